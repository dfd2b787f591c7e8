"""Run logs from the foreign pseudo-reality: :func:`generate` and :func:`draw_case`.

Every log is one program driven from one start pose in this package's own
physics (:mod:`gprobot.foreign.physics`) and written in the shared run-log
format (``docs/runlog.md``) with ``gprobot.runlog``'s writer.  The
effects and the per-run nuisances (odometry scale errors, heading drift,
tracker noise) go only into a sealed truth file beside the log directory.
"""
from __future__ import annotations

import dataclasses
import datetime as _dt
import math
import os
import sys
from pathlib import Path
from typing import Sequence

import numpy as np
from tqdm import tqdm

from .. import runlog
from ..errors import UsageError
from ..gap import truth as truth_mod
from ..interpreter import Program
from . import constants as C
from . import effects as E
from . import physics as P
from .environment import Environment, load_environment

KINDS = ("null", "single", "pair", "outside")

#: effects draw_case may name in "single" and "pair" cases (odometry is left out: every
#: foreign run already carries per-run odometry errors as nuisances)
DRAWN_LIBRARY = ("specular", "beam", "noise", "ring", "blind", "latency", "turn_gain", "speed", "accel")

#: magnitude ranges (low, high) per parameter, alternatives as lists; the numbers of
#: gprobot.gap.recorder.BLIND_MAGNITUDES where the effect exists in both
MAGNITUDES: dict[str, dict] = {
    "specular": {"critical_deg": [(10.0, 50.0)], "multipath": [(0, 1)], "soft_deg": [(1.0, 5.0)]},
    "beam": {"half_deg": [(5.0, 10.0), (20.0, 40.0)]},
    "noise": {"sigma_m": [(0.003, 0.05)], "rel": [(0.0, 0.03)]},
    "blind": {"min_m": [(0.15, 0.5)]},
    "latency": {"latency_s": [(0.1, 1.0)]},
    "turn_gain": {"gain": [(0.6, 0.95), (1.05, 1.4)]},
    "speed": {"scale": [(0.6, 0.95), (1.05, 1.3)], "decay_per_min": [(0.0, 0.0), (0.0, 0.05)]},
    "accel": {"rot_rps2": [(0.3, 3.0)], "trans_mps2": [(0.0, 0.0)]},
    "crosstalk": {"p": [(0.05, 0.4)]},
}
RING_PERIOD_S = (0.2, 1.5)            # gprobot's range for ring period_s
RING_B21_INTERVAL_S = (0.10, 0.11)    # the form: 4 interleaved groups, one every 0.10-0.11 s

#: per-run nuisances: |scale error| of odometry distance and turning, and
#: |heading drift| at full speed (rad/s); each with a random sign
ODO_SCALE_ERR = (0.01, 0.02)
ODO_DRIFT_RPS = (0.005 * C.DEG, 0.02 * C.DEG)


# --- drawing cases ----------------------------------------------------------------
def _draw_params(name: str, rng: np.random.Generator) -> str:
    cls = E.EFFECTS[name]
    parts = []
    for f in dataclasses.fields(cls):
        alts = MAGNITUDES[name][f.name]
        lo, hi = alts[int(rng.integers(len(alts)))]
        if f.type in (int, "int"):
            parts.append(f"{f.name}={int(rng.integers(int(lo), int(hi) + 1))}")
        else:
            parts.append(f"{f.name}={round(float(rng.uniform(lo, hi)), 4):g}")
    return f"{name}:" + ",".join(parts)


def _draw_ring(rng: np.random.Generator) -> str:
    if rng.uniform() < 0.5:                    # the B21-like form
        g, inter = 4, 1
        period = 4 * float(rng.uniform(*RING_B21_INTERVAL_S))
    else:
        g = int(rng.choice([2, 3, 4, 6, 8, 12, 24]))
        inter = int(rng.integers(2))
        period = float(rng.uniform(*RING_PERIOD_S))
    steps = [s for s in range(1, g) if math.gcd(s, g) == 1] or [1]
    step = int(rng.choice(steps))
    return f"ring:period_s={round(period, 4):g},groups={g},interleave={inter},order_step={step}"


def _draw_effect(name: str, rng: np.random.Generator) -> str:
    if name == "ring":
        return _draw_ring(rng)
    if name == "dead_sonar":
        stuck = 0.0 if rng.uniform() < 0.5 else round(float(rng.uniform(0.5, 3.0)), 3)
        return f"dead_sonar:index={int(rng.integers(1, C.N_SONAR + 1))},stuck_m={stuck:g}"
    return _draw_params(name, rng)


