"""The simulator's Python API: validate at the edge, then one compiled call.

:class:`Simulator` evaluates whole populations over the fitness cases of an
environment (the GP engine's batch-fitness seam) and records trajectories of
single cases on demand (for plots and, as run logs, for the gap diagnosis).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numba
import numpy as np

from .. import tree
from ..config import RobotConfig, SonarConfig, sonar_bearings_rad
from ..interpreter import Program
from . import effects as effects_mod
from . import kernel, learned
from . import memo as memo_mod
from ..fitness import FitnessResult, case_raw_fitness, fitness_code
from .world import World, load_world


def robot_params(robot: RobotConfig, sonar: SonarConfig) -> np.ndarray:
    """The robot parameter vector of the kernels (layout ``kernel.RP_*``)."""
    rp = np.zeros(kernel.N_RP)
    rp[kernel.RP_RADIUS] = robot.radius_m
    rp[kernel.RP_SPEED] = robot.speed_mps
    rp[kernel.RP_TURN_RATE] = robot.turn_rate_rps
    rp[kernel.RP_DT] = robot.control_period_s
    rp[kernel.RP_T_LIMIT] = robot.time_limit_s
    rp[kernel.RP_ABORT] = robot.abort_range_m
    rp[kernel.RP_MAX_TR] = robot.sonar_max_m
    rp[kernel.RP_OFFSET] = robot.sonar_offset_m
    rp[kernel.RP_N_RAYS] = sonar.rays
    rp[kernel.RP_HALF] = sonar.half_angle_rad
    rp[kernel.RP_STEPS] = robot.steps_per_case
    return rp


@dataclass(frozen=True)
class CaseResults:
    """Per individual x per case outcomes of a batch evaluation."""

    survival_s: np.ndarray      # (n, C)
    rotation_sum_rad: np.ndarray
    reason: np.ndarray          # (n, C) int8: kernel.REASON_*
    raw_case: np.ndarray        # (n, C)
    time_limit_s: float
    turn_rate_rps: float        # the robot's turn rate w, for R_s

    @property
    def raw(self) -> np.ndarray:
        return self.raw_case.mean(axis=1)

    @property
    def success(self) -> np.ndarray:
        """Survived the full time in every case (spec)."""
        return np.all(self.reason == kernel.REASON_TIME, axis=1)

    @property
    def unbalanced_turning(self) -> np.ndarray:
        t = np.where(self.survival_s > 0, self.survival_s, np.inf)
        return np.minimum(np.abs(self.rotation_sum_rad) / (self.turn_rate_rps * t), 1.0)


@dataclass(frozen=True)
class Trajectory:
    """One recorded fitness case."""

    t: np.ndarray            # (k,) times at which the controller ran
    pose: np.ndarray         # (k + 1, 3) true pose; the last row is where it stopped
    odometry: np.ndarray     # (k + 1, 3)
    sonar: np.ndarray        # (k, 24) readings the controller saw
    cmd: np.ndarray          # (k, 2) turn (rad/s), speed (m/s) commanded
    survival_s: float
    rotation_sum_rad: float
    reason: str
    raw: float
    start_pose: np.ndarray = field(repr=False)


class Simulator:
    """Population x fitness-case evaluation in one environment.

    ``cases`` is the number of fitness cases (the first start poses of the
    environment) or an explicit (C, 3) array of start poses.  ``seed`` keys
    the random effects (noise, crosstalk); the nominal simulator is
    deterministic.  ``threads`` (None = numba's default) never changes results.
    ``memo`` (default on) evaluates batches through the behavioural memo
    (``memo.py``: each distinct state of a case is simulated once, kept across
    calls; bit-identical to ``memo=False``), whose tables use at most ``memo_mb``
    megabytes.
    """

    def __init__(self, world: World | str = "corridor", cases: int | np.ndarray = 3,
                 robot: RobotConfig = RobotConfig(), sonar: SonarConfig = SonarConfig(),
                 effects: Sequence[effects_mod.Effect] | str = (), fitness: str = "sqrt",
                 seed: int = 0, threads: int | None = None, memo: bool = True, memo_mb: float = 256.0):
        self.world = load_world(world) if isinstance(world, str) else world
        if isinstance(cases, (int, np.integer)):
            k = len(self.world.start_poses)
            if not 1 <= int(cases) <= k:
                raise ValueError(f"environment {self.world.name!r} lists {k} start poses; "
                                 f"cannot run {int(cases)} fitness cases")
            starts = self.world.start_poses[:int(cases)]
        else:
            starts = np.asarray(cases, dtype=np.float64)
            if starts.ndim != 2 or starts.shape[1] != 3 or len(starts) == 0:
                raise ValueError(f"start poses must be an array of shape (C, 3), got {starts.shape}")
        self.starts = np.ascontiguousarray(starts, dtype=np.float64)
        self.robot = robot
        self.sonar = sonar
        self.effects = effects_mod.parse_spec(effects) if isinstance(effects, str) else tuple(effects)
        self.fx = effects_mod.pack(self.effects)
        self.fitness = fitness
        self.kind = fitness_code(fitness)
        if not (isinstance(seed, (int, np.integer)) and seed >= 0):
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self.seed = int(seed)
        self.threads = threads
        self.rp = robot_params(robot, sonar)
        self.bearings = sonar_bearings_rad()
        self.memo = bool(memo)
        if not memo_mb > 0:
            raise ValueError(f"memo_mb must be positive, got {memo_mb!r}")
        self.memo_mb = float(memo_mb)
        self._memo_table = None

    def __getstate__(self):
        # a pickled simulator (sent to a worker) travels without its memo: a cold memo
        # only re-simulates, so results are the same
        state = self.__dict__.copy()
        state["_memo_table"] = None
        return state

    def memo_table(self) -> memo_mod.MemoTable:
        """The memo tables of this simulator's cases (created on first use)."""
        if self._memo_table is None:
            aux = memo_mod.aux_width(self.fx, self.rp, len(self.bearings))
            per_case = int(self.memo_mb * 1e6 / (memo_mod.MemoTable.bytes_per_node(aux) * self.n_cases))
            self._memo_table = memo_mod.MemoTable(self.n_cases, aux, max(per_case, self.robot.steps_per_case + 2))
        return self._memo_table

    @property
    def n_cases(self) -> int:
        return len(self.starts)

    def evaluate_cases(self, population: tree.Population) -> CaseResults:
        n, c = len(population), self.n_cases
        survival = np.zeros((n, c))
        rotation = np.zeros((n, c))
        reason = np.zeros((n, c), dtype=np.int8)
        raw = np.zeros((n, c))
        if n:
            old = numba.get_num_threads()
            if self.threads is not None:
                numba.set_num_threads(max(1, min(int(self.threads), numba.config.NUMBA_NUM_THREADS)))
            try:
                if self.memo and not learned.on(self.fx):    # learned effect: plain kernel (docs/learned.md)
                    self.memo_table().evaluate(population, self.world.arrays, self.starts, self.rp,
                                               self.bearings, self.fx, self.seed, self.kind,
                                               survival, rotation, reason, raw)
                else:
                    kernel.run_population(population.codes, population.spans, population.offsets,
                                          self.world.arrays, self.starts, self.rp, self.bearings, self.fx,
                                          self.seed, self.kind, survival, rotation, reason, raw)
            finally:
                numba.set_num_threads(old)
        return CaseResults(survival, rotation, reason, raw, self.robot.time_limit_s, self.robot.turn_rate_rps)

    #: results kept for programs seen before (a run re-evaluates its reproduced individuals)
    CACHE_SIZE = 200_000

    def __call__(self, population: tree.Population, generation: int = 0):
        """The GP engine's batch-fitness seam: raw fitness plus per-individual extras.

        A program's outcome is a pure function of the program and this
        simulator's settings (noise is keyed by seed, case, step and sonar, not by
        generation or individual), so outcomes are cached by program: individuals
        copied by reproduction are not simulated again.
        """
        cache = self.__dict__.setdefault("_cache", {})
        keys = [population.program(i).tobytes() for i in range(len(population))]
        todo = sorted({k: i for i, k in reversed(list(enumerate(keys))) if k not in cache}.values())
        if todo:
            res = self.evaluate_cases(population.subset(todo))
            surv, succ, rs = res.survival_s.mean(axis=1), res.success, res.unbalanced_turning.mean(axis=1)
            if len(cache) + len(todo) > self.CACHE_SIZE:
                cache.clear()
            for j, i in enumerate(todo):
                cache[keys[i]] = (res.raw[j], surv[j], succ[j], rs[j])
        rows = np.array([cache[k] for k in keys], dtype=np.float64).reshape(len(keys), 4)
        return FitnessResult(raw=rows[:, 0].copy(), extras={
            "survival_s": rows[:, 1].copy(),
            "success": rows[:, 2].astype(bool),
            "unbalanced_turning": rows[:, 3].copy(),
        })

    def trajectory(self, program: Program | str, case: int = 0,
                   start_pose: np.ndarray | None = None) -> Trajectory:
        """Record one case of one program: path, readings and commands."""
        prog = Program.parse(program) if isinstance(program, str) else program
        pose0 = self.starts[case] if start_pose is None else np.asarray(start_pose, dtype=np.float64)
        n = self.robot.steps_per_case
        rec_t = np.zeros(n)
        rec_pose = np.zeros((n + 1, 3))
        rec_odo = np.zeros((n + 1, 3))
        rec_sonar = np.zeros((n, len(self.bearings)))
        rec_cmd = np.zeros((n, 2))
        s, r, why, k = kernel.run_case(prog.codes, prog.spans, 0, len(prog.codes), self.world.arrays,
                                       np.ascontiguousarray(pose0), self.rp, self.bearings, self.fx,
                                       self.seed, case, rec_t, rec_pose, rec_odo, rec_sonar, rec_cmd)
        raw = case_raw_fitness(s, r, self.kind, self.robot.time_limit_s, self.robot.turn_rate_rps)
        return Trajectory(rec_t[:k].copy(), rec_pose[:k + 1].copy(), rec_odo[:k + 1].copy(),
                          rec_sonar[:k].copy(), rec_cmd[:k].copy(), float(s), float(r),
                          kernel.REASONS[why], float(raw), pose0.copy())

    def trajectories(self, program: Program | str) -> list[Trajectory]:
        return [self.trajectory(program, c) for c in range(self.n_cases)]
