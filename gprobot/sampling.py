"""The random-sampling baseline of paper 4.4: evaluate ramped half-and-half individuals.

The paper evaluated 3,750 random individuals (as many as one GP run of 75 x 50 evaluates;
ramped half-and-half, depths 2..6, three fitness cases) and found none successful, then
continued with other seeds up to 75,000 and found one (its Fig. 10).  :func:`sample` draws
the individuals of one seed with :func:`gprobot.evolve.ramped_half_and_half` (the engine's
own initialiser, so the baseline samples exactly what a GP run starts from) and evaluates
them with the simulator; the CLI (``gprobot sample``) and ``experiments/random_sampling.py``
both use it, one seed per task on Dask (:func:`sample_task`, :mod:`gprobot.runner`).

Two notions of success are reported (``docs/results.md`` says why):

* ``success`` (spec ``b21.md``): survived the full time limit in every fitness case;
* ``success_strict``: that, and R_s <= :data:`gprobot.fitness.CIRCLING_RS` in every case.  In our corridor a
  robot that turns one way all the time (radius 0.143 m) never comes within 0.40 m of a wall
  and so "survives"; about a third of random individuals do that.  R_s near 1 marks them.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from . import evolve, tree
from .config import RobotConfig, SonarConfig
# CIRCLING_RS (R_s above it in any case marks a circler) is defined once, in gprobot.fitness;
# survivors cluster at R_s ~ 1 with a thin spread below, so the experiments also report the
# counts at 0.1 ... 0.9 (docs/results.md).
from .fitness import strict_success


@dataclass(frozen=True)
class SampleResult:
    """One seed's random individuals and their per-case outcomes."""

    seed: int
    world: str
    fitness: str
    population: tree.Population
    raw: np.ndarray          # (n,) mean raw fitness over the cases (minimised)
    survival_s: np.ndarray   # (n, C)
    reason: np.ndarray       # (n, C) int8, kernel.REASON_*
    rs: np.ndarray           # (n, C) R_s per case
    time_limit_s: float

    @property
    def n(self) -> int:
        return len(self.raw)

    @property
    def success(self) -> np.ndarray:
        return np.all(self.reason == 0, axis=1)

    @property
    def success_strict(self) -> np.ndarray:
        return strict_success(self.success, self.rs)

    @property
    def sizes(self) -> np.ndarray:
        return self.population.sizes()

    def best(self) -> int:
        """Index of the lowest raw fitness (the first one on ties)."""
        return int(np.argmin(self.raw))

    def summary(self) -> dict:
        """JSON-able counts and the best individual."""
        b = self.best()
        strict = np.flatnonzero(self.success_strict)
        return {
            "seed": self.seed, "n": self.n, "world": self.world, "fitness": self.fitness,
            "fitness_cases": int(self.raw_cases), "time_limit_s": self.time_limit_s,
            "successful": int(self.success.sum()),
            "successful_strict": int(len(strict)),
            "strict_programs": [self.population.sexpr(int(i)) for i in strict],
            "best": {"index": b, "program": self.population.sexpr(b), "size": int(self.sizes[b]),
                     "raw": float(self.raw[b]), "adjusted": float(1.0 / (1.0 + self.raw[b])),
                     "survival_s": self.survival_s[b].tolist(), "rs": self.rs[b].tolist(),
                     "success": bool(self.success[b]), "success_strict": bool(self.success_strict[b])},
        }

    @property
    def raw_cases(self) -> int:
        return self.survival_s.shape[1]


def sample(n: int = 3750, seed: int = 0, world: str = "corridor", cases: int = 3, fitness: str = "sqrt",
           min_depth: int = 2, max_depth: int = 6, robot: RobotConfig = RobotConfig(),
           effects: str = "none", threads: int | None = None, chunk: int = 375,
           progress: Callable[[int], None] | None = None, sonar: SonarConfig = SonarConfig()) -> SampleResult:
    """Draw ``n`` ramped half-and-half individuals from ``seed`` and evaluate them.

    The individuals are those of ``ramped_half_and_half(make_rng(seed), n, ...)``; they
    are simulated ``chunk`` at a time and ``progress(k)`` is called after each chunk with
    the number just done.  Deterministic in ``seed`` whatever ``threads`` and ``chunk``.
    """
    from .sim.simulator import Simulator
    if not (isinstance(n, (int, np.integer)) and n >= 1):
        raise ValueError(f"n must be an integer >= 1, got {n!r}")
    if not (isinstance(chunk, int) and chunk >= 1):
        raise ValueError(f"chunk must be an integer >= 1, got {chunk!r}")
    sim = Simulator(world, cases=cases, robot=robot, sonar=sonar, fitness=fitness, effects=effects, threads=threads)
    pop = evolve.ramped_half_and_half(evolve.make_rng(seed), int(n), min_depth, max_depth)
    c = sim.n_cases
    raw = np.zeros(n)
    survival = np.zeros((n, c))
    reason = np.zeros((n, c), dtype=np.int8)
    rs = np.zeros((n, c))
    for lo in range(0, n, chunk):
        hi = min(n, lo + chunk)
        res = sim.evaluate_cases(pop.subset(range(lo, hi)))
        raw[lo:hi] = res.raw
        survival[lo:hi] = res.survival_s
        reason[lo:hi] = res.reason
        rs[lo:hi] = res.unbalanced_turning
        if progress is not None:
            progress(hi - lo)
    return SampleResult(int(seed), sim.world.name, fitness, pop, raw, survival, reason, rs,
                        robot.time_limit_s)


def sample_task(task: dict) -> dict:
    """One seed as a :mod:`gprobot.runner` task: its inputs -> :meth:`SampleResult.summary`.

    task keys: n, seed, env, cases, fitness, min_depth, max_depth, effects, time_limit_s
    (None: the default), sim (a :data:`gprobot.config.SIM_PRESETS` name; absent: default).  The
    result depends on these only (the seed is one of them).
    """
    from dataclasses import replace
    from .config import sim_preset
    preset = sim_preset(task.get("sim", "default"))
    robot = preset.robot if task.get("time_limit_s") is None else replace(preset.robot, time_limit_s=task["time_limit_s"])
    res = sample(int(task["n"]), int(task["seed"]), task["env"], int(task["cases"]), task["fitness"],
                 int(task["min_depth"]), int(task["max_depth"]), robot=robot, effects=task["effects"],
                 sonar=preset.sonar)
    return res.summary()
