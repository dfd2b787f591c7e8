"""Node evaluations per second of THE interpreter on one core, and the DEAP way for comparison.

    python benchmarks/bench_interpreter.py [--trees 1000] [--sonars 1000] [--repeats 7]

A population of random trees (ramped half-and-half, depths 2..6) is run on
many random sonar vectors.  "gprobot" is a small njit loop that calls
``interpreter.execute`` (the one interpreter; the loop only iterates) once per
tree per sonar vector, carrying the command over as a controller does; node
evaluations are summed from execute's returned counts.  "DEAP" builds a
``deap.gp.PrimitiveSet`` with the same primitives, lazy IFLTE / PROGN2 by the
closure pattern of DEAP's artificial-ant example (primitives return thunks),
``gp.compile``s each tree once and calls the compiled thunk per control step;
it makes the same node evaluations (checked: the same commands come out).
The figures are medians of ``--repeats`` runs; numba runs single-threaded.
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numba
import numpy as np

from gprobot import evolve, tree
from gprobot.config import RobotConfig
from gprobot.interpreter import execute
from machine import cpu_name  # noqa: E402  (benchmarks/machine.py)

W = RobotConfig().turn_rate_rps


@numba.njit(cache=True)
def run_population(codes, spans, offsets, sonars, turn_rate_rps, frames, saved, turns_out):
    """Run every tree on every sonar vector in order; returns total nodes evaluated."""
    total = 0
    for i in range(len(offsets) - 1):
        turn = 0.0
        for k in range(sonars.shape[0]):
            turn, nodes = execute(codes, spans, offsets[i], sonars[k], turn, turn_rate_rps, frames, saved)
            total += nodes
        turns_out[i] = turn
    return total


# --- the DEAP way ------------------------------------------------------------------
class _Robot:
    """What DEAP's ant example calls the simulator: state read and written by terminals."""

    def __init__(self):
        self.s = [0.0] * 24
        self.turn = 0.0


def deap_pset(robot: _Robot):
    from deap import gp

    pset = gp.PrimitiveSet("MAIN", 0)

    def iflte(a, b, c, d):
        return lambda: c() if a() <= b() else d()

    def progn2(a, b):
        def f():
            a()
            return b()
        return f

    pset.addPrimitive(iflte, 4, name="IFLTE")
    pset.addPrimitive(progn2, 2, name="PROGN2")
    r = robot


    def fl(): s = r.s; return min(s[6], s[7], s[8], s[9])
    def fm(): s = r.s; return min(s[10], s[11], s[12], s[13])
    def fr(): s = r.s; return min(s[14], s[15], s[16], s[17])
    def bl(): s = r.s; return min(s[2], s[3], s[4], s[5])
    def bm(): s = r.s; return min(s[22], s[23], s[0], s[1])
    def br(): s = r.s; return min(s[18], s[19], s[20], s[21])
    def ss(): return min(r.s)
    def edg(): return 0.50
    def msd(): return 0.70

    def tl():
        r.turn = W
        return 0.5 * (r.s[10] + r.s[11])

    def rhalt():
        r.turn = 0.0
        return 0.5 * (r.s[11] + r.s[12])

    def tr():
        r.turn = -W
        return 0.5 * (r.s[12] + r.s[13])

    funcs = {"FL": fl, "FM": fm, "FR": fr, "BL": bl, "BM": bm, "BR": br, "SS": ss,
             "EDG": edg, "MSD": msd, "TL": tl, "RHALT": rhalt, "TR": tr}
    for name in tree.NAMES[2:]:
        pset.addTerminal(funcs[name], name=name)
    return pset


def deap_trees(population, pset):
    from deap import gp

    by_name = {p.name: p for p in pset.primitives[pset.ret]}
    by_name.update({t.name: t for t in pset.terminals[pset.ret]})
    return [gp.PrimitiveTree([by_name[tree.NAMES[int(op)]] for op in population.program(i)])
            for i in range(len(population))]


