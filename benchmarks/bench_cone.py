"""Exact cone sonar (gprobot/sim/cone.py) vs the nominal 5-ray fan: cost and readings.

    python benchmarks/bench_cone.py [--poses 20000] [--repeats 5]

At random free poses (at least the robot radius from every wall), one thread, CPU time of
the thread: the 24 readings of one pose by ``kernel.sense`` (nominal, 5 rays per sonar
through the grid) and by ``cone.cone_sense`` (brute force over all segments).  Also how the
readings differ (the cone can only be shorter) and a check against a 1001-ray fan.  Not a test.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numba
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_raycast import random_poses  # noqa: E402
from gprobot.config import RobotConfig, SonarConfig, sonar_bearings_rad  # noqa: E402
from gprobot.sim import cone, kernel  # noqa: E402
from gprobot.sim.simulator import robot_params  # noqa: E402
from gprobot.sim.world import load_world  # noqa: E402
from machine import cpu_name  # noqa: E402


@numba.njit(nogil=True)
def fan_all(world, poses, rays, rp, fx, out):
    readings = np.empty(24)
    scratch = np.empty(24)
    for p in range(poses.shape[0]):
        kernel.sense(world, poses[p, 0], poses[p, 1], poses[p, 2], rays, rp, fx, 0, 0, 0, readings, scratch)
        out[p, :] = readings


@numba.njit(nogil=True)
def cone_all(world, poses, bearings, rp, half, out):
    readings = np.empty(24)
    for p in range(poses.shape[0]):
        cone.cone_sense(world, poses[p, 0], poses[p, 1], poses[p, 2], bearings, rp, half, readings)
        out[p, :] = readings


def timed(fn, *args, repeats):
    ts = []
    for _ in range(repeats):
        t = time.thread_time()
        fn(*args)
        ts.append(time.thread_time() - t)
    return statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--poses", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    numba.set_num_threads(1)
    print(f"machine: {cpu_name()}")
    rng = np.random.default_rng(0)
    bearings = sonar_bearings_rad()
    fx = np.asarray(kernel.fx_.NOMINAL).copy()
    half = SonarConfig().half_angle_rad
    print("env       segments  fan us/pose  cone us/pose  cone/fan  mean fan-cone m  share shorter  "
          "max |cone - 1001-ray fan| m")
    for env in ("corridor", "large"):
        w = load_world(env)
        poses = random_poses(w.free_space, args.poses, rng, RobotConfig().radius_m)
        rp5 = robot_params(RobotConfig(), SonarConfig())
        rays5 = kernel.ray_table(bearings, rp5, fx)
        a = np.empty((len(poses), 24))
        b = np.empty((len(poses), 24))
        fan_all(w.arrays, poses[:10], rays5, rp5, fx, a[:10])
        cone_all(w.arrays, poses[:10], bearings, rp5, half, b[:10])
        tf = timed(fan_all, w.arrays, poses, rays5, rp5, fx, a, repeats=args.repeats)
        tc = timed(cone_all, w.arrays, poses, bearings, rp5, half, b, repeats=args.repeats)
        rp_dense = robot_params(RobotConfig(), SonarConfig(rays=1001))
        rays_d = kernel.ray_table(bearings, rp_dense, fx)
        d = np.empty((500, 24))
        fan_all(w.arrays, poses[:500], rays_d, rp_dense, fx, d)
        assert np.all(b <= a + 1e-9), "the cone read longer than the fan"
        print(f"{env:9s} {w.n_segments:8d}  {tf / len(poses) * 1e6:11.2f}  {tc / len(poses) * 1e6:12.2f}  "
              f"{tc / tf:8.2f}  {np.mean(a - b):15.4f}  {np.mean(a - b > 1e-9):13.3f}  "
              f"{np.max(np.abs(d - b[:500])):.2e}")


if __name__ == "__main__":
    main()
