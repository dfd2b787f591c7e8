"""The default GP run built the way a DEAP user would build it, side by side with gprobot.

    python benchmarks/bench_deap_evolve.py --generations 3

DEAP side (deap.gp): the same primitive set (IFLTE lazy through closures, as DEAP's ant example
does it; PROGN2; the sonar, constant and motor terminals as bound methods of a robot object),
`gp.compile` to a Python callable per individual, and a Python loop per control step over the same
environment and the *same sonar model* (gprobot's compiled `kernel.sense`, called from Python each
step, which favours DEAP: its users usually write the sensor in Python too), tournament 7,
`cxOnePointLeafBiased(termpb=0.1)`, `mutUniform` with `genGrow`, a Koza depth limit of 17 through
`gp.staticLimit`, 85/10/5 operator shares, ramped half-and-half 2..6 (`genHalfAndHalf`).

gprobot side: `evolve.run` with `Simulator` (batched, compiled, all cores).

Both run `--generations` generations of 75 individuals x 3 cases in the corridor; the figure of
merit is wall seconds per simulated control step (the populations differ, since the RNGs differ),
and the full 50-generation DEAP time is extrapolated from its measured per-step cost and the number
of steps gprobot's full run simulates.  Not a test.
"""
from __future__ import annotations

import argparse
import operator
import os
import random
import time
from functools import partial

import numpy as np
from deap import base, creator, gp, tools

from gprobot import evolve, tree
from gprobot.config import DEG, GPConfig, RobotConfig, sonar_bearings_rad
from gprobot.sim import kernel
from gprobot.fitness import case_fitness
from gprobot.sim.simulator import Simulator, robot_params
from gprobot.sim.world import load_world


class Robot:
    """What a DEAP user writes: a robot object whose methods are the terminals."""

    def __init__(self):
        self.s = np.zeros(24)
        self.turn = 0.0

    def _min(self, idx):
        return min(self.s[i] for i in idx)

    def fl(self): return self._min((6, 7, 8, 9))
    def fm(self): return self._min((10, 11, 12, 13))
    def fr(self): return self._min((14, 15, 16, 17))
    def bl(self): return self._min((2, 3, 4, 5))
    def bm(self): return self._min((22, 23, 0, 1))
    def br(self): return self._min((18, 19, 20, 21))
    def ss(self): return float(self.s.min())
    def edg(self): return 0.5
    def msd(self): return 0.7

    def tl(self):
        self.turn = 40.0 * DEG
        return 0.5 * (self.s[10] + self.s[11])

    def rhalt(self):
        self.turn = 0.0
        return 0.5 * (self.s[11] + self.s[12])

    def tr(self):
        self.turn = -40.0 * DEG
        return 0.5 * (self.s[12] + self.s[13])


def _iflte(a, b, c, d):
    return c() if a() <= b() else d()


def iflte(a, b, c, d):
    return partial(_iflte, a, b, c, d)


def _progn(a, b):
    a()
    return b()


def progn2(a, b):
    return partial(_progn, a, b)


def build_pset(robot: Robot) -> gp.PrimitiveSet:
    pset = gp.PrimitiveSet("MAIN", 0)
    pset.addPrimitive(iflte, 4, name="IFLTE")
    pset.addPrimitive(progn2, 2, name="PROGN2")
    for name in ("FL", "FM", "FR", "BL", "BM", "BR", "SS", "EDG", "MSD", "TL", "RHALT", "TR"):
        pset.addTerminal(getattr(robot, name.lower()), name=name)
    return pset


