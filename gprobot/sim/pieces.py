"""The compiled piece of each effect: what the pipeline does with its slots.

One small ``@numba.njit`` function per effect of :mod:`gprobot.sim.effects`
(each class names its piece, and registration refuses a class whose piece is
missing here).  The stages of ``kernel.py`` (``sense``, ``actuate``, the
odometry beside ``move``), the behavioural memo and the diagnosis' replays
(``gap/replay.py``) all call these pieces; none repeats what they do.  Each
reads its effect's slots of the ``float64`` parameter vector ``fx`` by index
(a vector may be longer than ``effects.N_PARAMS``) and is the identity when
its effect is off, so the nominal simulator is every piece switched off.

Randomness (range noise, cross-talk) comes from a counter-based hash of (seed,
case, step, sonar), so results depend neither on thread count nor on order,
and the state after k periods is a function of the start pose and the
commands (what the memo needs: ``Effect.commands_determine``).
"""
from __future__ import annotations

import math

import numba
import numpy as np

from . import slots as fx_
from .raycast import cast_ray, incidence_rad

_SPEC_ANGLE = fx_.SPECULAR_ANGLE
_SPEC_MODE = fx_.SPECULAR_MODE
_SPEC_SOFT = fx_.SPECULAR_SOFT
_SPEC_TRIALS = fx_.SPECULAR_TRIALS
_NOISE_ABS = fx_.NOISE_ABS
_NOISE_REL = fx_.NOISE_REL
_RING = fx_.RING_PERIOD
_RING_GROUPS = fx_.RING_GROUPS
_RING_INTERLEAVE = fx_.RING_INTERLEAVE
_RING_ORDER = fx_.RING_ORDER
_BLIND = fx_.BLIND_MIN
_XTALK = fx_.CROSSTALK_P
_LATENCY = fx_.LATENCY
_GAIN = fx_.TURN_GAIN
_SPEED = fx_.SPEED_SCALE
_DECAY = fx_.SPEED_DECAY
_ROT_ACC = fx_.ROT_ACCEL
_TRANS_ACC = fx_.TRANS_ACCEL
_ODO_DIST = fx_.ODO_DIST
_ODO_HEAD = fx_.ODO_HEAD
_BEAM = fx_.BEAM_HALF
_LAG = fx_.SONAR_LAG
_DEAD = fx_.DEAD_SONAR
_SIDE_DEG = fx_.SIDE_LOBE_DEG
_SIDE_P = fx_.SIDE_LOBE_P
_ABSORB_P = fx_.ABSORB_P
_ABSORB_PARITY = fx_.ABSORB_PARITY


# --- counter-based random numbers -----------------------------------------
@numba.njit(cache=True, nogil=True)
def _mix64(z):
    # splitmix64 finaliser (Steele, Lea & Flood 2014)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@numba.njit(cache=True, nogil=True)
def hash_uniform(seed, a, b, c, d):
    """A uniform number in (0, 1) that is a pure function of five integers."""
    z = _mix64(np.uint64(seed) + np.uint64(0x9E3779B97F4A7C15))
    z = _mix64(z ^ np.uint64(a))
    z = _mix64(z ^ np.uint64(b))
    z = _mix64(z ^ np.uint64(c))
    z = _mix64(z ^ np.uint64(d))
    return ((z >> np.uint64(11)) + np.uint64(1)) * (1.0 / 9007199254740994.0)


@numba.njit(cache=True, nogil=True)
def hash_normal(seed, a, b, c):
    """A standard normal number keyed like :func:`hash_uniform` (Box-Muller)."""
    u1 = hash_uniform(seed, a, b, c, 0)
    u2 = hash_uniform(seed, a, b, c, 1)
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)


# --- sensing: per ray -------------------------------------------------------
@numba.njit(cache=True, nogil=True)
def blind_ray(t, fx):
    """Blind zone: True when a first hit at ``t`` (m from the transducer) returns no echo."""
    return t < fx[_BLIND]


