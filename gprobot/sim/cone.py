"""An exact cone sonar: the nearest wall point inside each sonar's cone (measured option).

The nominal simulator samples each sonar's cone with a fan of rays (``kernel.sense``:
5 rays over +-15 deg) and reads the nearest hit.  The exact reading of the same model is
the nearest wall point inside the cone: that point is always visible (anything hiding it
would lie in the cone and be nearer), so no ray needs casting.  Per wall segment: clip it
to the cone's two half-planes through the apex (one linear inequality each in the segment
parameter), then take the distance from the apex to the clipped piece.  The fan can only
read longer (it sees a subset of the cone), so cone <= fan, with equality when a ray hits
the nearest point.

Not the nominal model: adopting it would change every result in ``docs/``.  It is here to
be measured (``benchmarks/bench_cone.py``, ``docs/benchmarks.md``) and tested; no ray
effects (specular, blind zone) are applied.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from . import kernel


@numba.njit(cache=True, nogil=True, fastmath={"contract"})
def _clip(a, b, t0, t1):
    """Clip the parameter interval [t0, t1] to where a + b t >= 0 (one half-plane through the
    apex); an empty result has t0 > t1."""
    if b > 0.0:
        return max(t0, -a / b), t1
    if b < 0.0:
        return t0, min(t1, -a / b)
    if a < 0.0:
        return 1.0, 0.0
    return t0, t1


@numba.njit(cache=True, nogil=True, fastmath={"contract"})
def cone_range(segments, px, py, ax, ay, cos_h, sin_h, max_t):
    """Distance (m) from the apex (px, py) to the nearest wall point within ``half`` of the
    unit axis (ax, ay) (``cos_h``, ``sin_h`` of the half-angle, below 90 deg), brute force
    over ``segments``; ``max_t`` when none lies within ``max_t``."""
    u1x = ax * cos_h + ay * sin_h          # the cone's right edge (axis turned by -half)
    u1y = ay * cos_h - ax * sin_h
    u2x = ax * cos_h - ay * sin_h          # left edge (+half)
    u2y = ay * cos_h + ax * sin_h
    best = max_t
    for k in range(segments.shape[0]):
        qx = segments[k, 0] - px
        qy = segments[k, 1] - py
        ex = segments[k, 2] - segments[k, 0]
        ey = segments[k, 3] - segments[k, 1]
        # inside iff cross(u1, X) >= 0 and cross(X, u2) >= 0, X = q + t e
        t0, t1 = _clip(u1x * qy - u1y * qx, u1x * ey - u1y * ex, 0.0, 1.0)
        t0, t1 = _clip(qx * u2y - qy * u2x, ex * u2y - ey * u2x, t0, t1)
        if t0 > t1:
            continue
        ee = ex * ex + ey * ey
        t = -(qx * ex + qy * ey) / ee if ee > 0.0 else t0
        t = min(max(t, t0), t1)
        d = math.hypot(qx + t * ex, qy + t * ey)
        if d < best:
            best = d
    return best


@numba.njit(cache=True, nogil=True)
def cone_sense(world, x, y, th, bearings, rp, half, readings):
    """The 24 nominal readings (centre origin, like ``kernel.sense`` with every effect off)
    from exact cones of half-angle ``half`` (rad)."""
    radius = rp[kernel.RP_RADIUS]
    max_tr = rp[kernel.RP_MAX_TR]
    offset = rp[kernel.RP_OFFSET]
    ch = math.cos(half)
    sh = math.sin(half)
    for i in range(bearings.shape[0]):
        ax = math.cos(th + bearings[i])
        ay = math.sin(th + bearings[i])
        readings[i] = cone_range(world.segments, x + radius * ax, y + radius * ay, ax, ay, ch, sh, max_tr) + offset


def cone_readings(world, pose, half_rad: float, rp) -> np.ndarray:
    """Python edge: the 24 cone readings at one pose."""
    from ..config import sonar_bearings_rad
    out = np.empty(24)
    cone_sense(world.arrays, float(pose[0]), float(pose[1]), float(pose[2]), sonar_bearings_rad(), rp,
               float(half_rad), out)
    return out