def deap_run(generations: int, seed: int) -> tuple[float, int]:
    random.seed(seed)
    world = load_world("corridor")
    rcfg = RobotConfig()
    rp = robot_params(rcfg, Simulator(world).sonar)
    fx = np.asarray(Simulator(world).fx)
    bearings = sonar_bearings_rad()
    rays = kernel.ray_table(bearings, rp, fx)
    robot = Robot()
    pset = build_pset(robot)
    if not hasattr(creator, "FitnessMin"):
        creator.create("FitnessMin", base.Fitness, weights=(-1.0,))
        creator.create("Individual", gp.PrimitiveTree, fitness=creator.FitnessMin)
    tb = base.Toolbox()
    tb.register("expr", gp.genHalfAndHalf, pset=pset, min_=2, max_=6)
    tb.register("individual", tools.initIterate, creator.Individual, tb.expr)
    tb.register("population", tools.initRepeat, list, tb.individual)
    tb.register("select", tools.selTournament, tournsize=7)
    tb.register("mate", gp.cxOnePointLeafBiased, termpb=0.1)
    tb.register("expr_mut", gp.genGrow, min_=0, max_=4)
    tb.register("mutate", gp.mutUniform, expr=tb.expr_mut, pset=pset)
    for op in ("mate", "mutate"):
        tb.decorate(op, gp.staticLimit(key=operator.attrgetter("height"), max_value=17))

    steps_total = 0
    readings = np.empty(24)
    scratch = np.empty(24)
    dt = rcfg.control_period_s

    def evaluate(ind):
        nonlocal steps_total
        routine = gp.compile(ind, pset)
        raws = []
        for c in range(3):
            pose = world.start_poses[c].copy()
            robot.turn = 0.0
            rot = 0.0
            k = 0
            while k < rcfg.steps_per_case:
                if kernel.in_contact(world.arrays, pose[0], pose[1], rcfg.radius_m):
                    break
                kernel.sense(world.arrays, pose[0], pose[1], pose[2], rays, rp, fx, 0, c, k, readings, scratch)
                if readings.min() < rcfg.abort_range_m:
                    break
                robot.s = readings
                routine()
                kernel.move(pose, robot.turn, rcfg.speed_mps, dt)
                rot += robot.turn * dt
                k += 1
            steps_total += k
            raws.append(case_fitness(k * dt, rot, "sqrt", rcfg))
        return (sum(raws) / 3.0,)

    tb.register("evaluate", evaluate)
    pop = tb.population(n=75)
    t0 = time.perf_counter()
    for ind in pop:
        ind.fitness.values = tb.evaluate(ind)
    for _ in range(1, generations):
        parents = [tb.clone(i) for i in tb.select(pop, len(pop))]
        offspring = []
        while len(offspring) < len(pop):
            r = random.random()
            if r < 0.85 and len(offspring) + 1 < len(pop):
                a, b = tb.mate(random.choice(parents), random.choice(parents))
                offspring += [a, b]
            elif r < 0.90:
                (m,) = tb.mutate(tb.clone(random.choice(parents)))
                offspring.append(m)
            else:
                offspring.append(tb.clone(random.choice(parents)))
        for ind in offspring:
            del ind.fitness.values
            ind.fitness.values = tb.evaluate(ind)
        pop = offspring
    return time.perf_counter() - t0, steps_total


def gprobot_run(generations: int, seed: int, threads: int | None) -> tuple[float, int]:
    sim = Simulator("corridor", cases=3, threads=threads)
    sim(tree.Population.from_sexprs(["(IFLTE FR FL TL TR)"]), 0)   # JIT warm
    steps = 0

    def fitness(pop, g):
        nonlocal steps
        res = sim.evaluate_cases(pop)
        steps += int(round(res.survival_s.sum() / 0.1))
        return res.raw

    t0 = time.perf_counter()
    evolve.run(GPConfig(generations=generations), fitness, seed=seed)
    return time.perf_counter() - t0, steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--generations", type=int, default=3)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--full-generations", type=int, default=50,
                    help="also time one whole gprobot run of this many generations (0: skip)")
    args = ap.parse_args()
    print(f"load average {os.getloadavg()}, {os.cpu_count()} cores")
    g_wall, g_steps = gprobot_run(args.generations, args.seed, None)
    g1_wall, g1_steps = gprobot_run(args.generations, args.seed, 1)
    c0 = time.process_time()
    d_wall, d_steps = deap_run(args.generations, args.seed)
    d_cpu = time.process_time() - c0
    per_g = g_wall / g_steps
    per_g1 = g1_wall / g1_steps
    per_d = d_wall / d_steps
    print(f"{args.generations} generations x 75 x 3 cases, corridor")
    print(f"  gprobot, all cores : {g_wall:8.2f} s, {g_steps:9d} steps, {per_g * 1e6:8.2f} us/step")
    print(f"  gprobot, 1 thread  : {g1_wall:8.2f} s, {g1_steps:9d} steps, {per_g1 * 1e6:8.2f} us/step")
    print(f"  DEAP-style, 1 core : {d_wall:8.2f} s, {d_steps:9d} steps, {per_d * 1e6:8.2f} us/step")
    print(f"  ratio per step: DEAP / gprobot(1 thread) = {per_d / per_g1:.1f}x, "
          f"DEAP / gprobot(all cores) = {per_d / per_g:.1f}x")
    print(f"  DEAP-style CPU time {d_cpu:.2f} s ({d_cpu / d_steps * 1e6:.2f} us/step per CPU second)")
    if args.full_generations:
        full_wall, full_steps = gprobot_run(args.full_generations, args.seed, None)
        print(f"full run ({args.full_generations} generations): gprobot {full_wall:.1f} s ({full_steps} steps); "
              f"DEAP-style extrapolated {full_steps * per_d:.0f} s ({full_steps * per_d / full_wall:.0f}x)")
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
