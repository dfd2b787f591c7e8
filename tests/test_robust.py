"""Robust evaluation across simulator configurations (gprobot/robust.py, docs/robust.md)."""
import json

import numpy as np
import pytest

from gprobot import robust
from gprobot.config import RobotConfig
from gprobot.errors import UsageError
from gprobot.sim import effects as fx
from gprobot.sim.simulator import Simulator
from gprobot.tree import Population

from _robust_util import experiment, run_cli, run_cli_stopped

PROGRAMS = ["(IFLTE FR FL TL TR)", "(IFLTE FL EDG TR (IFLTE FR EDG TL RHALT))", "TL", "(IFLTE BL FL FL TL)",
            "(PROGN2 FM TR)"]
SHORT = RobotConfig(time_limit_s=30.0)
GRID27 = "grid:noise:sigma_m=0.01|0.03|0.05;latency:latency_s=0.1|0.3|0.5;turn_gain:gain=0.8|1|1.2"


# --------------------------------------------------------------------------- specs
def test_grid_is_the_product_in_order():
    cs = robust.parse(GRID27)
    assert len(cs) == 27 and set(cs.kinds) == {"grid"}
    got = [(c[0].sigma_m, c[1].latency_s, c[2].gain) for c in cs.configurations]
    want = [(a, b, c) for a in (0.01, 0.03, 0.05) for b in (0.1, 0.3, 0.5) for c in (0.8, 1.0, 1.2)]
    assert got == want
    # unnamed parameters keep the effect's defaults, as --effects does
    assert all(c[0].rel == fx.RangeNoise().rel for c in cs.configurations)
    assert cs.specs()[0] == "noise:sigma_m=0.01,rel=0.01;latency:latency_s=0.1;turn_gain:gain=0.8"


def test_random_draws_lie_in_their_ranges_and_follow_the_seed():
    spec = "random:40:latency:latency_s=0.1..1.0;turn_gain:gain=0.6..0.95|1.05..1.4;specular:multipath=0..1"
    a, b, c = robust.parse(spec, seed=5), robust.parse(spec, seed=5), robust.parse(spec, seed=6)
    assert len(a) == 40 and a.configurations == b.configurations and a.configurations != c.configurations
    lat = np.array([x[0].latency_s for x in a.configurations])
    gain = np.array([x[1].gain for x in a.configurations])
    mp = {x[2].multipath for x in a.configurations}
    assert lat.min() >= 0.1 and lat.max() <= 1.0 and np.ptp(lat) > 0.3
    assert np.all(((gain >= 0.6) & (gain <= 0.95)) | ((gain >= 1.05) & (gain <= 1.4)))
    assert (gain < 1).any() and (gain > 1).any()
    assert mp == {0, 1}
    assert all(x[2].critical_deg == fx.SpecularReflection().critical_deg for x in a.configurations)


def _diag(tmp_path, doc, name="d.json"):
    p = tmp_path / name
    p.write_text(json.dumps(doc))
    return p


def test_diagnosis_draws_follow_the_fitted_magnitudes(tmp_path):
    doc = {"schema": 1, "verdict": "identified", "spec": "latency:latency_s=0.6",
           "effects": [{"name": "latency", "part": "actuation", "values": {"latency_s": 0.6},
                        "uncertainty": {"latency_s": 0.05}, "rank": 1},
                       {"name": "turn_gain", "values": {"gain": 1.2}}],        # no uncertainty: exact
           "ambiguous_with": []}
    cs = robust.parse(f"{_diag(tmp_path, doc)}:200", seed=3)
    assert len(cs) == 200 and set(cs.kinds) == {"diagnosis"}
    lat = np.array([c[0].latency_s for c in cs.configurations])
    assert abs(lat.mean() - 0.6) < 0.015 and 0.03 < lat.std() < 0.07
    assert {c[1].gain for c in cs.configurations} == {1.2}
    assert len(robust.parse(str(_diag(tmp_path, doc)), seed=3)) == robust.DEFAULT_DIAGNOSIS_DRAWS


def test_ambiguous_diagnosis_switches_the_rival_on_in_some_draws(tmp_path):
    doc = {"verdict": "ambiguous", "effects": [{"name": "turn_gain", "values": {"gain": 0.8},
                                                "uncertainty": {"gain": 0.01}}],
           "ambiguous_with": ["speed", "not_an_effect"]}
    cs = robust.parse(f"{_diag(tmp_path, doc)}:60", seed=1)
    with_speed = [c for c in cs.configurations if len(c) == 2]
    assert 10 < len(with_speed) < 50
    assert all(c[1].name == "speed" and 0.6 <= c[1].scale <= 1.3 for c in with_speed)


