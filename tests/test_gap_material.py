"""Gap diagnosis on physics it did not write (docs/gap.md): practical significance, nominal bands,
baseline mismatch, odometry as a nuisance, structure from the data, one ranking, end to end."""
from pathlib import Path

import numpy as np
import pytest

from gprobot import cli
from gprobot.errors import UsageError
from gprobot.gap import diagnosis, recorder, replay, tolerance
from gprobot.sim import effects as fx

PROGS = ["(IFLTE FR FL TL TR)",
         "(IFLTE FM MSD (IFLTE FR FL TL TR) (IFLTE BR EDG TR (IFLTE FR EDG TL RHALT)))"]
T = 40.0


@pytest.fixture(scope="module")
def tmp(tmp_path_factory):
    return tmp_path_factory.mktemp("gapm")


def _record(tmp, name, spec, **kw):
    d = Path(tmp) / name
    recorder.record(PROGS, spec, 2, d, seed=4, time_limit_s=T, **kw)
    return d


def _foreign(tmp, name, spec, tracker=True):
    from gprobot.foreign import generate
    d = Path(tmp) / name
    generate(PROGS, spec, 2, d, seed=3, tracker=tracker, time_limit_s=T)
    return d


# --- tolerances -----------------------------------------------------------------------
def test_nominal_bands_and_overrides(tmp, capsys):
    tol = tolerance.DEFAULT
    assert tol.is_nominal(fx.EFFECTS["beam"](half_deg=15.6))
    assert not tol.is_nominal(fx.EFFECTS["beam"](half_deg=17.0))
    assert tol.is_nominal(fx.EFFECTS["noise"](sigma_m=0.002, rel=0.002))
    assert not tol.is_nominal(fx.EFFECTS["noise"](sigma_m=0.002, rel=0.02))
    assert tol.is_nominal(fx.EFFECTS["turn_gain"](gain=0.99)) and not tol.is_nominal(fx.EFFECTS["turn_gain"](gain=0.9))
    assert tol.is_nominal(fx.EFFECTS["accel"](rot_rps2=0.0, trans_mps2=0.0))
    assert not tol.is_nominal(fx.EFFECTS["accel"](rot_rps2=2.0, trans_mps2=0.0))
    t2 = tolerance.parse_overrides(["turn_gain=0.2", "decision-flip-share=0.1"])
    assert t2.turn_gain == 0.2 and t2.decision_flip_share == 0.1 and t2.beam_half_deg == tol.beam_half_deg
    assert t2.is_nominal(fx.EFFECTS["turn_gain"](gain=0.9))
    for bad in (["bogus=1"], ["turn_gain"], ["turn_gain=abc"], ["turn_gain=-1"]):
        with pytest.raises(UsageError):
            tolerance.parse_overrides(bad)
    d = _record(tmp, "tolcli", "none", tracker_sigma=None)
    assert cli.main(["diagnose", str(d), "--tolerance", "bogus=1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("gprobot: error:") and "Traceback" not in err


# --- decision flips: THE interpreter on simulated readings ----------------------------------
def test_decision_flips_name_the_terminal_and_range(tmp):
    ls = replay.load_logs([_record(tmp, "flips", "none", tracker_sigma=None)])
    same = replay.decision_flips(ls, ls.sonar.copy())
    assert same["flips"] == 0 and same["share"] == 0.0
    S = ls.sonar.copy()
    S[:, 14:18] = 0.45                      # FR (sonars 15-18) sees a wall close by
    f = replay.decision_flips(ls, S)
    assert f["flips"] > 0
    assert max(f["by_terminal"], key=f["by_terminal"].get) == "FR"
    assert sum(b["flips"] for b in f["by_reference_range_m"]) == f["flips"]
    # a clear-decision margin only ever removes flips
    assert replay.decision_flips(ls, S, margin_m=0.05)["flips"] <= f["flips"]


# --- no material gap: statistically clear is not enough ----------------------------------
def test_foreign_null_is_no_material_gap(tmp):
    """Physics the diagnosis did not write (17-ray cones, 1 mm readings, 1 ms motion, per-run
    odometry errors, 0.5 deg tracker noise), with no effect: no material gap, nothing named."""
    doc = diagnosis.diagnose([_foreign(tmp, "fnull", "none")]).doc
    assert doc["verdict"] == "none", doc["parts"]
    assert doc["effects"] == []
    bm = doc["baseline_mismatch"]
    assert bm["material"] is False and "sensing" in bm["per_part"]
    assert bm["per_part"]["sensing"]["sonar_mean_abs_m"] > 0           # the mismatch is there, and reported
    assert doc["tolerances"]["decision_flip_share"] == tolerance.DEFAULT.decision_flip_share


def test_a_fitted_magnitude_within_its_band_is_not_an_effect(tmp):
    doc = diagnosis.diagnose([_record(tmp, "beam155", "beam:half_deg=15.5")]).doc
    assert doc["verdict"] == "none" and doc["effects"] == []


# --- structure from the data, ranking ---------------------------------------------------
def test_ring_groups_are_read_from_the_logs(tmp):
    """Foreign ring timing: 4 interleaved groups, one every 0.105 s (not the library's form)."""
    doc = diagnosis.diagnose([_foreign(tmp, "fring", "ring:period_s=0.42,groups=4")]).doc
    ring = doc["structure"]["ring"]
    assert ring["observed"] and ring["n_groups"] == 4
    groups = [set(g) for g in ring["groups_in_firing_order"]]
    assert sorted(groups, key=min) == [set(range(g + 1, 25, 4)) for g in range(4)]
    assert ring["cycle_s"] == pytest.approx(0.42, rel=0.02)
    assert doc["verdict"] == "identified" and doc["effects"][0]["name"] == "ring", doc["parts"]["sensing"]
    assert doc["effects"][0]["values"]["groups"] == 4
    assert doc["effects"][0]["rank"] == 1
    # the schedule is the effect's form: the corrected simulator fires the same groups
    spec = doc["effects"][0]["spec"]
    assert spec.startswith("ring:period_s=") and spec.endswith(",groups=4,interleave=1,order_step=1"), spec


def test_a_ring_schedule_read_from_the_logs_is_what_the_simulator_fires(tmp):
    """Contiguous blocks of 4 sonars, fired in the order 0, 5, 4, 3, 2, 1: the diagnosis names
    that schedule in its spec, and the simulator with it repeats readings where the logs do."""
    d = _foreign(tmp, "fring6", "ring:period_s=0.66,groups=6,interleave=0,order_step=5")
    doc = diagnosis.diagnose([d]).doc
    e = doc["effects"][0]
    assert e["name"] == "ring" and e["spec"].endswith(",groups=6,interleave=0,order_step=5"), e["spec"]
    ls = replay.load_logs([d])
    maxr = ls.robot.sonar_limit_m

    def agreement(spec):
        S = replay.predict_sonar(ls, fx.pack(fx.parse_spec(spec)))
        same = ls.log_of[1:] == ls.log_of[:-1]
        ok = same[:, None] & (ls.sonar[1:] < maxr - 1e-6) & (ls.sonar[:-1] < maxr - 1e-6)
        return ((S[1:] != S[:-1]) == (ls.sonar[1:] != ls.sonar[:-1]))[ok].mean()
    fitted = agreement(e["spec"])
    library = agreement(e["spec"].split(",groups")[0])   # the same period, the library's sequence
    assert fitted > 0.95 and fitted > library + 0.1, (fitted, library)


def test_effects_are_ranked_by_held_out_behaviour_explained(tmp):
    doc = diagnosis.diagnose([_record(tmp, "lat", "latency:latency_s=0.5")]).doc
    assert doc["verdict"] == "identified"
    e = doc["effects"][0]
    assert e["name"] == "latency" and e["rank"] == 1
    assert e["behaviour_gap_explained_heldout"] is not None
    g = e["behaviour_gap_heldout_m"]
    assert g["with_effect"] <= g["nominal"]


def test_odometry_errors_per_run_are_a_nuisance(tmp):
    """Odometry scale errors that differ from run to run: fitted per run and reported, and
    never the reason for an unexplained verdict."""
    dirs = []
    for r, (dist, head) in enumerate([(0.05, -0.04), (-0.05, 0.04)]):
        dirs.append(Path(tmp) / f"odo_run{r}")
        recorder.record(PROGS, f"odometry:distance={dist},heading={head}", 1, dirs[-1], seed=4, time_limit_s=T,
                        first_run=r)
    doc = diagnosis.diagnose(dirs).doc
    assert doc["verdict"] != "unexplained", doc["parts"]
    assert doc["parts"]["odometry"]["status"] in ("nuisance", "identified", "none")
    per_run = doc["where"]["odometry"]["per_run_fit"]
    assert per_run is not None
    dist = np.array(per_run["distance"])
    names = doc["logs"]["names"]
    first = np.array([("r000" in n) for n in names])
    assert np.all(np.abs(dist[first] - 0.05) < 0.015) and np.all(np.abs(dist[~first] + 0.05) < 0.015)
