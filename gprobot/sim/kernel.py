"""The compiled simulator: small numba pieces composed into one per-case loop.

Pipeline of one control period (spec, ``effects.py``)::

    sense:    pose -> ray fan per sonar -> ray effects (specular, blind zone)
              -> nearest echo -> sensor effects (ring timing, noise, crosstalk)
              -> the 24 readings the controller sees (from the centre)
    guards:   contact (disc touches a wall) or any reading < 0.40 m ends the case
    decide:   interpreter.execute (THE interpreter) -> rotation command
    actuate:  command -> latency -> turn gain / speed scale -> acceleration limit
    move:     exact arc integration of (v, w) over the period; odometry beside it

Every piece takes arrays and scalars and returns values or fills arrays, so
each can be tested alone and the single-robot simulator (``robot.py``) calls
the very same pieces step by step.  Randomness (range noise, crosstalk) comes
from a counter-based hash of (seed, case, step, sonar), so results do not
depend on thread count or order.
"""
from __future__ import annotations

import math

import numba
import numpy as np
from numba import prange

from .. import interpreter
from ..fitness import case_raw_fitness
from ..outcome import REASON_BUMP, REASON_SONAR, REASON_TIME  # noqa: F401 (kernel.REASON_*: the sim's codes)
from ..outcome import SIM_REASONS as REASONS  # noqa: F401 (kernel.REASONS[code] names a code)
from . import effects as fx_
from .raycast import cast_ray, incidence_rad, nearest_wall_m

# --- robot parameter vector (built by simulator.robot_params) -------------
RP_RADIUS, RP_SPEED, RP_TURN_RATE, RP_DT, RP_T_LIMIT, RP_ABORT, RP_MAX_TR, RP_OFFSET, \
    RP_N_RAYS, RP_HALF, RP_STEPS = range(11)
N_RP = 11

_FX_SPEC_ANGLE = fx_.SPECULAR_ANGLE
_FX_SPEC_MODE = fx_.SPECULAR_MODE
_FX_NOISE_ABS = fx_.NOISE_ABS
_FX_NOISE_REL = fx_.NOISE_REL
_FX_RING = fx_.RING_PERIOD
_FX_BLIND = fx_.BLIND_MIN
_FX_XTALK = fx_.CROSSTALK_P
_FX_LATENCY = fx_.LATENCY
_FX_GAIN = fx_.TURN_GAIN
_FX_SPEED = fx_.SPEED_SCALE
_FX_DECAY = fx_.SPEED_DECAY
_FX_ROT_ACC = fx_.ROT_ACCEL
_FX_TRANS_ACC = fx_.TRANS_ACCEL
_FX_ODO_DIST = fx_.ODO_DIST
_FX_ODO_HEAD = fx_.ODO_HEAD
_FX_BEAM = fx_.BEAM_HALF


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


# --- sensing --------------------------------------------------------------
@numba.njit(cache=True, nogil=True)
def ray_effects(world, px, py, dx, dy, t, seg, max_t, fx):
    """The ray effects on a first hit (t, seg): blind zone, specular loss, multipath.

    Returns the range the transducer reports for this ray (``max_t`` = no echo).
    """
    if seg < 0 or t < fx[_FX_BLIND]:
        return max_t
    crit = fx[_FX_SPEC_ANGLE]
    if crit >= 0.5 * math.pi or incidence_rad(world, seg, dx, dy) <= crit:
        return t
    if fx[_FX_SPEC_MODE] < 0.5:
        return max_t                   # specular: the echo leaves and never returns
    # one mirror bounce (multipath): reflect about the wall and follow the ray once more
    ex = world.segments[seg, 2] - world.segments[seg, 0]
    ey = world.segments[seg, 3] - world.segments[seg, 1]
    n = math.hypot(ex, ey)
    nx = ey / n
    ny = -ex / n
    dn = dx * nx + dy * ny
    rx = dx - 2.0 * dn * nx
    ry = dy - 2.0 * dn * ny
    t2, seg2 = cast_ray(world, px + t * dx + 1e-9 * rx, py + t * dy + 1e-9 * ry, rx, ry, max_t - t)
    if seg2 < 0 or incidence_rad(world, seg2, rx, ry) > crit:
        return max_t
    return t + t2


