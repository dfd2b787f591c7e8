"""The learned effect's cost per control period, against the plain kernel without it.

    python benchmarks/bench_learned.py FILE            # a learned file (gprobot diagnose --learned-out)
    python benchmarks/bench_learned.py FILE --repeats 5 --population 200

Times ``Simulator(memo=False).evaluate_cases`` on one random population (3 cases of 300 s),
once with ``noise:sigma_m=1e-9`` and once with ``noise:sigma_m=1e-9;learned:FILE``: the
learned effect runs the plain kernel without cycle skipping, and the negligible noise turns
cycle skipping off in the reference too, so both simulate every period.  The wall time is
divided by the periods simulated.  The two alternate repeat by repeat (so that the machine's
load falls on both); median of ``--repeats`` per period, and the median of the repeats' paired
differences.  One thread.  Not a test.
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
    ap.add_argument("--population", type=int, default=200, help="random programs evaluated per repeat (default 200)")
    ap.add_argument("--repeats", type=int, default=5, help="timed repeats of each simulator, alternating (default 5)")
    ap.add_argument("--seed", type=int, default=1, help="seed of the random population (default 1)")
    a = ap.parse_args()
    import numba
    numba.set_num_threads(1)
    from gprobot import evolve
    from gprobot.sim.simulator import Simulator
    pop = evolve.ramped_half_and_half(evolve.make_rng(a.seed), a.population, 2, 6)
    labels = ("plain (cycle skipping off)", "learned")
    sims = {label: Simulator("corridor", 3, effects=spec, memo=False, threads=1)
            for label, spec in zip(labels, ("noise:sigma_m=1e-9", f"noise:sigma_m=1e-9;learned:{a.file}"))}
    for sim in sims.values():
        sim.evaluate_cases(pop.subset(range(4)))          # JIT warm-up
    # the two alternate, repeat by repeat, so that a change of the machine's load falls on both
    us = {label: [] for label in labels}
    periods = {}
    load = [os.getloadavg()[0]]
    for _ in range(a.repeats):
        for label, sim in sims.items():
            t = time.perf_counter()
            res = sim.evaluate_cases(pop)
            dt = time.perf_counter() - t
            periods[label] = int(round(res.survival_s.sum() / sim.robot.control_period_s))
            us[label].append(1e6 * dt / periods[label])
    load.append(os.getloadavg()[0])
    rows = {label: {"periods": periods[label], "us_per_period": statistics.median(us[label]),
                    "all_us_per_period": [round(x, 2) for x in us[label]]} for label in labels}
    # the extra cost, repeat by repeat (each pair ran back to back), and its median
    extra = [b - p for p, b in zip(us[labels[0]], us[labels[1]])]
    rows["learned"]["extra_us_per_period"] = statistics.median(extra)
    rows["learned"]["extra_us_per_period_all"] = [round(x, 2) for x in extra]
    out = {"machine": cpu_name(), "load_1min_start_end": load, "population": a.population,
           "repeats": a.repeats, "threads": 1, "rows": rows}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
