"""Smoke tests of the paper-reproduction scripts (``experiments/``) and the sampling baseline.

Each script's ``--quick`` mode must run and write its PNG and its JSON; the statistics
helpers must give known values; the random-sampling baseline must be deterministic in its
seed; the hand-built individuals must parse and behave as their files say.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
EXP = ROOT / "experiments"
sys.path.insert(0, str(EXP))

import _common as C  # noqa: E402


def _run(script: str, out: Path, *extra: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(EXP / script), "--quick", "--out", str(out), *extra]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def _png(path: Path) -> None:
    assert path.is_file()
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_handbuilt_quick_writes_figure_and_numbers(tmp_path):
    _run("handbuilt.py", tmp_path)
    _png(tmp_path / "fig3_handbuilt_quick.png")
    doc = json.loads((tmp_path / "fig3_handbuilt_quick.json").read_text())
    names = [r["name"] for r in doc["individuals"]]
    assert names == ["centring", "centring_core", "wall_follower_right", "wall_follower_search"]
    for r in doc["individuals"]:
        assert set(r["worlds"]) == {"corridor", "large"}
        assert len(r["worlds"]["large"]["reason"]) == 5


def test_fig7_quick_two_workers_records_seeds_and_table(tmp_path):
    _run("fig7_fitness_cases.py", tmp_path, "--seed", "5", "--workers", "2")
    _png(tmp_path / "fig7_quick_paths.png")
    _png(tmp_path / "fig7_quick_fitness.png")
    doc = json.loads((tmp_path / "fig7_quick.json").read_text())
    assert set(doc["table"]) == {"1", "2", "3"}
    for k in ("1", "2", "3"):
        t = doc["table"][k]
        assert t["seeds"] == [5, 6]                    # run r uses seed + r, for every case count
        assert t["best_success_strict"]["paper_n"] == 20
        assert 0 <= t["best_success_strict"]["k"] <= t["runs"] == 2
    assert doc["paper_best_individual"]["3"]["program"] == "(IFLTE FR FL TL TR)"
    # a second call finds every run in the cache and reproduces the same numbers
    first = doc["table"]["3"]["best_raw"]
    _run("fig7_fitness_cases.py", tmp_path, "--seed", "5", "--no-run")
    again = json.loads((tmp_path / "fig7_quick.json").read_text())
    assert again["table"]["3"]["best_raw"] == first


def test_fig6_quick_writes_figure_and_numbers(tmp_path):
    _run("fig6_cubed_large.py", tmp_path, "--workers", "1")
    _png(tmp_path / "fig6_cubed_large_quick.png")
    doc = json.loads((tmp_path / "fig6_cubed_large_quick.json").read_text())
    assert doc["seeds"] == [1]
    assert len(doc["per_generation"]["best_adjusted"]) == doc["generations"] == 3
    assert len(doc["best"]["turning_per_start"]) == 5


def test_random_sampling_quick_writes_figure_and_numbers(tmp_path):
    _run("random_sampling.py", tmp_path, "--workers", "1")
    _png(tmp_path / "fig10_random_sampling_quick.png")
    doc = json.loads((tmp_path / "fig10_random_sampling_quick.json").read_text())
    assert doc["seeds"] == [1, 2]
    assert doc["all_seeds"]["n"] == 120 and doc["first_seed"]["n"] == 60
    a = doc["all_seeds"]
    assert a["success_strict"]["k"] <= a["success"]["k"] <= a["n"]


def test_sampling_is_deterministic_in_its_seed_whatever_the_chunking():
    from gprobot.sampling import sample
    from gprobot.config import RobotConfig
    robot = RobotConfig(time_limit_s=10.0)
    a = sample(30, seed=3, robot=robot, chunk=7, threads=1)
    b = sample(30, seed=3, robot=robot, chunk=30, threads=1)
    c = sample(30, seed=4, robot=robot, threads=1)
    assert np.array_equal(a.population.codes, b.population.codes)
    assert np.array_equal(a.raw, b.raw) and np.array_equal(a.reason, b.reason)
    assert not np.array_equal(a.population.codes, c.population.codes)
    assert a.population.depths().min() >= 1 and a.population.depths().max() <= 6
    # strict success is spec success minus the circlers (R_s above CIRCLING_RS in some case),
    # and this sample holds both kinds, so each side of the rule is exercised
    from gprobot.fitness import CIRCLING_RS
    circler = np.any(a.rs > CIRCLING_RS, axis=1)
    assert np.any(a.success & circler) and np.any(a.success & ~circler)
    assert np.array_equal(a.success_strict, a.success & ~circler)


def test_strict_success_tells_a_circler_from_the_papers_best():
    from gprobot import tree
    from gprobot.fitness import CIRCLING_RS, strict_success
    from gprobot.sim.simulator import Simulator
    res = Simulator("corridor", cases=3, threads=1).evaluate_cases(
        tree.Population.from_sexprs(["TL", "(IFLTE FR FL TL TR)"]))
    assert res.success.tolist() == [True, True]          # both survive every case ...
    assert res.unbalanced_turning[0].min() > 0.99 > CIRCLING_RS  # ... TL by turning left all the time
    assert strict_success(res.success, res.unbalanced_turning).tolist() == [False, True]


def test_sample_command_json(capsys):
    from gprobot import cli
    assert cli.main(["sample", "-n", "10", "--seeds", "2", "--seed", "7", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["individuals"] == 20 and doc["seeds"] == [7, 8]
    assert doc["successful_strict"] <= doc["successful"] <= 20
    assert cli.main(["sample", "--min-depth", "5", "--max-depth", "3"]) == 2


def test_intervals_and_fisher_match_known_values():
    lo, hi = C.clopper_pearson(8, 20)
    assert lo == pytest.approx(0.1912, abs=1e-4) and hi == pytest.approx(0.6395, abs=1e-4)
    assert C.clopper_pearson(0, 20)[1] == pytest.approx(1 - 0.025 ** (1 / 20), rel=1e-6)
    lo, hi = C.wilson(8, 20)
    assert lo == pytest.approx(0.2188, abs=1e-4) and hi == pytest.approx(0.6134, abs=1e-4)
    # Fisher's exact test, two-sided: 2/20 vs 8/20 gives p = 0.0648 (R: fisher.test)
    assert C.fisher_exact(2, 18, 8, 12) == pytest.approx(0.06483, abs=1e-4)
    assert C.fisher_exact(5, 5, 5, 5) == pytest.approx(1.0)
    # large n (75,000) must not overflow
    assert 0 <= C.fisher_exact(1, 74999, 30, 74970) < 1e-6


def test_handbuilt_individuals_parse_and_the_core_meets_the_thin_board():
    """The centring core survives the small corridor but drives into a thin board end-on
    in the large environment (start 2 faces the right board along the corridor's centre line)."""
    from gprobot import tree
    from gprobot.sim.simulator import Simulator
    for f in sorted((EXP / "individuals").glob("*.sexpr")):
        tree.parse(C.read_individual(f.stem))
    core = C.read_individual("centring_core")
    assert core == "(IFLTE FR FL TL TR)"
    small = C.describe_program(Simulator("corridor", cases=3, threads=1), core)
    large = C.describe_program(Simulator("large", cases=3, threads=1), core)
    assert small["success_strict"]
    assert large["reason"][1] != "time_limit" and large["survival_s"][1] < 60
