"""The batched kernel's speed without the memo: nominal, and with ring timing.

    python benchmarks/bench_kernel.py [--repeats 7] [--effects "ring:period_s=0.5" ...]

Control periods per CPU second of one thread through ``kernel.run_population`` (no memo:
``Simulator(memo=False)``), three cases of 300 s in the corridor, programs that never circle
(so no cycle is skipped) and survive every case: the paper's best (IFLTE FR FL TL TR) four
times.  Median of ``--repeats`` after a warm-up.  Each spec of ``--effects`` is measured
beside the nominal one ("" = nominal).  Not a test: the machines are shared, so the load
average is printed beside the figures.
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

import numba

from gprobot import tree
from gprobot.sim.simulator import Simulator
from machine import cpu_name

FOLLOWER = "(IFLTE FR FL TL TR)"


def periods_per_cpu_s(spec: str, repeats: int) -> tuple[float, float]:
    """(control periods per CPU second, simulated periods of one evaluation)."""
    numba.set_num_threads(1)
    sim = Simulator("corridor", cases=3, threads=1, memo=False, effects=spec)
    pop = tree.Population.from_sexprs([FOLLOWER] * 4)
    res = sim.evaluate_cases(pop)                  # compile / warm
    periods = float(res.survival_s.sum()) / sim.robot.control_period_s
    cpus = []
    for _ in range(repeats):
        c0 = time.process_time()
        sim.evaluate_cases(pop)
        cpus.append(time.process_time() - c0)
    return periods / statistics.median(cpus), periods


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--effects", nargs="*", default=["", "ring:period_s=0.5", "ring:period_s=0.4,groups=4"])
    args = ap.parse_args()
    print(f"machine: {cpu_name()}, {os.cpu_count()} cores; load average {os.getloadavg()}")
    for spec in args.effects:
        rate, periods = periods_per_cpu_s(spec, args.repeats)
        print(f"{spec or 'nominal':32s} {rate:12.0f} control periods per CPU second ({periods:.0f} periods)")
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