def run_deap(routines, robot, sonars):
    turns = np.empty(len(routines))
    rows = [list(map(float, s)) for s in sonars]
    for i, routine in enumerate(routines):
        robot.turn = 0.0
        for s in rows:
            robot.s = s
            routine()
        turns[i] = robot.turn
    return turns


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trees", type=int, default=1000)
    ap.add_argument("--sonars", type=int, default=1000, help="sonar vectors per tree (gprobot)")
    ap.add_argument("--deap-sonars", type=int, default=50, help="sonar vectors per tree (DEAP; it is slow)")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-deap", action="store_true")
    args = ap.parse_args(argv)

    numba.set_num_threads(1)
    load0 = os.getloadavg()[0]
    pop = evolve.ramped_half_and_half(evolve.make_rng(args.seed), args.trees, 2, 6)
    rng = np.random.default_rng(args.seed + 1)
    sonars = rng.uniform(0.3, 5.267, (args.sonars, 24))
    sonars[::4] = np.round(sonars[::4], 1)                 # some ties, as real readings have
    n_scratch = int(pop.sizes().max()) + 1
    frames, saved = np.zeros(n_scratch, np.int64), np.zeros(n_scratch)
    turns = np.empty(len(pop))

    run_population(pop.codes, pop.spans, pop.offsets, sonars[:2], W, frames, saved, turns)   # compile
    times, cpu, nodes = [], [], 0
    for _ in range(args.repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        nodes = run_population(pop.codes, pop.spans, pop.offsets, sonars, W, frames, saved, turns)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    t_med = statistics.median(times)
    rate = nodes / t_med
    cpu_rate = nodes / statistics.median(cpu)
    steps = len(pop) * len(sonars)
    print(f"machine: {cpu_name()}; numba {numba.__version__}, numpy {np.__version__}, "
          f"python {platform.python_version()}; numba threads: {numba.get_num_threads()}; "
          f"load average before/after: {load0:.2f} / {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    print(f"population: {len(pop)} trees (ramped half-and-half 2..6), mean size {pop.sizes().mean():.1f} nodes, "
          f"max {pop.sizes().max()}; mean nodes evaluated per step {nodes / steps:.1f}")
    print()
    print("| evaluator | sonar vectors/tree | node evals | median wall time (s) | node evals/s (wall) "
          "| node evals per CPU-second | ns/step (wall) |")
    print("|---|---|---|---|---|---|---|")
    print(f"| gprobot interpreter.execute (njit loop, 1 thread) | {len(sonars)} | {nodes:,} | {t_med:.4f} | "
          f"{rate / 1e6:,.1f} M | {cpu_rate / 1e6:,.1f} M | {t_med / steps * 1e9:.1f} |")

    if not args.no_deap:
        from deap import gp

        robot = _Robot()
        pset = deap_pset(robot)
        dtrees = deap_trees(pop, pset)
        t0 = time.perf_counter()
        routines = [gp.compile(t, pset) for t in dtrees]
        compile_us = (time.perf_counter() - t0) / len(dtrees) * 1e6
        ds = sonars[:args.deap_sonars]
        ref_turns = np.empty(len(pop))
        dnodes = run_population(pop.codes, pop.spans, pop.offsets, ds, W, frames, saved, ref_turns)
        dtimes, dcpu = [], []
        for _ in range(args.repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            dturns = run_deap(routines, robot, ds)
            dtimes.append(time.perf_counter() - t0)
            dcpu.append(time.process_time() - c0)
        if not np.array_equal(dturns, ref_turns):
            print("ERROR: DEAP and gprobot commands differ", file=sys.stderr)
            return 1
        d_med = statistics.median(dtimes)
        drate = dnodes / d_med
        dcpu_rate = dnodes / statistics.median(dcpu)
        dsteps = len(pop) * len(ds)
        print(f"| DEAP gp.compile closures (ant.py pattern), per step | {len(ds)} | {dnodes:,} | {d_med:.4f} | "
              f"{drate / 1e6:,.2f} M | {dcpu_rate / 1e6:,.2f} M | {d_med / dsteps * 1e9:.0f} |")
        print()
        print(f"ratio gprobot / DEAP: {rate / drate:,.0f}x node evals/s (wall), {cpu_rate / dcpu_rate:,.0f}x per CPU-second; "
              f"DEAP gp.compile: {compile_us:.0f} us per tree "
              f"(once per individual, not included above)")
    print(f"all times (s): gprobot {[round(t, 4) for t in times]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