@numba.njit(cache=True, nogil=True)
def specular_threshold(fx, key, seed=0, case_key=0, step=0):
    """The critical angle (rad) of ray ``key`` (64 x sonar + ray): the slot's, or with a soft
    loss (``soft_deg`` > 0) the slot's plus soft x logit(u^(1/trials)), u keyed by the ray alone,
    so the share of rays that lose an echo at incidence a is p^trials, p the logistic
    1 / (1 + exp(-(a - crit) / soft)) (lost only when all its ``trials`` independent echo trials
    are), drawn anew per ray and ping: u keyed by (seed, case, step, ray), as the physics of a
    random loss has it (fixed thresholds made some sonars always lose what others always kept)."""
    crit = fx[_SPEC_ANGLE]
    soft = fx[_SPEC_SOFT]
    if soft > 0.0 and crit < 0.5 * math.pi:
        u = hash_uniform(seed, case_key, step, key, 17)
        if fx[_SPEC_TRIALS] > 1.0:
            u = u ** (1.0 / fx[_SPEC_TRIALS])
        crit += soft * math.log(u / (1.0 - u))
    return crit


@numba.njit(cache=True, nogil=True)
def specular_ray(world, px, py, dx, dy, t, seg, max_t, fx, key=0, seed=0, case_key=0, step=0):
    """Specular loss and multipath on a first hit (t, seg) of ray ``key``: the range reported
    (``max_t`` = no echo); the critical angle is :func:`specular_threshold`'s."""
    if fx[_SPEC_ANGLE] >= 0.5 * math.pi:
        return t
    crit = fx[_SPEC_ANGLE] if fx[_SPEC_SOFT] == 0.0 else specular_threshold(fx, key, seed, case_key, step)
    if incidence_rad(world, seg, dx, dy) <= crit:
        return t
    if fx[_SPEC_MODE] < 0.5:
        return max_t                   # specular: the echo leaves and never returns
    t2, seg2, rx, ry = mirror_bounce(world, px, py, dx, dy, t, seg, max_t)
    if seg2 < 0 or incidence_rad(world, seg2, rx, ry) > crit:
        return max_t
    return t + t2


@numba.njit(cache=True, nogil=True)
def mirror_bounce(world, px, py, dx, dy, t, seg, max_t):
    """Multipath's one mirror bounce of a ray that hit wall ``seg`` at range ``t``: reflect it
    about the wall and follow it once more; (range of the second leg, its wall (-1: none),
    the reflected direction)."""
    ex = world.segments[seg, 2] - world.segments[seg, 0]
    ey = world.segments[seg, 3] - world.segments[seg, 1]
    n = math.hypot(ex, ey)
    nx = ey / n
    ny = -ex / n
    dn = dx * nx + dy * ny
    rx = dx - 2.0 * dn * nx
    ry = dy - 2.0 * dn * ny
    t2, seg2 = cast_ray(world, px + t * dx + 1e-9 * rx, py + t * dy + 1e-9 * ry, rx, ry, max_t - t)
    return t2, seg2, rx, ry


@numba.njit(cache=True, nogil=True)
def absorption_ray(world, seg, dx, dy, fx, seed, case_key, step, key):
    """Absorption: True when the echo of ray ``key`` off wall ``seg`` (absorbing when its index
    has the slot's parity) is lost, with probability p x incidence / 90 deg."""
    p = fx[_ABSORB_P]
    if p <= 0.0 or seg % 2 != int(fx[_ABSORB_PARITY]):
        return False
    return hash_uniform(seed, case_key, step, key, 13) < p * incidence_rad(world, seg, dx, dy) / (0.5 * math.pi)


@numba.njit(cache=True, nogil=True)
def ray_pieces_on(fx):
    """Whether any per-ray piece (blind zone, specular loss, absorption) is on: the fast
    path skips them."""
    return fx[_BLIND] > 0.0 or fx[_SPEC_ANGLE] < 0.5 * math.pi or fx[_ABSORB_P] > 0.0


@numba.njit(cache=True, nogil=True)
def beam_half_angle(rp_half, fx):
    """Beam width: the fan's half-angle (rad), ``rp_half`` (the SonarConfig's) when off."""
    return fx[_BEAM] if fx[_BEAM] > 0.0 else rp_half


