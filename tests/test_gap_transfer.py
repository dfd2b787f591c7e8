"""experiments/gap_transfer.py: the transfer test of the gap diagnosis (--quick, and its statistics)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

import experiment_scripts  # noqa: E402  (tests/: the experiments' module loader)

SCRIPT = experiment_scripts.EXPERIMENTS / "gap_transfer.py"


def test_fisher_matches_known_values():
    c = experiment_scripts.load("_common")
    # Fisher's tea-tasting table: two-sided p = 34/70
    assert c.fisher_exact(3, 1, 1, 3) == pytest.approx(34 / 70)
    assert c.fisher_exact(10, 0, 0, 10) == pytest.approx(2 / 184756)
    assert c.fisher_exact(5, 5, 5, 5) == pytest.approx(1.0)
    # symmetric in the swap of the two rows
    assert c.fisher_exact(7, 13, 15, 5) == pytest.approx(c.fisher_exact(15, 5, 7, 13))


def test_permutation_test_exact_values():
    c = experiment_scripts.load("_common")
    # complete separation of 3 vs 3 runs: 2 of the C(6,3) = 20 splits are as extreme
    assert c.permutation_p([10, 10, 10], [0, 0, 0]) == pytest.approx(2 / 20)
    assert c.permutation_p([4, 4], [4, 4]) == 1.0
    assert c.permutation_p([9, 8, 10, 7], [1, 0, 2, 3]) == pytest.approx(2 / 70)
    # 4 + 4 runs with a mean difference of 2: as large in 10 of the C(8,4) = 70 splits
    assert c.permutation_p([3, 5, 4, 6], [2, 4, 3, 1]) == pytest.approx(10 / 70)
    # sign flips of 3 paired differences, all positive: 2 of the 8 sign patterns are as extreme
    assert c.paired_p([1.0, 2.0, 3.0]) == pytest.approx(2 / 8)


def test_permutation_tests_too_large_for_exact_are_repeatable():
    """16 + 16 runs (6e8 splits) and 20 pairs (1e6 sign patterns) are resampled: seeded, so a
    re-summary of the same results gives the same p, and near the exact value."""
    c = experiment_scripts.load("_common")
    x, y = list(range(16)), [v + 3 for v in range(16)]
    assert c.permutation_p(x, y) == c.permutation_p(x, y)
    assert 0.05 < c.permutation_p(x, y) < 0.15
    d = [1.0] * 17 + [-1.0] * 3
    assert c.paired_p(d) == c.paired_p(d) == pytest.approx(0.0026, abs=0.0006)   # exact: 2 * 1351 / 2**20 = 0.00258


def _run(out: Path, workers: int, cache: Path | None = None) -> dict:
    subprocess.run([sys.executable, str(SCRIPT), "--quick", "--out", str(out), "--workers", str(workers),
                    "--cache", str(cache or out / "cache")],
                   check=True, capture_output=True, text=True, timeout=600)  # a hang guard, not a timing assert
    assert (out / "gap_transfer_quick.png").stat().st_size > 1000
    return json.loads((out / "gap_transfer_quick.json").read_text())


def test_quick_run_is_consistent_and_deterministic(tmp_path):
    doc = _run(tmp_path / "a", 2)
    st = doc["settings"]
    assert st["quick"] is True and st["test_runs"] == 10
    names = {r["reality"].split(":")[0] for r in doc["realities"]}
    assert names == {"latency", "turn_gain"}
    for r in doc["realities"]:
        for side in ("nominal", "corrected"):
            s = r[side]
            assert len(s["per_run_survived"]) == st["seeds"]
            assert s["tests"] == st["seeds"] * st["test_runs"]
            assert s["survived"] == sum(s["per_run_survived"])
            assert 0 <= s["mean_survival_s"] <= st["time_limit_s"]
            lo, hi = s["wilson95"]
            assert lo <= s["survived"] / s["tests"] <= hi
        assert 0 < r["fisher_p_pooled"] <= 1 and 0 < r["permutation_p_per_run"] <= 1
        # the corrected simulator is the diagnosis' fit, not the truth: latency comes back in
        # whole control periods (0.91 s -> 0.9 s), the turn gain with a fitting error
        assert r["diagnosis"]["spec"] != r["reality"]
        assert r["diagnosed_right"]
    # the nominal runs are shared: the same best programs under every pseudo-reality
    assert doc["realities"][0]["nominal"]["best"] == doc["realities"][1]["nominal"]["best"]
    # 2 workers of a local Dask cluster, then 1 (inline, a fresh cache): same --seed, same results
    again = _run(tmp_path / "b", 1)
    assert again["realities"] == doc["realities"]
    # one cache file per task: 2 diagnoses + 2 nominal + 2 x 2 corrected GP runs
    cached = sorted((tmp_path / "a" / "cache").glob("*.json"))
    assert len(cached) == 2 + st["seeds"] * (1 + 2)
    # a rerun on the first cache reads every task back (their measured times too: nothing
    # was run again) and writes the same numbers
    resumed = _run(tmp_path / "c", 2, cache=tmp_path / "a" / "cache")
    assert resumed["realities"] == doc["realities"]
    assert resumed["timing"]["diagnose_s"] == doc["timing"]["diagnose_s"]
    assert resumed["timing"]["evolve_s_max"] == doc["timing"]["evolve_s_max"]
