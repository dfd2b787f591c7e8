"""The GP engine: initialisation, operators, selection, breeding, runs."""
from __future__ import annotations

import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gprobot import evolve, fitness, tree
from gprobot.config import GPConfig
from synthetic_fitness import synthetic_fitness


def clone(rng):
    c = np.random.Generator(np.random.PCG64())
    c.bit_generator.state = rng.bit_generator.state
    return c


def leaf_depths(codes):
    nd = tree.node_depths(codes)
    return nd[np.asarray(codes) >= tree.FL]


def is_valid(codes):
    try:
        tree.validate(codes)
    except tree.InvalidProgramError:
        return False
    return codes.dtype == np.uint8


# --- random trees ---------------------------------------------------------------
def test_full_and_grow():
    rng = evolve.make_rng(0)
    for d in range(0, 6):
        for _ in range(20):
            f = evolve.full(rng, d)
            assert set(leaf_depths(f).tolist()) == {d}                     # every leaf at depth d
            assert all(op in tree.FUNCTIONS for op in f[tree.node_depths(f) < d])
            g = evolve.grow(rng, d)
            assert tree.depth(g) <= d and is_valid(g)
            if d > 0:
                assert g[0] in tree.FUNCTIONS                              # Koza: root from F
    # grow without a root function may be a lone terminal; grow(0) always is
    rng = evolve.make_rng(1)
    assert any(len(evolve.grow(rng, 3, root_function=False)) == 1 for _ in range(50))
    assert len(evolve.grow(rng, 0)) == 1


def test_full_depth_6_sizes_are_koza_sized():
    rng = evolve.make_rng(3)
    sizes = [len(evolve.full(rng, 6)) for _ in range(40)]
    assert min(sizes) >= 127 and max(sizes) <= (4 ** 7 - 1) // 3        # 2^7-1 .. 5461 nodes


@pytest.mark.parametrize("n", [100, 75, 77])
def test_ramped_half_and_half_shape(n):
    pop = evolve.ramped_half_and_half(evolve.make_rng(n), n, 2, 6)
    assert len(pop) == n
    depths = pop.depths()
    i = 0
    for j, d in enumerate(range(2, 7)):
        count = n // 5 + (1 if j < n % 5 else 0)
        n_full = (count + 1) // 2
        for k in range(count):
            p = pop.program(i)
            assert p[0] in tree.FUNCTIONS
            if k < n_full:
                assert set(leaf_depths(p).tolist()) == {d}, (d, k)        # FULL: all leaves at d
            else:
                assert 1 <= depths[i] <= d                                   # GROW: depth <= d
            i += 1
    assert len({p.tobytes() for p in pop.programs()}) == n                   # no duplicates
    assert np.array_equal(pop.spans, np.concatenate([tree.spans(p) for p in pop.programs()]))


def test_ramped_half_and_half_mixes_grow_depths_and_full_sizes():
    pop = evolve.ramped_half_and_half(evolve.make_rng(9), 500)
    grow_depths = [tree.depth(pop.program(i)) for i in range(400, 500) if (i - 400) >= 50]
    assert min(grow_depths) < 6 and max(grow_depths) == 6


def test_duplicates_accepted_when_unavoidable():
    # depth 0 allows only the 12 terminals: 20 trees need 8 duplicates, after the retries
    pop = evolve.ramped_half_and_half(evolve.make_rng(0), 20, 0, 0, duplicate_retries=5)
    assert len(pop) == 20 and len({p.tobytes() for p in pop.programs()}) == 12


def test_same_seed_same_population_and_no_global_random():
    np.random.seed(1)
    random.seed(1)
    a = evolve.ramped_half_and_half(evolve.make_rng(42), 60)
    np.random.seed(2)
    random.seed(2)
    b = evolve.ramped_half_and_half(evolve.make_rng(42), 60)
    c = evolve.ramped_half_and_half(evolve.make_rng(43), 60)
    assert np.array_equal(a.codes, b.codes) and np.array_equal(a.offsets, b.offsets)
    assert not np.array_equal(a.codes[:len(c.codes)], c.codes[:len(a.codes)])


# --- operators ----------------------------------------------------------------------
def deep_chain(rng, depth):
    """An IFLTE chain of exactly ``depth`` with random terminals."""
    out = []
    for _ in range(depth):
        out += [tree.IFLTE, *rng.choice(tree.TERMINALS, 2)]
    out.append(rng.choice(tree.TERMINALS))
    for _ in range(depth):
        out.append(rng.choice(tree.TERMINALS))
    codes = np.array(out, dtype=np.uint8)
    # the chain goes through argument c: IFLTE a b <chain> d
    assert tree.depth(codes) == depth
    return codes


