"""The foreign generator's physics: small numba kernels, arrays in, numbers out.

One case runs as one compiled loop over 1 ms substeps::

    substep s:  fire the sonars scheduled at s (all at every control period, or one
                ring group at its own millisecond) at the pose of that millisecond
                -> per ray: brute-force cast over every wall segment, blind zone,
                   smooth specular loss (optionally one mirror bounce), lobe range
                -> nearest echo of the cone, range noise, cross-talk, dead sonar
                -> + ring radius, rounded to 1 mm, held until the sonar fires again
            if s starts a control period: abort guard (< 0.40 m), THE interpreter
                (``gprobot.interpreter.execute``), record the step
            command in force (latency, to the ms) -> speed scale/decay -> slew limits
            -> wheel speeds (turn gain on the wheels) -> midpoint integration of the
               body; odometry integrated from the wheel speeds with its own scales
            -> contact (the disc touches a wall), checked whenever the robot may
               have moved far enough to reach one

Random numbers come from a counter-based hash of (run key, substep, sonar, ray,
purpose), so a run is a pure function of its seed.  Nothing here imports
gprobot's simulator.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from .. import interpreter
from . import effects as E

# --- the run parameter vector --------------------------------------------------
RP_RADIUS, RP_SPEED, RP_TURN_RATE, RP_STEPS, RP_SUB, RP_H, RP_ABORT, RP_MAX_TR, RP_TRACK, \
    RP_ODO_L, RP_ODO_R, RP_ODO_TRACK, RP_MAX_READING = range(13)
N_RP = 13

# the end reasons' names and codes are the shared run-log vocabulary, not physics
from ..outcome import REASON_BUMP, REASON_SONAR, REASON_TIME  # noqa: E402,F401
from ..outcome import SIM_REASONS as REASONS  # noqa: E402,F401 (REASONS[code] names a code)

_M1 = np.uint64(0xFF51AFD7ED558CCD)      # MurmurHash3's fmix64 constants
_M2 = np.uint64(0xC4CEB9FE1A85EC53)
_GOLD = np.uint64(0x9E3779B97F4A7C15)


@numba.njit(cache=True, nogil=True)
def _fmix(z):
    z ^= z >> np.uint64(33)
    z *= _M1
    z ^= z >> np.uint64(33)
    z *= _M2
    z ^= z >> np.uint64(33)
    return z


@numba.njit(cache=True, nogil=True)
def uniform(key, s, i, j, purpose):
    """Uniform in (0, 1), a pure function of the run key and four counters."""
    z = _fmix(np.uint64(key) + np.uint64(s) * _GOLD)
    z = _fmix(z ^ (np.uint64(i) << np.uint64(40)) ^ (np.uint64(j) << np.uint64(16)) ^ np.uint64(purpose))
    return (float(z >> np.uint64(11)) + 0.5) * (1.0 / 9007199254740992.0)


@numba.njit(cache=True, nogil=True)
def normal(key, s, i, purpose):
    """Standard normal (Box-Muller on two hashed uniforms)."""
    u1 = uniform(key, s, i, 0, purpose)
    u2 = uniform(key, s, i, 1, purpose)
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)


# --- geometry ------------------------------------------------------------------
@numba.njit(cache=True, nogil=True)
def cast(segs, ox, oy, dx, dy, max_t):
    """Nearest wall along o + t d, t in [0, max_t], testing every segment: ``(t, seg)``;
    ``(max_t, -1)`` when none.  ``d`` must be a unit vector."""
    best = max_t
    hit = -1
    for k in range(segs.shape[0]):
        x0 = segs[k, 0]
        y0 = segs[k, 1]
        ex = segs[k, 2] - x0
        ey = segs[k, 3] - y0
        den = dx * ey - dy * ex
        if den == 0.0:
            continue                     # parallel: a ray along a wall meets its ends instead
        wx = x0 - ox
        wy = y0 - oy
        t = (wx * ey - wy * ex) / den
        if t < -1e-10 or t >= best:
            continue
        u = (wx * dy - wy * dx) / den
        if u < -1e-10 or u > 1.0 + 1e-10:
            continue
        best = max(t, 0.0)
        hit = k
    return best, hit


@numba.njit(cache=True, nogil=True)
def nearest_wall(segs, x, y):
    """Distance (m) from (x, y) to the nearest wall point."""
    best = np.inf
    for k in range(segs.shape[0]):
        x0 = segs[k, 0]
        y0 = segs[k, 1]
        ex = segs[k, 2] - x0
        ey = segs[k, 3] - y0
        ll = ex * ex + ey * ey
        u = ((x - x0) * ex + (y - y0) * ey) / ll
        u = min(max(u, 0.0), 1.0)
        d = math.hypot(x0 + u * ex - x, y0 + u * ey - y)
        if d < best:
            best = d
    return best


@numba.njit(cache=True, nogil=True)
def incidence(segs, k, dx, dy):
    """Angle (rad) between the ray direction and wall k's normal: 0 head-on, pi/2 grazing."""
    ex = segs[k, 2] - segs[k, 0]
    ey = segs[k, 3] - segs[k, 1]
    c = abs(dx * ey - dy * ex) / math.hypot(ex, ey)
    return math.acos(min(c, 1.0))


