"""Gap diagnosis: recorder, where (replay), which (fit and verdict), bad input."""
import ast
import json
from pathlib import Path

import numpy as np
import pytest

from gprobot import cli, runlog
from gprobot.gap import diagnosis, recorder, replay, truth
from gprobot.sim import effects as fx_mod

PROGS = ["(IFLTE FR FL TL TR)",
         "(IFLTE FM MSD (IFLTE FR FL TL TR) (IFLTE BR EDG TR (IFLTE FR EDG TL RHALT)))"]
T = 40.0


def _record(tmp, name, spec, runs=2, tracker=recorder.TRACKER_SIGMA, progs=PROGS, env="corridor"):
    d = Path(tmp) / name
    recorder.record(progs, spec, runs, d, world=env, seed=4, tracker_sigma=tracker, time_limit_s=T)
    return d


@pytest.fixture(scope="module")
def tmp(tmp_path_factory):
    return tmp_path_factory.mktemp("gap")


# --- recorder -------------------------------------------------------------------
def test_recorder_writes_valid_logs_and_seals_the_truth(tmp):
    d = _record(tmp, "rec", "latency:latency_s=0.3;odometry:distance=0.05,heading=0")
    logs = runlog.read_runlogs(d)
    assert len(logs) == 4 and all(lg.complete for lg in logs)
    lg = logs[0]
    assert lg.header["pose_sources"] == ["odometry", "tracker"] and lg.n > 100
    assert lg.controller == PROGS[0] and lg.environment["name"] == "corridor"
    text = "".join(p.read_text() for p in d.glob("*.jsonl"))
    assert "latency" not in text and "odometry\": {" not in text        # the logs never name the effects
    sealed = d.with_name("rec.truth.json")
    assert "latency" not in sealed.read_text()                          # sealed, not plain text
    t = truth.unseal(sealed)
    assert t["effects"] == "latency:latency_s=0.3;odometry:distance=0.05,heading=0"
    # odometry drifts from the tracker (5 % distance scale), the tracker is noisy
    assert np.abs(lg.odometry[-1, :2] - lg.tracker[-1, :2]).max() > 0.05


def test_blind_draws_are_deterministic_and_cover_the_kinds():
    assert recorder.draw_blind(7) == recorder.draw_blind(7)
    kinds = {recorder.draw_blind(s)[0] for s in range(60)}
    assert kinds == set(recorder.BLIND_KINDS)
    assert recorder.draw_blind(3, "outside")[1][0].name == "crosstalk"
    assert recorder.draw_blind(3, "null")[1] == ()


def test_the_diagnosis_never_imports_the_truth():
    src = Path(diagnosis.__file__).parent
    for mod in ("diagnosis", "replay", "fit", "closure", "report"):
        tree = ast.parse((src / f"{mod}.py").read_text())
        names = {a.name for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom)) for a in n.names}
        mods = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
        assert "truth" not in names and not any(m and m.endswith("truth") for m in mods), mod


# --- where: a null pseudo-reality replays exactly -----------------------------------
def test_null_pseudo_reality_has_no_residual(tmp):
    d = _record(tmp, "null_odo", "none", tracker=None)
    ls = replay.load_logs([d])
    assert ls.pose_source == "odometry"
    f0 = fx_mod.pack(())
    assert np.count_nonzero(replay.decision_residual(ls)) == 0          # decision: exactly zero
    assert np.abs(ls.sonar - replay.predict_sonar(ls, f0)).max() < 1e-4  # sensing: log rounding only
    assert np.nanmax(np.abs(replay.motion_residual(ls, f0))) < 1e-5     # actuation
    b = replay.behaviour(ls, f0)
    assert np.array_equal(b.sim_survival_s, b.log_survival_s) and b.path_distance_m.max() < 1e-5


@pytest.mark.parametrize("spec", ["sonar_lag:mask=6710886", "sonar_lag:mask=6710886;ring:period_s=0.5",
                                  "ring:period_s=0.7", "ring:period_s=0.42,groups=4,interleave=1,order_step=3"])
def test_the_replay_applies_the_sensing_timing_exactly_as_the_kernel(tmp, spec):
    """Sonar lag and ring timing (one rule each, ``pieces``; a ring-fired sonar at the pose of
    its firing, between two logged poses) replayed at the logged poses give the logged readings:
    the replay and the simulator share the pieces, not copies."""
    d = _record(tmp, "timing_" + spec.replace(":", "_").replace(";", "_").replace("=", ""), spec, tracker=None)
    ls = replay.load_logs([d])
    S = replay.predict_sonar(ls, fx_mod.pack(fx_mod.parse_spec(spec)))
    assert np.abs(ls.sonar - S).max() < 1e-4                             # log rounding only
    assert np.abs(ls.sonar - replay.predict_sonar(ls, fx_mod.pack(()))).max() > 0.01   # and it matters


