"""Per-configuration start poses of a robust run (RobustConfig.poses, docs/robust.md) and the
experiment's ceiling check (controllers on the test poses without a reality gap)."""
import json

import numpy as np
import pytest

from gprobot import robust
from gprobot.config import RobotConfig, RobustConfig
from gprobot.errors import UsageError
from gprobot.sim.simulator import Simulator
from gprobot.sim.world import load_world
from gprobot.tree import Population

from _robust_util import experiment, run_cli, run_cli_stopped, run_tiny_experiment

PROGRAMS = ["(IFLTE FR FL TL TR)", "(IFLTE FL EDG TR (IFLTE FR EDG TL RHALT))", "TL", "(IFLTE BL FL FL TL)"]
SHORT = RobotConfig(time_limit_s=20.0)
GRID = "grid:latency:latency_s=0|0.6;turn_gain:gain=0.7|1.3"


def test_configuration_poses_cycle_through_every_start_pose_jittered():
    world = load_world("corridor")
    base = world.start_poses
    ps = robust.configuration_poses(world, 3, 4, seed=11)
    assert len(ps) == 4 and all(p.shape == (3, 3) for p in ps)
    assert np.array_equal(ps[0], base[:3])                      # configuration 0: the plain run's cases
    seen = set()
    for i in range(1, 4):
        for j, q in enumerate(ps[i]):
            b = base[(i * 3 + j) % len(base)]
            d = q - b
            assert abs(d[0]) <= 0.2 and abs(d[1]) <= 0.08 and abs(d[2]) <= 0.35     # the recorder's jitter
            assert np.abs(q[None, :] - base).max(axis=1).min() > 0              # never an environment pose
            seen.add((i * 3 + j) % len(base))
    assert seen == set(range(len(base)))                       # 9 jittered poses reach all 5 starts
    flat = np.concatenate(ps)
    assert len(np.unique(flat.round(12), axis=0)) == len(flat)  # no two cases share a pose
    again = robust.configuration_poses(world, 3, 4, seed=11)
    assert all(np.array_equal(a, b) for a, b in zip(ps, again))
    other = robust.configuration_poses(world, 3, 4, seed=12)
    assert not np.array_equal(ps[1], other[1]) and np.array_equal(ps[0], other[0])
    with pytest.raises(ValueError):
        robust.configuration_poses(world, 6, 2, seed=1)        # more cases than start poses
    with pytest.raises(ValueError):
        robust.configuration_poses(world, base[:2], 2, seed=1)  # explicit poses


@pytest.mark.parametrize("rule", ["mean", "q0.25"])
def test_per_configuration_fitness_equals_each_simulator_on_its_own_poses(rule):
    cs = robust.parse(GRID, seed=0)
    rf = robust.RobustFitness(cs, rule, "corridor", cases=2, robot=SHORT, seed=4, threads=1, poses="per-configuration")
    poses = robust.configuration_poses(load_world("corridor"), 2, len(cs), seed=4)
    pop = Population.from_sexprs(PROGRAMS)
    got = rf(pop, 0)
    per = [Simulator("corridor", cases=p, robot=SHORT, seed=4, threads=1, memo=False, effects=c).evaluate_cases(pop)
           for c, p in zip(cs.configurations, poses)]
    assert np.array_equal(got.raw, robust.aggregate(np.stack([p.raw for p in per]), rule))
    assert np.array_equal(got.extras["success"], np.all([p.success for p in per], axis=0))
    shared = robust.RobustFitness(cs, rule, "corridor", cases=2, robot=SHORT, seed=4, threads=1)
    assert all(np.array_equal(s.starts, shared.simulators[0].starts) for s in shared.simulators)
    assert not np.array_equal(shared(pop, 0).raw, got.raw)     # the poses matter for these programs
    assert np.array_equal(rf.starts, shared.starts)            # configuration 0 keeps the plain cases
    with pytest.raises(ValueError):
        robust.RobustFitness(cs, rule, "corridor", cases=2, poses="everywhere")