def parents(rng):
    kinds = [evolve.full(rng, int(rng.integers(0, 4))), evolve.grow(rng, 6),
             deep_chain(rng, int(rng.integers(12, 18))), np.array([rng.choice(tree.TERMINALS)], np.uint8)]
    return kinds


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2 ** 32 - 1))
def test_operators_never_yield_invalid_or_too_deep_trees(seed):
    rng = evolve.make_rng(seed)
    pool = parents(rng)
    for _ in range(40):
        a = pool[int(rng.integers(len(pool)))]
        b = pool[int(rng.integers(len(pool)))]
        c1, c2, rejected = evolve._crossover(rng, a, b, 17, 0.9)
        m = evolve.mutation(rng, a, 17, 4)
        r = evolve.reproduction(a)
        for child in (c1, c2, m, r):
            assert is_valid(child) and tree.depth(child) <= 17
        if rejected == 0:                       # crossover swaps material, nothing lost
            assert len(c1) + len(c2) == len(a) + len(b)
            assert sorted(np.concatenate([c1, c2]).tolist()) == sorted(np.concatenate([a, b]).tolist())
        assert r is not a and np.array_equal(r, a)
        pool += [c1, c2, m]
        pool = pool[-12:]


def test_too_deep_offspring_is_replaced_by_its_parent():
    rng = evolve.make_rng(7)
    a, b = deep_chain(rng, 17), deep_chain(rng, 17)
    seen = 0
    for _ in range(200):
        c1, c2, rejected = evolve._crossover(rng, a, b, 17, 0.9)
        for child, parent in ((c1, a), (c2, b)):
            assert tree.depth(child) <= 17
        if rejected:
            seen += 1
            assert any(np.array_equal(c, p) for c, p in ((c1, a), (c2, b)))
    assert seen > 20


def test_mutation_at_the_depth_limit_inserts_terminals_only():
    rng = evolve.make_rng(8)
    a = deep_chain(rng, 17)
    for _ in range(200):
        m = evolve.mutation(rng, a, 17, 4)
        assert tree.depth(m) <= 17
    # mutation subtrees are GROW trees of depth <= mutation_max_depth
    small = tree.parse("(PROGN2 TL TR)")
    for _ in range(200):
        assert tree.depth(evolve.mutation(rng, small, 17, 4)) <= 5


def test_crossover_point_bias_90_10():
    rng = evolve.make_rng(4)
    codes = evolve.full(rng, 3)
    internal = sum(codes[evolve._pick_point(rng, codes, 0.9)] in tree.FUNCTIONS for _ in range(5000))
    assert 0.88 < internal / 5000 < 0.92
    leaf = np.array([tree.SS], np.uint8)
    assert all(evolve._pick_point(rng, leaf, 0.9) == 0 for _ in range(50))


def test_tournament_picks_min_raw_among_drawn_first_on_ties():
    rng = evolve.make_rng(5)
    raw = np.random.default_rng(0).uniform(0, 1, 50)
    raw[10] = raw[20] = raw.min() - 1          # a tie for the best
    for _ in range(300):
        twin = clone(rng)
        winner = evolve.tournament(rng, raw, 7)
        drawn = twin.integers(0, len(raw), size=7)
        best = raw[drawn].min()
        assert raw[winner] == best
        assert winner == drawn[list(raw[drawn]).index(best)]      # the first drawn among equals
    flat = np.zeros(10)
    twin = clone(rng)
    assert evolve.tournament(rng, flat, 7) == twin.integers(0, 10, size=7)[0]


def test_breeding_fills_exactly_and_operator_frequencies():
    cfg = GPConfig(population=1000, tournament_size=7)
    rng = evolve.make_rng(6)
    pop = evolve.ramped_half_and_half(rng, 1000)
    raw = np.random.default_rng(1).uniform(0, 1, 1000)
    totals = dict.fromkeys(evolve.OPERATORS, 0)
    for _ in range(4):
        res = evolve.breed(rng, pop, raw, cfg)
        assert len(res.population) == 1000
        for k, v in res.operations.items():
            totals[k] += v
    n = sum(totals.values())
    share = {k: v / n for k, v in totals.items()}
    assert abs(share["crossover"] - 0.85) < 0.025
    assert abs(share["reproduction"] - 0.10) < 0.02
    assert abs(share["mutation"] - 0.05) < 0.015
    # only crossover, odd size: the second child of the last crossover is dropped
    cfg = GPConfig(population=5, tournament_size=3, p_crossover=1.0, p_reproduction=0.0, p_mutation=0.0)
    small = evolve.ramped_half_and_half(rng, 5)
    res = evolve.breed(rng, small, np.arange(5.0), cfg)
    assert len(res.population) == 5 and res.operations["crossover"] == 3


def test_reproduction_copies_winners_unchanged():
    cfg = GPConfig(population=30, p_crossover=0.0, p_reproduction=1.0, p_mutation=0.0)
    rng = evolve.make_rng(3)
    pop = evolve.ramped_half_and_half(rng, 30)
    raw = np.arange(30.0)
    res = evolve.breed(rng, pop, raw, cfg)
    old = {p.tobytes() for p in pop.programs()}
    assert all(p.tobytes() in old for p in res.population.programs())
    # selection pressure: size-7 tournaments rarely pick the worst third
    chosen = [next(i for i in range(30) if np.array_equal(pop.program(i), p)) for p in res.population.programs()]
    assert np.mean(chosen) < 10


