"""Where: replay run logs against the simulator, one part of the loop at a time.

Each part is compared with the log while the other parts are *given* by the
log (reset-to-real-state replay, as DROPO does, so errors do not compound):

* **sensing** - the simulator's sonar at the logged pose against the logged
  sonar (per sonar, per range, per incidence angle, per place, over time);
* **decision** - THE interpreter on the logged sonar, with the logged
  previous command in force, against the logged command (exactly zero unless
  timing differs: the log's sonar is what the controller saw);
* **actuation and timing** - the pose one period later predicted from the
  logged pose under the logged commands, against the logged pose (along-track,
  lateral, heading), and the lag between command and response;
* **odometry** - with a tracker, the odometry increments against the
  tracker's;
* **behaviour** - the same controller from the same start pose, closed loop in
  the simulator, against the log: survival, fitness, path distance, where and
  when the paths part.

The per-step work runs in the small compiled kernels below, which call the
simulator's own ``kernel.sense`` / ``kernel.actuate`` / ``kernel.move`` /
``kernel.run_case``; nothing here loops over steps in Python.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numba
import numpy as np
from numba import prange

from .. import runlog, tree
from ..config import RobotConfig, SonarConfig, sonar_bearings_rad
from ..errors import UsageError
from ..interpreter import Program
from ..interpreter import execute as interpreter_execute  # THE interpreter
from ..interpreter import terminal_values
from ..sim import effects as fx_mod
from ..sim import kernel, pieces
from ..fitness import case_raw_fitness, fitness_code
from ..outcome import CENSORING
from ..sim.raycast import cast_ray, incidence_rad
from ..sim.simulator import robot_params
from ..sim.world import World, load_world

#: a reading and a prediction both at the maximum are a perfect match
_MAX_EPS = 1e-6


# --- compiled replay kernels ------------------------------------------------
@numba.njit(cache=True, parallel=True)
def sense_at_poses(world, poses, steps, rays, rp, fx, out):
    """The sensing pipeline at every given pose (no state between rows: the sensing
    effects with memory must be off in ``fx``, see :func:`at_pose`; apply them with
    :func:`apply_timing`)."""
    n = poses.shape[0]
    m = rays.shape[0]
    for k in prange(n):
        readings = np.empty(m)
        scratch = np.empty(m)
        kernel.sense(world, poses[k, 0], poses[k, 1], poses[k, 2], rays, rp, fx, 0, 0, steps[k],
                     readings, scratch)
        for i in range(m):
            out[k, i] = readings[i]


@numba.njit(cache=True, parallel=True)
def sense_fired(world, poses, steps, rays, rp, fx, out):
    """The sensing pipeline at every row with ``fx``'s ring timing: each sonar that fires
    in a row's period reads at the pose of its firing, between the logged pose of the row
    before (same log: ``steps`` > 0) and the row's (``kernel.sense``'s rule, the same call);
    a sonar that does not fire there is NaN (:func:`apply_timing` takes each reading from its
    last firing).  Sonar lag must be off in ``fx``."""
    n = poses.shape[0]
    m = rays.shape[0]
    for k in prange(n):
        readings = np.empty(m)
        for i in range(m):
            readings[i] = np.nan
        scratch = np.empty(2 * m)
        prev = np.empty(3)
        j = np.int64(k)                    # (the prange index may be unsigned)
        if steps[k] > 0:
            j -= 1
        for q in range(3):
            prev[q] = poses[j, q]
        kernel.sense(world, poses[k, 0], poses[k, 1], poses[k, 2], rays, rp, fx, 0, 0, steps[k],
                     readings, scratch, prev)
        for i in range(m):
            out[k, i] = readings[i]


@numba.njit(cache=True)
def timing_index(steps, starts, fx, dt, m, out):
    """The row whose at-pose reading each sonar reports at each row, under the sensing
    timing effects of ``fx`` (``pieces.ring_fires``: the last firing; ``pieces.sonar_lagged``:
    the previous period's; the rules ``kernel.sense`` applies).

    ``starts[j]`` .. ``starts[j+1]`` are the rows of log j, in step order.
    """
    fired = np.zeros(m, dtype=np.int64)          # row of each sonar's last firing
    for j in range(starts.shape[0] - 1):
        for k in range(starts[j], starts[j + 1]):
            for i in range(m):
                prev = fired[i]
                if k == starts[j] or pieces.ring_fires(i, m, steps[k], dt, fx):
                    fired[i] = k
                out[k, i] = prev if k > starts[j] and pieces.sonar_lagged(i, fx) else fired[i]


@numba.njit(cache=True)
def gather(base, idx, out):
    for k in range(idx.shape[0]):
        for i in range(idx.shape[1]):
            out[k, i] = base[idx[k, i], i]


@numba.njit(cache=True, parallel=True)
def axis_geometry(world, poses, rays, rp, range_out, inc_out):
    """Range (from the transducer) and incidence angle of each sonar's axis ray."""
    n = poses.shape[0]
    m = rays.shape[0]
    na = rays.shape[1] - 1
    radius = rp[kernel.RP_RADIUS]
    max_tr = rp[kernel.RP_MAX_TR]
    for k in prange(n):
        c = math.cos(poses[k, 2])
        s = math.sin(poses[k, 2])
        for i in range(m):
            ax = rays[i, na, 0]
            ay = rays[i, na, 1]
            dx = c * ax - s * ay
            dy = s * ax + c * ay
            t, seg = cast_ray(world, poses[k, 0] + radius * dx, poses[k, 1] + radius * dy, dx, dy, max_tr)
            range_out[k, i] = t if seg >= 0 else max_tr
            inc_out[k, i] = incidence_rad(world, seg, dx, dy) if seg >= 0 else np.nan


@numba.njit(cache=True)
def decide_logged(codes, spans, sonar, cmd_turn, turn_rate, out):
    """The interpreter on each logged reading set, with the logged previous command in force."""
    n = sonar.shape[0]
    frames = np.empty(codes.shape[0] + 1, dtype=np.int64)
    saved = np.empty(codes.shape[0] + 1)
    prev = 0.0
    for k in range(n):
        turn, _ = interpreter_execute(codes, spans, 0, sonar[k], prev, turn_rate, frames, saved)
        out[k] = turn
        prev = cmd_turn[k]



@numba.njit(cache=True, parallel=True)
def decide_rows(codes, spans, offsets, prog_of, sonar, prev_turn, turn_rate, out):
    """THE interpreter on each row's readings with that row's previous command in force;
    row k runs program ``prog_of[k]`` (an index into the flat population arrays)."""
    n = sonar.shape[0]
    for k in prange(n):
        frames = np.empty(codes.shape[0] + 1, dtype=np.int64)
        saved = np.empty(codes.shape[0] + 1)
        turn, _ = interpreter_execute(codes, spans, offsets[prog_of[k]], sonar[k], prev_turn[k], turn_rate,
                                      frames, saved)
        out[k] = turn


@numba.njit(cache=True)
def actuate_logged(cmd, starts, rp, fx, out):
    """The velocities (w, v) the base executes under the logged commands, per log."""
    dt = rp[kernel.RP_DT]
    q = pieces.latency_steps(fx, dt) + 1
    for j in range(starts.shape[0] - 1):
        queue = np.zeros((q, 2))
        act = np.zeros(2)
        act[1] = kernel.initial_velocity(rp, fx)
        for k in range(starts[j], starts[j + 1]):
            kernel.actuate(cmd[k, 0], cmd[k, 1], k - starts[j], rp, fx, queue, act)
            out[k, 0] = act[0]
            out[k, 1] = act[1]


@numba.njit(cache=True)
def window_starts(starts, horizon, out):
    """The rows where the H-period windows of each log start (every H-th step; windows do
    not overlap, so their residuals are independent); sets every row of ``out`` to NaN."""
    out[:, :] = np.nan
    n = 0
    for j in range(starts.shape[0] - 1):
        n += max(starts[j + 1] - 1 - starts[j], 0) // horizon
    ks = np.empty(n, dtype=np.int64)
    q = 0
    for j in range(starts.shape[0] - 1):
        k = starts[j]
        while k + horizon <= starts[j + 1] - 1:
            ks[q] = k
            q += 1
            k += horizon
    return ks


@numba.njit(cache=True)
def _frame_residual(end, k, e, p, heading_error, out):
    """Row k of a window residual: ``end[e]`` minus the predicted pose ``p``, in the
    robot frame of ``end[k]`` (along-track, lateral), and the heading error (wrapped)."""
    ex = end[e, 0] - p[0]
    ey = end[e, 1] - p[1]
    c = math.cos(end[k, 2])
    s = math.sin(end[k, 2])
    out[k, 0] = c * ex + s * ey
    out[k, 1] = -s * ex + c * ey
    out[k, 2] = math.atan2(math.sin(heading_error), math.cos(heading_error))


@numba.njit(cache=True)
def motion_residuals(poses, wv, starts, dt, horizon, out):
    """Logged pose k+H minus pose k moved H periods under the predicted (w, v), in the
    robot frame of pose k: along-track (m), lateral (m), heading (rad).

    Windows start at every H-th step of each log and do not overlap, so their
    residuals are independent; the other rows are NaN.  A horizon of several
    periods lets a small systematic effect (a speed scale) grow above the
    pose noise, which stays the same.
    """
    p = np.empty(3)
    for k in window_starts(starts, horizon, out):
        p[:] = poses[k]
        for t in range(k, k + horizon):
            kernel.move(p, wv[t, 0], wv[t, 1], dt)
        e = k + horizon
        _frame_residual(poses, k, e, p, poses[e, 2] - p[2], out)


@numba.njit(cache=True)
def odometry_windows(odo, trk, starts, horizon, dt, distance, heading, out):
    """Tracker pose k+H against the tracker pose k moved along the odometry's own
    steps, each de-scaled by (1 + error) (exact inversion of the drift: odometry is
    the arc integral of the scaled velocities); frame and windows as
    :func:`motion_residuals`."""
    p = np.empty(3)
    for k in window_starts(starts, horizon, out):
        p[:] = trk[k]
        th_sum = 0.0
        for t in range(k, k + horizon):
            d = odo[t + 1, 2] - odo[t, 2]
            d = math.atan2(math.sin(d), math.cos(d))
            chord = math.hypot(odo[t + 1, 0] - odo[t, 0], odo[t + 1, 1] - odo[t, 1])
            arc = chord if abs(d) < 1e-9 else chord * (0.5 * d) / math.sin(0.5 * d)
            w = d / (1.0 + heading) / dt
            kernel.move(p, w, arc / (1.0 + distance) / dt, dt)
            th_sum += w * dt
        e = k + horizon
        _frame_residual(trk, k, e, p, trk[e, 2] - (trk[k, 2] + th_sum), out)


@numba.njit(cache=True, parallel=True)
def resimulate(codes, spans, offsets, prog, world, starts, rp, bearings, fx, seed, keys,
               survival, rotation, reason, nsteps, path):
    """Closed-loop re-runs: program ``prog[j]`` from ``starts[j]``; paths into ``path[j]``."""
    m = starts.shape[0]
    n_steps = int(rp[kernel.RP_STEPS])
    nb = bearings.shape[0]
    for j in prange(m):
        rec_t = np.zeros(n_steps)
        rec_pose = np.zeros((n_steps + 1, 3))
        rec_odo = np.zeros((n_steps + 1, 3))
        rec_sonar = np.zeros((n_steps, nb))
        rec_cmd = np.zeros((n_steps, 2))
        i = prog[j]
        s, r, why, k = kernel.run_case(codes, spans, offsets[i], offsets[i + 1] - offsets[i], world,
                                       starts[j], rp, bearings, fx, seed, keys[j],
                                       rec_t, rec_pose, rec_odo, rec_sonar, rec_cmd)
        survival[j] = s
        rotation[j] = r
        reason[j] = why
        nsteps[j] = k
        for t in range(k + 1):
            path[j, t, 0] = rec_pose[t, 0]
            path[j, t, 1] = rec_pose[t, 1]
            path[j, t, 2] = rec_pose[t, 2]


# --- the logs, checked and flattened ------------------------------------------
@dataclass
class LogSet:
    """Run logs of one environment, checked, with their steps flattened.

    Rows of the flat arrays are the steps of all logs in order; log ``j`` owns
    rows ``starts[j]:starts[j+1]``.
    """

    logs: list
    world: World
    robot: RobotConfig
    rp: np.ndarray
    bearings: np.ndarray
    pose_source: str               # "tracker" or "odometry"
    programs: list                 # Program per log
    starts: np.ndarray             # int64[n_logs + 1]
    steps: np.ndarray              # int64[N]: step index within its log
    log_of: np.ndarray             # int64[N]
    poses: np.ndarray              # float64[N, 3]: the pose source
    odometry: np.ndarray           # float64[N, 3]
    tracker: np.ndarray | None
    sonar: np.ndarray              # float64[N, 24] logged readings
    cmd: np.ndarray                # float64[N, 2]
    warnings: list = field(default_factory=list)
    skipped: list = field(default_factory=list)

    @property
    def n_logs(self) -> int:
        return len(self.logs)

    @property
    def names(self) -> list:
        return [lg.path.name for lg in self.logs]

    def rows(self, js: Sequence[int]) -> np.ndarray:
        return np.concatenate([np.arange(self.starts[j], self.starts[j + 1]) for j in js]) \
            if len(js) else np.zeros(0, dtype=np.int64)


def load_logs(paths: Sequence[str | Path], env: str | None = None) -> LogSet:
    """Read, check and flatten run logs; bad input is a :class:`UsageError` naming the file."""
    if not paths:
        raise UsageError("no run logs given")
    logs = runlog.read_runlogs(paths)
    if not logs:
        raise UsageError(f"no run logs (*.jsonl) found in {', '.join(map(str, paths))}")
    names = sorted({lg.environment.get("name") for lg in logs})
    if env is None:
        if len(names) > 1:
            raise UsageError(f"the logs come from mixed environments ({', '.join(map(str, names))}); "
                             "diagnose one environment at a time",
                             hint="pass the logs of one environment, or --env to name it")
        world = _world_for(logs[0])
    else:
        world = load_world(env)
        wrong = [lg for lg in logs if lg.environment.get("name") != world.name]
        if wrong:
            raise UsageError(f"{len(wrong)} log(s) were recorded in environment "
                             f"{wrong[0].environment.get('name')!r} (e.g. {wrong[0].path.name}), "
                             f"not in {world.name!r} given by --env")
    for lg in logs:
        sha = lg.environment.get("sha256")
        if sha and world.sha256 and sha != world.sha256:
            raise UsageError(f"{lg.path.name}: environment {world.name!r} differs from the file the log "
                             f"was recorded in (sha256 {sha[:12]}... vs {world.sha256[:12]}...)")
    warnings, skipped, kept, programs = [], [], [], []
    for lg in logs:
        if not lg.complete:
            warnings.append(f"{lg.path.name}: truncated or unfinished; its {lg.n} complete steps are used")
        if lg.n < 2:
            skipped.append(lg.path.name)
            warnings.append(f"{lg.path.name}: fewer than 2 steps; skipped")
            continue
        try:
            programs.append(Program.parse(lg.controller))
        except ValueError as exc:
            raise UsageError(f"{lg.path.name}: the controller in the header does not parse: {exc}") from None
        kept.append(lg)
    if not kept:
        raise UsageError("no usable run log (every log has fewer than 2 steps)")
    h0 = kept[0].header
    for lg in kept[1:]:
        if abs(lg.header["control_period_s"] - h0["control_period_s"]) > 1e-9:
            raise UsageError(f"{lg.path.name}: control period {lg.header['control_period_s']} s differs from "
                             f"{h0['control_period_s']} s of {kept[0].path.name}")
    robot = _robot_from_header(h0)
    rp = robot_params(robot, SonarConfig())
    rp[kernel.RP_STEPS] = max(int(round(lg.header["time_limit_s"] / robot.control_period_s)) for lg in kept)
    has_tracker = all(lg.tracker is not None and not np.isnan(lg.tracker).any() for lg in kept)
    source = "tracker" if has_tracker else "odometry"
    for lg in kept:
        if lg.odometry is None or np.isnan(lg.odometry).any():
            if not has_tracker:
                raise UsageError(f"{lg.path.name}: no pose on some steps (neither tracker nor odometry)")
    lens = np.array([lg.n for lg in kept])
    starts = np.concatenate([[0], np.cumsum(lens)]).astype(np.int64)
    cat = np.concatenate
    odo = cat([lg.odometry if lg.odometry is not None else np.full((lg.n, 3), np.nan) for lg in kept])
    trk = cat([lg.tracker for lg in kept]) if has_tracker else None
    return LogSet(
        logs=kept, world=world, robot=robot, rp=rp, bearings=sonar_bearings_rad(), pose_source=source,
        programs=programs, starts=starts,
        steps=cat([np.arange(n) for n in lens]).astype(np.int64),
        log_of=cat([np.full(n, j) for j, n in enumerate(lens)]).astype(np.int64),
        poses=np.ascontiguousarray(trk if has_tracker else odo), odometry=np.ascontiguousarray(odo),
        tracker=trk, sonar=np.ascontiguousarray(cat([lg.sonar for lg in kept])),
        cmd=np.ascontiguousarray(cat([np.stack([lg.cmd_turn, lg.cmd_speed], 1) for lg in kept])),
        warnings=warnings, skipped=skipped)


def _world_for(lg) -> World:
    env = lg.environment
    name, path = env.get("name"), env.get("file")
    try:
        return load_world(name)
    except UsageError:
        if path and Path(path).is_file():
            return load_world(path)
        raise UsageError(f"environment {name!r} of {lg.path.name} is not known here",
                         hint="pass --env with the environment file") from None


def _robot_from_header(h: dict) -> RobotConfig:
    r = h["robot"]
    origin = r.get("sonar_origin", "centre")
    offset = float(r["radius_m"]) if origin == "centre" else 0.0
    try:
        return RobotConfig(radius_m=float(r["radius_m"]), speed_mps=float(r["speed_mps"]),
                           turn_rate_rps=float(r["turn_rate_rps"]),
                           control_period_s=float(h["control_period_s"]),
                           time_limit_s=float(h["time_limit_s"]), sonar_origin=origin,
                           sonar_max_m=float(r["sonar_max_m"]) - offset)
    except ValueError as exc:
        raise UsageError(f"run log header: {exc}") from None


# --- replays --------------------------------------------------------------------
def predict_sonar(ls: LogSet, fx: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
    """Simulated readings at the logged poses under ``fx`` (noise and cross-talk off).

    Ring timing needs every step: with ``rows`` given and ring timing on, the
    full replay is computed and then subset.
    """
    f, timing = at_pose(fx)
    rays = kernel.ray_table(ls.bearings, ls.rp, f)
    if timed(ls, timing):
        out = apply_timing(ls, timed_base(ls, f, timing, ls.poses, rays), timing)
        return out if rows is None else out[rows]
    r = np.arange(len(ls.steps)) if rows is None else rows
    out = np.empty((len(r), len(ls.bearings)))
    sense_at_poses(ls.world.arrays, np.ascontiguousarray(ls.poses[r]), np.ascontiguousarray(ls.steps[r]),
                   rays, ls.rp, f, out)
    return out


def predict_sonar_at(ls: LogSet, fx: np.ndarray, rows: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """As :func:`predict_sonar` on ``rows``, but at the given poses (ring timing: full replay)."""
    f, timing = at_pose(fx)
    rays = kernel.ray_table(ls.bearings, ls.rp, f)
    if timed(ls, timing):
        full = ls.poses.copy()
        full[rows] = poses
        return apply_timing(ls, timed_base(ls, f, timing, full, rays), timing)[rows]
    out = np.empty((len(rows), len(ls.bearings)))
    sense_at_poses(ls.world.arrays, np.ascontiguousarray(poses), np.ascontiguousarray(ls.steps[rows]),
                   rays, ls.rp, f, out)
    return out


#: the sensing effects with memory (and their forms, e.g. the ring's schedule): the replay
#: senses at each pose without them, then applies them over the steps of each log
#: (:func:`apply_timing`)
TIMING_SLOTS = np.array(sorted(c.slots[p] for c in fx_mod.EFFECTS.values() if c.part == "sensing" and c.memory
                               for p in c.memory + tuple(c.form_params)), dtype=np.int64)


def at_pose(fx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(f, timing)``: ``fx`` without its stochastic effects and without its sensing
    effects with memory (what :func:`sense_at_poses` can replay pose by pose), and a
    vector that holds only those timing effects."""
    f = fx_mod.strip_stochastic(fx)
    timing = fx_mod.NOMINAL.copy()
    timing[TIMING_SLOTS] = f[TIMING_SLOTS]
    f[TIMING_SLOTS] = fx_mod.NOMINAL[TIMING_SLOTS]
    return f, timing


def timed(ls: LogSet, timing: np.ndarray) -> bool:
    """Whether a timing vector of :func:`at_pose` changes any reading of these logs."""
    return timing[fx_mod.RING_PERIOD] > ls.robot.control_period_s or timing[fx_mod.SONAR_LAG] != 0.0


#: the ring's slots (period and form): the replay fires the ring at these poses itself
RING_SLOTS = np.array(sorted(fx_mod.EFFECTS["ring"].slots.values()), dtype=np.int64)


def timed_base(ls: LogSet, f: np.ndarray, timing: np.ndarray, poses: np.ndarray,
               rays: np.ndarray | None = None) -> np.ndarray:
    """The full-step replay that :func:`apply_timing` gathers from: ``f`` (of :func:`at_pose`)
    with the ring of ``timing``, each ring-fired sonar read at its firing pose between the rows'
    ``poses`` (:func:`sense_fired`; the other entries NaN, never gathered)."""
    g = np.array(f, dtype=np.float64, copy=True)
    g[RING_SLOTS] = timing[RING_SLOTS]
    rays = kernel.ray_table(ls.bearings, ls.rp, g) if rays is None else rays
    base = np.empty((len(ls.steps), len(ls.bearings)))
    sense_fired(ls.world.arrays, np.ascontiguousarray(poses), ls.steps, rays, ls.rp, g, base)
    return base


def apply_timing(ls: LogSet, base: np.ndarray, timing: np.ndarray) -> np.ndarray:
    """Readings under the sensing timing effects from a full-step replay ``base``
    (exactly kernel.sense's rules, the same compiled pieces)."""
    idx = np.empty(base.shape, dtype=np.int64)
    timing_index(ls.steps, ls.starts, timing, ls.robot.control_period_s, base.shape[1], idx)
    out = np.empty_like(base)
    gather(base, idx, out)
    return out


def gather_observed(ls: LogSet, base: np.ndarray) -> np.ndarray:
    """Readings under the firing schedule the logs show: at each step, each sonar's
    reading from ``base`` (a full-step replay without ring timing) at the step where
    its logged reading last changed (a sonar that did not fire repeats bit for bit)."""
    ch = np.ones(ls.sonar.shape, dtype=bool)
    ch[1:] = ls.sonar[1:] != ls.sonar[:-1]
    ch[ls.starts[:-1]] = True
    pos = np.where(ch, np.arange(len(ls.steps))[:, None], 0)
    idx = np.maximum.accumulate(pos, axis=0)
    out = np.empty_like(base)
    gather(base, idx, out)
    return out


def lagged(ls: LogSet, base: np.ndarray, lags: np.ndarray) -> np.ndarray:
    """``base`` (one row per step) with sonar i taken ``lags[i]`` steps back (within its log)."""
    rows = np.arange(len(ls.steps))
    out = np.empty_like(base)
    for i, lag in enumerate(np.asarray(lags, dtype=np.int64)):
        src = rows - np.minimum(ls.steps, lag)
        out[:, i] = base[src, i]
    return out


@numba.njit(cache=True)
def poses_back(poses, steps, back, out):
    """Row k's pose moved a share ``back[k]`` of the way back to the row before (within its
    log; ``pieces.fire_pose``, the simulator's rule for a ring firing's pose)."""
    for k in range(poses.shape[0]):
        j = k - 1 if steps[k] > 0 else k
        x, y, th = pieces.fire_pose(poses[k, 0], poses[k, 1], poses[k, 2], poses[j, 0], poses[j, 1],
                                    poses[j, 2], back[k])
        out[k, 0] = x
        out[k, 1] = y
        out[k, 2] = th


def fire_poses(ls: LogSet, interval_s: float, t0_s: float) -> np.ndarray:
    """The pose at which each step's newest reading was taken, when a group of sonars
    fires every ``interval_s`` from ``t0_s``: between the logged poses of the step before
    and the step itself (the firing falls between them; :func:`poses_back`)."""
    dt = ls.robot.control_period_s
    t = ls.steps * dt
    n = np.floor((t - t0_s) / interval_s)
    tf = t0_s + n * interval_s
    inside = (n >= 0) & (tf > t - dt + 1e-12) & (ls.steps > 0)
    back = np.where(inside, np.clip((t - tf) / dt, 0.0, 1.0), 0.0)
    out = np.empty_like(ls.poses)
    poses_back(ls.poses, ls.steps, back, out)
    return out


def predict_velocities(ls: LogSet, fx: np.ndarray) -> np.ndarray:
    out = np.empty((len(ls.steps), 2))
    actuate_logged(ls.cmd, ls.starts, ls.rp, fx, out)
    return out


#: periods over which motion is predicted open loop (choice: 1 s, ten periods)
HORIZON = 10


def motion_residual(ls: LogSet, fx: np.ndarray, poses: np.ndarray | None = None,
                    horizon: int = HORIZON) -> np.ndarray:
    """(N, 3) along / lateral / heading residual of the H-period motion prediction
    (NaN except at window starts)."""
    wv = predict_velocities(ls, fx)
    out = np.empty((len(ls.steps), 3))
    motion_residuals(ls.poses if poses is None else poses, wv, ls.starts, ls.robot.control_period_s,
                     horizon, out)
    return out


#: odometry drift is a few per cent of the distance: 5 s windows lift it above tracker noise
ODO_HORIZON = 50


def odometry_residual(ls: LogSet, distance: float = 0.0, heading: float = 0.0,
                      horizon: int = ODO_HORIZON) -> np.ndarray | None:
    """(N, 3) tracker against de-scaled odometry over H-period windows; None without a tracker."""
    if ls.tracker is None:
        return None
    out = np.empty((len(ls.steps), 3))
    odometry_windows(ls.odometry, ls.tracker, ls.starts, horizon, ls.robot.control_period_s,
                     float(distance), float(heading), out)
    return out


def decision_residual(ls: LogSet) -> np.ndarray:
    """Interpreter command minus logged command, per step (exactly 0 when nothing differs)."""
    out = np.empty(len(ls.steps))
    for j, prog in enumerate(ls.programs):
        a, b = ls.starts[j], ls.starts[j + 1]
        decide_logged(prog.codes, prog.spans, np.ascontiguousarray(ls.sonar[a:b]),
                      np.ascontiguousarray(ls.cmd[a:b, 0]), ls.robot.turn_rate_rps, out[a:b])
    return out - ls.cmd[:, 0]


def _population(ls: LogSet):
    if getattr(ls, "_pop", None) is None:
        ls._pop = tree.Population.from_programs([p.codes for p in ls.programs])
    return ls._pop


def decisions(ls: LogSet, sonar: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
    """THE interpreter's turn command on ``sonar`` (readings of ``rows``), with the logged
    previous command in force: what the controller would have decided had it seen them."""
    rows = np.arange(len(ls.steps)) if rows is None else np.asarray(rows)
    pop = _population(ls)
    prev = np.where(ls.steps[rows] > 0, ls.cmd[np.maximum(rows - 1, 0), 0], 0.0)
    out = np.empty(len(rows))
    decide_rows(pop.codes, pop.spans, pop.offsets, np.ascontiguousarray(ls.log_of[rows]),
                np.ascontiguousarray(sonar), np.ascontiguousarray(prev), ls.robot.turn_rate_rps, out)
    return out


def clear_decisions(ls: LogSet, sonar: np.ndarray, rows: np.ndarray, margin_m: float, tries: int = 4,
                    seed: int = 0) -> np.ndarray:
    """Rows where the controller's decision on ``sonar`` is *clear*: it stays the same
    when every reading moves by +-``margin_m`` (``tries`` random sign patterns).

    A comparator controller such as ``(IFLTE FR FL TL TR)`` steers so that its two
    readings stay nearly equal, so its decision is a coin toss at many steps; a
    simulator that differs there by a millimetre flips it without mattering.
    """
    base = decisions(ls, sonar, rows)
    ok = np.ones(len(rows), dtype=bool)
    rng = np.random.default_rng([int(seed), 0xDEC])
    maxr = ls.robot.sonar_limit_m
    for _ in range(tries):
        u = rng.choice((-1.0, 1.0), size=sonar.shape)
        ok &= np.abs(decisions(ls, np.minimum(sonar + margin_m * u, maxr), rows) - base) < 1e-9
    return ok


def decision_flips(ls: LogSet, sim: np.ndarray, rows: np.ndarray | None = None,
                   reference: np.ndarray | None = None, margin_m: float = 0.0) -> dict:
    """How often the controller decides differently on ``sim`` than on ``reference``
    (default: the logged readings) at the same ``rows``, counting only steps whose
    reference decision is clear by ``margin_m`` (:func:`clear_decisions`): share of
    steps, which sensor terminal the program reads differs most where it flips, at
    what reference range, in which log and where."""
    rows = np.arange(len(ls.steps)) if rows is None else np.asarray(rows)
    ref = ls.sonar[rows] if reference is None else reference
    d_sim = decisions(ls, sim, rows)
    d_ref = decisions(ls, ref, rows)
    clear = clear_decisions(ls, ref, rows, margin_m) if margin_m > 0 else np.ones(len(rows), dtype=bool)
    flip = (np.abs(d_sim - d_ref) > 1e-9) & clear
    out = {"steps": int(len(rows)), "clear_steps": int(clear.sum()), "flips": int(flip.sum()),
           "share": float(flip.mean()) if len(rows) else 0.0}
    if flip.any():
        k = np.flatnonzero(flip)
        tv_s, tv_r = np.zeros((len(k), 14)), np.zeros((len(k), 14))     # slots 0, 1: functions
        for q, r in enumerate(k):
            terminal_values(np.ascontiguousarray(sim[r]), tv_s[q])
            terminal_values(np.ascontiguousarray(ref[r]), tv_r[q])
        diff = np.abs(tv_s - tv_r)
        which = np.empty(len(k), dtype=np.int64)
        for q, r in enumerate(k):
            used = _used_terminals(ls, int(ls.log_of[rows[r]]))
            which[q] = used[int(np.argmax(diff[q, used]))] if len(used) else tree.SS
        names, counts = np.unique(which, return_counts=True)
        out["by_terminal"] = {tree.NAMES[int(n)]: int(c) for n, c in sorted(zip(names, counts), key=lambda x: -x[1])}
        rng_at = tv_r[np.arange(len(k)), which]
        h = np.histogram(np.minimum(rng_at, RANGE_BINS_M[-1] - 1e-9), bins=RANGE_BINS_M)[0]
        out["by_reference_range_m"] = [{"range_m": [RANGE_BINS_M[b], RANGE_BINS_M[b + 1]], "flips": int(h[b])}
                                       for b in range(len(h)) if h[b]]
        out["by_log"] = np.bincount(ls.log_of[rows][k], minlength=ls.n_logs).tolist()
        xy = ls.poses[rows[k], :2]
        out["where_xy_median"] = [float(np.median(xy[:, 0])), float(np.median(xy[:, 1]))]
    return out


def _used_terminals(ls: LogSet, j: int) -> np.ndarray:
    """The sensor terminals (and motor terminals, which also return readings) program j reads."""
    codes = ls.programs[j].codes
    return np.array(sorted({int(c) for c in codes if tree.FL <= c <= tree.TR and c not in (tree.EDG, tree.MSD)}),
                    dtype=np.int64)


@dataclass
class Behaviour:
    """Closed-loop re-runs of the logged cases in a simulator, against the logs."""

    sim_survival_s: np.ndarray
    log_survival_s: np.ndarray
    sim_raw: np.ndarray
    log_raw: np.ndarray
    path_distance_m: np.ndarray     # mean distance between the paths over their common time
    part_time_s: np.ndarray         # when the paths first part by more than PART_M (NaN: never)
    part_place: np.ndarray          # (n, 2) where (on the logged path)
    sim_paths: list
    sim_reason: list
    censored_at_s: np.ndarray       # where the log was cut short from outside (outcome.CENSORING), else NaN


PART_M = 0.10   # paths "part" when they are this far apart (choice: ~ one robot step of 1 s)


def behaviour(ls: LogSet, fx: np.ndarray, js: Sequence[int] | None = None, seed: int = 0,
              fitness: str = "sqrt") -> Behaviour:
    """Re-run each logged case (controller + start pose) in the simulator with ``fx``."""
    js = list(range(ls.n_logs)) if js is None else list(js)
    pop = tree.Population.from_programs([ls.programs[j].codes for j in js])
    m = len(js)
    n_steps = int(ls.rp[kernel.RP_STEPS])
    starts = np.ascontiguousarray(np.stack([ls.logs[j].start_pose for j in js]))
    survival, rotation = np.zeros(m), np.zeros(m)
    reason, nsteps = np.zeros(m, dtype=np.int64), np.zeros(m, dtype=np.int64)
    path = np.zeros((m, n_steps + 1, 3))
    resimulate(pop.codes, pop.spans, pop.offsets, np.arange(m), ls.world.arrays, starts, ls.rp,
               ls.bearings, fx, seed, np.array(js, dtype=np.int64), survival, rotation, reason, nsteps, path)
    kind = fitness_code(fitness)
    w, dt = ls.robot.turn_rate_rps, ls.robot.control_period_s
    out = Behaviour(survival, np.zeros(m), np.zeros(m), np.zeros(m), np.zeros(m), np.full(m, np.nan),
                    np.full((m, 2), np.nan), [], [], np.full(m, np.nan))
    for q, j in enumerate(js):
        lg = ls.logs[j]
        T_j = float(lg.header["time_limit_s"])
        lp = ls.poses[ls.starts[j]:ls.starts[j + 1]]
        rot = float(np.unwrap(lp[:, 2])[-1] - lp[0, 2] + ls.cmd[ls.starts[j + 1] - 1, 0] * dt)
        sim_s, sim_rot = float(survival[q]), float(rotation[q])
        if lg.reason in CENSORING:
            # cut short from outside (a guard, the link, the operator): compare both runs up to
            # the stop, as if the time limit were there, since what came after was never seen
            t_c = float(lg.survival_s)
            out.censored_at_s[q] = t_c
            if sim_s > t_c:
                n_c = min(int(round(t_c / dt)), int(nsteps[q]))
                sim_s = t_c
                sim_rot = float(np.unwrap(path[q, :n_c + 1, 2])[-1] - path[q, 0, 2])
            T_j = max(t_c, dt)
        out.sim_survival_s[q] = sim_s
        out.sim_raw[q] = case_raw_fitness(sim_s, sim_rot, kind, T_j, w)
        out.log_survival_s[q] = lg.survival_s
        out.log_raw[q] = case_raw_fitness(lg.survival_s, rot, kind, T_j, w)
        sp = path[q, :nsteps[q] + 1]
        n = min(len(sp), len(lp))
        d = np.hypot(sp[:n, 0] - lp[:n, 0], sp[:n, 1] - lp[:n, 1])
        out.path_distance_m[q] = float(d.mean())
        far = np.flatnonzero(d > PART_M)
        if len(far):
            out.part_time_s[q] = far[0] * dt
            out.part_place[q] = lp[far[0], :2]
        out.sim_paths.append(sp.copy())
        out.sim_reason.append(kernel.REASONS[reason[q]])
    return out


def lag_steps(ls: LogSet, max_lag: int = 15) -> int:
    """Lag (periods) at the peak cross-correlation of commanded and observed turn rate."""
    obs = np.diff(np.unwrap(ls.poses[:, 2]), append=np.nan)
    best, best_c = 0, -np.inf
    for lag in range(max_lag + 1):
        ok = np.zeros(len(obs), dtype=bool)
        ok[:len(obs) - lag] = True
        ok &= (ls.steps >= lag)
        # keep pairs inside one log
        idx = np.flatnonzero(ok)
        idx = idx[(idx + lag < len(obs)) & (ls.log_of[np.minimum(idx + lag, len(obs) - 1)] == ls.log_of[idx])]
        a, b = ls.cmd[idx, 0], obs[idx + lag]
        good = np.isfinite(b)
        if good.sum() < 10 or a[good].std() == 0 or b[good].std() == 0:
            continue
        c = np.corrcoef(a[good], b[good])[0, 1]
        if c > best_c:
            best, best_c = lag, c
    return best


# --- where: the breakdowns ----------------------------------------------------------
RANGE_BINS_M = (0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 5.0, 5.3)
INCIDENCE_BINS_DEG = tuple(range(0, 91, 10))
PLACE_CELL_M = 0.25


def sensing_breakdown(ls: LogSet, sim: np.ndarray, rows: np.ndarray | None = None,
                      geometry: tuple | None = None) -> dict:
    """The sonar residual (logged - simulated) per sonar, range, incidence, place and time."""
    rows = np.arange(len(ls.steps)) if rows is None else rows
    L = ls.sonar[rows]
    maxr = ls.robot.sonar_limit_m
    both = (L >= maxr - _MAX_EPS) & (sim >= maxr - _MAX_EPS)
    r = np.where(both, 0.0, L - sim)
    a = np.abs(r)
    out = {
        "mean_abs_m": float(a.mean()),
        "rms_m": float(np.sqrt((r ** 2).mean())),
        "share_long": float((r > 0.05).mean()),
        "share_short": float((r < -0.05).mean()),
        "per_sonar_mean_abs_m": a.mean(axis=0).round(5).tolist(),
        "per_sonar_share_long": (r > 0.05).mean(axis=0).round(5).tolist(),
    }
    rb = np.digitize(np.minimum(sim, RANGE_BINS_M[-1] - 1e-9), RANGE_BINS_M) - 1
    out["per_range"] = [{"range_m": [RANGE_BINS_M[b], RANGE_BINS_M[b + 1]], "n": int((rb == b).sum()),
                         "mean_abs_m": float(a[rb == b].mean()) if (rb == b).any() else None}
                        for b in range(len(RANGE_BINS_M) - 1)]
    if geometry is not None:
        inc = np.degrees(geometry[1][rows])
        ib = np.digitize(np.nan_to_num(inc, nan=-1.0), INCIDENCE_BINS_DEG) - 1
        out["per_incidence"] = [{"incidence_deg": [INCIDENCE_BINS_DEG[b], INCIDENCE_BINS_DEG[b + 1]],
                                 "n": int((ib == b).sum()),
                                 "mean_abs_m": float(a[ib == b].mean()) if (ib == b).any() else None,
                                 "share_long": float((r[ib == b] > 0.05).mean()) if (ib == b).any() else None}
                                for b in range(len(INCIDENCE_BINS_DEG) - 1)]
    xy = ls.poses[rows, :2]
    x0, y0, x1, y1 = ls.world.free_space.bounds
    nx = max(1, int(math.ceil((x1 - x0) / PLACE_CELL_M)))
    ny = max(1, int(math.ceil((y1 - y0) / PLACE_CELL_M)))
    cx = np.clip(((xy[:, 0] - x0) / PLACE_CELL_M).astype(int), 0, nx - 1)
    cy = np.clip(((xy[:, 1] - y0) / PLACE_CELL_M).astype(int), 0, ny - 1)
    cell = cy * nx + cx
    sums = np.bincount(cell, weights=a.mean(axis=1), minlength=nx * ny)
    cnt = np.bincount(cell, minlength=nx * ny)
    grid = np.where(cnt > 0, sums / np.maximum(cnt, 1), np.nan).reshape(ny, nx)
    out["place"] = {"x0": x0, "y0": y0, "cell_m": PLACE_CELL_M,
                    "mean_abs_m": [[None if not np.isfinite(v) else round(float(v), 5) for v in row] for row in grid]}
    worst = np.unravel_index(np.nanargmax(grid), grid.shape) if np.isfinite(grid).any() else None
    if worst is not None:
        out["worst_place_xy"] = [x0 + (worst[1] + 0.5) * PLACE_CELL_M, y0 + (worst[0] + 0.5) * PLACE_CELL_M]
    tb = (ls.steps[rows] * ls.robot.control_period_s // 30).astype(int)
    out["per_time_30s"] = [float(a[tb == b].mean()) if (tb == b).any() else None for b in range(int(tb.max()) + 1)]
    return out


# --- structure from the data ---------------------------------------------------------
def step_timing(ls: LogSet) -> dict:
    """The logged control loop's timing against the simulator's fixed period.

    The simulator advances exactly ``control_period_s`` per step; a bridge's loop
    runs on a wall clock, so its periods jitter and may drift.  The replays index
    time by step, so a real difference shows here first.
    """
    dt = ls.robot.control_period_s
    d = np.concatenate([np.diff(lg.t) for lg in ls.logs if lg.n > 1])
    if len(d) == 0:
        return {"control_period_s": dt}
    return {"control_period_s": dt, "mean_period_s": float(d.mean()), "sd_period_s": float(d.std()),
            "min_period_s": float(d.min()), "max_period_s": float(d.max()),
            "share_off_by_10pct": float((np.abs(d - dt) > 0.1 * dt).mean()),
            "differs": bool(abs(d.mean() - dt) > 0.01 * dt or (np.abs(d - dt) > 0.1 * dt).mean() > 0.05)}


def ring_schedule(ls: LogSet, sim: np.ndarray, period_s: float | None = None, min_repeat_share: float = 0.5,
                  min_change_m: float = 0.03) -> dict:
    """Which sonars fire together and in what order, from readings that repeat bit for bit.

    A sonar that did not fire in a period repeats its last reading exactly, so
    where the simulator says a reading should change (by ``min_change_m``, well
    above the log's rounding and what pose noise moves) but the logged one
    repeats, that sonar did not fire.  Sonars that fire at the same steps form a
    group; the groups' order is that of their firing phase within the cycle
    ``period_s`` (the ring period read off the logs, ``fit.ring_period_hint``).
    """
    dt = ls.robot.control_period_s
    maxr = ls.robot.sonar_limit_m
    m = ls.sonar.shape[1]
    same = ls.log_of[1:] == ls.log_of[:-1]
    L0, L1, S0, S1 = ls.sonar[:-1][same], ls.sonar[1:][same], sim[:-1][same], sim[1:][same]
    informative = (np.abs(S1 - S0) > min_change_m) & (S1 < maxr - 1e-6) & (S0 < maxr - 1e-6) & \
        (L1 < maxr - 1e-6) & (L0 < maxr - 1e-6)
    fired = L1 != L0
    n_inf = informative.sum(axis=0)
    if n_inf.sum() < 50:
        return {"observed": False, "note": "too few informative steps"}
    share = np.where(n_inf > 0, (fired & informative).sum(axis=0) / np.maximum(n_inf, 1), 1.0)
    repeat = float(1.0 - (fired & informative).sum() / informative.sum())
    if repeat < min_repeat_share:
        return {"observed": False, "repeat_share": repeat,
                "note": "readings change whenever the geometry says they should: every sonar fires every period"}
    steps = np.flatnonzero(same) + 1            # the step of each pair's second reading
    # group sonars that fire at the same steps (where both are informative)
    groups, left = [], list(range(m))
    while left:
        i = left.pop(0)
        g = [i]
        for k in list(left):
            both = informative[:, i] & informative[:, k]
            if both.sum() >= 10 and (fired[both, i] == fired[both, k]).mean() > 0.9:
                g.append(k)
        left = [k for k in left if k not in g]
        groups.append(g)
    n_g = len(groups)
    fire_rate = float(np.mean(share))
    cycle = float(period_s) if period_s else dt / max(fire_rate, 1e-9)
    phase = []
    for g in groups:
        k = steps[fired[:, g[0]] & informative[:, g[0]]]
        a = 2 * np.pi * ((ls.steps[k] * dt) % cycle) / cycle
        phase.append(float(np.angle(np.exp(1j * a).mean()) % (2 * np.pi)) if len(k) else 0.0)
    q = np.argsort(phase, kind="stable")
    order = [groups[i] for i in q]
    return {"observed": True, "repeat_share": repeat,
            "groups_in_firing_order": [[int(i) + 1 for i in sorted(g)] for g in order],
            "phase_in_cycle": [round(phase[i] / (2 * np.pi), 3) for i in q],
            "n_groups": n_g, "fire_share_per_step": float(fire_rate), "cycle_s": cycle,
            "group_interval_s": cycle / n_g,
            "note": "sonars numbered 1-24; a cycle is the time for every sonar to fire once"}


def structure(ls: LogSet, sim: np.ndarray, range_m: np.ndarray, incidence: np.ndarray,
              ring_period_s: float | None = None, ring: dict | None = None) -> dict:
    """The form of the sensing effects, read from the logs against the nominal geometry:
    the ring's firing schedule, the blind zone's range and the specular loss's shape."""
    maxr = ls.robot.sonar_limit_m
    off = ls.robot.sonar_offset_m
    L = ls.sonar
    lost = (L >= maxr - 1e-6) & (sim < maxr - 1e-6)          # no echo where the geometry gives one
    long_ = (L - sim > 0.05) & (sim < maxr - 1e-6)
    out = {"ring": ring if ring is not None else ring_schedule(ls, sim, ring_period_s)}
    # blind zone: the transducer ranges at which echoes go missing, head-on walls only
    head_on = np.isfinite(incidence) & (np.degrees(np.nan_to_num(incidence)) < 20.0)
    near = head_on & (range_m < 1.0)
    if near.sum() >= 20:
        edges = np.arange(0.0, 1.0001, 0.05)
        b = np.digitize(range_m[near], edges) - 1
        loss = [float(lost[near][b == q].mean()) if (b == q).sum() >= 5 else None for q in range(len(edges) - 1)]
        lossy = [edges[q + 1] for q, v in enumerate(loss) if v is not None and v > 0.5]
        out["blind"] = {"range_bins_m": edges.round(3).tolist(), "lost_share_head_on": loss,
                        "blind_to_m": float(max(lossy)) if lossy else None,
                        "note": "range from the transducer; readings are from the centre (+%.3f m)" % off}
    # specular loss: share of readings lost or too long, per incidence of the sonar's axis
    inc_deg = np.degrees(incidence)
    edges = np.arange(0.0, 90.0001, 5.0)
    ok = np.isfinite(inc_deg)
    b = np.digitize(inc_deg[ok], edges) - 1
    bad = (lost | long_)[ok]
    curve = [float(bad[b == q].mean()) if (b == q).sum() >= 20 else None for q in range(len(edges) - 1)]
    shape = {"incidence_bins_deg": edges.tolist(), "lost_or_long_share": curve}
    vals = [(edges[q] + 2.5, v) for q, v in enumerate(curve) if v is not None]
    if vals:
        lo = min(v for _, v in vals)
        hi = max(v for _, v in vals)
        if hi - lo > 0.2:
            mid = lo + 0.5 * (hi - lo)
            x10 = next((x for x, v in vals if v >= lo + 0.1 * (hi - lo)), None)
            x50 = next((x for x, v in vals if v >= mid), None)
            x90 = next((x for x, v in vals if v >= lo + 0.9 * (hi - lo)), None)
            shape.update({"onset_deg": x50, "width_10_90_deg": None if x10 is None or x90 is None else x90 - x10,
                          "form": "step" if x10 is not None and x90 is not None and x90 - x10 <= 10 else "gradual"})
    out["specular"] = shape
    return out