# --- sensing -------------------------------------------------------------------
def ray_table(bearings: np.ndarray, half_rad: float, resolution_rad: float) -> np.ndarray:
    """Unit ray directions in the robot frame, (24, n_rays + 1, 2): rays at most
    ``resolution_rad`` apart from ``-half`` to ``+half`` around each bearing; the last
    row is the sonar's axis (where its transducer sits on the ring)."""
    n = 1 if half_rad <= 0.0 else int(math.ceil(2.0 * half_rad / resolution_rad - 1e-9)) + 1
    off = np.zeros(1) if n == 1 else np.linspace(-half_rad, half_rad, n)
    off = np.concatenate([off, [0.0]])
    a = bearings[:, None] + off[None, :]
    return np.ascontiguousarray(np.stack([np.cos(a), np.sin(a)], axis=-1))


@numba.njit(cache=True, nogil=True)
def _echo(segs, px, py, dx, dy, t, seg, max_t, fx, key, s, i, j):
    """Range this ray reports after the blind zone and the specular loss (max_t = none)."""
    if seg < 0 or t < fx[E.BLIND_MIN]:
        return max_t
    if fx[E.ABSORB_RANGE] > 0.0 and t > fx[E.ABSORB_RANGE] * math.cos(incidence(segs, seg, dx, dy)) ** fx[E.ABSORB_EXP]:
        return max_t                      # absorbed: too weak to be heard at this range and angle
    crit = fx[E.SPEC_CRIT]
    if crit >= 0.5 * math.pi:
        return t
    soft = fx[E.SPEC_SOFT]
    a = incidence(segs, seg, dx, dy)
    if uniform(key, s, i, j, 1) >= 1.0 / (1.0 + math.exp(-(a - crit) / soft)):
        return t                          # the echo came back
    if fx[E.SPEC_MULTI] < 0.5:
        return max_t
    ex = segs[seg, 2] - segs[seg, 0]      # mirror the ray about the wall, follow it once
    ey = segs[seg, 3] - segs[seg, 1]
    n = math.hypot(ex, ey)
    nx = -ey / n
    ny = ex / n
    dn = dx * nx + dy * ny
    rx = dx - 2.0 * dn * nx
    ry = dy - 2.0 * dn * ny
    hx = px + t * dx + 1e-9 * rx
    hy = py + t * dy + 1e-9 * ry
    t2, seg2 = cast(segs, hx, hy, rx, ry, max_t - t)
    if seg2 < 0:
        return max_t
    a2 = incidence(segs, seg2, rx, ry)
    if uniform(key, s, i, j, 2) < 1.0 / (1.0 + math.exp(-(a2 - crit) / soft)):
        return max_t
    return t + t2


