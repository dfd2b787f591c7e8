"""Ray-casting throughput: rays per second on one core, grid walk vs brute force.

Workload: the simulator's sonar fan, 24 sonars x 5 rays over +-15 deg (120 rays per robot step),
cast from the robot's centre with the spec's maximum 5.267 m, at random free poses (at least the
robot radius from every wall).  Single thread; each figure is the median of --repeats runs,
timed with the thread's CPU time (``time.thread_time``) so that other jobs on a shared machine
do not count against it.

    python benchmarks/bench_raycast.py [--poses 20000] [--repeats 7] [--sweep]

Also a scaling check: the ``large`` env with 0..400 random 0.1-0.3 m boxes added (4 walls each),
showing that the grid's cost stays nearly flat while brute force grows with the segment count.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numba
import numpy as np
import shapely
from shapely.geometry import box

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout

from gprobot.sim import raycast as rc  # noqa: E402
from gprobot.sim.world import load_world, make_arrays  # noqa: E402
from machine import cpu_name  # noqa: E402  (benchmarks/machine.py)

RADIUS_M = 0.267
MAX_T_M = 5.0 + RADIUS_M


def _make_fan(cast):
    """A kernel casting every ray of every pose with ``cast``; returns the sum of the ranges.

    One cos/sin per pose; each ray's direction is the pose heading rotated by the ray's
    precomputed offset, as a sonar kernel does it.  Not cached on disk: numba's cache does not
    notice when a called function (the caster) changes, and a benchmark must not time stale code.
    """
    @numba.njit(nogil=True)
    def fan(arr, poses, ray_cos, ray_sin, max_t):
        total = 0.0
        for p in range(poses.shape[0]):
            x = poses[p, 0]
            y = poses[p, 1]
            c = math.cos(poses[p, 2])
            s = math.sin(poses[p, 2])
            for j in range(ray_cos.shape[0]):
                dx = c * ray_cos[j] - s * ray_sin[j]
                dy = s * ray_cos[j] + c * ray_sin[j]
                t, k = cast(arr, x, y, dx, dy, max_t)
                total += t
        return total
    return fan


_FAN_GRID = _make_fan(rc.cast_ray)
_FAN_BRUTE = _make_fan(rc.cast_ray_brute)


def fan_angles() -> np.ndarray:
    bearings = np.deg2rad(172.5 - 15.0 * np.arange(24))
    offsets = np.deg2rad(np.linspace(-15.0, 15.0, 5))
    return (bearings[:, None] + offsets[None, :]).ravel().astype(np.float64)


def random_poses(free, n: int, rng, clearance=RADIUS_M) -> np.ndarray:
    inner = free.buffer(-clearance)
    x0, y0, x1, y1 = inner.bounds
    out = []
    shapely.prepare(inner)
    while len(out) < n:
        xs = rng.uniform(x0, x1, 4 * n)
        ys = rng.uniform(y0, y1, 4 * n)
        ok = shapely.contains_xy(inner, xs, ys)
        out.extend(zip(xs[ok], ys[ok]))
    out = np.array(out[:n])
    return np.column_stack([out, rng.uniform(-math.pi, math.pi, n)])


def rays_per_s(arr, poses, angles, brute: bool, repeats: int) -> float:
    rcos, rsin = np.cos(angles), np.sin(angles)
    fan = _FAN_BRUTE if brute else _FAN_GRID
    fan(arr, poses[:2], rcos, rsin, MAX_T_M)            # compile / warm
    times = []
    for _ in range(repeats):
        t0 = time.thread_time()
        fan(arr, poses, rcos, rsin, MAX_T_M)
        times.append(time.thread_time() - t0)
    return poses.shape[0] * angles.shape[0] / float(np.median(times))


def walk_per_ray(arr, poses, angles) -> tuple[float, float]:
    """Mean cells visited and segments tested per ray (raycast.walk_counts)."""
    th = (poses[:, 2][:, None] + angles[None, :]).ravel()
    ox = np.repeat(poses[:, 0], angles.size)
    oy = np.repeat(poses[:, 1], angles.size)
    c = np.zeros(2, dtype=np.int64)
    rc.walk_counts(arr, ox, oy, np.cos(th), np.sin(th), MAX_T_M, c)
    return c[0] / ox.size, c[1] / ox.size


def with_boxes(world, n_boxes: int, rng):
    """The world's walls plus n random small boxes inside its free space -> (arrays, free)."""
    free = world.free_space
    boxes = []
    x0, y0, x1, y1 = free.bounds
    while len(boxes) < n_boxes:
        cx, cy = rng.uniform(x0, x1), rng.uniform(y0, y1)
        h = rng.uniform(0.05, 0.15)
        b = box(cx - h, cy - h, cx + h, cy + h)
        if free.buffer(-0.05).contains(b):
            boxes.append(b)
    segs = [world.segments]
    for b in boxes:
        c = np.asarray(b.exterior.coords)
        segs.append(np.hstack([c[:-1], c[1:]]))
    allsegs = np.vstack(segs)
    freeb = free.difference(shapely.unary_union(boxes)) if boxes else free
    return make_arrays(allsegs, bounds=free.bounds, free=freeb), freeb, len(allsegs)


SWEEP_CELLS_M = (0.25, 0.35, 0.5, 0.75, 1.0, 1.5)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--sweep", action="store_true",
                    help="also time the grid at fixed cell sizes (checks the automatic choice)")
    args = ap.parse_args()
    numba.set_num_threads(1)
    rng = np.random.default_rng(args.seed)
    angles = fan_angles()
    print(f"machine: {cpu_name()}; numba {numba.__version__}; {args.poses} poses x "
          f"{angles.size} rays, median of {args.repeats}, per thread-CPU-second")
    cases = []
    for name in ("corridor", "large"):
        w = load_world(name)
        cases.append((name, w.arrays, w.free_space, w.n_segments))
    w = load_world("large")
    for n_boxes in (25, 100, 400):
        arr, freeb, nseg = with_boxes(w, n_boxes, np.random.default_rng(args.seed + n_boxes))
        cases.append((f"large+{n_boxes} boxes", arr, freeb, nseg))
    print(f"{'env':<20}{'segments':>9}{'cell m':>8}{'cells/ray':>10}{'tests/ray':>10}"
          f"{'grid Mrays/s':>14}{'brute Mrays/s':>15}")
    sweeps = []
    for name, arr, free, nseg in cases:
        poses = random_poses(free, args.poses, rng)
        g = rays_per_s(arr, poses, angles, False, args.repeats)
        b = rays_per_s(arr, poses, angles, True, args.repeats if nseg < 200 else max(1, args.repeats // 3))
        cells, tests = walk_per_ray(arr, poses, angles)
        print(f"{name:<20}{nseg:>9}{arr.cell_m:>8.3f}{cells:>10.2f}{tests:>10.2f}"
              f"{g / 1e6:>14.1f}{b / 1e6:>15.2f}", flush=True)
        if args.sweep:
            row = []
            for cell in SWEEP_CELLS_M:
                a2 = make_arrays(arr.segments, bounds=free.bounds, cell_m=cell)
                row.append(rays_per_s(a2, poses, angles, False, args.repeats) / 1e6)
            sweeps.append((name, row))
    if sweeps:
        print("grid Mrays/s at fixed cell sizes: " + "  ".join(f"{c:>5}" for c in SWEEP_CELLS_M))
        for name, row in sweeps:
            print(f"  {name:<31}" + "  ".join(f"{v:>5.1f}" for v in row))


if __name__ == "__main__":
    main()