@numba.njit(cache=True, nogil=True)
def ray_effects_on(fx):
    return fx[_FX_BLIND] > 0.0 or fx[_FX_SPEC_ANGLE] < 0.5 * math.pi


@numba.njit(cache=True, nogil=True)
def ray_range(world, px, py, dx, dy, max_t, fx):
    """Range (m) of one ray from a transducer after the ray effects; ``max_t`` = no echo."""
    t, seg = cast_ray(world, px, py, dx, dy, max_t)
    return ray_effects(world, px, py, dx, dy, t, seg, max_t, fx)


@numba.njit(cache=True, nogil=True)
def ray_table(bearings, rp, fx):
    """Unit ray directions in the robot frame, (n_sonars, n_rays + 1, 2).

    Row j < n_rays is ray j of the fan; the last row is the sonar's axis (where
    its transducer sits on the ring).  Computed once per case, so the per-step
    loop needs no trigonometry beyond the robot's heading.
    """
    n_rays = int(rp[RP_N_RAYS])
    half = fx[_FX_BEAM] if fx[_FX_BEAM] > 0.0 else rp[RP_HALF]
    out = np.empty((bearings.shape[0], n_rays + 1, 2))
    for i in range(bearings.shape[0]):
        b = bearings[i]
        for j in range(n_rays):
            a = b if n_rays == 1 else b - half + 2.0 * half * j / (n_rays - 1)
            out[i, j, 0] = math.cos(a)
            out[i, j, 1] = math.sin(a)
        out[i, n_rays, 0] = math.cos(b)
        out[i, n_rays, 1] = math.sin(b)
    return out


@numba.njit(cache=True, nogil=True)
def sense(world, x, y, th, rays, rp, fx, seed, case_key, step, readings, scratch):
    """Fill ``readings`` (24, metres in the configured origin) for pose (x, y, th).

    ``rays`` is :func:`ray_table`.  ``readings`` carries state between steps:
    with ring timing, a sonar that does not fire in this period keeps its
    previous value.
    """
    radius = rp[RP_RADIUS]
    max_tr = rp[RP_MAX_TR]
    offset = rp[RP_OFFSET]
    n_rays = rays.shape[1] - 1
    dt = rp[RP_DT]
    t = step * dt
    period = fx[_FX_RING]
    sig_a = fx[_FX_NOISE_ABS]
    sig_r = fx[_FX_NOISE_REL]
    effects_on = ray_effects_on(fx)
    c = math.cos(th)
    s = math.sin(th)
    n = rays.shape[0]
    for i in range(n):
        if period > dt and step > 0:
            phase = i * period / n
            if math.floor((t - phase) / period) == math.floor((t - dt - phase) / period):
                scratch[i] = readings[i]      # this sonar did not fire in this period
                continue
        ax = rays[i, n_rays, 0]
        ay = rays[i, n_rays, 1]
        px = x + radius * (c * ax - s * ay)   # the transducer, on the ring
        py = y + radius * (s * ax + c * ay)
        best = max_tr
        for j in range(n_rays):
            lx = rays[i, j, 0]
            ly = rays[i, j, 1]
            dx = c * lx - s * ly
            dy = s * lx + c * ly
            # one call site of the caster in this loop, so that LLVM inlines it (2x faster
            # than calling through ray_range); the effects run only when switched on
            r, seg = cast_ray(world, px, py, dx, dy, max_tr)
            if effects_on:
                r = ray_effects(world, px, py, dx, dy, r, seg, max_tr, fx)
            if r < best:
                best = r
        if best < max_tr:
            if sig_a > 0.0 or sig_r > 0.0:
                best += (sig_a + sig_r * best) * hash_normal(seed, case_key, step, i)
                best = min(max(best, 0.0), max_tr)
        scratch[i] = best + offset
    p = fx[_FX_XTALK]
    for i in range(n):
        r = scratch[i]
        if p > 0.0 and hash_uniform(seed, case_key, step, i, 7) < p:
            r = scratch[(i + 1) % n]          # the neighbour's echo arrives first
        readings[i] = r


@numba.njit(cache=True, nogil=True)
def in_contact(world, x, y, radius):
    """Tactile event: a wall point inside the robot's disc."""
    return nearest_wall_m(world, x, y, 2.0 * radius) <= radius


