"""experiments/gap_blind_validation.py on the runner: one task per case, seeded by the case,
cached one file per case, the same results on a cluster, inline and from the cache."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from gprobot import runner

import experiment_scripts  # noqa: E402  (tests/: the experiments' module loader)

SCRIPT = experiment_scripts.EXPERIMENTS / "gap_blind_validation.py"


def _module():
    return experiment_scripts.load("gap_blind_validation")


@pytest.mark.parametrize("generator", ["gprobot", "foreign", "bridge"])
def test_one_task_per_case_in_plan_order(generator):
    gv = _module()
    cases = gv.PLANS[generator](True, 0, False)
    tasks = gv.case_tasks(generator, True, 0, False, 2, 40.0)
    assert [t["case"] for t in tasks] == list(range(len(cases)))
    assert [t["spec"] for t in tasks] == [gv._case_spec(c) for c in cases]
    keys = [runner.task_key(t) for t in tasks]
    assert len(set(keys)) == len(keys)                    # one cache file per case
    json.dumps(tasks)                                     # the inputs travel as JSON
    # another seed draws other cases: other task names, so no stale cache is read
    other = gv.case_tasks(generator, True, 1, False, 2, 40.0)
    assert not set(keys) & {runner.task_key(t) for t in other}


def test_a_task_that_does_not_match_the_plan_is_refused():
    gv = _module()
    t = gv.case_tasks("gprobot", True, 0, False, 2, 40.0)[0]
    with pytest.raises(ValueError, match="not the task's"):
        gv.case_task({**t, "spec": "latency:latency_s=0.123"})


def _cases(out: Path, name: str) -> list[dict]:
    doc = json.loads((out / name).read_text())
    return [{k: v for k, v in c.items() if k != "elapsed_s"} for c in doc["cases"]]


def test_bridge_quick_same_cases_on_a_cluster_inline_and_from_the_cache(tmp_path):
    gv = _module()
    base = ["--quick", "--generator", "bridge", "--no-transfer"]
    gv.main(base + ["--workers", "2", "--out", str(tmp_path / "a"), "--cache", str(tmp_path / "ca")])
    cached = sorted((tmp_path / "ca").glob("*.json"))
    assert len(cached) == len(gv.bridge_plan(True, 0))
    gv.main(base + ["--workers", "1", "--out", str(tmp_path / "b"), "--cache", str(tmp_path / "cb")])
    a = _cases(tmp_path / "a", "results_bridge_quick.json")
    assert a == _cases(tmp_path / "b", "results_bridge_quick.json")
    assert [c["case"] for c in a] == list(range(len(a)))
    # an interrupted validation: one case lost; the rerun runs it alone and reads the other back
    cached[0].unlink()
    gv.main(base + ["--workers", "1", "--out", str(tmp_path / "c"), "--cache", str(tmp_path / "ca")])
    assert a == _cases(tmp_path / "c", "results_bridge_quick.json")
    assert len(list((tmp_path / "ca").glob("*.json"))) == len(cached)


def test_some_cases_of_a_plan_give_their_closure_and_no_score(tmp_path):
    """--cases with --from-results: the asked cases' specs and held-out closure, as the results
    file holds them (the before/after tables of docs/gap.md); a case outside the plan is a usage error."""
    gv = _module()
    src = Path(gv.ROOT) / "docs" / "gap" / "results_foreign.json"
    assert gv.main(["--generator", "foreign", "--cases", "15,10", "--from-results", str(src),
                    "--out", str(tmp_path)]) == 0
    got = json.loads((tmp_path / "results_foreign_cases.json").read_text())
    full = {c["case"]: c for c in json.loads(src.read_text())["cases"]}
    assert sorted(r["case"] for r in got["cases"]) == [10, 15]
    for r in got["cases"]:
        assert r["spec"] == full[r["case"]]["spec"]
        assert r["closure"]["fitness_gap"] == full[r["case"]]["closure"]["fitness_gap"]
    assert not (tmp_path / "results_foreign.json").exists()             # no score over a subset
    for bad in ("999", "x", ""):
        with pytest.raises(SystemExit) as e:
            gv.main(["--generator", "foreign", "--cases", bad, "--out", str(tmp_path)])
        assert e.value.code == 2