def draw_case(seed: int, kind: str | None = None) -> tuple[str, str]:
    """Draw a blind-validation case from ``seed``: ``(kind, effects spec)``.

    ``kind`` None = drawn (null 15 %, single 50 %, pair 20 %, outside 15 %, as
    gprobot's recorder).  "outside" is cross-talk or a dead sonar.  Null gives "none".
    """
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise UsageError(f"seed must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng([int(seed), 0xF0E1])
    if kind is None:
        kind = KINDS[int(rng.choice(4, p=[0.15, 0.5, 0.2, 0.15]))]
    if kind not in KINDS:
        raise UsageError(f"unknown case kind {kind!r}; one of {', '.join(KINDS)}")
    if kind == "null":
        return kind, "none"
    if kind == "single":
        names = [DRAWN_LIBRARY[int(rng.integers(len(DRAWN_LIBRARY)))]]
    elif kind == "pair":
        names = [DRAWN_LIBRARY[int(i)] for i in rng.choice(len(DRAWN_LIBRARY), size=2, replace=False)]
    else:
        names = ["crosstalk" if rng.uniform() < 0.5 else "dead_sonar"]
    return kind, ";".join(_draw_effect(n, rng) for n in names)


# --- runs -----------------------------------------------------------------------
def _nominal_rp(radius: float = C.RADIUS_M) -> np.ndarray:
    rp = np.zeros(P.N_RP)
    rp[P.RP_RADIUS] = radius
    rp[P.RP_SPEED] = C.SPEED_MPS
    rp[P.RP_TURN_RATE] = C.TURN_RATE_RPS
    rp[P.RP_SUB] = C.SUBSTEPS_PER_PERIOD
    rp[P.RP_H] = C.SUBSTEP_S
    rp[P.RP_ABORT] = C.ABORT_M
    rp[P.RP_MAX_TR] = C.SONAR_MAX_TRANSDUCER_M
    rp[P.RP_TRACK] = C.TRACK_M
    rp[P.RP_ODO_L] = rp[P.RP_ODO_R] = 1.0
    rp[P.RP_ODO_TRACK] = C.TRACK_M
    rp[P.RP_MAX_READING] = C.SONAR_MAX_M
    return rp


BEARINGS = np.array(C.sonar_bearings_rad())


def nominal_readings(env: Environment, pose) -> np.ndarray:
    """The 24 nominal readings (m, from the centre) at a pose: every sonar fired once."""
    fx, group, _ = E.pack(())
    rays = P.ray_table(BEARINGS, fx[E.BEAM_HALF], C.BEAM_RESOLUTION_DEG * C.DEG)
    out = np.full(C.N_SONAR, C.SONAR_MAX_M)
    P.fire(env.segments, float(pose[0]), float(pose[1]), float(pose[2]), group, -1, rays, _nominal_rp(),
           fx, np.uint64(0), 0, out)
    return out


def start_pose(env: Environment, seed: int, run: int, clearance_m: float = C.START_CLEARANCE_M,
               front_m: float = C.START_FRONT_M) -> np.ndarray:
    """Start pose of run ``run``: uniform over the free space and heading, redrawn until the
    centre is ``clearance_m`` from every wall, every nominal reading is at least that long and
    the front sonars (FM: 11-14) read at least ``front_m`` (room to turn before the abort).
    It depends only on (environment, seed, run), so every program starts run r alike."""
    rng = np.random.default_rng([int(seed), int(run), 0x57A7])
    x0, y0, x1, y1 = env.free_space.bounds
    from shapely import contains_xy
    for _ in range(20000):
        x, y = rng.uniform(x0, x1), rng.uniform(y0, y1)
        th = rng.uniform(-math.pi, math.pi)
        if not contains_xy(env.free_space, x, y):
            continue
        if P.nearest_wall(env.segments, x, y) < clearance_m:
            continue
        rd = nominal_readings(env, (x, y, th))
        if rd.min() < clearance_m or rd[10:14].min() < front_m:
            continue
        return np.array([x, y, th])
    raise UsageError(f"environment {env.name!r}: no start pose found with {clearance_m} m clearance")


def nuisances(seed: int, p: int, r: int, odometry: E.Odometry | None) -> dict:
    """The per-run odometry errors of log (program p, run r), wheel scales included."""
    rng = np.random.default_rng([int(seed), int(p), int(r), 0x0D0])

    def signed(lo, hi):
        return float(rng.choice([-1.0, 1.0]) * rng.uniform(lo, hi))
    dist = 1.0 + signed(*ODO_SCALE_ERR)
    turn = 1.0 + signed(*ODO_SCALE_ERR)
    drift = signed(*ODO_DRIFT_RPS)
    if odometry is not None:          # the systematic odometry effect, on top
        dist *= 1.0 + odometry.distance
        turn *= 1.0 + odometry.heading
    e = drift * C.TRACK_M / (2.0 * turn * C.SPEED_MPS)
    return {"distance_scale": dist, "turn_scale": turn, "heading_drift_rps": drift,
            "wheel_scale_left": dist * (1.0 - e), "wheel_scale_right": dist * (1.0 + e),
            "track_m": C.TRACK_M * dist / turn}


def _header(program: str, env: Environment, case: int, pose, n_steps: int, sources, created: str) -> dict:
    return {
        "format": runlog.FORMAT, "version": runlog.VERSION,
        "source": "foreign", "generator": "foreign",
        "created": created, "controller": program,
        "environment": {"name": env.name, "file": str(env.path), "sha256": env.sha256},
        "case": int(case), "start_pose": [float(v) for v in pose],
        "control_period_s": C.CONTROL_PERIOD_S, "time_limit_s": round(n_steps * C.CONTROL_PERIOD_S, 9),
        "robot": {"radius_m": C.RADIUS_M, "speed_mps": C.SPEED_MPS, "turn_rate_rps": C.TURN_RATE_RPS,
                  "sonar_bearings_rad": [float(b) for b in BEARINGS], "sonar_origin": C.SONAR_ORIGIN,
                  "sonar_min_m": C.RADIUS_M, "sonar_max_m": C.SONAR_MAX_M},
        "pose_sources": list(sources),
    }


def _run_key(seed: int, p: int, r: int) -> np.uint64:
    return np.uint64(np.random.default_rng([int(seed), int(p), int(r), 0xFEED]).integers(0, 2 ** 63))


def simulate(program: Program, env: Environment, pose0, effects: Sequence[E.Effect], n_steps: int,
             key, odo: dict | None = None) -> dict:
    """One case in the foreign physics; the arrays of the steps it ran (no file)."""
    fx, group, order = E.pack(effects)
    rays = P.ray_table(BEARINGS, fx[E.BEAM_HALF], C.BEAM_RESOLUTION_DEG * C.DEG)
    rp = _nominal_rp()
    rp[P.RP_STEPS] = n_steps
    if odo is not None:
        rp[P.RP_ODO_L] = odo["wheel_scale_left"]
        rp[P.RP_ODO_R] = odo["wheel_scale_right"]
        rp[P.RP_ODO_TRACK] = odo["track_m"]
    pose = np.zeros((n_steps, 3))
    odom = np.zeros((n_steps, 3))
    sonar = np.zeros((n_steps, C.N_SONAR))
    turn = np.zeros(n_steps)
    end_sonar = np.full(C.N_SONAR, np.nan)
    k, why, t_end = P.run_case(program.codes, program.spans, env.segments,
                               np.ascontiguousarray(pose0, dtype=np.float64), rays, fx, group, order, rp,
                               np.uint64(key), pose, odom, sonar, turn, end_sonar)
    return {"steps": int(k), "reason": P.REASONS[why], "t_end": float(t_end), "pose": pose[:k],
            "odometry": odom[:k], "sonar": sonar[:k], "turn": turn[:k],
            "end_sonar": None if why != P.REASON_SONAR else end_sonar}


def generate(programs: Sequence[str], effects: str | Sequence[E.Effect], runs: int, log_dir: str | os.PathLike,
             env: str | os.PathLike | Environment = "corridor", seed: int = 0, tracker: bool = True,
             time_limit_s: float = C.TIME_LIMIT_S, truth_path: str | os.PathLike | None = None,
             truth_extra: dict | None = None, first_run: int = 0, progress: bool = False,
             created: str | None = None, noise_seed: int | None = None) -> list[Path]:
    """Write ``run-p{p:02d}-r{r:03d}.jsonl`` for every program p and run r in
    ``first_run .. first_run + runs - 1`` into the empty (or new) ``log_dir``, and the
    sealed truth to ``truth_path`` (default ``<log_dir>.truth.json``).  Returns the paths.

    ``created`` (default: now) is the headers' timestamp; fix it for byte-identical reruns.
    ``noise_seed`` (None: ``seed``) keys every random draw (effects, run-to-run nuisances,
    tracker) apart from the start poses: a second realisation of the same runs.
    """
    if isinstance(programs, str) or not programs:
        raise UsageError("give at least one program (a list of s-expressions)")
    progs = []
    for p, text in enumerate(programs):
        try:
            progs.append(Program.parse(str(text)))
        except ValueError as exc:
            raise UsageError(f"program {p} {str(text)!r}: {exc}") from None
    if isinstance(effects, str):
        fxs = E.parse_spec(effects)
    else:
        fxs = tuple(effects)
        if not all(isinstance(e, E.Effect) for e in fxs) or len({e.name for e in fxs}) != len(fxs):
            raise UsageError("effects must be a spec string or distinct gprobot.foreign effects")
    if not isinstance(runs, (int, np.integer)) or isinstance(runs, bool) or runs < 1:
        raise UsageError(f"runs must be a positive integer, got {runs!r}")
    if not isinstance(first_run, (int, np.integer)) or isinstance(first_run, bool) or first_run < 0:
        raise UsageError(f"first_run must be a non-negative integer, got {first_run!r}")
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise UsageError(f"seed must be a non-negative integer, got {seed!r}")
    ns = seed if noise_seed is None else noise_seed
    if not isinstance(ns, (int, np.integer)) or isinstance(ns, bool) or ns < 0:
        raise UsageError(f"noise_seed must be a non-negative integer, got {noise_seed!r}")
    try:
        t_lim = float(time_limit_s)
    except (TypeError, ValueError):
        t_lim = float("nan")
    n_steps = int(round(t_lim / C.CONTROL_PERIOD_S)) if math.isfinite(t_lim) else 0
    if n_steps < 1:
        raise UsageError(f"time limit must be at least one control period ({C.CONTROL_PERIOD_S} s), "
                         f"got {time_limit_s!r}")
    world = env if isinstance(env, Environment) else load_environment(env)
    log_dir = Path(log_dir)
    if log_dir.exists() and (not log_dir.is_dir() or any(log_dir.iterdir())):
        raise UsageError(f"{log_dir} is not an empty directory; generate into a new or empty one")
    truth_path = Path(truth_path) if truth_path is not None else log_dir.with_name(log_dir.name + ".truth.json")
    if truth_path.resolve().parent == log_dir.resolve():
        raise UsageError("the truth file must not be inside the log directory")
    if truth_path.exists():
        raise UsageError(f"truth file {truth_path} already exists; refusing to overwrite it")
    odo_fx = next((e for e in fxs if isinstance(e, E.Odometry)), None)
    created = created or _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    sources = ["odometry"] + (["tracker"] if tracker else [])
    poses = {r: start_pose(world, seed, r) for r in range(first_run, first_run + runs)}
    log_dir.mkdir(parents=True, exist_ok=True)
    paths, per_log = [], {}
    bar = tqdm(total=len(progs) * runs, desc="foreign", unit="log", file=sys.stderr, disable=not progress)
    for p, prog in enumerate(progs):
        for r in range(first_run, first_run + runs):
            odo = nuisances(ns, p, r, odo_fx)
            res = simulate(prog, world, poses[r], fxs, n_steps, _run_key(ns, p, r), odo)
            k = res["steps"]
            trk = None
            if tracker:
                rng = np.random.default_rng([int(ns), p, r, 0x7AC])
                sig = np.array([C.TRACKER_SIGMA_M, C.TRACKER_SIGMA_M, C.TRACKER_SIGMA_RAD])
                trk = res["pose"] + rng.normal(size=(k, 3)) * sig
            path = log_dir / f"run-p{p:02d}-r{r:03d}.jsonl"
            header = _header(prog.sexpr, world, r, poses[r], n_steps, sources, created)
            with runlog.RunLogWriter(path, header) as log:
                for i in range(k):
                    log.step(i * C.CONTROL_PERIOD_S, res["sonar"][i], False, float(res["turn"][i]),
                             C.SPEED_MPS, odometry=res["odometry"][i],
                             tracker=None if trk is None else trk[i])
                log.end(res["t_end"], res["reason"], res["t_end"], sonar=res["end_sonar"])
            paths.append(path)
            per_log[path.name] = {**odo, "start_pose": [float(v) for v in poses[r]],
                                  "reason": res["reason"], "survival_s": res["t_end"]}
            bar.update(1)
    bar.close()
    doc = {"generator": "foreign", "effects": E.format_spec(fxs),
           "effect_list": [{"name": e.name, "in_library": e.in_library, **e.params()} for e in fxs],
           "seed": int(seed), "noise_seed": int(ns), "environment": world.name,
           "nuisances": {"tracker_sigma": {"xy_m": C.TRACKER_SIGMA_M, "theta_rad": C.TRACKER_SIGMA_RAD}
                         if tracker else None, "odometry": per_log},
           "logs": [q.name for q in paths], **(truth_extra or {})}
    truth_mod.seal(doc, truth_path)
    return paths
