"""Fitness of a fitness case (paper 3.3, 4.2; spec "Fitness").

t = survival time, T = time limit, D = t / T;
r_s = sum of the signed rotations the robot made (rad), w = the turn rate,
R_s = |r_s| / (w t)  ("unbalanced turning");
raw fitness = 1 - D (1 - sqrt(R_s))   (``sqrt``, the default, paper 4.2)
           or 1 - D (1 - R_s)^3        (``cubed``, paper Fig. 6);
when t = 0 the raw fitness is 1 whatever R_s is.  An individual's raw fitness
is the mean over its cases; adjusted fitness = 1 / (1 + raw).

R_s is clipped to [0, 1]: with the nominal robot it cannot leave that range,
but an actuation effect such as a turn-rate gain above 1 can make the robot
turn faster than the nominal rate, and the paper's formulas assume it cannot.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from ..config import RobotConfig

FITNESS_CODES = {"sqrt": 0, "cubed": 1}


@numba.njit(cache=True, nogil=True)
def unbalanced_turning(survival_s, rotation_sum_rad, turn_rate_rps):
    """R_s = |r_s| / (w t), clipped to [0, 1]; 0 when t = 0."""
    if survival_s <= 0.0:
        return 0.0
    rs = abs(rotation_sum_rad) / (turn_rate_rps * survival_s)
    return min(rs, 1.0)


@numba.njit(cache=True, nogil=True)
def case_raw_fitness(survival_s, rotation_sum_rad, kind, time_limit_s, turn_rate_rps):
    """Raw fitness of one case; ``kind`` 0 = sqrt, 1 = cubed."""
    if survival_s <= 0.0:
        return 1.0
    d = survival_s / time_limit_s
    rs = unbalanced_turning(survival_s, rotation_sum_rad, turn_rate_rps)
    if kind == 0:
        return 1.0 - d * (1.0 - math.sqrt(rs))
    return 1.0 - d * (1.0 - rs) ** 3


def fitness_code(kind: str) -> int:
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
    """Adjusted fitness 1 / (1 + raw) (Koza)."""
    return 1.0 / (1.0 + np.asarray(raw, dtype=float))