@numba.njit(cache=True, nogil=True)
def sonar_range(segs, x, y, c, s_, i, rays, rp, fx, key, s, salt):
    """Transducer range (m; ``max`` = no echo) of sonar i at pose (x, y, heading with
    cos c, sin s_): the nearest echo over its cone, then range noise."""
    radius = rp[RP_RADIUS]
    max_t = rp[RP_MAX_TR]
    n_rays = rays.shape[1] - 1
    ax = rays[i, n_rays, 0]
    ay = rays[i, n_rays, 1]
    px = x + radius * (c * ax - s_ * ay)             # the transducer, on the ring
    py = y + radius * (s_ * ax + c * ay)
    best = max_t
    lobe = fx[E.LOBE_WIDTH]
    half = fx[E.BEAM_HALF]
    for j in range(n_rays):
        lx = rays[i, j, 0]
        ly = rays[i, j, 1]
        dx = c * lx - s_ * ly
        dy = s_ * lx + c * ly
        t, seg = cast(segs, px, py, dx, dy, max_t)
        r = _echo(segs, px, py, dx, dy, t, seg, max_t, fx, key, s, i + salt, j)
        if lobe > 0.0 and n_rays > 1:      # off-axis rays echo only from nearer surfaces
            phi = (-half + 2.0 * half * j / (n_rays - 1)) / lobe
            if r > max_t * 2.0 ** (-phi * phi):
                r = max_t
        if r < best:
            best = r
    side = fx[E.SIDE_RANGE]
    if side > 0.0:                         # the two side lobes: near echoes only
        for q in range(2):
            a = fx[E.SIDE_ANGLE] * (1.0 if q == 0 else -1.0)
            ca = math.cos(a)
            sa_ = math.sin(a)
            lx = ax * ca - ay * sa_
            ly = ax * sa_ + ay * ca
            dx = c * lx - s_ * ly
            dy = s_ * lx + c * ly
            t, seg = cast(segs, px, py, dx, dy, side)
            if seg >= 0 and uniform(key, s, i + salt, 200 + q, 5) < fx[E.SIDE_P]:
                r = _echo(segs, px, py, dx, dy, t, seg, max_t, fx, key, s, i + salt, 200 + q)
                if r < side and r < best:
                    best = r
    sa = fx[E.NOISE_ABS]
    sr = fx[E.NOISE_REL]
    if best < max_t and (sa > 0.0 or sr > 0.0):
        best += (sa + sr * best) * normal(key, s, i + salt, 3)
        best = min(max(best, 0.0), max_t)
    return best


@numba.njit(cache=True, nogil=True)
def fire(segs, x, y, th, group, g, rays, rp, fx, key, s, readings):
    """Fire every sonar of group ``g`` (g < 0: all) at this pose; update ``readings``
    (from the centre, rounded to 1 mm).  Unfired sonars keep their value untouched."""
    c = math.cos(th)
    sn = math.sin(th)
    n = readings.shape[0]
    p = fx[E.XTALK_P]
    dead = int(fx[E.DEAD_INDEX])
    for i in range(n):
        if g >= 0 and group[i] != g:
            continue
        r = sonar_range(segs, x, y, c, sn, i, rays, rp, fx, key, s, 0)
        if p > 0.0 and uniform(key, s, i, 0, 4) < p:
            nb = (i + 1) % n if uniform(key, s, i, 1, 4) < 0.5 else (i + n - 1) % n
            r = min(r, sonar_range(segs, x, y, c, sn, nb, rays, rp, fx, key, s, 64))
        v = math.floor((r + rp[RP_RADIUS]) * 1000.0 + 0.5) / 1000.0
        if i == dead:
            v = fx[E.DEAD_VALUE]
        readings[i] = min(v, rp[RP_MAX_READING])


# --- one case ------------------------------------------------------------------
@numba.njit(cache=True, nogil=True)
def _advance(pose, v, w, h):
    """Midpoint integration of (v, w) over h."""
    tm = pose[2] + 0.5 * w * h
    pose[0] += v * h * math.cos(tm)
    pose[1] += v * h * math.sin(tm)
    pose[2] += w * h


