"""The Dask runner (``gprobot.runner``): same results whatever runs the tasks, nothing lost.

One local cluster of two worker processes on the loopback interface is shared by the whole
module (starting one, and compiling the simulator in its workers, costs seconds); the
one-worker comparison scales it down and up again.
"""
from __future__ import annotations

import json
import os
import socket

import numpy as np
import pytest

from gprobot import runner
from gprobot.errors import UsageError


@pytest.fixture(scope="module")
def client():
    with runner.connect(workers=2, quiet=True) as c:
        c.wait_for_workers(2, timeout=60)
        yield c


def _sample(task: dict) -> dict:
    """A small real task: random individuals in the simulator, seeded by the task's inputs."""
    from gprobot.config import RobotConfig
    from gprobot.sampling import sample
    res = sample(task["n"], task["seed"], robot=RobotConfig(time_limit_s=task["time_limit_s"]), threads=1)
    return {"raw": res.raw.tolist(), "survival_s": res.survival_s.tolist(), "reason": res.reason.tolist(),
            "programs": [res.population.sexpr(i) for i in range(res.n)], "pid": os.getpid()}


TASKS = [{"seed": s, "n": 6, "time_limit_s": 5.0} for s in range(4)]


def _numbers(results):
    return [{k: v for k, v in r.items() if k != "pid"} for r in results]


def _workers(client, n: int) -> None:
    """Scale the module's local cluster to n workers and wait until it has them."""
    import time
    client.cluster.scale(n)
    client.wait_for_workers(n, timeout=60)
    while len(client.scheduler_info()["workers"]) != n:     # scaling down retires asynchronously
        time.sleep(0.1)


def test_one_worker_two_workers_and_a_rerun_give_identical_results(client, tmp_path):
    two = runner.run_tasks(_sample, TASKS, client=client, cache=tmp_path / "two", progress=False)
    pids = {r["pid"] for r in two}
    assert len(pids) == 2 and os.getpid() not in pids        # both workers ran some
    _workers(client, 1)
    try:
        one = runner.run_tasks(_sample, TASKS, client=client, progress=False)
    finally:
        _workers(client, 2)
    assert len({r["pid"] for r in one}) == 1
    assert _numbers(two) == _numbers(one)
    # the seeds matter (the task's inputs seed it, not where it ran)
    assert two[0]["programs"] != two[1]["programs"]
    rerun = runner.run_tasks(_sample, TASKS, client=client, cache=tmp_path / "two", progress=False)
    assert rerun == two                                     # from the cache, pids and all
    assert sorted(p.name for p in (tmp_path / "two").iterdir()) == sorted(
        f"{runner.task_key(t)}.json" for t in TASKS)


def _threads(task: dict) -> dict:
    import numba
    return {"numba_threads": numba.get_num_threads(), "available": numba.config.NUMBA_NUM_THREADS}


def test_numba_runs_one_thread_per_task_on_a_cluster_unless_asked(client):
    out = runner.run_tasks(_threads, [{"i": i} for i in range(2)], client=client, progress=False)
    assert [r["numba_threads"] for r in out] == [1, 1]
    out = runner.run_tasks(_threads, [{"i": i} for i in range(2)], client=client, threads=2, progress=False)
    assert [r["numba_threads"] for r in out] == [min(2, r["available"]) for r in out]


def _maybe_fail(task: dict) -> dict:
    if task["x"] == 3 and not os.path.exists(task["fixed"]):
        raise ZeroDivisionError("x = 3 is not allowed")
    return {"y": task["x"] * 10}


def _always_fail(task: dict) -> dict:
    raise RuntimeError("should have come from the cache")


