"""Held-out closure: a stochastic corrected simulator predicts the mean over draws, a
deterministic one stays one re-run, bit for bit."""
from pathlib import Path

import numpy as np
import pytest

from gprobot.gap import closure, learn, recorder, replay
from gprobot.sim import effects as fx_mod

PROGS = ["(IFLTE FR FL TL TR)", "(IFLTE FL EDG TR (IFLTE FR EDG TL RHALT))"]


@pytest.fixture(scope="module")
def noisy_logs(tmp_path_factory):
    d = Path(tmp_path_factory.mktemp("closure")) / "noise"
    recorder.record(PROGS, "noise:sigma_m=0.03,rel=0.02", 2, d, seed=3, time_limit_s=30.0)
    return replay.load_logs([d])


def test_stochastic_means_a_random_effect_is_on():
    assert not closure.stochastic(fx_mod.pack(()))
    assert not closure.stochastic(fx_mod.pack(fx_mod.parse_spec("ring:period_s=0.4;latency:latency_s=0.3")))
    assert closure.stochastic(fx_mod.pack(fx_mod.parse_spec("noise:sigma_m=0.01,rel=0")))
    assert closure.stochastic(fx_mod.pack(fx_mod.parse_spec("crosstalk:p=0.2")))
    # a soft specular loss is drawn per ray and ping (kept by the replays, so not stripped):
    # its behaviour is a mean over draws too; the hard cut is deterministic
    assert closure.stochastic(fx_mod.pack(fx_mod.parse_spec("specular:critical_deg=20,soft_deg=3,trials=3.4")))
    assert not closure.stochastic(fx_mod.pack(fx_mod.parse_spec("specular:critical_deg=20,multipath=1")))
    assert fx_mod.SPECULAR_SOFT in fx_mod.MEMORY_SLOTS and fx_mod.SPECULAR_SOFT not in fx_mod.STOCHASTIC_SLOTS


def test_a_deterministic_correction_is_one_rerun_bit_for_bit(noisy_logs):
    ls, held = noisy_logs, [1, 3]
    eff = fx_mod.parse_spec("latency:latency_s=0.3")
    doc, extra = closure.closure(ls, held, eff, ls.rows(held))
    one = replay.behaviour(ls, fx_mod.pack(eff), held, seed=0)
    assert doc["behaviour"]["after_draws"] == 1
    assert np.array_equal(extra["beh_after"].sim_raw, one.sim_raw)
    assert doc["levels"]["fitness_gap"]["after"] == float(np.abs(one.sim_raw - one.log_raw).mean())


def test_a_stochastic_correction_predicts_the_mean_over_draws(noisy_logs):
    ls, held = noisy_logs, [1, 3]
    eff = fx_mod.parse_spec("noise:sigma_m=0.03,rel=0.02")
    doc, extra = closure.closure(ls, held, eff, ls.rows(held), seed=7)
    draws = [replay.behaviour(ls, fx_mod.pack(eff), held, seed=7 + q) for q in range(closure.BEHAVIOUR_SEEDS)]
    mean_raw = np.mean([b.sim_raw for b in draws], axis=0)
    mean_surv = np.mean([b.sim_survival_s for b in draws], axis=0)
    assert doc["behaviour"]["after_draws"] == closure.BEHAVIOUR_SEEDS
    assert np.allclose(extra["beh_after"].sim_raw, mean_raw)
    assert doc["levels"]["fitness_gap"]["after"] == pytest.approx(float(np.abs(mean_raw - draws[0].log_raw).mean()))
    assert doc["levels"]["survival_gap_s"]["after"] == pytest.approx(
        float(np.abs(mean_surv - draws[0].log_survival_s).mean()))
    # the draws differ (the noise reaches the controller), so the mean is not the first draw
    assert not np.array_equal(draws[0].sim_raw, draws[1].sim_raw)
    # the nominal "before" stays one run
    nom = replay.behaviour(ls, fx_mod.pack(()), held, seed=7)
    assert doc["levels"]["fitness_gap"]["before"] == float(np.abs(nom.sim_raw - nom.log_raw).mean())