def test_settings_store_the_poses_only_when_not_the_default():
    assert RobustConfig().poses == "shared"
    plain = robust.cli_settings(GRID, None, 3)
    assert "robust_poses" not in plain                      # a run without the option = a run from before it
    assert robust.cli_settings(GRID, None, 3, "shared") == plain
    pc = robust.cli_settings(GRID, None, 3, "per-configuration")
    assert pc == {**plain, "robust_poses": "per-configuration"}
    from gprobot.config import GPConfig
    fit = robust.fitness_from_settings(pc, load_world("corridor"), GPConfig(fitness_cases=2), 3, threads=1)
    assert fit.poses == "per-configuration" and not np.array_equal(fit.simulators[1].starts, fit.simulators[0].starts)
    assert "start poses per configuration" in robust.summary_line(pc)
    with pytest.raises(UsageError):
        robust.cli_settings(None, None, 3, "per-configuration")
    with pytest.raises(UsageError):
        robust.cli_settings(GRID, None, 3, "sometimes")


CLI = ("--robust", "grid:latency:latency_s=0|0.5", "--robust-poses", "per-configuration", "--population", "8",
       "--generations", "2", "--fitness-cases", "1", "--seed", "5", "--no-progress", "--threads", "1")


def test_cli_per_configuration_run_resumes_exactly(tmp_path, capsys, monkeypatch):
    whole = tmp_path / "whole"
    assert run_cli("evolve", *CLI, "--out", whole) == 0
    assert "start poses per configuration" in capsys.readouterr().out
    cut = tmp_path / "cut"
    assert run_cli_stopped("evolve", *CLI, "--out", cut) == 130
    assert run_cli("evolve", "--resume", cut, "--no-progress") == 0
    assert (cut / "stats.jsonl").read_text() == (whole / "stats.jsonl").read_text()
    shared = tmp_path / "shared"
    args = list(CLI)
    args[args.index("per-configuration")] = "shared"
    assert run_cli("evolve", *args, "--out", shared) == 0
    assert (shared / "stats.jsonl").read_text() != (whole / "stats.jsonl").read_text()
    capsys.readouterr()
    assert run_cli("evolve", "--resume", cut, "--robust-poses", "shared") == 2
    assert run_cli("evolve", "--robust-poses", "per-configuration", "--out", tmp_path / "x") == 2
    assert "goes with --robust" in capsys.readouterr().err


def test_ceiling_tests_on_the_test_poses_in_the_training_simulators():
    """The ceiling's counts are the tests' own (same poses, same noise seed) in a reality with the
    training configuration's effects: checked against test_in directly."""
    rt = experiment()
    T, seed = 30.0, 1
    grid = "grid:latency:latency_s=0|1"
    prog = "(IFLTE FL EDG TR (IFLTE FR EDG TL RHALT))"
    diag = {"verdict": "identified", "spec": "latency:latency_s=0.6",
            "effects": [{"name": "latency", "values": {"latency_s": 0.6}, "uncertainty": {}}], "ambiguous_with": []}
    reals = [{"key": "g0-single", "generator": "gprobot", "spec": "none", "diagnosis": diag}]
    cell = {"g0-single": {"per_run_survived": [7]}}
    doc = {"settings": {"seed": seed, "time_limit_s": T, "gp_seeds": [101], "grid": grid, "diag_n": 2,
                        "random": "random:2:latency:latency_s=0..1"},
           "realities": reals, "table": [{"method": m, "cells": cell} for m in rt.METHODS],
           "best_programs": {f"{m}|{'g0-single' if m in ('corrected', 'robust-diagnosis') else '*'}|101": prog
                             for m in rt.METHODS}}
    out = rt.ceiling_check(doc)
    ts = seed * 1000 + 17
    direct = lambda spec: sum(rt.test_in(prog, {"generator": "gprobot", "spec": spec}, T, ts))
    by = {r["method"]: r for r in out["rows"]}
    assert by["nominal"]["own"] == [direct("none")] and by["nominal"]["nominal"] == direct("none")
    assert by["robust-grid"]["own"] == [direct("latency:latency_s=0"), direct("latency:latency_s=1")]
    assert by["corrected"]["own"] == [direct("latency:latency_s=0.6")]
    assert by["robust-grid"]["own"][0] != by["robust-grid"]["own"][1]   # the configurations differ here
    assert by["corrected"]["tests"] == {"g0-single": 7}
    s = out["summary"]["robust-grid"]
    assert s["own_configurations_passing"] == np.mean([x >= 8 for x in by["robust-grid"]["own"]])
    assert s["pairs_passing_tests"] == 0.0                    # 7 of 10 is not a pass
    assert "| robust-grid |" in rt.ceiling_markdown(out)


