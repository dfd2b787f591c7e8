"""End to end (docs/gap.md): logs written by the B21 bridge driving the emulated B21r, in
lockstep in this process (the path of ``gprobot run --port emulate://``), then diagnosed.

Without an effect the only gap is the real timing difference between the base's sonar schedule
and the control loop: it must be named for what it is, the library's ``sonar_lag`` with exactly
the 12 sonars the emulated base reports one period late (read from the logs), never an invented
range noise; with it the simulator replays the logs with a sonar residual near zero.  An effect
the emulator carries is named."""
from pathlib import Path

import pytest

from gprobot.gap import diagnosis, recorder
from gprobot.sim import effects

PROGS = ["(IFLTE FR FL TL TR)", "(IFLTE FM MSD TL (IFLTE FR FL TL TR))"]
T = 30.0


@pytest.fixture(scope="module")
def tmp(tmp_path_factory):
    return tmp_path_factory.mktemp("gape2e")


BRIDGE_LAG = effects.SonarLag(mask=effects.sonar_mask(effects.BRIDGE_LATE_SONARS))


def _timing(doc) -> list:
    """The named effects that are the bridge's sonar timing: sonar_lag with exactly the 12 sonars."""
    return [e for e in doc["effects"] if e["name"] == "sonar_lag" and e["spec"] == BRIDGE_LAG.spec()]


@pytest.mark.parametrize("tracker", [None, (0.005, 0.005)], ids=["odometry", "tracker"])
def test_bridge_logs_without_an_effect_show_only_the_timing(tmp, tracker):
    d = Path(tmp) / f"null_{'trk' if tracker else 'odo'}"
    recorder.record_bridge(PROGS, "none", 2, d, seed=1, tracker_sigma=tracker, time_limit_s=T)
    doc = diagnosis.diagnose([d]).doc
    assert doc["pose_source"] == ("tracker" if tracker else "odometry")
    assert doc["verdict"] == "identified", doc["parts"]
    assert len(doc["effects"]) == 1 and _timing(doc), doc["effects"]       # the timing, and only it
    assert doc["spec"] == BRIDGE_LAG.spec()                               # what --effects would take
    assert effects.parse_spec(doc["spec"])[0].sonars() == (2, 3, 6, 7, 10, 11, 14, 15, 18, 19, 22, 23)
    sonar = doc["closure"]["levels"]["sonar_mean_abs_m"]                  # held-out, with the lag on
    # at odometry poses (exact here) only the 1 mm rounding of the readings is left; at tracker
    # poses the 5 mm tracker noise moves the simulated readings too
    assert sonar["before"] > 0.01 and sonar["after"] < (0.3 * sonar["before"] if tracker else 0.002), sonar
    assert doc["where"]["decision"]["mismatches"] == 0
    assert doc["parts"]["motion"]["status"] != "unexplained"
    assert not doc["where"]["timing"]["differs"]          # the bridge's loop keeps the 0.1 s period


def test_bridge_logs_with_an_emulated_effect_name_it(tmp):
    d = Path(tmp) / "latency"
    recorder.record_bridge(PROGS, "latency:latency_s=0.5", 2, d, seed=1, tracker_sigma=None, time_limit_s=T)
    doc = diagnosis.diagnose([d]).doc
    assert doc["verdict"] != "unexplained", doc["parts"]
    lat = doc["effects"][0]                               # the first in the one ranking is THE cause
    assert lat["name"] == "latency" and lat["rank"] == 1, doc["effects"]
    assert abs(lat["values"]["latency_s"] - 0.5) <= max(0.05, 2 * lat["uncertainty"]["latency_s"])
    assert "noise" not in {e["name"] for e in doc["effects"]}    # the sonar timing is not range noise
    assert _timing(doc), doc["effects"]                            # and it is named beside the latency