# --- actuation and motion -------------------------------------------------
@numba.njit(cache=True, nogil=True)
def latency_steps(fx, dt):
    return int(round(fx[_FX_LATENCY] / dt))


@numba.njit(cache=True, nogil=True)
def actuate(cmd_turn, cmd_speed, step, rp, fx, queue, act):
    """Turn this period's command into the velocities the base executes.

    ``queue`` (float64[L+1, 2]) delays commands by L periods (latency);
    ``act`` (float64[2]: w, v) is the base's actual velocity, slewed under the
    acceleration limits.  Returns nothing: ``act`` is updated in place.
    """
    dt = rp[RP_DT]
    q = queue.shape[0]
    queue[step % q, 0] = cmd_turn
    queue[step % q, 1] = cmd_speed
    if step >= q - 1:
        w = queue[(step - (q - 1)) % q, 0]
        v = queue[(step - (q - 1)) % q, 1]
    else:                                  # nothing has arrived yet: the start-up command
        w = 0.0
        v = rp[RP_SPEED]
    w *= fx[_FX_GAIN]
    v *= max(fx[_FX_SPEED] - fx[_FX_DECAY] * (step * dt) / 60.0, 0.0)
    acc_w = fx[_FX_ROT_ACC]
    acc_v = fx[_FX_TRANS_ACC]
    if acc_w > 0.0:
        w = act[0] + min(max(w - act[0], -acc_w * dt), acc_w * dt)
    if acc_v > 0.0:
        v = act[1] + min(max(v - act[1], -acc_v * dt), acc_v * dt)
    act[0] = w
    act[1] = v


@numba.njit(cache=True, nogil=True)
def move(pose, w, v, dt):
    """Exact arc integration of constant (v, w) over dt (synchro drive)."""
    th = pose[2]
    if abs(w) < 1e-12:
        pose[0] += v * dt * math.cos(th)
        pose[1] += v * dt * math.sin(th)
    else:
        th2 = th + w * dt
        pose[0] += v / w * (math.sin(th2) - math.sin(th))
        pose[1] -= v / w * (math.cos(th2) - math.cos(th))
        pose[2] = th2


@numba.njit(cache=True, nogil=True)
def initial_velocity(rp, fx):
    """What the base does at t = 0: already at speed, unless accelerations are limited."""
    return 0.0 if fx[_FX_TRANS_ACC] > 0.0 else rp[RP_SPEED]


# --- one fitness case -----------------------------------------------------
CYCLE_TOL = 1e-9   # m and rad: states this close count as the same state


@numba.njit(cache=True, nogil=True)
def memoryless(fx):
    """True when the next state is a function of (pose, command) alone: no noise,
    no crosstalk, no ring timing, no latency, no acceleration limit, no battery
    decay.  Only then can a repeated state be extrapolated (see :func:`run_case`)."""
    return (fx[_FX_NOISE_ABS] == 0.0 and fx[_FX_NOISE_REL] == 0.0 and fx[_FX_XTALK] == 0.0
            and fx[_FX_RING] == 0.0 and fx[_FX_LATENCY] == 0.0 and fx[_FX_ROT_ACC] == 0.0
            and fx[_FX_TRANS_ACC] == 0.0 and fx[_FX_DECAY] == 0.0)


@numba.njit(cache=True, nogil=True)
def _same_state(pose, turn, ref):
    d = (pose[2] - ref[2]) % (2.0 * math.pi)
    d = min(d, 2.0 * math.pi - d)
    return (turn == ref[3] and abs(pose[0] - ref[0]) <= CYCLE_TOL
            and abs(pose[1] - ref[1]) <= CYCLE_TOL and d <= CYCLE_TOL)