def test_experiment_with_per_configuration_poses_and_the_pose_control(tmp_path, monkeypatch):
    """The pipeline at tiny size with --robust-poses per-configuration and --pose-control (a canned
    diagnosis stands in for the real one, as in test_robust.py)."""
    rt, doc, by = run_tiny_experiment(tmp_path, monkeypatch, "--robust-poses", "per-configuration", "--pose-control")
    assert [r["method"] for r in doc["table"]] == list(rt.BASE_METHODS) + [rt.POSE_CONTROL]
    assert doc["settings"]["robust_poses"] == "per-configuration"
    # only the robust sets and the control run per-configuration poses; nominal and corrected keep their tasks
    assert all(by[m].get("robust_poses") == "per-configuration" for m in rt.ROBUST + (rt.POSE_CONTROL,))
    assert "robust_poses" not in by["nominal"] and "robust_poses" not in by["corrected"]
    assert by[rt.POSE_CONTROL]["configurations"] == [[]] * rt.POSE_CONTROL_N
    assert rt.POSE_CONTROL in doc["across_realities"]
    assert "| nominal-poses |" in (tmp_path / "robust_transfer_quick_table.md").read_text()
    # the same tasks from the cache, without the control
    assert rt.main(["--tiny", "--out", str(tmp_path), "--workers", "1", "--robust-poses", "per-configuration"]) == 0
    assert [r["method"] for r in json.loads((tmp_path / "robust_transfer_quick.json").read_text())["table"]] == \
        list(rt.BASE_METHODS)
    assert rt.METHODS == rt.BASE_METHODS                      # the control is not left on for the next run


def test_compare_runs_pairs_the_same_gp_runs():
    rt = experiment()
    def doc(grid, diag):
        return {"settings": {"seeds": 2}, "table": [
            {"method": "robust-grid", "cells": {"r1": {"per_run_survived": grid[0]}, "r2": {"per_run_survived": grid[1]}}},
            {"method": "robust-diagnosis", "cells": {"r1": {"per_run_survived": diag[0]}, "r2": {"per_run_survived": diag[1]}}}]}
    a = doc([[2, 9], [3, 8]], [[5, 5], [5, 5]])
    b = doc([[9, 9], [8, 7]], [[9, 5], [5, 5]])
    out = rt.compare_runs(a, b)
    g = out["robust-grid"]     # one run per seed, tested in both realities: seed 0 +12, seed 1 -1
    assert (g["a_survived"], g["b_survived"], g["tests"], g["runs"]) == (22, 33, 40, 2)
    assert (g["runs_better"], g["runs_worse"]) == (1, 1)
    assert g["a_pairs_with_8_of_10"] == 0.5 and g["b_pairs_with_8_of_10"] == 0.75
    d = out["robust-diagnosis"]   # one run per (reality, seed): 4 runs, one better
    assert (d["runs"], d["runs_better"], d["runs_worse"]) == (4, 1, 0)
    assert 0 < d["paired_permutation_p_per_run"] <= 1
    assert "| robust-grid | 22/40, 50 % | 33/40, 75 % | 1 / 1 |" in rt.compare_markdown(out, "a", "b")


