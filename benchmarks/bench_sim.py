"""Simulator speed: real-time factor per core, and the wall time of the default `gprobot evolve`.

    python benchmarks/bench_sim.py                 # RTF + 3 default evolve runs
    python benchmarks/bench_sim.py --evolve-runs 0 # RTF only

Real-time factor = simulated seconds per wall second on one core (numba threads = 1), nominal
5-ray sonar model, with a controller that never circles (so no cycle is skipped): the paper's best
individual (IFLTE FR FL TL TR), which survives every 300 s case in the corridor, plus a wall
follower in the large environment.  Evolve: population 75, 50 generations, 3 cases, corridor, JIT
warm (one evaluation before timing), all cores; median of the runs; peak memory = max RSS of the
process.  Not a test: the machines are shared, so the script prints the load average beside the
figures.
"""
from __future__ import annotations

import argparse
import os
import resource
import statistics
import time

import numba

from gprobot import evolve, tree
from gprobot.config import GPConfig
from gprobot.sim.simulator import Simulator
from machine import cpu_name  # noqa: E402  (benchmarks/machine.py)

FOLLOWER = "(IFLTE FR FL TL TR)"


def real_time_factor(env: str, program: str, repeats: int) -> tuple[float, float]:
    """(RTF per wall second, RTF per CPU second) on one thread, medians of ``repeats``."""
    numba.set_num_threads(1)
    sim = Simulator(env, cases=3, threads=1)
    pop = tree.Population.from_sexprs([program] * 4)
    res = sim.evaluate_cases(pop)          # compile / warm
    simulated = float(res.survival_s.sum())
    walls, cpus = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        sim.evaluate_cases(pop)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return simulated / statistics.median(walls), simulated / statistics.median(cpus)


def evolve_once(seed: int) -> float:
    sim = Simulator("corridor", cases=3)
    sim(tree.Population.from_sexprs([FOLLOWER]), 0)   # JIT warm
    t0 = time.perf_counter()
    evolve.run(GPConfig(), sim, seed=seed)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--evolve-runs", type=int, default=3)
    args = ap.parse_args()
    print(f"machine: {cpu_name()}, {os.cpu_count()} cores; load average {os.getloadavg()}")
    for env in ("corridor", "large"):
        rtf_wall, rtf_cpu = real_time_factor(env, FOLLOWER, args.repeats)
        print(f"real-time factor, {env:8s}: {rtf_cpu:8.0f} simulated s per CPU second "
              f"({rtf_cpu * 10:.0f} control steps/s); {rtf_wall:8.0f} per wall second")
    if args.evolve_runs:
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        walls = [evolve_once(seed) for seed in range(1, args.evolve_runs + 1)]
        rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(f"default evolve (75 x 50, 3 cases, corridor, {numba.get_num_threads()} threads): "
              f"median {statistics.median(walls):.1f} s over seeds 1..{args.evolve_runs} "
              f"({', '.join(f'{w:.1f}' for w in walls)}); peak memory {rss_mb:.0f} MB")
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