# --- sensing: per sonar -----------------------------------------------------
@numba.njit(cache=True, nogil=True)
def ring_groups(n, groups):
    """The number of groups the ring's slot holds, for ``n`` sonars: one that does not
    divide n (or below 1) counts as n (one by one)."""
    g_n = int(groups)
    if g_n < 1 or n % g_n != 0:
        return n
    return g_n


@numba.njit(cache=True, nogil=True)
def ring_slot(i, n, groups, interleave, order_step):
    """The firing slot of sonar ``i`` of ``n`` under the ring's schedule: its group
    (``i mod groups`` interleaved, else ``i // (n / groups)``) is fired at slot m where
    ``m * order_step = group (mod groups)``; with groups = n and order 1 the slot is i."""
    g_n = ring_groups(n, groups)
    g = i % g_n if interleave > 0.5 else i // (n // g_n)
    k = int(order_step)
    for m in range(g_n):
        if (m * k) % g_n == g:
            return m
    return g


@numba.njit(cache=True, nogil=True)
def ring_age(i, n, step, dt, fx):
    """Ring timing: how long ago (s, in [0, dt)) sonar ``i`` of ``n`` fired within period
    ``step``, i.e. t - t_f for its firing time t_f in (t - dt, t], or -1.0 when it did not
    fire (it keeps its last reading).  Sonar i fires at phase slot * period / groups of each
    ring period, its slot from the schedule (:func:`ring_slot`; the default schedule: phase
    i * period / n).  Without ring timing (period <= dt) and at step 0 every sonar fires
    now (age 0)."""
    period = fx[_RING]
    if period > dt and step > 0:
        t = step * dt
        g_n = fx[_RING_GROUPS]
        if g_n == n and fx[_RING_ORDER] == 1.0:
            phase = i * period / n                  # the library's sequence (bit for bit as before)
        else:
            m = ring_slot(i, n, g_n, fx[_RING_INTERLEAVE], fx[_RING_ORDER])
            phase = m * period / ring_groups(n, g_n)
        c1 = math.floor((t - phase) / period)
        if c1 == math.floor((t - dt - phase) / period):
            return -1.0
        age = t - (phase + c1 * period)             # the firing c1 fell in this period
        return min(max(age, 0.0), dt)
    return 0.0


@numba.njit(cache=True, nogil=True)
def ring_fires(i, n, step, dt, fx):
    """Ring timing: whether sonar ``i`` of ``n`` takes a new reading in period ``step``
    (:func:`ring_age` >= 0; one that does not fire keeps its last reading)."""
    return ring_age(i, n, step, dt, fx) >= 0.0


@numba.njit(cache=True, nogil=True)
def fire_pose(x, y, th, x0, y0, th0, back):
    """The pose a share ``back`` (age / dt, in [0, 1]) of the way from the period's pose
    (x, y, th) back to the previous period's (x0, y0, th0): x, y linearly, the heading
    along the shortest arc.  ``back`` = 0 gives (x, y, th) exactly.  Where a ring-fired
    sonar took its reading (the simulator's and the replays' one rule)."""
    d = th - th0
    d = math.atan2(math.sin(d), math.cos(d))
    return x - back * (x - x0), y - back * (y - y0), th - back * d


@numba.njit(cache=True, nogil=True)
def noise_reading(r, max_tr, fx, seed, case_key, step, i):
    """Range noise on an echo ``r`` (m, < ``max_tr``): Gaussian, sigma = abs + rel * r."""
    sig_a = fx[_NOISE_ABS]
    sig_r = fx[_NOISE_REL]
    if sig_a > 0.0 or sig_r > 0.0:
        r += (sig_a + sig_r * r) * hash_normal(seed, case_key, step, i)
        r = min(max(r, 0.0), max_tr)
    return r


@numba.njit(cache=True, nogil=True)
def crosstalk_reading(values, i, n, fx, seed, case_key, step):
    """Cross-talk: sonar i of n reports its neighbour's echo with probability p."""
    p = fx[_XTALK]
    if p > 0.0 and hash_uniform(seed, case_key, step, i, 7) < p:
        return values[(i + 1) % n]            # the neighbour's echo arrives first
    return values[i]


