"""Simulator presets (``--sim``) and the calibration experiment (docs/calibration.md)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from gprobot import cli
from gprobot.config import DEFAULT_ENV, RobotConfig, SonarConfig, sim_preset

sys.path.insert(0, str(Path(__file__).resolve().parent))
import experiment_scripts  # noqa: E402  (tests/: the experiments' module loader)


@pytest.fixture(scope="module")
def calib():
    return experiment_scripts.load("paper_calibration")


def run_cli(*args):
    return cli.main([str(a) for a in args])


# --------------------------------------------------------------------------- presets
def test_default_preset_is_the_plain_defaults():
    p = sim_preset("default")
    assert p.robot == RobotConfig() and p.sonar == SonarConfig() and p.env == DEFAULT_ENV


def test_paper_preset_is_valid_and_differs_from_the_default():
    from gprobot.sim.world import load_world
    p, d = sim_preset("paper"), sim_preset("default")
    assert p.name == "paper" and p.description
    assert (p.robot, p.sonar, p.env) != (d.robot, d.sonar, d.env)
    assert load_world(p.env).name == p.env


def test_unknown_preset_names_the_known_ones():
    with pytest.raises(ValueError, match="unknown simulator preset 'bogus'.*default, paper"):
        sim_preset("bogus")


@pytest.mark.parametrize("command", [["eval", "TL"], ["sample", "-n", "5"], ["evolve", "--population", "8"],
                                     ["emulate", "--duration", "0.1"], ["record", "TL", "--log", "LOG"]])
def test_unknown_sim_is_one_line_and_exit_2(command, tmp_path, capsys):
    args = [str(tmp_path / "x") if a == "LOG" else a for a in command]
    if command[0] == "evolve":
        args += ["--out", str(tmp_path / "run")]
    assert run_cli(*args, "--sim", "bogus") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--sim: unknown simulator preset 'bogus'" in err[0] and "paper" in err[0]
    assert not (tmp_path / "run").exists() and not (tmp_path / "x").exists()


def test_eval_uses_the_preset(capsys):
    from gprobot import tree
    from gprobot.sim.simulator import Simulator
    p = sim_preset("paper")
    program = "(IFLTE FR FL TL TR)"
    assert run_cli("eval", program, "--sim", "paper", "--json") == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["simulator"] == "paper" and doc["environment"] == p.env
    res = Simulator(p.env, cases=3, robot=p.robot, sonar=p.sonar).evaluate_cases(tree.Population.from_sexprs([program]))
    assert [c["survival_s"] for c in doc["cases"]] == pytest.approx(list(res.survival_s[0]))
    assert doc["raw_fitness"] == pytest.approx(float(res.raw[0]))
    # an explicit --env wins over the preset's
    assert run_cli("eval", program, "--sim", "paper", "--env", "large", "--json") == 0
    assert json.loads(capsys.readouterr().out)["environment"] == "large"


def test_sample_task_uses_the_preset():
    from gprobot.sampling import sample, sample_task
    p = sim_preset("paper")
    task = {"n": 30, "seed": 3, "env": p.env, "cases": 3, "fitness": "sqrt", "min_depth": 2, "max_depth": 6,
            "effects": "none", "time_limit_s": 30.0, "sim": "paper"}
    got = sample_task(task)
    from dataclasses import replace
    ref = sample(30, 3, p.env, 3, "sqrt", robot=replace(p.robot, time_limit_s=30.0), sonar=p.sonar).summary()
    assert got == ref
    plain = sample_task({**task, "sim": "default"})
    assert plain == sample(30, 3, p.env, 3, "sqrt", robot=RobotConfig(time_limit_s=30.0)).summary()


def test_evolve_stores_the_preset_and_refuses_it_with_robust(tmp_path, capsys):
    from gprobot import checkpoint as ckpt
    out = tmp_path / "run"
    assert run_cli("evolve", "--sim", "paper", "--population", "8", "--generations", "1", "--fitness-cases", "1",
                   "--out", out, "--no-progress") == 0
    assert "simulator paper" in capsys.readouterr().out
    state = ckpt.load(out / ckpt.FILENAME)
    assert state.settings["sim"] == "paper" and state.settings["env"] == sim_preset("paper").env
    assert run_cli("evolve", "--resume", out, "--sim", "paper") == 2          # a resumed run keeps its own
    assert "--sim" in capsys.readouterr().err
    assert run_cli("evolve", "--sim", "paper", "--robust", "grid:latency:latency_s=0.1|0.2",
                   "--out", tmp_path / "r") == 2
    assert "--robust" in capsys.readouterr().err


# --------------------------------------------------------------------------- the experiment
def test_grid_and_labels(calib):
    grid = calib.configurations()
    assert len(grid) == len(calib.ENVS) * len(calib.ORIGINS) * (1 + 3 * 3)     # one ray: no half-angle
    labels = [calib.label(c) for c in grid]
    assert len(set(labels)) == len(labels)
    assert all(calib.parse_label(s) == c for s, c in zip(labels, grid))
    assert calib.label({"env": "corridor", "origin": "centre", "rays": 5, "half_deg": 15.0}) == "corridor/centre/r5/h15"
    for bad in ("corridor/sideways/r5/h15", "corridor/centre/r1/h15", "corridor/centre/r5", "corridor/centre/x"):
        with pytest.raises(argparse.ArgumentTypeError):
            calib.parse_label(bad)
    # a control period other than gprobot's 0.1 s is a label suffix; 0.1 s leaves the old labels
    timed = calib.configurations(rays=(1,), origins=("centre",), envs=("corridor",), periods=(None, 0.1, 0.5))
    assert [calib.label(c) for c in timed] == ["corridor/centre/r1", "corridor/centre/r1/p0.5"]
    assert calib.parse_label("corridor/centre/r1/p0.5") == timed[1]
    assert calib.sim_settings(timed[1])[0].control_period_s == 0.5
    robot, sonar, env = calib.sim_settings(calib.parse_label("corridor_walls/transducer/r9/h25"))
    assert robot.sonar_origin == "transducer" and sonar.rays == 9 and sonar.half_angle_rad == pytest.approx(np.radians(25))
    assert env == "corridor_walls"


@pytest.mark.parametrize("k, n, paper_k, paper_n, expected", [
    (1, 20, 2, 20, True), (0, 20, 2, 20, False), (6, 20, 2, 20, True), (7, 20, 2, 20, False),
    (3, 5, 8, 20, True), (4, 5, 8, 20, False),
    (0, 3750, 0, 3750, True), (3, 3750, 0, 3750, True), (4, 3750, 0, 3750, False),
    (0, 75000, 1, 75000, False), (5, 75000, 1, 75000, True), (6, 75000, 1, 75000, False),
])
def test_inside_the_papers_interval(calib, k, n, paper_k, paper_n, expected):
    assert calib.inside(k, n, paper_k, paper_n) is expected


def test_quick_screen_runs_caches_and_reaggregates(calib, tmp_path):
    args = ["--quick", "--scheduler", "inline", "--out", str(tmp_path), "--rays", "1", "--envs", "corridor",
            "--stages", "screen"]
    assert calib.main(args) == 0
    doc = json.loads((tmp_path / "paper_calibration_quick.json").read_text())
    assert set(doc["rows"]) == {"corridor/centre/r1", "corridor/transducer/r1"}
    centre, transducer = doc["rows"]["corridor/centre/r1"], doc["rows"]["corridor/transducer/r1"]
    assert centre["screen"]["n"] == 40
    # readings from the transducer leave the centre a 0.23 m band: nothing outlives the centre's
    assert transducer["screen"]["mean_survival_s"] < centre["screen"]["mean_survival_s"]
    assert len(list((tmp_path / "runs" / "paper_calibration_quick").glob("*.json"))) == 2
    assert calib.main(args[:-2] + ["--stages", "screen", "--no-run"]) == 0
    again = json.loads((tmp_path / "paper_calibration_quick.json").read_text())
    assert again["rows"] == doc["rows"]
    assert "corridor/centre/r1" in (tmp_path / "paper_calibration_quick.md").read_text()


def test_quick_fig7_counts_and_the_three_case_check(calib, tmp_path):
    assert calib.main(["--quick", "--scheduler", "inline", "--out", str(tmp_path), "--rays", "1", "--envs",
                       "corridor_walls", "--origins", "centre", "--stages", "fig7",
                       "--fig7", "corridor_walls/centre/r1"]) == 0
    doc = json.loads((tmp_path / "paper_calibration_quick.json").read_text())
    f7 = doc["rows"]["corridor_walls/centre/r1"]["fig7"]
    assert set(f7) == {"1", "2", "3"} and all(f7[k]["runs"] == 1 for k in f7)
    # a 3-case run's best re-run in the same three start poses is counted the same
    assert f7["3"]["strict_in_3_cases"]["k"] == f7["3"]["strict"]["k"]
    assert f7["3"]["success_in_3_cases"]["k"] == f7["3"]["success"]["k"]
    assert all(f7[k]["strict"]["paper_k"] == calib.PAPER_FIG7[int(k)] for k in f7)


def test_the_paper_preset_is_the_calibrated_configuration(calib):
    # docs/calibration.md: --sim paper is corridor_walls/centre/r1/p2 of the experiment's tables
    p = sim_preset("paper")
    assert calib.sim_settings(calib.parse_label("corridor_walls/centre/r1/p2")) == (p.robot, p.sonar, p.env)
