"""Pseudo-reality recorder: run logs from a simulator that carries hidden effects.

A pseudo-reality (Ligot & Birattari 2020) is the nominal simulator plus
unmodelled effects from :mod:`gprobot.sim.effects`.  :func:`record` drives
controllers in it and writes one run log per case, exactly as the B21 bridge
would (``docs/runlog.md``): the readings the controller saw, the
commands it issued, odometry (with the drift of the ``odometry`` effect, if
any) and, when asked, a tracker pose with a little Gaussian noise.  The logs
never name the effects: those go only into a sealed truth file
(:mod:`gprobot.gap.truth`) kept outside the log directory.

:func:`draw_blind` draws effects and magnitudes from a seed, for blind
validation: null, one library effect, a pair, or an effect outside the
library (sonar cross-talk).
"""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Sequence

import numpy as np
from tqdm import tqdm

from .. import runlog
from ..config import RobotConfig, SonarConfig
from ..errors import UsageError
from ..sim import effects as fx
from ..sim import kernel
from ..sim.simulator import Simulator
from ..sim.world import World, load_world
from . import truth as truth_mod

#: tracker noise used when asked for a tracker without a sigma (m, rad)
TRACKER_SIGMA = (0.005, 0.005)

#: magnitudes drawn by --blind, per effect: (low, high) per parameter, or a
#: list of such alternatives (e.g. slower or faster than nominal), declared by each
#: effect's class (``Effect.blind``).  They span from barely noticeable to strong,
#: so the validation can measure the detectability threshold.
BLIND_MAGNITUDES: dict[str, dict] = {n: c.blind for n, c in fx.EFFECTS.items() if c.blind}
#: the library effects the blind validation draws (those with blind magnitudes)
BLIND_LIBRARY = tuple(n for n in fx.LIBRARY if n in BLIND_MAGNITUDES)
BLIND_KINDS = ("null", "single", "pair", "outside")


def draw_effect(name: str, rng: np.random.Generator, level: float | None = None) -> fx.Effect:
    """One effect with magnitudes drawn from :data:`BLIND_MAGNITUDES`.

    ``level`` in [0, 1] (None = uniform draw) places every parameter at that
    fraction of its drawn interval, for magnitude sweeps.
    """
    cls = fx.EFFECTS[name]
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in cls.form_params:
            continue                     # the effect's form keeps the library's (never drawn)
        alts = BLIND_MAGNITUDES[name][f.name]
        lo, hi = alts[int(rng.integers(len(alts)))]
        u = rng.uniform() if level is None else float(level)
        if f.type in (int, "int"):
            kwargs[f.name] = int(rng.integers(int(lo), int(hi) + 1))
        else:
            kwargs[f.name] = float(round(lo + u * (hi - lo), 4))
    return cls(**kwargs)


def draw_blind(seed: int, kind: str | None = None) -> tuple[str, tuple[fx.Effect, ...]]:
    """Draw a pseudo-reality from ``seed``: ``(kind, effects)``.

    ``kind`` (None = drawn: null 15 %, single 50 %, pair 20 %, outside 15 %)
    is one of :data:`BLIND_KINDS`.  Pairs combine two library effects of
    different parts of the loop or of the same part.
    """
    rng = np.random.default_rng([int(seed), 0xB1D])
    if kind is None:
        kind = BLIND_KINDS[int(rng.choice(4, p=[0.15, 0.5, 0.2, 0.15]))]
    if kind not in BLIND_KINDS:
        raise UsageError(f"unknown blind kind {kind!r}; one of {', '.join(BLIND_KINDS)}")
    lib = list(BLIND_LIBRARY)
    if kind == "null":
        return kind, ()
    if kind == "single":
        return kind, (draw_effect(lib[int(rng.integers(len(lib)))], rng),)
    if kind == "pair":
        a, b = rng.choice(len(lib), size=2, replace=False)
        return kind, (draw_effect(lib[int(a)], rng), draw_effect(lib[int(b)], rng))
    return kind, (draw_effect("crosstalk", rng),)


def start_poses(world: World, runs: int, seed: int, radius_m: float = 0.267) -> np.ndarray:
    """``runs`` start poses: the environment's own first, then jittered copies.

    Jitter (choice): +-0.2 m along x, +-0.08 m along y, +-0.35 rad heading,
    redrawn until the disc is at least 0.2 m clear of every wall.
    """
    base = world.start_poses
    out = np.empty((runs, 3))
    rng = np.random.default_rng([int(seed), 0x5747])
    for r in range(runs):
        p = base[r % len(base)].copy()
        if r >= len(base):
            for _ in range(200):
                q = p + rng.uniform([-0.2, -0.08, -0.35], [0.2, 0.08, 0.35])
                if world.free_space.contains(_point(q)) and \
                        not kernel.in_contact(world.arrays, q[0], q[1], radius_m + 0.2):
                    p = q
                    break
        out[r] = p
    return out


