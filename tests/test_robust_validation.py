"""Champion validation (``GPConfig.validation_cases``, ``gprobot evolve --validate N``; docs/gp.md)."""
import dataclasses
import json

import numpy as np
import pytest

from gprobot import evolve, robust, tree
from gprobot.config import GPConfig, RobotConfig
from gprobot.fitness import FitnessResult
from gprobot.sim.simulator import Simulator
from gprobot.sim.world import load_world

from _robust_util import run_cli, run_cli_stopped


class KeyedFitness:
    """A fake fitness: raw fitness a fixed pseudo-random function of the program bytes and a salt."""

    def __init__(self, salt):
        self.salt, self.calls = salt, 0

    def value(self, codes):
        return float(np.random.default_rng([self.salt, *np.asarray(codes, np.uint8).tolist()]).random())

    def __call__(self, population, generation=0):
        self.calls += 1
        return FitnessResult(np.array([self.value(population.program(i)) for i in range(len(population))]))


class Overfit(KeyedFitness):
    """Validation that reverses the training order: the better on training, the worse here."""

    def __init__(self, train):
        self.train, self.calls = train, 0

    def value(self, codes):
        return 1.0 - self.train.value(codes)


class Refuses:
    def __call__(self, population, generation=0):
        raise AssertionError("validation must not run when it is off")


SMALL = GPConfig(population=16, generations=3, fitness_cases=1, tournament_size=3)


def test_the_champion_is_the_best_candidate_on_validation_not_the_training_best():
    train = KeyedFitness(1)
    val = Overfit(train)
    res = evolve.run(dataclasses.replace(SMALL, validation_cases=4, validation_candidates=5), train, 11,
                     validation=val)
    ch = res.champion
    assert ch.candidates[0] == res.best_program                      # the best so far is always a candidate
    assert len(ch.candidates) == 6 and len(set(ch.candidates)) == 6    # plus 5 distinct ones of the last generation
    vals = [val.value(tree.parse(p)) for p in ch.candidates]
    np.testing.assert_array_equal(ch.validation_raw_all, vals)
    assert ch.validation_raw == min(vals) and ch.program == ch.candidates[int(np.argmin(vals))]
    # the training best is the overfit: the worst candidate on validation, never picked
    assert ch.index != 0 and vals[0] == max(vals) > ch.validation_raw
    assert ch.training_raw == max(ch.training_raw_all) > res.best_raw
    assert val.calls == 1                                              # one batch


def test_ties_on_validation_go_to_the_lower_training_raw_then_the_earlier_candidate():
    assert evolve.pick_champion(np.array([0.3, 0.1, 0.2]), np.array([0.5, 0.5, 0.4])) == 2
    assert evolve.pick_champion(np.array([0.3, 0.1, 0.2]), np.array([0.5, 0.5, 0.6])) == 1
    assert evolve.pick_champion(np.array([0.1, 0.1]), np.array([0.5, 0.5])) == 0


def test_candidates_are_the_best_so_far_then_the_top_k_distinct_by_training_raw():
    progs = ["(IFLTE FR FL TL TR)", "(PROGN2 TL TR)", "(PROGN2 TL TR)", "(IFLTE FL FR TR TL)", "(PROGN2 TR TL)"]
    pop = tree.Population.from_sexprs(progs)
    raw = np.array([0.4, 0.1, 0.1, 0.3, 0.2])
    best = tree.parse("(IFLTE FL FR TR TL)")
    got, train = evolve.champion_candidates(pop, raw, best, 0.05, 3)
    assert [tree.to_sexpr(p) for p in got] == ["(IFLTE FL FR TR TL)", "(PROGN2 TL TR)", "(PROGN2 TR TL)",
                                              "(IFLTE FR FL TL TR)"]
    np.testing.assert_array_equal(train, [0.05, 0.1, 0.2, 0.4])


def test_validation_off_is_the_old_run_bit_for_bit(tmp_path):
    old = evolve.run(SMALL, KeyedFitness(1), 11, out_dir=tmp_path / "old")
    new = evolve.run(dataclasses.replace(SMALL, validation_cases=0, validation_candidates=3), KeyedFitness(1), 11,
                     out_dir=tmp_path / "new", validation=Refuses())
    assert new.champion is None and old.champion is None
    assert new.history == old.history and new.best_program == old.best_program
    assert sorted(p.name for p in (tmp_path / "new").iterdir()) == sorted(p.name for p in (tmp_path / "old").iterdir())
    for name in ("stats.jsonl", "best.sexpr"):
        assert (tmp_path / "new" / name).read_bytes() == (tmp_path / "old" / name).read_bytes()


def test_bad_validation_settings():
    for bad in (-1, 1001, 2.5, True):
        with pytest.raises(ValueError, match="validation_cases"):
            GPConfig(validation_cases=bad)
    with pytest.raises(ValueError, match="validation_candidates"):
        GPConfig(validation_candidates=0)
    with pytest.raises(ValueError, match="needs a validation fitness"):
        evolve.run(dataclasses.replace(SMALL, validation_cases=3), KeyedFitness(1), 1)


