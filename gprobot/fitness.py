"""Fitness, in one place for the GP engine, the simulator and the robot (paper 3.3, 4.2).

t = survival time, T = time limit, D = t / T;
r_s = sum of the signed rotations the robot made (rad), w = the turn rate,
R_s = |r_s| / (w t)  ("unbalanced turning");
raw fitness = 1 - D (1 - sqrt(R_s))   (``sqrt``, the default, paper 4.2)
           or 1 - D (1 - R_s)^3        (``cubed``, paper Fig. 6);
when t = 0 the raw fitness is 1 whatever R_s is.  An individual's raw fitness
is the mean over its cases (minimised); adjusted fitness = 1 / (1 + raw)
(Koza; 1 is best).

R_s is clipped to [0, 1]: with the nominal robot it cannot leave that range,
but an actuation effect such as a turn-rate gain above 1 can make the robot
turn faster than the nominal rate, and the paper's formulas assume it cannot.

Two notions of success (``docs/results.md`` says why): *success* (the spec's)
is surviving the time limit in every case; *strict success* adds R_s <=
:data:`CIRCLING_RS` in every case, because in our corridor a robot that turns
one way all the time never comes near a wall and so "survives".

The kernels here are numba functions, so the simulator's compiled loop and
the gap replay call the same code as the Python side.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, Mapping

import numba
import numpy as np

from .config import FITNESS_FUNCTIONS, RobotConfig

if TYPE_CHECKING:                       # for the annotation only: this module imports no more than config
    from .tree import Population

#: the int codes of the fitness functions inside compiled code (``kind``)
FITNESS_CODES = {name: code for code, name in enumerate(FITNESS_FUNCTIONS)}
_SQRT = FITNESS_CODES["sqrt"]

#: R_s above this in any case marks a circler.  R_s is the net turning as a fraction of turning
#: one way all the time; 0.5 means the robot turned one way at most half its time more than the
#: other.  Survivors cluster at R_s ~ 1 (about 95 % of random survivors are above 0.95) with a
#: thin spread below, so the count depends a little on the value: the experiments report the
#: counts at 0.1 ... 0.9 as well (``docs/results.md``).
CIRCLING_RS = 0.5


@dataclass(frozen=True)
class FitnessResult:
    """What a fitness function returns for one population.

    ``raw``: float64[n], minimised, one per individual.  ``extras``: optional
    per-individual arrays (e.g. ``survival_s``, ``success``, ``rs``); their
    means go into the per-generation statistics as ``mean_<name>``.
    """

    raw: np.ndarray
    extras: Mapping[str, np.ndarray] = field(default_factory=dict)


#: fitness(population, generation) -> FitnessResult or a raw float array.  It
#: must be a function of its arguments only (any noise keyed on the run's seed,
#: the generation and the individual), or a resumed run cannot repeat a run.
FitnessFunction = Callable[["Population", int], "FitnessResult | np.ndarray"]


@numba.njit(cache=True, nogil=True)
def unbalanced_turning(survival_s, rotation_sum_rad, turn_rate_rps):
    """R_s = |r_s| / (w t), clipped to [0, 1]; 0 when t = 0."""
    if survival_s <= 0.0:
        return 0.0
    rs = abs(rotation_sum_rad) / (turn_rate_rps * survival_s)
    return min(rs, 1.0)


@numba.njit(cache=True, nogil=True)
def case_raw_fitness(survival_s, rotation_sum_rad, kind, time_limit_s, turn_rate_rps):
    """Raw fitness of one case; ``kind`` is a :data:`FITNESS_CODES` value (0 = sqrt, 1 = cubed)."""
    if survival_s <= 0.0:
        return 1.0
    d = survival_s / time_limit_s
    rs = unbalanced_turning(survival_s, rotation_sum_rad, turn_rate_rps)
    if kind == _SQRT:
        return 1.0 - d * (1.0 - math.sqrt(rs))
    return 1.0 - d * (1.0 - rs) ** 3


def fitness_code(kind: str) -> int:
    """The compiled code of a fitness function's name; ValueError naming the choices otherwise."""
    try:
        return FITNESS_CODES[kind]
    except KeyError:
        raise ValueError(f"unknown fitness function {kind!r}; choose one of {sorted(FITNESS_CODES)}") from None


def case_fitness(survival_s: float, rotation_sum_rad: float, kind: str = "sqrt",
                 robot: RobotConfig = RobotConfig()) -> float:
    """Raw fitness of one fitness case (the formulas above)."""
    return float(case_raw_fitness(float(survival_s), float(rotation_sum_rad), fitness_code(kind),
                                  robot.time_limit_s, robot.turn_rate_rps))


def adjusted(raw):
    """Koza's adjusted fitness ``1 / (1 + raw)`` (1 is best)."""
    return 1.0 / (1.0 + np.asarray(raw, dtype=np.float64))


def strict_success(success, rs, circling_rs: float = CIRCLING_RS):
    """Success and R_s <= ``circling_rs`` in every case (the last axis of ``rs``): not a circler."""
    return np.asarray(success, dtype=bool) & np.all(np.asarray(rs) <= circling_rs, axis=-1)
