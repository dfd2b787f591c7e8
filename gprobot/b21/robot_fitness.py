"""Evolution on the robot: a fitness function for :func:`gprobot.evolve.run` that drives a B21r.

``make_robot_fitness(port_url, out_dir, cases, env_name, ...)`` returns
``fitness(population, generation) -> FitnessResult``.  Every individual's
cases are driven on the robot (or the emulator) with :class:`Bridge`, each
with its run log (``out_dir/robot_logs/gGGG/iIII_cC.jsonl``), with the
paper's reposition between cases (3.3).

Pausing loses nothing (paper 4.3: evolution halted to exchange batteries,
also in the middle of a generation): every finished evaluation is appended,
flushed and fsync'ed to ``out_dir/robot_journal.jsonl`` as one line keyed by
(generation, individual, program, case).  When the engine re-evaluates a
generation after a resume, journaled evaluations are taken from the journal,
never driven again.  A journal line whose program differs from the
population's is an error (the journal belongs to another run).  A log file
left by an evaluation that did not finish is kept under a new name
(``.unfinished-N``), never overwritten.

Only evaluations the robot finished count (``bridge.counts_as_evaluation``:
time limit, sonar or bumper abort, or a controller fault).  A stop for a
lost link, stale data or an operator stop is not an evaluation: the function
raises :class:`gprobot.errors.SafetyStop` (exit 3), the engine stops, and
``gprobot evolve --resume`` continues with that very case.

Against an emulated base (``emulate://ENV?...``, :mod:`gprobot.b21.lockstep`)
each evaluation gets its own emulator on a virtual clock, set up from the
evaluation's key alone: the robot placed at the environment's start pose of
the case (as an operator would), the physics seeded by (seed, generation,
individual, case), then the paper's reposition and the case, in lockstep.
Random faults (``random_faults=RATE`` per robot hour) are drawn per attempt
(the number of ``.unfinished-N`` logs of that evaluation), start at a random
control period of the case, and are kinds that stop a case without counting
(stale data, a lost link, a bad clock); an attempt in which a random fault
started never counts, whatever ended it (it is driven again after the
resume).  So a run with faults, stops and resumes gives exactly the result of
a run with none, on any machine, under any load.

Fitness per case: ``gprobot.fitness.case_fitness`` (spec: D = t/T,
R_s = |r_s| / (w t), ``1 - D(1 - sqrt(R_s))``).
"""
from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Callable

import numpy as np

from .. import config
from ..errors import SafetyStop, UsageError
from ..interpreter import Controller
from . import lockstep
from .bridge import Bridge
from .guards import Clock, GuardThresholds

JOURNAL = "robot_journal.jsonl"
MAX_EMULATED_ATTEMPTS = 20      # an emulated evaluation is deterministic: a stop that repeats is not a fault


