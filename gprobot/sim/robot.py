"""One simulated B21, stepped from Python (a small Gymnasium-like surface).

The B21 emulator and the plots drive a robot one period at a time; this class
calls the very same compiled pieces as the batched kernel (``kernel.sense``,
``kernel.actuate``, ``kernel.move``), so a robot stepped here moves exactly as
one evaluated in a population.  It holds no controller: whoever drives it
runs the interpreter and passes the command in.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from ..config import RobotConfig, SonarConfig, sonar_bearings_rad
from . import effects as effects_mod
from . import kernel, learned, pieces
from .simulator import robot_params
from .world import World, load_world


class SimRobot:
    """A simulated B21 in a world, with optional unmodelled effects.

    Steps are fixed-length control periods of ``robot.control_period_s``
    (effects with memory, such as latency and ring timing, count periods);
    :meth:`step` accepts a ``dt_s`` equal to that period only.
    """

    def __init__(self, world: World | str, robot: RobotConfig = RobotConfig(),
                 sonar: SonarConfig = SonarConfig(),
                 effects: Sequence[effects_mod.Effect] | str = (), seed: int = 0, case_key: int = 0):
        self.world = load_world(world) if isinstance(world, str) else world
        self.robot = robot
        self.effects = effects_mod.parse_spec(effects) if isinstance(effects, str) else tuple(effects)
        self.fx = effects_mod.pack(self.effects)
        self.rp = robot_params(robot, sonar)
        self.bearings = sonar_bearings_rad()
        self.seed = int(seed)
        self.case_key = int(case_key)
        self.reset(self.world.start_poses[0])

    def reset(self, pose) -> None:
        self._pose = np.array(pose, dtype=np.float64).reshape(3).copy()
        self._prev = self._pose.copy()   # the previous period's pose (ring timing senses between)
        self._odo = self._pose.copy()
        self._rays = kernel.ray_table(self.bearings, self.rp, self.fx)
        self._readings = np.empty(len(self.bearings))
        self._scratch = kernel.sense_scratch(len(self.bearings))
        self._queue = np.zeros((pieces.latency_steps(self.fx, self.robot.control_period_s) + 1, 2))
        self._act = np.zeros(2)
        self._act[1] = kernel.initial_velocity(self.rp, self.fx)
        self._step = 0
        self._sensed_at = -1
        self._history = np.zeros(2)    # the learned motion's command history
        self.rotation_sum_rad = 0.0

    @property
    def t(self) -> float:
        return self._step * self.robot.control_period_s

    @property
    def pose(self) -> np.ndarray:
        return self._pose.copy()

    @property
    def odometry(self) -> np.ndarray:
        return self._odo.copy()

    def sonar(self) -> np.ndarray:
        """The 24 readings (m, from the centre by default) at the current period."""
        if self._sensed_at != self._step:
            x, y, th = self._pose
            kernel.sense(self.world.arrays, x, y, th, self._rays, self.rp, self.fx, self.seed,
                         self.case_key, self._step, self._readings, self._scratch, self._prev)
            self._sensed_at = self._step
        return self._readings.copy()

    def contact(self) -> bool:
        """The robot's disc touches a wall (the bumper event)."""
        return bool(kernel.in_contact(self.world.arrays, self._pose[0], self._pose[1], self.robot.radius_m))

    def step(self, turn_rps: float, speed_mps: float, dt_s: float | None = None) -> None:
        """Execute one control period of the command (turn, speed)."""
        dt = self.robot.control_period_s
        if dt_s is not None and abs(dt_s - dt) > 1e-9:
            raise ValueError(f"SimRobot steps are control periods of {dt} s, got dt_s={dt_s}")
        if self._sensed_at != self._step:
            self.sonar()       # ring timing needs every period sensed, in order
        kernel.actuate(float(turn_rps), float(speed_mps), self._step, self.rp, self.fx, self._queue, self._act)
        w, v = self._act
        self._prev[:] = self._pose
        kernel.move(self._pose, w, v, dt)
        if learned.motion_on(self.fx):
            learned.move(self.fx, self._pose, w * dt, float(turn_rps), self._step, self._history)
        odo_w, odo_v = pieces.odometry_scales(self.fx)
        kernel.move(self._odo, w * odo_w, v * odo_v, dt)
        self.rotation_sum_rad += w * dt
        self._step += 1
