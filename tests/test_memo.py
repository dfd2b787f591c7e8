"""The behavioural memo (gprobot/sim/memo.py) gives bit-identical results to the plain kernel."""
import numpy as np
import pytest

from gprobot import evolve, interpreter, tree
from gprobot.config import GPConfig, RobotConfig
from gprobot.sim import kernel, memo
from gprobot.sim.simulator import Simulator

SHORT = RobotConfig(time_limit_s=60.0)    # short cases keep the tests fast; the kernel is the same

ALL_EFFECTS = (
    "none",
    "specular:critical_deg=20",
    "specular:critical_deg=25,multipath=1",
    "beam:half_deg=30",
    "noise:sigma_m=0.03,rel=0.01",
    "ring:period_s=0.5",
    "blind:min_m=0.3",
    "crosstalk:p=0.2",
    "latency:latency_s=0.3",
    "turn_gain:gain=0.8",
    "speed:scale=0.9,decay_per_min=0.05",
    "accel:rot_rps2=1.5,trans_mps2=0.3",
    "odometry:distance=0.02,heading=0.01",
    "noise:sigma_m=0.02;ring:period_s=0.7;latency:latency_s=0.2;accel:rot_rps2=2",
    "sonar_lag:mask=6710886",
    "sonar_lag:mask=6710886;ring:period_s=0.5;crosstalk:p=0.1",
    "dead_sonar:sonar=7;side_lobe:angle_deg=30,p=0.3;absorption:p=0.6,parity=1",
)


def _same(a, b):
    for name in ("survival_s", "rotation_sum_rad", "reason", "raw_case"):
        x, y = getattr(a, name), getattr(b, name)
        assert np.array_equal(x, y), f"{name}: {np.sum(x != y)} of {x.size} differ"


def _random(n, seed):
    return evolve.ramped_half_and_half(evolve.make_rng(seed), n, 2, 6)


def test_compressed_readings_give_the_same_terminal_values():
    rng = np.random.default_rng(0)
    full, again = np.empty(14), np.empty(14)
    r, s = np.empty(memo.N_RED), np.empty(24)
    for _ in range(200):
        readings = rng.uniform(0.3, 5.3, 24)
        memo.compress(readings, r)
        memo.expand(r, s)
        interpreter.terminal_values(readings, full)
        interpreter.terminal_values(s, again)
        assert np.array_equal(full[tree.FL:], again[tree.FL:])   # slots 0, 1 are the functions'


@pytest.mark.parametrize("threads", [1, 2])
def test_random_populations_are_bit_identical(threads):
    plain = Simulator("corridor", 3, memo=False)
    memod = Simulator("corridor", 3, memo=True, threads=threads)
    for seed in (1, 2):
        pop = _random(150, seed)
        _same(plain.evaluate_cases(pop), memod.evaluate_cases(pop))
    walked, simulated, _ = memod.memo_table().counts.sum(axis=0)
    assert simulated < walked          # states were shared, between programs and between calls


@pytest.mark.parametrize("spec", ALL_EFFECTS)
def test_every_effect_is_bit_identical(spec):
    pop = _random(60, 3)
    a = Simulator("corridor", 2, robot=SHORT, effects=spec, seed=4, memo=False).evaluate_cases(pop)
    sim = Simulator("corridor", 2, robot=SHORT, effects=spec, seed=4, memo=True)
    _same(a, sim.evaluate_cases(pop))
    _same(a, sim.evaluate_cases(pop))              # a second pass walks the table only
    # state carried between periods is stored beside each node exactly when the pipeline has some
    assert (sim.memo_table().aux_width == 0) == bool(kernel.memoryless(sim.fx))


def test_evolved_populations_are_bit_identical():
    cfg = GPConfig(population=40, generations=4)
    plain = Simulator("corridor", 3, robot=SHORT, memo=False)
    memod = Simulator("corridor", 3, robot=SHORT, memo=True)
    pops = []

    def fitness(pop, g):
        pops.append(pop)
        return memod(pop, g)

    evolve.run(cfg, fitness, seed=5)
    assert len(pops) == 4
    for pop in pops:
        _same(plain.evaluate_cases(pop), Simulator("corridor", 3, robot=SHORT, memo=True).evaluate_cases(pop))
    # the run's own table, kept across generations, agrees as well
    _same(plain.evaluate_cases(pops[-1]), memod.evaluate_cases(pops[-1]))


def test_a_small_budget_evicts_and_changes_nothing():
    pop = _random(120, 6)
    plain = Simulator("corridor", 3, robot=SHORT, memo=False).evaluate_cases(pop)
    tiny = Simulator("corridor", 3, robot=SHORT, memo=True, memo_mb=0.3)
    _same(plain, tiny.evaluate_cases(pop))
    _same(plain, tiny.evaluate_cases(pop))
    table = tiny.memo_table()
    assert table.evictions > 0
    assert table.nbytes <= 0.3e6 + 1


def test_a_repeated_population_simulates_nothing_new():
    pop = _random(50, 7)
    sim = Simulator("corridor", 3, robot=SHORT)
    first = sim.evaluate_cases(pop)
    simulated = sim.memo_table().counts[:, 1].copy()
    _same(first, sim.evaluate_cases(pop))
    assert np.array_equal(sim.memo_table().counts[:, 1], simulated)


def test_cycle_skipping_still_skips_through_the_table():
    sim = Simulator("corridor", 1)
    res = sim.evaluate_cases(tree.Population.from_sexprs(["TL"]))
    assert res.survival_s[0, 0] == 300.0
    # a circle takes 90 periods; Brent finds it within a few hundred, not 3000
    assert sim.memo_table().counts[0, 1] < 400


def test_a_pickled_simulator_leaves_its_table_behind():
    import pickle
    pop = _random(20, 8)
    sim = Simulator("corridor", 2, robot=SHORT)
    first = sim.evaluate_cases(pop)
    copy = pickle.loads(pickle.dumps(sim))
    assert copy._memo_table is None and sim.memo_table().nodes > 0
    _same(first, copy.evaluate_cases(pop))