class Journal:
    """Append-only record of finished evaluations: ``(generation, individual, case) -> entry``."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.entries: dict[tuple[int, int, int], dict] = {}
        if self.path.exists():
            lines = self.path.read_text(encoding="utf-8").split("\n")
            for n, line in enumerate(lines, 1):
                if not line.strip():
                    continue
                try:
                    e = json.loads(line)
                    key = (int(e["generation"]), int(e["individual"]), int(e["case"]))
                except (ValueError, KeyError, TypeError):
                    if n == len(lines) or (n == len(lines) - 1 and lines[-1] == ""):
                        continue          # a line cut by a kill: that evaluation did not finish
                    raise UsageError(f"{self.path}:{n}: not a journal line") from None
                self.entries[key] = e

    def get(self, generation: int, individual: int, case: int, sexpr: str) -> dict | None:
        e = self.entries.get((generation, individual, case))
        if e is not None and e["sexpr"] != sexpr:
            raise UsageError(f"{self.path}: generation {generation} individual {individual} was "
                             f"{e['sexpr'][:60]!r}, not {sexpr[:60]!r}: this journal belongs to another run")
        return e

    def add(self, entry: dict) -> None:
        key = (int(entry["generation"]), int(entry["individual"]), int(entry["case"]))
        data = self.path.read_bytes() if self.path.exists() else b""
        with open(self.path, "a", encoding="utf-8") as f:
            if data and not data.endswith(b"\n"):
                f.write("\n")                 # end a line cut by an earlier kill
            f.write(json.dumps(entry) + "\n")
            f.flush()
            os.fsync(f.fileno())
        self.entries[key] = entry


def make_robot_fitness(port_url: str, out_dir, cases: int = 2, env_name: str = "corridor",
                       fitness: str = "sqrt", robot: config.RobotConfig = config.RobotConfig(),
                       thresholds: GuardThresholds = GuardThresholds(), time_scale: float = 1.0,
                       start_pose=None, reposition: bool = True, time_limit_s: float | None = None,
                       progress: Callable[[str], None] | None = None):
    """The robot fitness seam for ``gprobot evolve --robot URL``; see the module docstring.

    The bridge connects on the first evaluation that is not in the journal and
    stays connected; ``fitness.close()`` disconnects (also done at exit).
    """
    from ..fitness import FitnessResult, case_fitness
    from ..sim.world import load_world

    world = load_world(env_name)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    journal = Journal(out_dir / JOURNAL)
    envd = {"name": world.name, "file": str(world.path), "sha256": world.sha256}
    pose = list(world.start_poses[0]) if start_pose is None else list(start_pose)
    limit = robot.time_limit_s if time_limit_s is None else float(time_limit_s)
    case_robot = config.RobotConfig(**{**config.to_dict(robot), "time_limit_s": limit})
    state: dict = {"bridge": None}
    emulated = port_url.startswith(lockstep.EMULATE)
    spec = lockstep.parse_emulate_url(port_url) if emulated else None
    n_poses = len(world.start_poses)

    def bridge() -> Bridge:
        if state["bridge"] is None:
            state["bridge"] = Bridge(port_url, robot=robot, thresholds=thresholds, start_pose=pose,
                                     clock=None if port_url.startswith(lockstep.SCHEME) else Clock(time_scale))
        return state["bridge"]

    def log_path(g: int, i: int, c: int) -> tuple[Path, int]:
        """The log of (g, i, c) and the attempt number (how many unfinished logs it has)."""
        p = out_dir / "robot_logs" / f"g{g:03d}" / f"i{i:03d}_c{c}.jsonl"
        if p.exists():                              # left by an evaluation that did not finish
            k = 1
            while p.with_suffix(f".unfinished-{k}").exists():
                k += 1
            p.rename(p.with_suffix(f".unfinished-{k}"))
        k = 0
        while p.with_suffix(f".unfinished-{k + 1}").exists():
            k += 1
        return p, k

    def emulated_case(sexpr: str, g: int, i: int, c: int, path: Path, attempt: int):
        """One evaluation on its own emulator, set up from (seed, g, i, c) alone; faults per attempt."""
        from .emulator import Emulator
        from .faults import random_stopping_fault
        key = [int(spec.seed), int(g), int(i), int(c)]
        pose = world.start_poses[c % n_poses]
        faults = list(spec.faults)
        random_fault, at_k = None, -1
        if spec.random_faults_per_hour > 0:
            fr = np.random.default_rng(key + [int(attempt), 0xFA17])
            if fr.random() < -np.expm1(-spec.random_faults_per_hour * limit / 3600.0):
                random_fault = random_stopping_fault(fr, 1.0)
                at_k = int(fr.integers(0, max(1, int(limit / robot.control_period_s))))
        unit = spec.clock_unit_s
        emu = Emulator(world, start_pose=pose, robot=robot, effects=spec.effects or (),
                       seed=int(np.random.default_rng(key).integers(2 ** 31)), transport="lockstep",
                       faults=faults, thresholds=thresholds, clock_unit_s=unit, clock_speed=spec.clock_speed,
                       sonar_jitter_raw=1)   # else driving along a wall can repeat all 24 readings exactly
        url = emu.start()
        try:
            with Bridge(url, robot=robot, thresholds=thresholds, start_pose=pose) as b:
                if reposition:
                    b.reposition()
                injected = []

                def on_period(k, t):
                    if k == at_k and not injected:
                        injected.append(emu.inject(random_fault))
                r = b.run_case(Controller(sexpr, robot.turn_rate_rps), c, path, envd, limit, on_period=on_period)
            emulated_case.robot_s = emu.clock.now()    # robot time of this session (bring-up included)
            if injected and r.counts:            # a fault started in this attempt: it never counts
                note = f"a random {random_fault.kind} fault started in this attempt: driven again"
                r = dataclasses.replace(r, counts=False, detail=f"{r.detail}; {note}" if r.detail else note)
            return r
        finally:
            emu.stop()

    def fitness_fn(population, generation: int):
        n = len(population)
        raw = np.zeros(n)
        surv = np.zeros(n)
        success = np.zeros(n)
        for i in range(n):
            sexpr = population.sexpr(i)
            per_raw, per_surv = [], []
            for c in range(cases):
                e = journal.get(generation, i, c, sexpr)
                if e is None:
                    path, attempt = log_path(generation, i, c)
                    if emulated and attempt >= MAX_EMULATED_ATTEMPTS:
                        raise UsageError(f"generation {generation} individual {i} case {c} stopped {attempt} times "
                                         "on the emulated base, where an evaluation is deterministic: its stop "
                                         f"is no random fault (see {path.with_suffix('.unfinished-1')})")
                    if emulated:
                        r = emulated_case(sexpr, generation, i, c, path, attempt)
                    else:
                        b = bridge()
                        try:
                            r = b.run_case(Controller(sexpr, robot.turn_rate_rps), c, path, envd, limit)
                        except BaseException:
                            close()           # Ctrl-C or a bug mid-case: stop + brake now, not at exit
                            raise
                    if not r.counts:
                        close()
                        raise SafetyStop(f"robot evaluation of generation {generation} individual {i} case {c} "
                                         f"stopped: {r.reason} ({r.detail}); fix it, then resume",
                                         hint="gprobot evolve --resume DIR repeats no finished evaluation",
                                         reason=r.cause)
                    e = {"generation": generation, "individual": i, "case": c, "sexpr": sexpr,
                         "survival_s": r.survival_s, "rotation_sum_rad": r.rotation_sum_rad,
                         "reason": r.reason, "attempt": attempt,
                         **({"robot_time_s": round(emulated_case.robot_s, 3)} if emulated else {}),
                         "raw": case_fitness(r.survival_s, r.rotation_sum_rad, fitness, case_robot),
                         "log": str(r.log_path.relative_to(out_dir)) if r.log_path else None}
                    journal.add(e)
                    if progress is not None:
                        progress(f"g{generation} i{i} c{c}: {r.reason} after {r.survival_s:.1f} s")
                    if reposition and not emulated:
                        b.reposition()
                per_raw.append(float(e["raw"]))
                per_surv.append(float(e["survival_s"]))
            raw[i] = float(np.mean(per_raw))
            surv[i] = float(np.mean(per_surv))
            success[i] = float(all(s >= limit - 1e-6 for s in per_surv))
        return FitnessResult(raw, {"survival_s": surv, "success": success})

    def close() -> None:
        if state["bridge"] is not None:
            state["bridge"].close()
            state["bridge"] = None

    fitness_fn.close = close
    fitness_fn.journal = journal
    return fitness_fn
