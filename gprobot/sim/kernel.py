"""The compiled simulator: small numba pieces composed into one per-case loop.

Pipeline of one control period (spec, ``effects.py``)::

    sense:    pose -> ray fan per sonar -> ray effects (specular, blind zone)
              -> nearest echo -> sensor effects (ring timing, noise, sonar lag, crosstalk)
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
from . import learned, pieces
from .raycast import cast_ray, incidence_rad, nearest_wall_m

# --- robot parameter vector (built by simulator.robot_params) -------------
RP_RADIUS, RP_SPEED, RP_TURN_RATE, RP_DT, RP_T_LIMIT, RP_ABORT, RP_MAX_TR, RP_OFFSET, \
    RP_N_RAYS, RP_HALF, RP_STEPS = range(11)
N_RP = 11

hash_uniform = pieces.hash_uniform     # noqa: F401 (the counter-based random numbers live with the pieces)
hash_normal = pieces.hash_normal       # noqa: F401


# --- sensing --------------------------------------------------------------
@numba.njit(cache=True, nogil=True)
def ray_effects(world, px, py, dx, dy, t, seg, max_t, fx, seed=0, case_key=0, step=0, key=0):
    """The ray effects on a first hit (t, seg): blind zone, absorption, then specular loss /
    multipath (``pieces.blind_ray``, ``pieces.absorption_ray``, ``pieces.specular_ray``);
    (seed, case_key, step, key) key the random ones (key: the ray of a sonar).

    Returns the range the transducer reports for this ray (``max_t`` = no echo).
    """
    if seg < 0 or pieces.blind_ray(t, fx) or pieces.absorption_ray(world, seg, dx, dy, fx, seed, case_key,
                                                                      step, key):
        return max_t
    return pieces.specular_ray(world, px, py, dx, dy, t, seg, max_t, fx, key, seed, case_key, step)


@numba.njit(cache=True, nogil=True)
def ray_echoes(world, x, y, th, rays, rp, fx, t_out, inc_out, b_out, inc2_out):
    """Per ray of each sonar at pose (x, y, th), what a specular loss acts on (the
    likelihood of a random loss, ``gap.fit``'s soft specular form): the first hit's
    transducer range ``t_out[i, j]`` after the blind zone (``max_t``: none), its incidence
    ``inc_out`` (rad), and the range ``b_out`` (``max_t``: none) and incidence ``inc2_out``
    of its multipath bounce (``pieces.mirror_bounce``, as :func:`sense` casts them)."""
    radius = rp[RP_RADIUS]
    max_tr = rp[RP_MAX_TR]
    n_rays = rays.shape[1] - 1
    c = math.cos(th)
    s = math.sin(th)
    for i in range(rays.shape[0]):
        ax = rays[i, n_rays, 0]
        ay = rays[i, n_rays, 1]
        px = x + radius * (c * ax - s * ay)
        py = y + radius * (s * ax + c * ay)
        for j in range(n_rays):
            lx = rays[i, j, 0]
            ly = rays[i, j, 1]
            dx = c * lx - s * ly
            dy = s * lx + c * ly
            t, seg = cast_ray(world, px, py, dx, dy, max_tr)
            t_out[i, j] = max_tr
            inc_out[i, j] = 0.0
            b_out[i, j] = max_tr
            inc2_out[i, j] = 0.0
            if seg < 0 or pieces.blind_ray(t, fx):
                continue
            t_out[i, j] = t
            inc_out[i, j] = incidence_rad(world, seg, dx, dy)
            t2, seg2, rx, ry = pieces.mirror_bounce(world, px, py, dx, dy, t, seg, max_tr)
            if seg2 >= 0:
                b_out[i, j] = t + t2
                inc2_out[i, j] = incidence_rad(world, seg2, rx, ry)


@numba.njit(cache=True, nogil=True)
def ray_effects_on(fx):
    return pieces.ray_pieces_on(fx)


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
    half = pieces.beam_half_angle(rp[RP_HALF], fx)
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
def sense(world, x, y, th, rays, rp, fx, seed, case_key, step, readings, scratch, prev=None):
    """Fill ``readings`` (24, metres in the configured origin) for pose (x, y, th).

    ``rays`` is :func:`ray_table`.  ``readings`` carries state between steps:
    with ring timing, a sonar that does not fire in this period keeps its
    previous value, and one that fires reads at the pose of its firing time
    (``pieces.ring_age``, ``pieces.fire_pose``: between ``prev``, the previous
    period's pose (x, y, th), and this one; without ``prev`` the robot stood
    still).  ``scratch`` is float64[2 x 24] (:func:`sense_scratch`): its
    second half holds the lagged sonars' readings between periods (sonar lag).
    """
    if prev is None:
        x0, y0, th0 = x, y, th
    else:
        x0, y0, th0 = prev[0], prev[1], prev[2]
    radius = rp[RP_RADIUS]
    max_tr = rp[RP_MAX_TR]
    offset = rp[RP_OFFSET]
    n_rays = rays.shape[1] - 1
    dt = rp[RP_DT]
    effects_on = ray_effects_on(fx)
    c = math.cos(th)
    s = math.sin(th)
    n = rays.shape[0]
    for i in range(n):
        age = pieces.ring_age(i, n, step, dt, fx)
        if age < 0.0:
            scratch[i] = readings[i]      # this sonar did not fire in this period
            continue
        xi, yi, ci, si = x, y, c, s
        if age > 0.0:                     # it fired age s ago: at the pose of that time
            xi, yi, thi = pieces.fire_pose(x, y, th, x0, y0, th0, age / dt)
            ci = math.cos(thi)
            si = math.sin(thi)
        ax = rays[i, n_rays, 0]
        ay = rays[i, n_rays, 1]
        ux = ci * ax - si * ay                  # the sonar's axis
        uy = si * ax + ci * ay
        px = xi + radius * ux                  # the transducer, on the ring
        py = yi + radius * uy
        best = max_tr
        for j in range(n_rays):
            lx = rays[i, j, 0]
            ly = rays[i, j, 1]
            dx = ci * lx - si * ly
            dy = si * lx + ci * ly
            # one call site of the caster in this loop, so that LLVM inlines it (2x faster
            # than calling through ray_range); the effects run only when switched on
            r, seg = cast_ray(world, px, py, dx, dy, max_tr)
            if effects_on:
                r = ray_effects(world, px, py, dx, dy, r, seg, max_tr, fx, seed, case_key, step, 64 * i + j)
            if r < best:
                best = r
        best = pieces.side_lobe_reading(world, px, py, ux, uy, best, max_tr, fx, seed, case_key, step, i)
        if best < max_tr:
            best = pieces.noise_reading(best, max_tr, fx, seed, case_key, step, i)
        scratch[i] = pieces.dead_sonar_reading(best + offset, i, max_tr + offset, fx)
    if learned.sensing_on(fx):             # the learned effect's draws (docs/learned.md)
        learned.sense(world, x, y, th, rays, rp[RP_RADIUS], rp[RP_MAX_TR], fx, seed, case_key, step,
                      scratch[:n])
    pieces.sonar_lag_hold(scratch, n, step, dt, fx)
    for i in range(n):
        readings[i] = pieces.crosstalk_reading(scratch, i, n, fx, seed, case_key, step)


def sense_scratch(n_sonars: int) -> np.ndarray:
    """The ``scratch`` of :func:`sense` for ``n_sonars`` sonars."""
    return np.zeros(2 * n_sonars)


def sense_state_width(fx: np.ndarray, n_sonars: int) -> int:
    """Numbers of sensing state carried from one period to the next: the readings (ring
    timing keeps them) and, with sonar lag, the held readings (``scratch[n:]``)."""
    return n_sonars * (2 if fx[fx_.SONAR_LAG] != 0.0 else 1)


@numba.njit(cache=True, nogil=True)
def in_contact(world, x, y, radius):
    """Tactile event: a wall point inside the robot's disc."""
    return nearest_wall_m(world, x, y, 2.0 * radius) <= radius


# --- actuation and motion -------------------------------------------------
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
    w = pieces.turn_gain_rate(w, fx)
    v *= pieces.speed_factor(step, dt, fx)
    pieces.accel_slew(w, v, act, dt, fx)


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
    return pieces.accel_initial_speed(rp[RP_SPEED], fx)


# --- one fitness case -----------------------------------------------------
CYCLE_TOL = 1e-9   # m and rad: states this close count as the same state


@numba.njit(cache=True, nogil=True)
def memoryless(fx):
    """True when every slot of ``effects.MEMORY_SLOTS`` (the stochastic effects and the
    effects with memory, from their flags) holds its nominal value: the next state is
    then a function of (pose, command) alone, so a repeated state can be extrapolated
    (see :func:`run_case`)."""
    if learned.on(fx):
        return False              # the learned effect draws numbers and keeps a command history
    slots = fx_.MEMORY_SLOTS
    nominal = fx_.NOMINAL
    for j in range(slots.shape[0]):
        if fx[slots[j]] != nominal[slots[j]]:
            return False
    return True


@numba.njit(cache=True, nogil=True)
def _same_state(pose, turn, ref):
    d = (pose[2] - ref[2]) % (2.0 * math.pi)
    d = min(d, 2.0 * math.pi - d)
    return (turn == ref[3] and abs(pose[0] - ref[0]) <= CYCLE_TOL
            and abs(pose[1] - ref[1]) <= CYCLE_TOL and d <= CYCLE_TOL)


# Brent's cycle detection state: ref = saved pose x, y, heading, saved command, saved
# rotation sum (float64[5]); st = skipping still on, saved step, Brent's power (int64[3])
B_REF_ROT = 4
B_SKIP, B_REF_K, B_POWER = 0, 1, 2


@numba.njit(cache=True, nogil=True)
def cycle_init(pose, skip, ref, st):
    """Brent's state at the start of a case: the start pose saved, the command 0."""
    ref[0] = pose[0]
    ref[1] = pose[1]
    ref[2] = pose[2]
    ref[3] = 0.0
    ref[B_REF_ROT] = 0.0
    st[B_SKIP] = 1 if skip else 0
    st[B_REF_K] = 0
    st[B_POWER] = 1


@numba.njit(cache=True, nogil=True)
def cycle_save(pose, turn, k, rot, ref, st):
    """Brent: the state of step ``k`` becomes the saved one, the power doubles."""
    ref[0] = pose[0]
    ref[1] = pose[1]
    ref[2] = pose[2]
    ref[3] = turn
    ref[B_REF_ROT] = rot
    st[B_REF_K] = k
    st[B_POWER] *= 2


@numba.njit(cache=True, nogil=True)
def cycle_check(pose, turn, k, rot, n_steps, ref, st):
    """One step of cycle skipping at the top of period ``k`` (state pose, command ``turn``).

    When the state is back at the saved one (within ``CYCLE_TOL``), whole cycles up to
    the time limit are added at once and skipping stops; else, at steps 1, 3, 7, ...
    past the saved one, the state is saved.  Returns ``(k, rot, jumped)``.  One piece
    for :func:`run_case` and the memo (``memo.memo_case``), so both skip alike.
    """
    if st[B_SKIP] != 0 and k > st[B_REF_K]:
        if _same_state(pose, turn, ref):
            period = k - st[B_REF_K]
            m = (n_steps - k) // period
            rot += m * (rot - ref[B_REF_ROT])
            k += m * period
            st[B_SKIP] = 0               # finish the remainder step by step
            return k, rot, True
        elif k - st[B_REF_K] == st[B_POWER]:
            cycle_save(pose, turn, k, rot, ref, st)
    return k, rot, False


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
    prev = pose0.copy()          # the previous period's pose (ring timing senses between them)
    odo = pose0.copy()
    rays = ray_table(bearings, rp, fx)
    readings = np.empty(bearings.shape[0])
    scratch = np.zeros(2 * bearings.shape[0])
    frames = np.empty(size + 1, dtype=np.int64)
    saved = np.empty(size + 1)
    queue = np.zeros((pieces.latency_steps(fx, dt) + 1, 2))
    act = np.zeros(2)
    act[1] = initial_velocity(rp, fx)
    odo_w, odo_v = pieces.odometry_scales(fx)
    learned_motion = learned.motion_on(fx)
    history = np.zeros(2)        # the learned motion's command history
    turn = 0.0
    rot_sum = 0.0
    reason = REASON_TIME
    ref = np.empty(5)            # Brent: the saved state (see cycle_check)
    st = np.empty(3, dtype=np.int64)
    cycle_init(pose, (not record) and memoryless(fx), ref, st)
    k = 0
    while k < n_steps:
        k, rot_sum, jumped = cycle_check(pose, turn, k, rot_sum, n_steps, ref, st)
        if jumped and k >= n_steps:
            break
        if in_contact(world, pose[0], pose[1], radius):
            reason = REASON_BUMP
            break
        sense(world, pose[0], pose[1], pose[2], rays, rp, fx, seed, case_key, k, readings, scratch, prev)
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
        prev[:] = pose                     # where the next period's ring firings start from
        move(pose, act[0], act[1], dt)
        if learned_motion:
            learned.move(fx, pose, act[0] * dt, turn, k, history)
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