@numba.njit(cache=True, nogil=True)
def sonar_lagged(i, fx):
    """Sonar lag: whether sonar ``i`` (0-based) reports the previous period's reading."""
    return (int(fx[_LAG]) >> i) & 1 == 1


@numba.njit(cache=True, nogil=True)
def sonar_lag_hold(scratch, n, step, dt, fx):
    """Sonar lag on this period's readings ``scratch[:n]`` (before cross-talk): each
    lagged sonar reports the reading of the previous period instead, held in
    ``scratch[n:2n]`` (state between periods; in period 0 its own).  A lagged sonar
    that the ring did not fire keeps its held reading."""
    if fx[_LAG] == 0.0:
        return
    if scratch.shape[0] < 2 * n:
        raise ValueError("sonar_lag: the sensing scratch must hold 2 x the sonars")
    for i in range(n):
        if sonar_lagged(i, fx):
            if not ring_fires(i, n, step, dt, fx):
                scratch[i] = scratch[n + i]
            v = scratch[i]
            if step > 0:
                scratch[i] = scratch[n + i]
            scratch[n + i] = v


@numba.njit(cache=True, nogil=True)
def side_lobe_reading(world, px, py, ux, uy, r, max_tr, fx, seed, case_key, step, i):
    """Side lobes: with probability p per ping, the nearest wall met by a secondary lobe at
    +-angle off the sonar's axis (ux, uy) from the transducer (px, py) shortens the echo
    ``r`` (m from the transducer)."""
    p = fx[_SIDE_P]
    if p <= 0.0 or hash_uniform(seed, case_key, step, i, 11) >= p:
        return r
    ca = math.cos(fx[_SIDE_DEG])
    sa = math.sin(fx[_SIDE_DEG])
    for k in range(2):
        sign = 2.0 * k - 1.0
        t, seg = cast_ray(world, px, py, ux * ca - sign * uy * sa, sign * ux * sa + uy * ca, max_tr)
        if seg >= 0 and t < r:
            r = t
    return r


@numba.njit(cache=True, nogil=True)
def dead_sonar_reading(r, i, no_echo, fx):
    """Dead sonar: sonar ``i`` (0-based) of the slot (1-based; 0 = none) reads ``no_echo``."""
    return no_echo if fx[_DEAD] == i + 1 else r


# --- actuation --------------------------------------------------------------
@numba.njit(cache=True, nogil=True)
def latency_steps(fx, dt):
    """Command latency in whole control periods (the length of the command queue - 1)."""
    return int(round(fx[_LATENCY] / dt))


@numba.njit(cache=True, nogil=True)
def turn_gain_rate(w, fx):
    """Turn-rate gain: the turn rate the base executes for a commanded ``w``."""
    return w * fx[_GAIN]


@numba.njit(cache=True, nogil=True)
def speed_factor(step, dt, fx):
    """Speed scale and battery decay: actual / commanded forward speed in period ``step``."""
    return max(fx[_SPEED] - fx[_DECAY] * (step * dt) / 60.0, 0.0)


@numba.njit(cache=True, nogil=True)
def accel_slew(w, v, act, dt, fx):
    """Acceleration limits: slew the base's velocity ``act`` (w, v) toward (w, v) in place."""
    acc_w = fx[_ROT_ACC]
    acc_v = fx[_TRANS_ACC]
    if acc_w > 0.0:
        w = act[0] + min(max(w - act[0], -acc_w * dt), acc_w * dt)
    if acc_v > 0.0:
        v = act[1] + min(max(v - act[1], -acc_v * dt), acc_v * dt)
    act[0] = w
    act[1] = v


@numba.njit(cache=True, nogil=True)
def accel_initial_speed(speed, fx):
    """What the base does at t = 0: already at ``speed``, unless translation is slewed."""
    return 0.0 if fx[_TRANS_ACC] > 0.0 else speed


# --- odometry ---------------------------------------------------------------
@numba.njit(cache=True, nogil=True)
def odometry_scales(fx):
    """Odometry drift: the factors (turn, forward) the odometry integrates the motion with."""
    return 1.0 + fx[_ODO_HEAD], 1.0 + fx[_ODO_DIST]
