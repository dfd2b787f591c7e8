"""The learned effect's cost per control period, against the plain kernel without it.

    python benchmarks/bench_learned.py FILE            # a learned file (gprobot diagnose --learned-out)
    python benchmarks/bench_learned.py FILE --repeats 5 --population 200

Times ``Simulator(memo=False).evaluate_cases`` on one random population (3 cases of 300 s),
once with ``noise:sigma_m=1e-9`` and once with ``noise:sigma_m=1e-9;learned:FILE``: the
learned effect runs the plain kernel without cycle skipping, and the negligible noise turns
cycle skipping off in the reference too, so both simulate every period.  The wall time is
divided by the periods simulated.  Median of ``--repeats``, one thread.  Not a test.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

from machine import cpu_name


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("file", help="a learned effect file")
    ap.add_argument("--population", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    import numba
    numba.set_num_threads(1)
    from gprobot import evolve
    from gprobot.sim.simulator import Simulator
    pop = evolve.ramped_half_and_half(evolve.make_rng(a.seed), a.population, 2, 6)
    rows = {}
    for label, spec in (("plain (cycle skipping off)", "noise:sigma_m=1e-9"),
                        ("learned", f"noise:sigma_m=1e-9;learned:{a.file}")):
        sim = Simulator("corridor", 3, effects=spec, memo=False, threads=1)
        sim.evaluate_cases(pop.subset(range(4)))          # JIT warm-up
        times, periods = [], 0
        for _ in range(a.repeats):
            t = time.perf_counter()
            res = sim.evaluate_cases(pop)
            times.append(time.perf_counter() - t)
            periods = int(round(res.survival_s.sum() / sim.robot.control_period_s))
        med = statistics.median(times)
        rows[label] = {"median_s": med, "periods": periods, "us_per_period": 1e6 * med / periods,
                       "all_s": [round(x, 3) for x in times]}
    base = rows["plain (cycle skipping off)"]["us_per_period"]
    rows["learned"]["extra_us_per_period"] = rows["learned"]["us_per_period"] - base
    out = {"machine": cpu_name(), "load_1min": os.getloadavg()[0], "population": a.population,
           "repeats": a.repeats, "threads": 1, "rows": rows}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