# --- runs ----------------------------------------------------------------------------------
SMALL = GPConfig(population=24, generations=5, tournament_size=4, init_max_depth=4)


def test_same_seed_same_run_different_seed_different_run():
    a = evolve.run(SMALL, synthetic_fitness, seed=11)
    b = evolve.run(SMALL, synthetic_fitness, seed=11)
    c = evolve.run(SMALL, synthetic_fitness, seed=12)
    assert a.history == b.history and a.best_program == b.best_program
    assert a.history != c.history
    assert len(a.history) == 5 and a.generations == 5
    h = a.history[0]
    for key in ("generation", "best_raw", "best_adjusted", "mean_raw", "mean_adjusted", "mean_size",
                "mean_depth", "best_size", "best_program", "best_so_far_raw",
                "mean_right_share", "mean_success", "best_success"):
        assert key in h, key
    assert h["best_adjusted"] == pytest.approx(1 / (1 + h["best_raw"]))
    # best so far never gets worse and is the minimum of the generations' bests
    sofar = [x["best_so_far_raw"] for x in a.history]
    assert sofar == list(np.minimum.accumulate([x["best_raw"] for x in a.history]))
    assert a.best_raw == min(x["best_raw"] for x in a.history)
    assert a.history[a.best_generation]["best_program"] == a.best_program


def test_elitism_keeps_the_best():
    cfg = GPConfig(population=24, generations=6, tournament_size=4, init_max_depth=4, elitism=2,
                   p_crossover=0.5, p_reproduction=0.0, p_mutation=0.5)
    seen = []
    res = evolve.run(cfg, synthetic_fitness, seed=5, progress=lambda g, s: seen.append(g))
    bests = [h["best_raw"] for h in res.history]
    assert all(b2 <= b1 for b1, b2 in zip(bests, bests[1:]))
    assert seen == list(range(6))
    # breed directly: the two best are copied unchanged and first
    rng = evolve.make_rng(1)
    pop = evolve.ramped_half_and_half(rng, 24, 2, 4)
    raw = np.random.default_rng(2).uniform(0, 1, 24)
    nxt = evolve.breed(rng, pop, raw, cfg).population
    order = np.argsort(raw)
    assert np.array_equal(nxt.program(0), pop.program(int(order[0])))
    assert np.array_equal(nxt.program(1), pop.program(int(order[1])))


def test_fitness_seam_accepts_arrays_and_checks_shapes():
    res = evolve.run(SMALL, lambda pop, g: pop.sizes() / 100.0, seed=1)
    assert res.best_raw == pytest.approx(min(h["best_size"] for h in res.history) / 100.0)
    with pytest.raises(ValueError, match="shape"):
        evolve.run(SMALL, lambda pop, g: np.zeros(3), seed=1)
    with pytest.raises(ValueError, match="NaN"):
        evolve.run(SMALL, lambda pop, g: np.full(len(pop), np.nan), seed=1)
    with pytest.raises(ValueError, match="extra 'x'"):
        evolve.run(SMALL, lambda pop, g: fitness.FitnessResult(np.zeros(len(pop)), {"x": np.zeros(2)}), seed=1)


def test_bad_seed_is_a_usage_error():
    from gprobot.errors import UsageError
    for bad in (-1, 1.5, "3", True):
        with pytest.raises(UsageError):
            evolve.make_rng(bad)


_THREADS_SCRIPT = """
import json, sys
import numba
assert numba.config.NUMBA_NUM_THREADS == 2, numba.config.NUMBA_NUM_THREADS
asked = []
_set = numba.set_num_threads
numba.set_num_threads = lambda n: (asked.append(int(n)), _set(n))[1]
from gprobot import evolve
from gprobot.config import GPConfig, RobotConfig
from gprobot.sim import effects
from gprobot.sim.simulator import Simulator
noise = (effects.RangeNoise(sigma_m=0.05, rel=0.02), effects.Crosstalk(p=0.2))
cfg = GPConfig(population=12, generations=2, tournament_size=3)
out = {}
for threads in (1, 2):
    del asked[:]
    sim = Simulator("corridor", cases=2, effects=noise, seed=9, threads=threads, robot=RobotConfig(time_limit_s=30.0))
    res = evolve.run(cfg, sim, seed=4)
    out[threads] = {"history": res.history, "asked": sorted(set(asked))}
json.dump(out, sys.stdout)
"""


def test_a_run_does_not_depend_on_the_thread_count():
    """Run in a child that numba lets use 2 threads, whatever this process was limited to."""
    from two_threads import run_with_two_threads
    out = run_with_two_threads(_THREADS_SCRIPT)
    assert out["2"]["asked"] == [2] and 1 in out["1"]["asked"]    # numba really was set to 2 threads, then 1
    assert out["1"]["history"] == out["2"]["history"]