def test_null_with_tracker_noise_is_no_gap(tmp):
    doc = diagnosis.diagnose([_record(tmp, "null_trk", "none")]).doc
    assert doc["verdict"] == "none" and doc["effects"] == []
    assert doc["where"]["decision"]["mismatches"] == 0


# --- which: clear effects are identified, out-of-library is not ----------------------------
@pytest.mark.parametrize("spec, name, param, true", [
    ("latency:latency_s=0.4", "latency", "latency_s", 0.4),
    ("specular:critical_deg=25,multipath=0", "specular", "critical_deg", 25.0),
    ("speed:scale=0.8", "speed", "scale", 0.8),
    ("odometry:distance=0.06,heading=0", "odometry", "distance", 0.06),
])
def test_clear_effects_are_identified_near_their_magnitude(tmp, spec, name, param, true):
    doc = diagnosis.diagnose([_record(tmp, name, spec)]).doc
    assert doc["verdict"] == "identified", doc["parts"]
    found = {e["name"]: e for e in doc["effects"]}
    assert name in found and len(found) == 1
    v, u = found[name]["values"][param], found[name]["uncertainty"][param]
    assert abs(v - true) <= max(0.1 * abs(true), 2 * u)


def test_crosstalk_is_unexplained(tmp):
    doc = diagnosis.diagnose([_record(tmp, "xtalk", "crosstalk:p=0.3")]).doc
    assert doc["verdict"] == "unexplained"
    assert doc["parts"]["sensing"]["status"] == "unexplained"


def test_truncated_logs_are_used_and_flagged(tmp):
    d = _record(tmp, "trunc", "latency:latency_s=0.4")
    p = sorted(d.glob("*.jsonl"))[0]
    lines = p.read_text().splitlines(keepends=True)
    p.write_text("".join(lines[:150]) + lines[150][:20])                 # cut mid-line, no end line
    dg = diagnosis.diagnose([d])
    assert dg.doc["verdict"] == "identified"
    assert p.name in dg.doc["logs"]["truncated"]
    assert any("truncated" in w for w in dg.doc["warnings"])
    assert dg.ls.logs[0].n == 149


def test_report_and_json_from_the_cli(tmp, capsys):
    d = _record(tmp, "cli", "latency:latency_s=0.4")
    assert cli.main(["diagnose", str(d), "--json", "--report", str(tmp / "rep")]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["schema"] == 1 and doc["verdict"] == "identified"
    assert (tmp / "rep" / "report.md").is_file() and (tmp / "rep" / "residual_map.png").is_file()


# --- bad input: one line, exit 2 ----------------------------------------------------------
def test_bad_input_is_a_clear_message(tmp, capsys):
    good = _record(tmp, "bad_good", "none", runs=1)
    other = _record(tmp, "bad_large", "none", runs=1, env="large", progs=PROGS[:1])
    cases = {
        "mixed": ["diagnose", str(good), str(other)],
        "wrong env": ["diagnose", str(good), "--env", "large"],
        "missing": ["diagnose", str(tmp / "nowhere")],
    }
    corrupt = tmp / "corrupt"
    corrupt.mkdir()
    src = sorted(good.glob("*.jsonl"))[0].read_text().splitlines()
    (corrupt / "a.jsonl").write_text("\n".join(src[:5] + ["{not json"] + src[5:]) + "\n")
    cases["corrupt"] = ["diagnose", str(corrupt)]
    noparse = tmp / "noparse"
    noparse.mkdir()
    h = json.loads(src[0])
    h["controller"] = "(IFLTE FR FL TL)"
    (noparse / "a.jsonl").write_text("\n".join([json.dumps(h)] + src[1:]) + "\n")
    cases["controller"] = ["diagnose", str(noparse)]
    one = tmp / "one"
    one.mkdir()
    (one / "a.jsonl").write_text("\n".join(src) + "\n")
    cases["too few"] = ["diagnose", str(one)]
    for what, argv in cases.items():
        assert cli.main(argv) == 2, what
        err = capsys.readouterr().err
        assert err.startswith("gprobot: error:") and "Traceback" not in err, (what, err)
    assert cli.main(["record", "(IFLTE FR", "--log", str(tmp / "x")]) == 2


def test_record_cli_blind_seals_what_it_drew(tmp, capsys):
    log = tmp / "blind_cli"
    assert cli.main(["record", PROGS[0], "--blind", "11", "--runs", "2", "--log", str(log),
                     "--time-limit", "10", "--tracker"]) == 0
    assert "hidden (blind)" in capsys.readouterr().out
    t = truth.unseal(tmp / "blind_cli.truth.json")
    kind, effects = recorder.draw_blind(11)
    assert t["blind_seed"] == 11 and t["kind"] == kind
    assert len(list(log.glob("*.jsonl"))) == 2
    assert cli.main(["record", PROGS[0], "--blind", "11", "--effects", "latency:latency_s=0.1",
                     "--log", str(tmp / "blind_cli2")]) == 2
