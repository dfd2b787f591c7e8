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