def _point(q):
    from shapely.geometry import Point
    return Point(float(q[0]), float(q[1]))


def record(programs: Sequence[str], effects: Sequence[fx.Effect] | str, runs: int, log_dir: str | Path,
           world: World | str = "corridor", seed: int = 0, tracker_sigma: tuple | None = TRACKER_SIGMA,
           time_limit_s: float | None = None, truth_path: str | Path | None = None,
           truth_extra: dict | None = None, first_run: int = 0, progress: bool = False,
           sonar: SonarConfig = SonarConfig(), noise_seed: int | None = None) -> list[Path]:
    """Run every program ``runs`` times in the pseudo-reality; write one log per run.

    Run ``r`` of program ``p`` starts at :func:`start_poses` ``[r]`` and keys
    its random effects on ``(seed, 1000 p + r)``.  ``tracker_sigma`` = None
    writes odometry only.  ``truth_path`` (None: ``<log_dir>.truth.json``
    beside the directory) receives the sealed truth.  ``sonar`` is the beam the
    pseudo-reality samples (e.g. more rays per cone than the diagnosis' nominal
    5).  ``noise_seed`` (None: ``seed``) keys the random draws (effects, tracker) apart
    from the start poses: the same seed with another noise seed is a second realisation
    of the same runs.  Returns the log paths.
    """
    ns = seed if noise_seed is None else noise_seed
    world = load_world(world) if isinstance(world, str) else world
    effects = fx.parse_spec(effects) if isinstance(effects, str) else tuple(effects)
    robot = RobotConfig() if time_limit_s is None else RobotConfig(time_limit_s=float(time_limit_s))
    sim = Simulator(world, cases=1, robot=robot, sonar=sonar, effects=effects, seed=ns)
    log_dir = Path(log_dir)
    if log_dir.exists() and any(log_dir.glob("*.jsonl")):
        raise UsageError(f"{log_dir} already holds run logs; record into an empty directory")
    if runs < 1:
        raise UsageError(f"--runs must be at least 1, got {runs}")
    poses = start_poses(world, first_run + runs, seed, robot.radius_m)
    rng = np.random.default_rng([int(ns), 0x7EAC])
    sources = ["odometry"] + (["tracker"] if tracker_sigma is not None else [])
    paths = []
    jobs = [(p, r) for p in range(len(programs)) for r in range(first_run, first_run + runs)]
    bar = tqdm(total=len(jobs), desc="record", unit="run", file=sys.stderr, disable=not progress)
    for p, r in jobs:
        tr = sim.trajectory(programs[p], case=1000 * p + r, start_pose=poses[r])
        header = runlog.make_header(programs[p], world.name, world.path, world.sha256, r, poses[r], robot,
                                    "sim", sources)
        path = log_dir / f"run-p{p:02d}-r{r:03d}.jsonl"
        k = len(tr.t)
        trk = None
        if tracker_sigma is not None:
            noise = rng.normal(size=(k, 3)) * np.array([tracker_sigma[0], tracker_sigma[0], tracker_sigma[1]])
            trk = tr.pose[:k] + noise
        with runlog.RunLogWriter(path, header) as log:
            for i in range(k):
                log.step(tr.t[i], tr.sonar[i], False, tr.cmd[i, 0], tr.cmd[i, 1],
                         odometry=tr.odometry[i], tracker=None if trk is None else trk[i])
            log.end(k * robot.control_period_s, tr.reason, tr.survival_s)
        paths.append(path)
        bar.update(1)
    bar.close()
    doc = {"effects": fx.format_spec(effects),
           "effect_list": [{"name": e.name, "in_library": e.in_library, **e.magnitudes()} for e in effects],
           "seed": int(seed), "noise_seed": int(ns), "tracker_sigma": None if tracker_sigma is None else list(tracker_sigma),
           "logs": [p.name for p in paths], **(truth_extra or {})}
    truth_path = Path(truth_path) if truth_path is not None else log_dir.with_name(log_dir.name + ".truth.json")
    if truth_path.resolve().parent == log_dir.resolve():
        raise UsageError("the truth file must not be inside the log directory")
    truth_mod.seal(doc, truth_path)
    return paths