def test_the_learned_effect_averages_with_closures_definition():
    assert learn.mean_behaviour is closure.mean_behaviour
    assert learn.BEHAVIOUR_SEEDS == closure.BEHAVIOUR_SEEDS


@pytest.mark.parametrize("groups,interleave,order_step,period_s",
                         [(4, 1, 3, 0.4029), (4, 1, 1, 0.4268), (6, 0, 5, 0.9415)])
def test_the_ring_fires_in_the_foreign_generators_phase(tmp_path, groups, interleave, order_step, period_s):
    """The library's ring with the schedule read from the logs fires each group in the step
    the foreign ring does (both fire every sonar at t = 0, then firing n = 1, 2, ... of
    group n * order_step mod groups at n * period / groups): every logged change of a reading
    falls in a step where ``replay.timing_index`` (kernel.sense's rule) fires that sonar.  The
    one exception is the foreign generator's 1 ms substep: a firing less than 1 ms after a
    period boundary is rounded onto it and read one step early."""
    from gprobot.foreign import effects as foreign_fx
    from gprobot.foreign import generate
    spec = f"ring:period_s={period_s},groups={groups},interleave={interleave},order_step={order_step}"
    d = tmp_path / "ring"
    generate(PROGS, spec, 1, d, seed=5, time_limit_s=30.0)
    ls = replay.load_logs([d])
    _, timing = replay.at_pose(fx_mod.pack(fx_mod.parse_spec(spec)))
    idx = np.empty(ls.sonar.shape, dtype=np.int64)
    dt = ls.robot.control_period_s
    replay.timing_index(ls.steps, ls.starts, timing, dt, 24, idx)
    fires = np.ones(ls.sonar.shape, dtype=bool)
    fires[1:] = idx[1:] != idx[:-1]
    changed = np.ones(ls.sonar.shape, dtype=bool)
    changed[1:] = ls.sonar[1:] != ls.sonar[:-1]
    fires[ls.starts[:-1]] = changed[ls.starts[:-1]] = True
    # the foreign firings rounded to its 1 ms substep onto an earlier step than their exact time
    ring = foreign_fx.parse_spec(spec)[0]
    group, order = ring.sonar_groups(), ring.firing_order()
    interval_s = period_s / groups
    early = np.zeros(ls.sonar.shape, dtype=bool)
    for n in range(1, int(30.0 / interval_s) + 1):
        ms = int(round(n * interval_s / 0.001))                        # the generator's own rounding
        k_foreign = -(-ms // 100)                                      # first step that reads it
        k_exact = int(np.ceil(n * interval_s / dt - 1e-9))
        if k_foreign != k_exact:
            for j in range(ls.n_logs):
                row = ls.starts[j] + k_foreign
                if row < ls.starts[j + 1]:
                    early[row, group == order[n % groups]] = True
    unexplained = changed & ~fires & ~early
    assert changed.sum() > 0.5 * fires.sum()                   # the readings do change when fired
    assert unexplained.sum() == 0, np.argwhere(unexplained)[:10]
    assert (changed & early).sum() < 0.05 * changed.sum()       # the substep's rounding is rare
    # and a schedule fired out of phase (the order reversed) does not pass
    wrong = fx_mod.parse_spec(f"ring:period_s={period_s},groups={groups},interleave={interleave},"
                              f"order_step={groups - order_step}")
    replay.timing_index(ls.steps, ls.starts, replay.at_pose(fx_mod.pack(wrong))[1], dt, 24, idx)
    fires[1:] = idx[1:] != idx[:-1]
    fires[ls.starts[:-1]] = True
    assert (changed & ~fires & ~early).sum() > 0.1 * changed.sum()