def test_validation_poses_follow_the_seed_and_are_never_start_poses():
    world = load_world("corridor")
    a, b, c = (robust.validation_poses(world, 12, s) for s in (4, 4, 5))
    assert a.shape == (12, 3)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    d = np.abs(a[:, None, :] - world.start_poses[None, :, :]).max(axis=2)
    assert d.min() > 0
    near = d.argmin(axis=1)                       # each is a small jitter of one start pose
    off = np.abs(a - world.start_poses[near])
    assert (off[:, 0] <= 0.2).all() and (off[:, 1] <= 0.08).all() and (off[:, 2] <= 0.35).all()


def test_simulator_champion_equals_a_plain_evaluation_on_the_validation_poses():
    cfg = GPConfig(population=12, generations=2, fitness_cases=1, tournament_size=3, validation_cases=3,
                   validation_candidates=4)
    robot = RobotConfig(time_limit_s=30.0)
    settings = {"effects": "noise:sigma_m=0.02"}
    train = Simulator("corridor", cases=1, robot=robot, effects=settings["effects"], seed=9, threads=1)
    val = robust.validation_fitness(settings, "corridor", cfg, 9, threads=1, robot=robot)
    np.testing.assert_array_equal(val.starts, robust.validation_poses(load_world("corridor"), 3, 9))
    res = evolve.run(cfg, train, 9, validation=val)
    plain = Simulator("corridor", cases=robust.validation_poses(load_world("corridor"), 3, 9), robot=robot,
                      effects=settings["effects"], seed=9, threads=1, memo=False)
    want = plain.evaluate_cases(tree.Population.from_sexprs(list(res.champion.candidates))).raw
    np.testing.assert_array_equal(res.champion.validation_raw_all, want)
    assert res.champion.validation_raw == want.min()
    again = evolve.run(cfg, Simulator("corridor", cases=1, robot=robot, effects=settings["effects"], seed=9,
                                      threads=1),
                       9, validation=robust.validation_fitness(settings, "corridor", cfg, 9, threads=1, robot=robot))
    assert again.champion.program == res.champion.program          # same seed, same champion
    np.testing.assert_array_equal(again.champion.validation_raw_all, res.champion.validation_raw_all)


def test_robust_validation_uses_the_same_configurations_and_rule():
    cfg = GPConfig(population=10, generations=2, fitness_cases=1, tournament_size=3, validation_cases=2,
                   validation_candidates=3)
    robot = RobotConfig(time_limit_s=20.0)
    settings = robust.cli_settings("grid:latency:latency_s=0|0.5", "worst", 3)
    val = robust.validation_fitness(settings, "corridor", cfg, 3, threads=1, robot=robot)
    assert isinstance(val, robust.RobustFitness) and val.rule == "worst" and len(val.simulators) == 2
    progs = tree.Population.from_sexprs(["(IFLTE FR FL TL TR)", "(PROGN2 TL FM)"])
    poses = robust.validation_poses(load_world("corridor"), 2, 3)
    per = [Simulator("corridor", cases=poses, robot=robot, effects=e, seed=3, threads=1, memo=False)
           .evaluate_cases(progs).raw for e in ("latency:latency_s=0", "latency:latency_s=0.5")]
    np.testing.assert_array_equal(val(progs).raw, np.maximum(*per))


VALIDATE_CLI = ("--population", "10", "--generations", "2", "--fitness-cases", "1", "--seed", "5",
                "--no-progress", "--threads", "1", "--validate", "3", "--validate-candidates", "4")


def _validation_doc(d):
    doc = json.loads((d / "validation.json").read_text())
    doc.pop("seconds")
    return doc


@pytest.mark.parametrize("stop_at", [0, 1])     # mid-run, and after the last checkpoint before the validation
def test_cli_validate_run_and_resume_is_exact(tmp_path, capsys, monkeypatch, stop_at):
    whole = tmp_path / "whole"
    assert run_cli("evolve", *VALIDATE_CLI, "--out", whole) == 0
    out = capsys.readouterr().out
    assert "champion  " in out and "on 3 fresh start poses" in out and "champion validation" in out
    doc = _validation_doc(whole)
    assert doc["validation_cases"] == 3 and len(doc["candidates"]) <= 5
    assert (whole / "champion.sexpr").read_text().strip() == doc["program"]

    cut = tmp_path / "cut"
    assert run_cli_stopped("evolve", *VALIDATE_CLI, "--out", cut, stop_at=stop_at) == 130
    assert not (cut / "validation.json").exists()
    assert run_cli("evolve", "--resume", cut, "--no-progress") == 0
    for name in ("stats.jsonl", "best.sexpr", "champion.sexpr"):
        assert (cut / name).read_text() == (whole / name).read_text()
    assert _validation_doc(cut) == doc
    capsys.readouterr()
    assert run_cli("evolve", "--resume", cut, "--validate", "5") == 2
    assert "--validate" in capsys.readouterr().err


@pytest.mark.parametrize("args, message", [
    (("--validate", "-1"), "--validate N takes 0"),
    (("--validate", "1001"), "--validate N takes 0"),
    (("--validate-candidates", "3"), "goes with --validate"),
    (("--validate", "2", "--validate-candidates", "0"), "at least 1"),
    (("--validate", "2", "--robot", "emulate://corridor"), "cannot go with --robot"),
])
def test_cli_bad_validation_exits_2(tmp_path, capsys, args, message):
    assert run_cli("evolve", *args, "--out", tmp_path / "x") == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) <= 2


def test_cli_validate_not_a_number_exits_2(capsys):
    with pytest.raises(SystemExit) as e:
        run_cli("evolve", "--validate", "many")
    assert e.value.code == 2