def record_bridge(programs: Sequence[str], effects: Sequence[fx.Effect] | str, runs: int, log_dir: str | Path,
                  world: World | str = "corridor", seed: int = 0, tracker_sigma: tuple | None = None,
                  time_limit_s: float = 60.0, truth_path: str | Path | None = None,
                  truth_extra: dict | None = None, progress: bool = False) -> list[Path]:
    """Run logs written by the B21 bridge driving the emulated B21r, end to end.

    Each (program, run) is one fitness case: a fresh emulator (carrying
    ``effects``, as ``gprobot emulate --effects`` would) at :func:`start_poses`
    ``[r]``, paired with a :class:`gprobot.b21.bridge.Bridge` in lockstep on a
    virtual clock in this process (the path of ``gprobot run --port
    emulate://``), behind the same guards.  The bridge logs odometry only; with
    ``tracker_sigma`` the emulator's true pose at each period's sensing moment,
    plus Gaussian noise, is added as a tracker, as a motion-capture export would.
    """
    from ..b21.bridge import Bridge
    from ..b21.emulator import Emulator
    from ..interpreter import Controller
    world = load_world(world) if isinstance(world, str) else world
    effects = fx.parse_spec(effects) if isinstance(effects, str) else tuple(effects)
    robot = RobotConfig(time_limit_s=float(time_limit_s))
    log_dir = Path(log_dir)
    if log_dir.exists() and any(log_dir.glob("*.jsonl")):
        raise UsageError(f"{log_dir} already holds run logs; record into an empty directory")
    log_dir.mkdir(parents=True, exist_ok=True)
    poses = start_poses(world, runs, seed, robot.radius_m)
    rng = np.random.default_rng([int(seed), 0xB21])
    envd = {"name": world.name, "file": str(world.path), "sha256": world.sha256}
    jobs = [(p, r) for p in range(len(programs)) for r in range(runs)]
    paths = []
    for p, r in tqdm(jobs, desc="bridge", unit="run", file=sys.stderr, disable=not progress):
        emu = Emulator(world, start_pose=poses[r], robot=robot, effects=effects, seed=int(seed) * 1000 + 100 * p + r,
                       transport="lockstep")
        url = emu.start()
        path = log_dir / f"run-p{p:02d}-r{r:03d}.jsonl"
        truth_poses = []
        try:
            with Bridge(url, robot=robot, start_pose=emu.sim.pose) as br:
                br.run_case(Controller(programs[p], robot.turn_rate_rps), r, path, env=envd,
                            time_limit_s=time_limit_s, on_period=lambda k, t: truth_poses.append(emu.sim.pose.copy()))
        finally:
            emu.stop()
        if tracker_sigma is not None:
            _add_tracker(path, np.array(truth_poses), tracker_sigma, rng)
        paths.append(path)
    doc = {"effects": fx.format_spec(effects), "generator": "bridge",
           # the emulator's own sonar timing relative to the bridge's loop: a known property
           # of the base, not a hidden effect (fx.SonarLag, docs/gap.md)
           "timing_effects": [fx.SonarLag().spec()],
           "effect_list": [{"name": e.name, "in_library": e.in_library, **e.magnitudes()} for e in effects],
           "seed": int(seed), "tracker_sigma": None if tracker_sigma is None else list(tracker_sigma),
           "logs": [q.name for q in paths], **(truth_extra or {})}
    truth_path = Path(truth_path) if truth_path is not None else log_dir.with_name(log_dir.name + ".truth.json")
    truth_mod.seal(doc, truth_path)
    return paths


def _add_tracker(path: Path, poses: np.ndarray, sigma: tuple, rng: np.random.Generator) -> None:
    """Rewrite a bridge log with a tracker pose on every step (the true pose plus noise)."""
    import json
    lines = path.read_text().splitlines()
    head = json.loads(lines[0])
    head["pose_sources"] = list(head.get("pose_sources", ["odometry"])) + ["tracker"]
    out = [json.dumps(head)]
    k = 0
    for line in lines[1:]:
        d = json.loads(line)
        if "sonar" in d and "cmd_turn" in d and k < len(poses):
            q = poses[k] + rng.normal(size=3) * np.array([sigma[0], sigma[0], sigma[1]])
            d["tracker"] = [round(float(v), 6) for v in q]
            k += 1
        out.append(json.dumps(d))
    path.write_text("\n".join(out) + "\n")
