"""The specular loss's soft shape: the simulator's form (critical angle, softness, echo trials)
and the diagnosis's likelihood of a loss drawn per ray and ping (``gap.fit.soft_specular_rows``)."""
import math

import numpy as np
import pytest

from gprobot.gap import fit, replay
from gprobot.sim import effects, kernel, pieces
from gprobot.sim.simulator import Simulator

DEG = math.pi / 180.0


def _order(T, B, max_t, multi):
    """The candidates of each reading nearest first (as ``fit.echoes_at_poses`` sorts them)."""
    n, m, R = T.shape
    order = np.full((n, m, 2 * R), -1, dtype=np.int8)
    for k in range(n):
        for i in range(m):
            vals = [(T[k, i, j], j) for j in range(R) if T[k, i, j] < max_t]
            vals += [(B[k, i, j], R + j) for j in range(R) if B[k, i, j] < max_t]
            vals.sort()
            order[k, i, :len(vals)] = [c for _, c in vals]
    return order


def _spike_tables(n_bins, h):
    """A density that is 1/h in the bin of residual 0 and tiny elsewhere: f(L) at a candidate's
    own range is then its mixture weight / h (the ranges are far apart)."""
    dens = np.full((7, n_bins), 1e-9)
    dens[:, n_bins // 2] = 1.0 / h
    return dens, np.full(7, 1e-9), np.zeros(7), np.zeros(7)


@pytest.mark.parametrize("multi", [False, True])
def test_the_mixture_weights_are_those_of_a_loss_drawn_per_ray(multi):
    rng = np.random.default_rng(1)
    R, max_t, offset = 4, 5.0, 0.25
    T = np.array([[[1.0, 1.3, 1.7, max_t]]])                   # the last ray hits nothing
    A = np.array([[[40.0, 15.0, 28.0, 0.0]]]) * DEG
    B = np.array([[[2.1, 2.5, max_t, max_t]]])                  # bounce ranges (rays 0 and 1)
    A2 = np.array([[[10.0, 35.0, 0.0, 0.0]]]) * DEG
    crit, soft, power = 25.0 * DEG, 4.0 * DEG, 1.7
    order = _order(T, B, max_t, multi)
    h, r_max = 0.0005, 0.5
    dens, tail, ent, var = _spike_tables(int(round(2 * r_max / h)), h)
    edges = np.array(fit.FloorDensity.RANGE_EDGES[1:-1])
    # Monte Carlo of the physics: each ray lost with p^power, a lost one bounces back unless lost again
    p = (1.0 / (1.0 + np.exp(-(A[0, 0] - crit) / soft))) ** power
    p2 = (1.0 / (1.0 + np.exp(-(A2[0, 0] - crit) / soft))) ** power
    n = 200_000
    lost = rng.random((n, R)) < p
    lost2 = rng.random((n, R)) < p2
    val = np.where(~lost, T[0, 0], np.where(multi & ~lost2 & (B[0, 0] < max_t), B[0, 0], max_t))
    val = np.where(T[0, 0] < max_t, val, max_t)
    reading = val.min(axis=1)
    for v in sorted(set(np.round(np.concatenate([T[0, 0], B[0, 0]]), 6)) - {max_t}):
        share = float((np.abs(reading - v) < 1e-9).mean())
        L = np.array([[v + offset + 0.5 * h]])                  # the middle of the candidate's bin
        out = fit.soft_specular_rows(L, T, A, B, A2, order, crit, soft, power, multi, offset, max_t + offset,
                                     edges, dens, tail, ent, var, r_max, h)
        assert math.exp(-out[0, 0, 0]) * h == pytest.approx(share, abs=0.004), v
    # no echo at all: a reading at the maximum costs -log P(no echo)
    out = fit.soft_specular_rows(np.array([[max_t + offset]]), T, A, B, A2, order, crit, soft, power, multi,
                                 offset, max_t + offset, edges, dens, tail, ent, var, r_max, h)
    assert math.exp(-out[0, 0, 0]) == pytest.approx(float((reading >= max_t).mean()), abs=0.004)


@pytest.fixture(scope="module")
def spec_logs(tmp_path_factory):
    from gprobot.foreign import generate
    d = tmp_path_factory.mktemp("soft")
    generate(["(IFLTE FR FL TL TR)", "(IFLTE FL EDG TR (IFLTE FR EDG TL RHALT))"],
             "specular:critical_deg=18,multipath=0,soft_deg=3", 2, d, seed=5, time_limit_s=40.0)
    return replay.load_logs([d])


def _sensing(ls, stride=2):
    rows = np.arange(0, len(ls.steps), stride)
    rng = np.random.default_rng(0)
    d = rng.normal(0.0, 0.01, 20000)
    floor = fit.FloorDensity(d, np.zeros(len(d), dtype=np.int64), ls.robot.sonar_limit_m, 0.002)
    return fit.SensingData(ls, rows, floor)


@pytest.mark.parametrize("multipath", [0, 1])
def test_a_vanishing_softness_over_the_fan_is_the_hard_cut(spec_logs, monkeypatch, multipath):
    """Over the simulator's own fan, the random loss with softness -> 0 is the hard cut: the
    same likelihood as the replay of the library's specular effect."""
    monkeypatch.setattr(fit, "SOFT_FAN_RAYS", int(spec_logs.rp[kernel.RP_N_RAYS]))
    sd = _sensing(spec_logs)
    hard = effects.SpecularReflection(critical_deg=21.3, multipath=multipath)
    want = sd.evaluate((hard,))
    got = sd.evaluate_soft(effects.pack((effects.SpecularReflection(critical_deg=21.3, multipath=multipath,
                                                                    soft_deg=1.0),)), soft_rad=1e-7)
    # NLL per log (the echo ranges are stored as float32: a residual at a 0.5 mm bin's edge may
    # fall in the next bin, a few hundredths of a nat)
    assert np.allclose(got[0], want[0], rtol=0.0, atol=0.05)
    assert np.allclose(got[3], want[3])                             # items
    # and a real softness is another likelihood
    soft = sd.evaluate((effects.SpecularReflection(critical_deg=21.3, multipath=multipath, soft_deg=3.0),))
    assert not np.allclose(soft[0], want[0], rtol=1e-3)


def test_the_echo_geometry_is_the_pipelines(spec_logs):
    """kernel.ray_echoes casts what kernel.sense casts: a hard cut applied to its ranges and
    incidences (and its bounces, with multipath) gives the pipeline's readings bit for bit."""
    ls = spec_logs
    for mp in (0, 1):
        fx = effects.pack((effects.SpecularReflection(critical_deg=24.0, multipath=mp),))
        rays = kernel.ray_table(ls.bearings, ls.rp, fx)
        crit = fx[effects.SPECULAR_ANGLE]
        max_t, offset = ls.rp[kernel.RP_MAX_TR], ls.rp[kernel.RP_OFFSET]
        shape = (rays.shape[0], rays.shape[1] - 1)
        for k in range(0, len(ls.steps), 97):
            x, y, th = ls.poses[k]
            T, A, B, A2 = (np.empty(shape) for _ in range(4))
            kernel.ray_echoes(ls.world.arrays, x, y, th, rays, ls.rp, fx, T, A, B, A2)
            ray = np.where(A <= crit, T, np.where((mp == 1) & (B < max_t) & (A2 <= crit), B, max_t))
            want = np.empty(24)
            kernel.sense(ls.world.arrays, x, y, th, rays, ls.rp, fx, 0, 0, 0, want, np.zeros(48))
            assert np.array_equal(ray.min(axis=1) + offset, want)


def test_trials_make_a_ray_lose_its_echo_with_p_to_the_trials():
    soft = effects.pack(effects.parse_spec("specular:critical_deg=25,soft_deg=4,trials=3"))
    th = np.degrees([pieces.specular_threshold(soft, k) for k in range(6000)])
    for a in (20.0, 25.0, 30.0):
        p = 1.0 / (1.0 + np.exp(-(a - 25.0) / 4.0))
        assert (th < a).mean() == pytest.approx(p ** 3, abs=0.03)
    # trials = 1 (the default) is the soft form as before, and a hard spec packs as before
    one = effects.pack(effects.parse_spec("specular:critical_deg=25,soft_deg=4,trials=1"))
    assert np.array_equal(one, effects.pack(effects.parse_spec("specular:critical_deg=25,soft_deg=4")))
    hard = effects.pack(effects.parse_spec("specular:critical_deg=25"))
    assert hard[effects.SPECULAR_TRIALS] == effects.NOMINAL[effects.SPECULAR_TRIALS] == 1.0
    assert effects.format_spec(effects.parse_spec("specular:critical_deg=25")) == "specular:critical_deg=25,multipath=0"


def test_trials_leave_the_hard_cut_bit_for_bit():
    from gprobot.config import RobotConfig
    robot = RobotConfig(time_limit_s=20.0)
    prog = "(IFLTE FR FL TL TR)"
    a = Simulator("corridor", cases=1, robot=robot, effects="specular:critical_deg=25").trajectory(prog, 0)
    b = Simulator("corridor", cases=1, robot=robot,
                  effects="specular:critical_deg=25,soft_deg=0,trials=4").trajectory(prog, 0)
    assert np.array_equal(a.sonar, b.sonar) and np.array_equal(a.pose, b.pose)


def test_the_fit_reads_a_soft_loss_and_keeps_a_hard_cut_hard(spec_logs, tmp_path):
    """On foreign soft-specular logs the specular candidate takes the soft form, with its
    critical angle near the truth (the hard cut sits degrees above it); on logs of gprobot's
    own hard cut it stays the hard cut."""
    sd = _sensing(spec_logs)
    train, held = [0, 1, 2], [3]
    f = fit.fit_candidate(sd, fit.CANDIDATES["specular"], train, held)
    v = f.values["specular"]
    assert f.form and f.form["shape"] == "soft"
    assert v["soft_deg"] > 1.0
    assert abs(v["critical_deg"] - 18.0) < 3.0
    assert f.train == train and f.held == held
    from gprobot.gap import recorder
    recorder.record(["(IFLTE FR FL TL TR)", "(IFLTE FL EDG TR (IFLTE FR EDG TL RHALT))"],
                    [effects.SpecularReflection(critical_deg=18.0)], 2, tmp_path / "hard", seed=2,
                    time_limit_s=40.0)
    sh = _sensing(replay.load_logs([tmp_path / "hard"]))
    g = fit.fit_candidate(sh, fit.CANDIDATES["specular"], train, held)
    assert not (g.form or {}).get("shape") == "soft"
    assert g.values["specular"]["critical_deg"] == pytest.approx(18.0, abs=1.0)


def test_the_soft_loss_is_drawn_per_ray_and_ping_and_reproducible():
    soft = effects.pack(effects.parse_spec("specular:critical_deg=25,soft_deg=4"))
    a = np.array([pieces.specular_threshold(soft, 7, 3, 1, s) for s in range(2000)])
    b = np.array([pieces.specular_threshold(soft, 7, 3, 1, s) for s in range(2000)])
    assert np.array_equal(a, b)                                  # keyed: the same seed draws the same
    assert len(np.unique(a)) == len(a)                           # a new draw every ping
    # one ray over many pings loses its echo at incidence 29 deg with the logistic's share
    assert (np.degrees(a) < 29.0).mean() == pytest.approx(1.0 / (1.0 + np.exp(-(29.0 - 25.0) / 4.0)), abs=0.03)
    other = np.array([pieces.specular_threshold(soft, 7, 4, 1, s) for s in range(2000)])
    assert not np.array_equal(a, other)                          # another seed, other draws
