"""A cheap, deterministic fitness function for the GP engine's tests.

Each individual drives the one interpreter for a few control periods on fixed
sonar vectors; raw fitness rewards turning right about a third of the time and
penalises size a little.  It is a pure function of (population, generation),
as a real fitness function must be for resumed runs to repeat.
"""
from __future__ import annotations

import numpy as np

from gprobot import fitness
from gprobot.interpreter import execute

W = 0.6981317007977318
SONARS = np.random.default_rng(1234).uniform(0.3, 3.0, (6, 24))


def synthetic_fitness(population, generation):
    n = len(population)
    frames = np.zeros(population.codes.size + 1, np.int64)
    saved = np.zeros(population.codes.size + 1)
    raw = np.empty(n)
    right = np.empty(n)
    for i in range(n):
        turn, rights = 0.0, 0
        for s in SONARS:
            turn, _ = execute(population.codes, population.spans, int(population.offsets[i]), s,
                              turn, W, frames, saved)
            rights += turn < 0
        right[i] = rights / len(SONARS)
        raw[i] = abs(right[i] - 1.0 / 3.0) + 0.001 * population.sizes()[i]
    return fitness.FitnessResult(raw, {"right_share": right, "success": right > 0.3})
