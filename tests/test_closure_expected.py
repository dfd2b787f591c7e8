"""The expected behavioural gap (gap/closure.py): a stochastic model's mean against the mean of
many realisations of a random reality, beside the single-realisation gap it replaces."""
import numpy as np
import pytest

from gprobot.gap import closure


def test_a_perfect_model_of_a_coin_flip_reality_has_a_single_gap_but_a_small_expected_one():
    # the reality: each run survives 120 s or dies at 48 s at random; the logged realisation died
    rng = np.random.default_rng(1)
    reality = np.where(rng.random((400, 3)) < 0.5, 120.0, 48.0)
    reality[0] = 48.0
    model = np.where(rng.random((400, 3)) < 0.5, 120.0, 48.0)    # the same distribution, other draws
    assert closure.single_gap(model, reality) == pytest.approx(np.abs(model.mean(0) - 48.0).mean())
    assert closure.single_gap(model, reality) > 30.0               # against one realisation: far off
    assert closure.expected_gap(model, reality) < 5.0              # against the reality's mean: close
    # the reality's own spread against its logged realisation: half the runs differ by 72 s
    assert closure.reality_spread(reality) == pytest.approx(np.mean(reality[1:] != 48.0) * 72.0)


def test_expected_floor_matches_the_spread_of_two_independent_means():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(200000, 2))
    spread = float(np.abs(x[:, 0] - x[:, 1]).mean())               # E|X - X'|
    R, D = 5, 3
    gaps = np.abs(rng.normal(size=(20000, R)).mean(1) - rng.normal(size=(20000, D)).mean(1)).mean()
    assert closure.expected_floor(spread, R, D) == pytest.approx(gaps, rel=0.02)
    assert closure.expected_floor(spread, 2, 2) < spread           # means spread less than single runs


def test_one_deterministic_draw_and_the_closable_share():
    reality = np.array([[10.0, 20.0], [12.0, 20.0], [14.0, 20.0]])
    assert closure.expected_gap([[12.0, 20.0]], reality) == 0.0
    assert closure.single_gap([12.0, 20.0], reality) == 1.0        # |12 - 10| / 2 runs
    assert closure.reality_spread(reality) == pytest.approx((2 + 4) / 4)
    assert closure.closable_closed(4.0, 2.0, 0.0) == 0.5
    assert closure.closable_closed(4.0, 2.5, 1.0) == 0.5
    assert closure.closable_closed(1.0, 0.5, 1.0) is None          # nothing closable
    with pytest.raises(ValueError):
        closure.reality_spread(reality[:1])
