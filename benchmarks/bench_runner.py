"""The Dask runner (gprobot/runner.py): start-up, overhead per task, scaling 1 -> 2 workers,
and the runner against a plain ProcessPoolExecutor (the hand-made pool it replaced).

    python benchmarks/bench_runner.py [--repeats 3] [--seeds 4] [--individuals 750] [--out FILE]

* start-up: a local cluster of 2 worker processes, until both workers answer;
* overhead per task: ``--tiny`` tasks that return at once, on 2 warm workers (wall / task);
* work: random sampling (``gprobot.sampling.sample``), ``--seeds`` tasks of ``--individuals``
  each, 3 cases, on warm workers (each worker ran one task first, so numba is compiled), with
  the runner on 1 and 2 workers and with ProcessPoolExecutor(2); medians of ``--repeats``.
  The results of every way are compared (they must be identical).  Not a test.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gprobot import runner  # noqa: E402
from machine import cpu_name  # noqa: E402


def nothing(task: dict) -> dict:
    return {"i": task["i"]}


def sample_seed(task: dict) -> dict:
    from gprobot.sampling import sample
    res = sample(task["n"], task["seed"], threads=1)
    return {"raw": res.raw.tolist(), "reason": res.reason.tolist()}


def _pool_warm(_):
    sample_seed({"n": 20, "seed": 999})
    time.sleep(2.0)          # hold this worker so that the other one takes the second warm-up
    return os.getpid()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--individuals", type=int, default=750)
    ap.add_argument("--tiny", type=int, default=200)
    ap.add_argument("--out", type=Path, default=None, help="write the numbers as JSON here")
    a = ap.parse_args(argv)
    tasks = [{"seed": s, "n": a.individuals} for s in range(1, a.seeds + 1)]
    warm = [{"seed": 1000 + i, "n": 20} for i in range(2)]
    doc = {"cpu": cpu_name(), "cores": os.cpu_count(), "load_before": os.getloadavg(), "repeats": a.repeats,
           "tasks": len(tasks), "individuals_per_task": a.individuals}
    reference = None
    timings: dict[str, list[float]] = {"runner_2_workers": [], "runner_1_worker": [], "pool_2_processes": []}
    startup, overhead = [], []
    for _ in range(a.repeats):
        t0 = time.perf_counter()
        with runner.connect(workers=2, quiet=True) as c:
            c.wait_for_workers(2)
            startup.append(time.perf_counter() - t0)
            runner.run_tasks(sample_seed, warm, client=c, progress=False)
            t0 = time.perf_counter()
            runner.run_tasks(nothing, [{"i": i} for i in range(a.tiny)], client=c, progress=False)
            overhead.append((time.perf_counter() - t0) / a.tiny)
            t0 = time.perf_counter()
            got = runner.run_tasks(sample_seed, tasks, client=c, progress=False)
            timings["runner_2_workers"].append(time.perf_counter() - t0)
            reference = reference or got
            assert got == reference, "2 workers gave other numbers"
        with runner.connect(workers=1, quiet=True) as c:
            runner.run_tasks(sample_seed, warm[:1], client=c, progress=False)
            t0 = time.perf_counter()
            got = runner.run_tasks(sample_seed, tasks, client=c, progress=False)
            timings["runner_1_worker"].append(time.perf_counter() - t0)
            assert got == reference, "1 worker gave other numbers"
        with ProcessPoolExecutor(max_workers=2) as pool:
            list(pool.map(_pool_warm, range(2)))
            t0 = time.perf_counter()
            got = list(pool.map(sample_seed, tasks))
            timings["pool_2_processes"].append(time.perf_counter() - t0)
            assert got == reference, "the pool gave other numbers"
    doc["startup_s"] = startup
    doc["overhead_per_task_s"] = overhead
    doc["work_s"] = timings
    doc["median"] = {"startup_s": statistics.median(startup), "overhead_per_task_ms": 1e3 * statistics.median(overhead),
                     **{k: statistics.median(v) for k, v in timings.items()}}
    doc["load_after"] = os.getloadavg()
    text = json.dumps(doc, indent=1)
    print(text)
    if a.out:
        a.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