@numba.njit(cache=True, nogil=True)
def run_case(codes, spans, segs, pose0, rays, fx, group, order, rp, key,
             rec_pose, rec_odo, rec_sonar, rec_turn, end_sonar):
    """Drive one program through one case; fills the ``rec_*`` rows of the steps it ran.

    Returns ``(steps, reason, t_end_s)``.  ``end_sonar`` receives the readings that
    made the sonar guard stop the robot.
    """
    radius = rp[RP_RADIUS]
    speed = rp[RP_SPEED]
    turn_rate = rp[RP_TURN_RATE]
    n_steps = int(rp[RP_STEPS])
    sub = int(rp[RP_SUB])
    h = rp[RP_H]
    abort = rp[RP_ABORT]
    track = rp[RP_TRACK]
    odo_l = rp[RP_ODO_L]
    odo_r = rp[RP_ODO_R]
    odo_track = rp[RP_ODO_TRACK]
    gain = fx[E.TURN_GAIN]
    scale = fx[E.SPEED_SCALE]
    decay = fx[E.SPEED_DECAY]
    acc_w = fx[E.ROT_ACC]
    acc_v = fx[E.TRANS_ACC]
    lat = int(round(fx[E.LATENCY] / h))
    interval = fx[E.RING_INTERVAL]
    ring = interval > 0.0
    n_groups = order.shape[0]
    pose = pose0.copy()
    odo = pose0.copy()
    readings = np.full(group.shape[0], rp[RP_MAX_READING])
    frames = np.zeros(codes.shape[0] + 1, dtype=np.int64)
    saved = np.zeros(codes.shape[0] + 1)
    v_act = 0.0 if acc_v > 0.0 else speed
    w_act = 0.0
    turn = 0.0
    n_fire = 1
    next_fire = int(round(interval / h)) if ring else 0
    slack = nearest_wall(segs, pose[0], pose[1]) - radius
    if slack <= 0.0:
        return 0, REASON_BUMP, 0.0
    k = 0
    for s in range(n_steps * sub):
        if s == 0 or (not ring and s % sub == 0):
            fire(segs, pose[0], pose[1], pose[2], group, -1, rays, rp, fx, key, s, readings)
        elif ring and s == next_fire:
            fire(segs, pose[0], pose[1], pose[2], group, order[n_fire % n_groups], rays, rp, fx,
                 key, s, readings)
            n_fire += 1
            next_fire = int(round(n_fire * interval / h))
        if s % sub == 0:
            k = s // sub
            if readings.min() < abort:
                end_sonar[:] = readings
                return k, REASON_SONAR, k * sub * h
            turn, _ = interpreter.execute(codes, spans, 0, readings, turn, turn_rate, frames, saved)
            rec_pose[k, :] = pose
            rec_odo[k, :] = odo
            rec_sonar[k, :] = readings
            rec_turn[k] = turn
        if s >= lat:                     # the command in force (latency to the millisecond)
            w_c = rec_turn[(s - lat) // sub]
        else:
            w_c = 0.0                    # before the first command arrives: straight ahead
        v_c = speed * max(scale - decay * (s * h) / 60.0, 0.0)
        if acc_w > 0.0:
            w_act += min(max(w_c - w_act, -acc_w * h), acc_w * h)
        else:
            w_act = w_c
        if acc_v > 0.0:
            v_act += min(max(v_c - v_act, -acc_v * h), acc_v * h)
        else:
            v_act = v_c
        vl = v_act - 0.5 * track * gain * w_act      # the wheels
        vr = v_act + 0.5 * track * gain * w_act
        v = 0.5 * (vl + vr)
        _advance(pose, v, (vr - vl) / track, h)
        _advance(odo, 0.5 * (vl * odo_l + vr * odo_r), (vr * odo_r - vl * odo_l) / odo_track, h)
        slack -= abs(v) * h
        if slack <= 1e-6:
            slack = nearest_wall(segs, pose[0], pose[1]) - radius
            if slack <= 0.0:
                return k + 1, REASON_BUMP, (s + 1) * h
    return n_steps, REASON_TIME, n_steps * sub * h