# --------------------------------------------------------------------------- every configuration on all the poses
def test_all_poses_are_the_per_configuration_union_at_least_the_minimum():
    world = load_world("corridor")
    m = RobustConfig().all_min_poses
    big = robust.all_poses(world, 3, 5, seed=11)              # 5 x 3 = 15 >= the minimum: the plain union
    assert np.array_equal(big, np.concatenate(robust.configuration_poses(world, 3, 5, seed=11)))
    small = robust.all_poses(world, 3, 2, seed=11)            # 2 x 3 = 6 < the minimum: extended to it
    assert len(small) == -(-m // 3) * 3 >= m
    assert np.array_equal(small[:6], np.concatenate(robust.configuration_poses(world, 3, 2, seed=11)))
    assert np.array_equal(small, big[:len(small)])
    assert np.array_equal(robust.all_poses(world, 3, 2, seed=11), small)
    assert not np.array_equal(robust.all_poses(world, 3, 2, seed=12), small)
    with pytest.raises(ValueError):
        robust.all_poses(world, world.start_poses[:2], 2, seed=1)   # explicit poses
    with pytest.raises(ValueError):
        RobustConfig(all_min_poses=0)


def test_all_fitness_runs_every_configuration_on_every_pose():
    cs = robust.parse(GRID, seed=0)
    rf = robust.RobustFitness(cs, "q0.25", "corridor", cases=2, robot=SHORT, seed=4, threads=1, poses="all")
    poses = robust.all_poses(load_world("corridor"), 2, len(cs), seed=4)
    assert len(poses) == max(len(cs) * 2, RobustConfig().all_min_poses)
    assert all(np.array_equal(s.starts, poses) for s in rf.simulators)
    pop = Population.from_sexprs(PROGRAMS)
    got = rf(pop, 0)
    per = [Simulator("corridor", cases=poses, robot=SHORT, seed=4, threads=1, memo=False, effects=c).evaluate_cases(pop)
           for c in cs.configurations]
    assert np.array_equal(got.raw, robust.aggregate(np.stack([p.raw for p in per]), "q0.25"))
    assert np.array_equal(got.extras["success"], np.all([p.success for p in per], axis=0))
    pc = robust.RobustFitness(cs, "q0.25", "corridor", cases=2, robot=SHORT, seed=4, threads=1, poses="per-configuration")
    assert not np.array_equal(pc(pop, 0).raw, got.raw)
    with pytest.raises(ValueError, match="simulations per individual"):
        robust.RobustFitness(robust.parse("random:1000:latency:latency_s=0..1", 0), "mean", "corridor", cases=3,
                             poses="all")


CLI_ALL = tuple("all" if a == "per-configuration" else a for a in CLI)


def test_cli_all_run_stores_its_setting_and_resumes_exactly(tmp_path, capsys, monkeypatch):
    whole = tmp_path / "whole"
    assert run_cli("evolve", *CLI_ALL, "--out", whole) == 0
    assert "every configuration on all the start poses" in capsys.readouterr().out
    assert robust.cli_settings("grid:latency:latency_s=0|0.5", None, 5, "all")["robust_poses"] == "all"
    cut = tmp_path / "cut"
    assert run_cli_stopped("evolve", *CLI_ALL, "--out", cut) == 130
    assert run_cli("evolve", "--resume", cut, "--no-progress") == 0
    assert (cut / "stats.jsonl").read_text() == (whole / "stats.jsonl").read_text()
    pc = tmp_path / "pc"
    assert run_cli("evolve", *CLI, "--out", pc) == 0
    assert (pc / "stats.jsonl").read_text() != (whole / "stats.jsonl").read_text()
    capsys.readouterr()
    assert run_cli("evolve", "--robust-poses", "all", "--out", tmp_path / "x") == 2
    assert "goes with --robust" in capsys.readouterr().err
    assert run_cli("evolve", *CLI_ALL, "--fitness-cases", "6", "--out", tmp_path / "y") == 2   # 6 > 5 start poses
    assert capsys.readouterr().err.strip().count("\n") == 0


def test_experiment_all_poses_on_some_sets(tmp_path, monkeypatch):
    rt, doc, by = run_tiny_experiment(tmp_path, monkeypatch, "--robust-poses", "all", "--sets", "robust-grid",
                                      "--pose-control")
    assert [r["method"] for r in doc["table"]] == ["nominal", "corrected", "robust-grid", rt.POSE_CONTROL]
    assert set(by) == {"nominal", "corrected", "robust-grid", rt.POSE_CONTROL}
    assert by["robust-grid"]["robust_poses"] == "all"
    assert by[rt.POSE_CONTROL]["robust_poses"] == "per-configuration"     # the control's task (and cache key) kept
    assert "robust_poses" not in by["nominal"] and "robust_poses" not in by["corrected"]
    with pytest.raises(SystemExit):
        rt.main(["--tiny", "--out", str(tmp_path), "--sets", "robust-nothing"])
    rt.METHODS = rt.BASE_METHODS