def test_a_failing_task_is_reported_with_its_inputs_and_the_others_finish(client, tmp_path):
    fixed = str(tmp_path / "fixed")
    tasks = [{"x": x, "fixed": fixed} for x in range(5)]
    cache = tmp_path / "cache"
    with pytest.raises(runner.TasksFailed) as err:
        runner.run_tasks(_maybe_fail, tasks, client=client, cache=cache, progress=False)
    msg = str(err.value)
    assert msg.startswith("1 of 5 tasks run failed") and '"x": 3' in msg and "ZeroDivisionError" in msg
    (f,) = err.value.failures
    assert f.task == tasks[3] and "x = 3 is not allowed" in f.traceback
    assert len(list(cache.glob("*.json"))) == 4             # the four others are cached
    # a rerun runs only the failed task (the others come from the cache)
    out = runner.run_tasks(_always_fail, tasks, client=client, cache=cache, progress=False,
                           raise_on_failure=False)
    assert [r["y"] for r in out[:3] + out[4:]] == [0, 10, 20, 40]
    assert isinstance(out[3], runner.TaskFailure) and "RuntimeError" in out[3].error
    open(fixed, "w").close()
    out = runner.run_tasks(_maybe_fail, tasks, client=client, cache=cache, progress=False)
    assert [r["y"] for r in out] == [0, 10, 20, 30, 40]


def test_the_environment_variable_chooses_the_scheduler(client, monkeypatch):
    monkeypatch.setenv(runner.SCHEDULER_ENV, client.scheduler.address)
    worker_pids = set(client.run(os.getpid).values())
    out = runner.run_tasks(_die_once, [{"x": 0, "marker": ""}, {"x": 2, "marker": ""}], progress=False, quiet=True)
    assert [r["y"] for r in out] == [100, 102] and {r["pid"] for r in out} <= worker_pids


def test_nothing_left_to_do_starts_no_cluster(tmp_path, monkeypatch):
    tasks = [{"x": 1, "fixed": ""}, {"x": 2, "fixed": ""}]
    runner.run_tasks(_maybe_fail, tasks, scheduler="inline", cache=tmp_path, progress=False, quiet=True)
    monkeypatch.setenv(runner.SCHEDULER_ENV, f"tcp://127.0.0.1:{_free_port()}")   # nobody there
    out = runner.run_tasks(_always_fail, tasks, cache=tmp_path, progress=False, quiet=True)
    assert out == [{"y": 10}, {"y": 20}]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_scheduler_that_does_not_answer_is_a_clear_usage_error():
    address = f"tcp://127.0.0.1:{_free_port()}"
    with pytest.raises(UsageError, match="no Dask scheduler answers at 'tcp://127.0.0.1:"):
        with runner.connect(address, timeout_s=1.0, quiet=True):
            pass


def test_task_key_is_made_of_the_inputs_only():
    assert runner.task_key({"a": 1, "b": [2, 3]}) == runner.task_key({"b": [2, 3], "a": 1})
    assert runner.task_key({"a": 1}) != runner.task_key({"a": 2})
    with pytest.raises(TypeError, match="a task must be a dict"):
        runner.run_tasks(_sample, [3], scheduler="inline", progress=False)


def _arrays(task: dict) -> dict:
    return {"x": np.arange(task["n"], dtype=np.int32), "names": np.array(["a", "bc"])}


def test_npz_results_are_cached_one_file_each(client, tmp_path):
    tasks = [{"n": 3}, {"n": 4}]
    key = (lambda t: f"n{t['n']}")
    out = runner.run_tasks(_arrays, tasks, client=client, cache=tmp_path, key=key, store=runner.NPZ,
                           progress=False)
    again = runner.load_cached(tasks + [{"n": 5}], tmp_path, key=key, store=runner.NPZ)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["n3.npz", "n4.npz"]
    assert again[2] is None
    for a, b in zip(out, again[:2]):
        assert np.array_equal(a["x"], b["x"]) and list(b["names"]) == ["a", "bc"]


def _die_once(task: dict) -> dict:
    marker = task["marker"]
    if task["x"] == 1 and not os.path.exists(marker):
        with open(marker, "w") as f:
            f.write(json.dumps({"pid": os.getpid()}))
        os._exit(1)                                   # the worker process dies mid-task
    return {"y": task["x"] + 100, "pid": os.getpid()}


def test_a_task_whose_worker_dies_is_run_again(client, tmp_path):
    """Runs last: the cluster's nanny restarts the dead worker."""
    marker = str(tmp_path / "died")
    tasks = [{"x": x, "marker": marker} for x in range(3)]
    out = runner.run_tasks(_die_once, tasks, client=client, progress=False)
    assert [r["y"] for r in out] == [100, 101, 102]
    dead = json.loads(open(marker).read())["pid"]
    assert out[1]["pid"] != dead                      # the second try ran in another process