@numba.njit(cache=True, nogil=True)
def run_case(codes, spans, start, size, world, pose0, rp, bearings, fx, seed, case_key,
             rec_t, rec_pose, rec_odo, rec_sonar, rec_cmd):
    """Drive one program through one fitness case.

    Returns ``(survival_s, rotation_sum_rad, reason, steps)``.  The ``rec_*``
    arrays record the run when they have room for every step (``rp[RP_STEPS]``
    rows); pass zero-row arrays to record nothing.

    Cycle skipping (not when recording, only when :func:`memoryless`): many
    programs, most of a random population, drive in a closed loop, e.g. a
    constant turn traces the same circle every 9 s.  Brent's cycle detection
    notices when the state (pose, command in force) comes back to within
    ``CYCLE_TOL``; the case can then no longer end early, and whole periods
    are added at once (survival = the time limit, rotation += periods x the
    rotation of one period).  It agrees with the full simulation except when a
    sonar reading sits within ~1e-9 m of a decision threshold.
    """
    dt = rp[RP_DT]
    n_steps = int(rp[RP_STEPS])
    radius = rp[RP_RADIUS]
    abort = rp[RP_ABORT]
    turn_rate = rp[RP_TURN_RATE]
    record = rec_t.shape[0] >= n_steps
    pose = pose0.copy()
    odo = pose0.copy()
    rays = ray_table(bearings, rp, fx)
    readings = np.empty(bearings.shape[0])
    scratch = np.empty(bearings.shape[0])
    frames = np.empty(size + 1, dtype=np.int64)
    saved = np.empty(size + 1)
    queue = np.zeros((latency_steps(fx, dt) + 1, 2))
    act = np.zeros(2)
    act[1] = initial_velocity(rp, fx)
    odo_w = 1.0 + fx[_FX_ODO_HEAD]
    odo_v = 1.0 + fx[_FX_ODO_DIST]
    turn = 0.0
    rot_sum = 0.0
    reason = REASON_TIME
    skip = (not record) and memoryless(fx)
    ref = np.empty(4)            # Brent: the saved state, its step and rotation sum
    ref[:3] = pose
    ref[3] = turn
    ref_k = 0
    ref_rot = 0.0
    power = 1
    k = 0
    while k < n_steps:
        if skip and k > ref_k:
            if _same_state(pose, turn, ref):
                period = k - ref_k
                m = (n_steps - k) // period
                rot_sum += m * (rot_sum - ref_rot)
                k += m * period
                skip = False         # finish the remainder step by step
                if k >= n_steps:
                    break
            elif k - ref_k == power:
                ref[:3] = pose
                ref[3] = turn
                ref_k = k
                ref_rot = rot_sum
                power *= 2
        if in_contact(world, pose[0], pose[1], radius):
            reason = REASON_BUMP
            break
        sense(world, pose[0], pose[1], pose[2], rays, rp, fx, seed, case_key, k, readings, scratch)
        if readings.min() < abort:
            reason = REASON_SONAR
            break
        turn, _ = interpreter.execute(codes, spans, start, readings, turn, turn_rate, frames, saved)
        if record:
            rec_t[k] = k * dt
            rec_pose[k, :] = pose
            rec_odo[k, :] = odo
            rec_sonar[k, :] = readings
            rec_cmd[k, 0] = turn
            rec_cmd[k, 1] = rp[RP_SPEED]
        actuate(turn, rp[RP_SPEED], k, rp, fx, queue, act)
        move(pose, act[0], act[1], dt)
        move(odo, act[0] * odo_w, act[1] * odo_v, dt)
        rot_sum += act[0] * dt
        k += 1
    if record and k < rec_pose.shape[0]:
        rec_pose[k, :] = pose              # where the robot stopped
        rec_odo[k, :] = odo
    return k * dt, rot_sum, reason, k


@numba.njit(cache=True, parallel=True)
def run_population(codes, spans, offsets, world, starts, rp, bearings, fx, seed, kind,
                   survival, rotation, reason, raw):
    """Every program x every start pose, in parallel; fills the (n, C) outputs."""
    n = offsets.shape[0] - 1
    n_cases = starts.shape[0]
    empty1 = np.zeros(0)
    empty2 = np.zeros((0, 3))
    empty3 = np.zeros((0, bearings.shape[0]))
    empty4 = np.zeros((0, 2))
    for job in prange(n * n_cases):
        i = job // n_cases
        c = job % n_cases
        s, r, why, _ = run_case(codes, spans, offsets[i], offsets[i + 1] - offsets[i], world,
                                starts[c], rp, bearings, fx, seed, c,
                                empty1, empty2, empty2, empty3, empty4)
        survival[i, c] = s
        rotation[i, c] = r
        reason[i, c] = why
        raw[i, c] = case_raw_fitness(s, r, kind, rp[RP_T_LIMIT], rp[RP_TURN_RATE])