def test_a_diagnosis_without_effects_gives_the_nominal_simulator(tmp_path):
    cs = robust.parse(f"{_diag(tmp_path, {'verdict': 'none', 'effects': []})}:3")
    assert cs.configurations == ((), (), ()) and cs.specs() == ["none"] * 3


def test_union_and_round_trip_through_settings(tmp_path):
    cs = robust.parse("grid:latency:latency_s=0|0.5 & random:3:turn_gain:gain=0.7..1.3", seed=2)
    assert cs.kinds == ("grid",) * 2 + ("random",) * 3
    back = robust.from_json(cs.spec, json.loads(json.dumps(robust.to_json(cs))), cs.kinds)
    assert back.configurations == cs.configurations


@pytest.mark.parametrize("spec, message", [
    ("", "empty robust spec"),
    ("grid:warp:x=1", "unknown effect 'warp'"),
    ("grid:latency:latency_s=0.1..0.3", "not a range"),
    ("grid:latency:delay=1", "bad parameter 'delay=1'"),
    ("grid:latency:latency_s=fast", "must be a number"),
    ("grid:latency:latency_s=9", "outside its range"),
    ("grid:latency:latency_s=1;latency:latency_s=2", "given twice"),
    ("random:0:latency:latency_s=0..1", "at least 1"),
    ("random:many:latency:latency_s=0..1", "needs the number of draws"),
    ("random:3:latency:latency_s=1..0", "runs backwards"),
    ("random:3:latency:latency_s=0..5", "outside its range"),
    ("random:3:specular:multipath=0.2..0.8", "holds none"),
    ("grid:latency:latency_s=0|1 & ", "empty part"),
    ("gird:latency:latency_s=1", "bad robust spec"),
    ("nofile.json", "no such diagnosis file"),
    ("grid:" + ";".join(f"{n}" for n in ("latency", "turn_gain")) + ";noise:sigma_m=" + "|".join(["0.01"] * 1001),
     "at most"),
])
def test_bad_specs_are_one_line_usage_errors(spec, message):
    with pytest.raises(UsageError, match=message):
        robust.parse(spec)


