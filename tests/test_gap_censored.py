"""A run cut short from outside (a guard's watchdog, the link, the operator) is not the
controller's behaviour: the diagnosis compares it with the simulator only up to its stop."""
import json
from pathlib import Path

import numpy as np
import pytest

from gprobot import outcome
from gprobot.gap import recorder, replay
from gprobot.sim import effects as fx_mod

PROGS = ["(IFLTE FR FL TL TR)"]
T = 30.0


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = Path(tmp_path_factory.mktemp("censored")) / "null"
    recorder.record(PROGS, "none", 1, d, seed=4, tracker_sigma=None, time_limit_s=T)
    return d


def _cut(src: Path, dst: Path, t_cut: float, reason: str) -> Path:
    """A copy of log ``src`` that stops at ``t_cut`` with ``reason``, as a guard's stop does."""
    lines = src.read_text().splitlines()
    steps = [ln for ln in lines[1:-1] if json.loads(ln)["t"] < t_cut - 1e-9]
    end = {"end": {"t": t_cut, "reason": reason, "survival_s": t_cut}}
    dst.mkdir(parents=True, exist_ok=True)
    (dst / src.name).write_text("\n".join([lines[0], *steps, json.dumps(end)]) + "\n")
    return dst


@pytest.mark.parametrize("reason", outcome.CENSORING[:-1])  # incomplete: set by a reader only
def test_a_run_stopped_from_outside_is_compared_up_to_its_stop(logs, tmp_path, reason):
    src = sorted(logs.glob("*.jsonl"))[0]
    full = replay.behaviour(replay.load_logs([logs]), fx_mod.pack(()))
    assert full.log_survival_s[0] > 15.0        # the uncut run lasts beyond the cut below
    cut = replay.behaviour(replay.load_logs([_cut(src, tmp_path / reason, 12.0, reason)]), fx_mod.pack(()))
    assert cut.censored_at_s[0] == pytest.approx(12.0)
    assert cut.sim_survival_s[0] == cut.log_survival_s[0] == pytest.approx(12.0)
    assert abs(cut.sim_raw[0] - cut.log_raw[0]) < 1e-3
    assert cut.path_distance_m[0] < 1e-5


def test_a_run_the_controller_ended_is_not_censored(logs, tmp_path):
    """The same cut told as a sonar abort is the controller's doing: the simulated run,
    which goes on, differs by the time it survives beyond it."""
    src = sorted(logs.glob("*.jsonl"))[0]
    b = replay.behaviour(replay.load_logs([_cut(src, tmp_path / "abort", 12.0, outcome.SONAR_ABORT)]),
                         fx_mod.pack(()))
    assert np.isnan(b.censored_at_s[0])
    assert b.sim_survival_s[0] - b.log_survival_s[0] > 3.0
