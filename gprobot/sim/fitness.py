"""Old home of the fitness formulas: they live in :mod:`gprobot.fitness` now.

These names stay only until every caller imports them from there.
"""
from ..fitness import (FITNESS_CODES, adjusted, case_fitness, case_raw_fitness,  # noqa: F401
                       fitness_code, unbalanced_turning)