def test_bad_diagnosis_files_are_usage_errors(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(UsageError, match="cannot read"):
        robust.parse(str(bad))
    with pytest.raises(UsageError, match="not a 'gprobot diagnose --json' document"):
        robust.parse(str(_diag(tmp_path, {"effects": "latency"})))
    with pytest.raises(UsageError, match="has no name and values"):
        robust.parse(str(_diag(tmp_path, {"effects": [{"name": "latency"}]})))
    with pytest.raises(UsageError, match="unknown effect 'warp'"):
        robust.parse(str(_diag(tmp_path, {"effects": [{"name": "warp", "values": {"x": 1}}]})))


def test_diagnosis_values_without_a_slot_are_left_out(tmp_path):
    doc = {"effects": [{"name": "ring", "values": {"period_s": 0.4, "groups": 4, "group_interval_s": 0.1},
                        "uncertainty": {"period_s": 0.0, "groups": 0.0}}]}
    # group_interval_s has no slot; groups is the ring's form (its firing schedule) and is kept
    assert robust.parse(f"{_diag(tmp_path, doc)}:2").configurations == ((fx.RingFiring(period_s=0.4, groups=4),),) * 2


@pytest.mark.parametrize("rule", ["median", "q", "q1.5", "q-0.1", "worst-case"])
def test_bad_rules(rule):
    with pytest.raises(UsageError, match="bad robust rule"):
        robust.parse_rule(rule)


# --------------------------------------------------------------------------- aggregation
def test_rules_on_a_known_table():
    raw = np.array([[0.1, 0.5], [0.2, 0.1], [0.9, 0.3], [0.4, 0.2]])
    assert np.allclose(robust.aggregate(raw, "mean"), [0.4, 0.275])
    assert np.allclose(robust.aggregate(raw, "worst"), [0.9, 0.5])
    assert np.allclose(robust.aggregate(raw, "q0"), [0.9, 0.5])
    assert np.allclose(robust.aggregate(raw, "q1"), [0.1, 0.1])
    # q0.25: a quarter of the configurations do worse; sorted raw of column 0: .1 .2 .4 .9 -> 0.75 quantile
    assert np.allclose(robust.aggregate(raw, "q0.25"), [0.525, 0.35])


@pytest.mark.parametrize("rule", ["mean", "worst", "q0.25"])
def test_robust_fitness_equals_the_hand_aggregated_simulators(rule):
    cs = robust.parse("grid:latency:latency_s=0|0.6;turn_gain:gain=0.7|1.3", seed=0)
    rf = robust.RobustFitness(cs, rule, "corridor", cases=2, robot=SHORT, base_effects="noise:sigma_m=0.02",
                              seed=4, threads=1)
    pop = Population.from_sexprs(PROGRAMS)
    got = rf(pop, 0)
    sims = [Simulator("corridor", cases=2, robot=SHORT, seed=4, threads=1, memo=False,
                      effects=(fx.RangeNoise(sigma_m=0.02),) + c) for c in cs.configurations]
    per = [s.evaluate_cases(pop) for s in sims]
    raw = np.stack([p.raw for p in per])
    assert np.array_equal(got.raw, robust.aggregate(raw, rule))
    assert np.array_equal(got.extras["success"], np.all([p.success for p in per], axis=0))
    assert np.allclose(got.extras["success_share"], np.mean([p.success for p in per], axis=0))
    surv = np.stack([p.survival_s.mean(axis=1) for p in per])
    assert np.allclose(got.extras["survival_s"], surv.mean(axis=0))
    assert np.allclose(got.extras["worst_survival_s"], surv.min(axis=0))
    # the configurations really differ for these programs (else the test proves little)
    assert np.ptp(raw, axis=0).max() > 0.01
    assert rf(pop, 1).raw.tolist() == got.raw.tolist()          # cached, same answer


def test_a_configuration_overrides_the_base_effect_of_the_same_name():
    base = (fx.CommandLatency(latency_s=0.9), fx.RangeNoise())
    assert robust.merged(base, (fx.CommandLatency(latency_s=0.1),)) == (fx.RangeNoise(), fx.CommandLatency(latency_s=0.1))


# --------------------------------------------------------------------------- runs
_THREADS_SCRIPT = """
import json, sys
import numba
assert numba.config.NUMBA_NUM_THREADS == 2, numba.config.NUMBA_NUM_THREADS
asked = []
_set = numba.set_num_threads
numba.set_num_threads = lambda n: (asked.append(int(n)), _set(n))[1]
from gprobot import evolve, robust
from gprobot.config import GPConfig, RobotConfig
out = {}
for threads, seed in ((1, 7), (2, 7), (1, 8)):
    del asked[:]
    cs = robust.parse("random:3:latency:latency_s=0..0.8;turn_gain:gain=0.7..1.3;noise:sigma_m=0.05", seed=seed)
    rf = robust.RobustFitness(cs, "q0.25", "corridor", cases=2, robot=RobotConfig(time_limit_s=30.0), seed=seed,
                              threads=threads)
    res = evolve.run(GPConfig(population=12, generations=3, fitness_cases=2, tournament_size=3), rf, seed)
    out[f"{threads},{seed}"] = {"history": res.history, "asked": sorted(set(asked))}
json.dump(out, sys.stdout)
"""


def test_same_seed_same_run_for_any_thread_count():
    """In a child that numba lets use 2 threads, whatever this process was limited to."""
    from two_threads import run_with_two_threads
    out = run_with_two_threads(_THREADS_SCRIPT)
    assert out["2,7"]["asked"] == [2] and 1 in out["1,7"]["asked"]     # really 2 threads, then 1
    assert out["1,7"]["history"] == out["2,7"]["history"]
    assert out["1,8"]["history"] != out["1,7"]["history"]


ROBUST_CLI = ("--robust", "grid:latency:latency_s=0|0.5", "--robust-rule", "worst", "--population", "10",
              "--generations", "2", "--fitness-cases", "1", "--seed", "5", "--no-progress", "--threads", "1")


def test_cli_robust_run_and_resume(tmp_path, capsys, monkeypatch):
    whole = tmp_path / "whole"
    assert run_cli("evolve", *ROBUST_CLI, "--out", whole) == 0
    out = capsys.readouterr().out
    assert "robust    2 configurations (grid:latency:latency_s=0|0.5), rule worst" in out
    stats = [json.loads(x) for x in (whole / "stats.jsonl").read_text().splitlines()]
    assert len(stats) == 2 and "mean_success_share" in stats[0] and "best_worst_survival_s" in stats[0]

    # stop a second run after its first generation (the checkpoint is written before progress is called)
    cut = tmp_path / "cut"
    assert run_cli_stopped("evolve", *ROBUST_CLI, "--out", cut) == 130       # the CLI's exit status for Ctrl-C
    assert len((cut / "stats.jsonl").read_text().splitlines()) == 1
    assert run_cli("evolve", "--resume", cut, "--no-progress") == 0
    assert (cut / "stats.jsonl").read_text() == (whole / "stats.jsonl").read_text()
    assert (cut / "best.sexpr").read_text() == (whole / "best.sexpr").read_text()
    capsys.readouterr()
    # the resumed run keeps its robust settings; giving them again is refused
    assert run_cli("evolve", "--resume", cut, "--robust", "grid:latency:latency_s=0") == 2
    assert "--robust" in capsys.readouterr().err


def test_cli_bad_robust_input_exits_2(tmp_path, capsys):
    assert run_cli("evolve", "--robust", "grid:latency:latency_s=0..1", "--out", tmp_path / "a") == 2
    assert "not a range" in capsys.readouterr().err
    assert run_cli("evolve", "--robust", "grid:latency:latency_s=0", "--robust-rule", "best",
                   "--out", tmp_path / "b") == 2
    assert "bad robust rule" in capsys.readouterr().err
    assert run_cli("evolve", "--robust-rule", "mean", "--out", tmp_path / "c") == 2
    assert "goes with --robust" in capsys.readouterr().err


CANNED_DIAGNOSIS = {"verdict": "ambiguous", "spec": "latency:latency_s=0.3",
                    "effects": [{"name": "latency", "values": {"latency_s": 0.3}, "uncertainty": {"latency_s": 0.05}}],
                    "ambiguous_with": ["turn_gain"], "seconds": 0.0}


def test_experiment_smoke(tmp_path, monkeypatch):
    """The whole pipeline at tiny sizes.  The diagnosis itself is tested in test_gap.py and costs a
    minute here, so a canned (ambiguous) diagnosis stands in for it."""
    import numba
    robust_transfer = experiment()
    monkeypatch.setenv("NUMBA_NUM_THREADS", str(numba.config.NUMBA_NUM_THREADS))
    monkeypatch.setattr(robust_transfer, "diagnose_task", lambda t: dict(CANNED_DIAGNOSIS))
    assert robust_transfer.main(["--tiny", "--out", str(tmp_path), "--workers", "1", "--validate", "2"]) == 0
    doc = json.loads((tmp_path / "robust_transfer_quick.json").read_text())
    for m in robust_transfer.METHODS:        # champion validation in every set, nominal included
        v = doc["selection"][m]
        assert v["champion_survived"] <= v["tests"] and v["best_survived"] <= v["tests"]
        assert 0 <= v["runs_where_champion_differs"] <= v["runs"] and 0 <= v["paired_permutation_p_per_run"] <= 1
        assert 0 <= v["margin_survived"] <= v["tests"] and 0 <= v["margin_vs_best_paired_p_per_run"] <= 1
        if v["runs_where_champion_differs"] == 0:      # nothing to switch: all three picks are one program
            assert v["margin_survived"] == v["best_survived"] == v["champion_survived"]
    assert set(doc["validation_timing"]) == set(robust_transfer.METHODS)
    chk = robust_transfer.overfit_check(doc)          # the champions on training and fresh poses
    assert len(chk["rows"]) == len(doc["best_programs"])
    assert all(0 <= r[k] <= 1 for r in chk["rows"] for k in ("train", "fresh", "test"))
    nominal = next(r for r in chk["rows"] if r["run"].startswith("nominal|"))
    assert nominal["test"] == np.mean(doc["table"][0]["cells"]["g0-single"]["per_run_survived"][:1] +
                                      doc["table"][0]["cells"]["f0-single"]["per_run_survived"][:1]) / 10
    assert [r["method"] for r in doc["table"]] == list(robust_transfer.METHODS)
    assert {r["generator"] for r in doc["realities"]} == {"gprobot", "foreign"}
    for r in doc["table"]:
        for c in r["cells"].values():
            assert 0 <= c["survived"] <= c["tests"] == 10 and c["survived"] == sum(c["per_run_survived"])
    for t in doc["per_reality"]:
        for m in robust_transfer.METHODS[1:]:
            assert 0 <= t[m]["fisher_p_pooled"] <= 1 and 0 <= t[m]["permutation_p_per_run"] <= 1
    assert (tmp_path / "robust_transfer_quick.png").exists()
    assert "| robust-diagnosis |" in (tmp_path / "robust_transfer_quick_table.md").read_text()
