"""Exact 2D ray casting against wall segments, on a uniform grid (numba, pure, no allocation).

All kernels take a :class:`gprobot.sim.world.WorldArrays` namedtuple ``arr`` (segments plus a
CSR uniform grid) and plain floats, allocate nothing, and are ``@njit(cache=True, nogil=True)``
(plus the options in ``_KERNEL``) so the simulator's kernels can call them per ray.

Conventions
-----------
* A ray is ``o + t d`` with ``d = (dx, dy)`` a unit vector and ``t`` in metres, ``t >= 0``.
* :func:`cast_ray` returns the smallest ``t`` in ``[0, max_t]`` at which the ray meets a segment,
  with the segment's index, or ``(max_t, -1)`` when nothing is met within ``max_t``.
* A ray that starts on a wall (or in an inside corner) hits it at ``t = 0``, whichever way it
  points.  A ray running along a wall (collinear) hits the nearest point of that segment at or
  ahead of the origin.  A ray through a vertex hits it (both neighbours accept it).

Tolerances (explicit, absolute, chosen far above double rounding on metre-scale maps (~1e-15 m)
and far below anything physical):

* ``EPS_T_M = 1e-10`` m: intersections with ``t >= -EPS_T_M`` count (reported as ``max(t, 0)``),
  so an origin on a wall is a hit at 0; a segment whose line passes within ``EPS_T_M`` of a
  parallel ray is collinear with it.  A ray re-cast from a hit point must therefore start at
  least ~1e-9 m along its new direction (a mirror bounce does), or it sees the same wall at 0.
* ``EPS_S = 1e-10`` (fraction of the segment): the segment parameter may overshoot ``[0, 1]``
  by this much, so a ray through a shared vertex cannot slip between its two segments.
* ``EPS_PAR = 1e-12``: a segment is parallel to the ray when ``|sin(angle)| < EPS_PAR``
  (measured with the segment's L1 length; within a factor sqrt(2)).

The grid walk is Amanatides & Woo (1987), "A fast voxel traversal algorithm for ray tracing":
visit the cells the ray crosses in order, test their segments, and stop as soon as the best hit
lies before the current cell's exit (segments are binned into every cell they touch, so no
later cell can hold an earlier hit).
"""
from __future__ import annotations

import math

import numba
import numpy as np

EPS_T_M = 1e-10
EPS_S = 1e-10
EPS_PAR = 1e-12
_INF = np.inf


# Kernel options (each measured on the 120-ray sonar fan, docs/benchmarks.md "Ray casting"):
# * ``_nrt=False``: these kernels allocate nothing; without it numba wraps every call in atomic
#   reference-count updates of the arrays taken from ``arr`` (3 increfs + 3 decrefs per ray,
#   about 40 % of the time).  Callers compiled with the runtime call them as usual.
# * ``error_model="numpy"``: no zero-division checks (we never divide by zero).
# * ``fastmath={"contract"}``: fused multiply-adds only (results move by ~1 ulp); none of the
#   NaN/inf/signed-zero assumptions, which the code relies on (inf = no hit, t = +0.0 on a wall).
_FM = {"contract"}
_KERNEL = dict(cache=True, nogil=True, _nrt=False, error_model="numpy", fastmath=_FM)


@numba.njit(cache=True, nogil=True, inline="always", error_model="numpy", fastmath=_FM)
def _hit_t(ax, ay, ex, ey, ox, oy, dx, dy):
    """Ray parameter t at which the ray meets segment (a, a + e), or inf (module tolerances)."""
    wx = ax - ox
    wy = ay - oy
    denom = dx * ey - dy * ex                     # cross(d, e) = |e| sin(angle)
    if abs(denom) <= EPS_PAR * (abs(ex) + abs(ey)):
        return _collinear_t(wx, wy, ex, ey, dx, dy)
    inv = 1.0 / denom
    s = (wx * dy - wy * dx) * inv                 # position along the segment, 0..1
    t = (wx * ey - wy * ex) * inv
    ok = (s >= -EPS_S) & (s <= 1.0 + EPS_S) & (t >= -EPS_T_M)
    t = t if t > 0.0 else 0.0                     # +0.0, never -0.0
    return t if ok else _INF                      # a select, not a branch: fewer mispredicts


@numba.njit(cache=True, nogil=True, inline="always", error_model="numpy", fastmath=_FM)
def _collinear_t(wx, wy, ex, ey, dx, dy):
    """A segment parallel to the ray: hit only when collinear, at its nearest point with t >= 0."""
    if not abs(wx * dy - wy * dx) <= EPS_T_M:
        return _INF
    t0 = wx * dx + wy * dy
    t1 = t0 + ex * dx + ey * dy
    lo = min(t0, t1)
    hi = max(t0, t1)
    if not hi >= -EPS_T_M:
        return _INF
    return lo if lo > 0.0 else 0.0


@numba.njit(**_KERNEL)
def cast_ray_brute(arr, ox, oy, dx, dy, max_t):
    """:func:`cast_ray` by testing every segment (reference for tests and benchmarks)."""
    segs = arr.segments
    best = _INF
    best_k = -1
    for k in range(segs.shape[0]):
        ax = segs[k, 0]
        ay = segs[k, 1]
        t = _hit_t(ax, ay, segs[k, 2] - ax, segs[k, 3] - ay, ox, oy, dx, dy)
        if t < best:
            best = t
            best_k = k
    if best_k < 0 or best > max_t:
        return max_t, -1
    return best, best_k


@numba.njit(**_KERNEL)
def cast_ray(arr, ox, oy, dx, dy, max_t):
    """Nearest wall along the ray within max_t: ``(t, segment)`` or ``(max_t, -1)``; grid walk."""
    return _walk(arr, ox, oy, dx, dy, max_t, None)


@numba.njit(cache=True, nogil=True, inline="always", error_model="numpy", fastmath=_FM)
def _walk(arr, ox, oy, dx, dy, max_t, counts):
    """The grid walk of :func:`cast_ray`; with an int64[2] ``counts``, also adds the cells
    visited and the segments tested to it (to choose the cell size; ``None`` compiles it out)."""
    cd = arr.cell_segs
    cs = arr.cell_start
    cell = arr.cell_m
    nx = arr.nx
    ny = arr.ny
    gx0 = arr.grid_x0
    gy0 = arr.grid_y0
    gx1 = gx0 + nx * cell
    gy1 = gy0 + ny * cell
    inv_dx = 1.0 / dx if dx != 0.0 else _INF
    inv_dy = 1.0 / dy if dy != 0.0 else _INF
    inv_cell = 1.0 / cell

    if ox >= gx0 and ox <= gx1 and oy >= gy0 and oy <= gy1:
        px = ox
        py = oy
    else:
        # outside the grid box: start where the ray enters it (slab test); all walls are inside
        t_in = 0.0
        t_out = max_t
        if dx != 0.0:
            a = (gx0 - ox) * inv_dx
            b = (gx1 - ox) * inv_dx
            t_in = max(t_in, min(a, b))
            t_out = min(t_out, max(a, b))
        elif ox < gx0 or ox > gx1:
            return max_t, -1
        if dy != 0.0:
            a = (gy0 - oy) * inv_dy
            b = (gy1 - oy) * inv_dy
            t_in = max(t_in, min(a, b))
            t_out = min(t_out, max(a, b))
        elif oy < gy0 or oy > gy1:
            return max_t, -1
        if t_in > t_out:
            return max_t, -1
        px = ox + t_in * dx
        py = oy + t_in * dy
    ix = min(max(int(math.floor((px - gx0) * inv_cell)), 0), nx - 1)
    iy = min(max(int(math.floor((py - gy0) * inv_cell)), 0), ny - 1)

    # Amanatides-Woo: t where the ray crosses the next x (y) cell boundary, and t per cell
    if dx > 0.0:
        step_x = 1
        t_max_x = (gx0 + (ix + 1) * cell - ox) * inv_dx
        t_dx = cell * inv_dx
    elif dx < 0.0:
        step_x = -1
        t_max_x = (gx0 + ix * cell - ox) * inv_dx
        t_dx = -cell * inv_dx
    else:
        step_x = 0
        t_max_x = _INF
        t_dx = 0.0
    if dy > 0.0:
        step_y = 1
        t_max_y = (gy0 + (iy + 1) * cell - oy) * inv_dy
        t_dy = cell * inv_dy
    elif dy < 0.0:
        step_y = -1
        t_max_y = (gy0 + iy * cell - oy) * inv_dy
        t_dy = -cell * inv_dy
    else:
        step_y = 0
        t_max_y = _INF
        t_dy = 0.0

    # unsigned indices: numba then skips its negative-index wrap-around checks (measured +7 %)
    best = _INF
    best_j = np.uint64(0)
    while True:
        c = np.uint64(iy * nx + ix)
        j = np.uint64(cs[c])
        j_end = np.uint64(cs[c + np.uint64(1)])
        while j < j_end:
            t = _hit_t(cd[j, 0], cd[j, 1], cd[j, 2], cd[j, 3], ox, oy, dx, dy)
            if t < best:
                best = t
                best_j = j
            j += np.uint64(1)
        if counts is not None:
            counts[0] += 1
            counts[1] += np.int64(j_end) - np.int64(cs[c])
        go_x = t_max_x < t_max_y
        t_exit = t_max_x if go_x else t_max_y
        if best <= t_exit or t_exit >= max_t:
            break
        # step without branching on the direction (selects); one combined bounds test
        ix = ix + step_x if go_x else ix
        iy = iy if go_x else iy + step_y
        t_max_x = t_max_x + t_dx if go_x else t_max_x
        t_max_y = t_max_y if go_x else t_max_y + t_dy
        if ix < 0 or ix >= nx or iy < 0 or iy >= ny:
            break
    if best > max_t:                  # also when nothing was hit (best = inf)
        return max_t, -1
    return best, np.int64(arr.cell_items[best_j])


@numba.njit(cache=True, nogil=True, inline="always", error_model="numpy", fastmath=_FM)
def _point_seg_dist(ax, ay, ex, ey, x, y):
    """Distance from (x, y) to the segment (a, a + e); exactly 0 for points on an axis wall."""
    wx = x - ax
    wy = y - ay
    along = wx * ex + wy * ey
    if along <= 0.0:
        return math.sqrt(wx * wx + wy * wy)
    ee = ex * ex + ey * ey
    if along >= ee:
        qx = wx - ex
        qy = wy - ey
        return math.sqrt(qx * qx + qy * qy)
    return abs(wx * ey - wy * ex) / math.sqrt(ee)


@numba.njit(**_KERNEL)
def nearest_wall_m(arr, x, y, search_m):
    """Distance from (x, y) to the nearest wall segment, looking only within search_m.

    Returns inf when no segment lies within search_m (the tactile test asks ``<= radius``).
    """
    cell = arr.cell_m
    nx = arr.nx
    ny = arr.ny
    inv_cell = 1.0 / cell
    fx0 = math.floor((x - search_m - arr.grid_x0) * inv_cell)
    fx1 = math.floor((x + search_m - arr.grid_x0) * inv_cell)
    fy0 = math.floor((y - search_m - arr.grid_y0) * inv_cell)
    fy1 = math.floor((y + search_m - arr.grid_y0) * inv_cell)
    if fx1 < 0.0 or fy1 < 0.0 or fx0 > nx - 1 or fy0 > ny - 1:
        return _INF
    ix0 = int(max(fx0, 0.0))
    ix1 = int(min(fx1, nx - 1.0))
    iy0 = int(max(fy0, 0.0))
    iy1 = int(min(fy1, ny - 1.0))
    cd = arr.cell_segs
    cs = arr.cell_start
    best = _INF
    for iy in range(iy0, iy1 + 1):
        for ix in range(ix0, ix1 + 1):
            c = iy * nx + ix
            for j in range(cs[c], cs[c + 1]):
                d = _point_seg_dist(cd[j, 0], cd[j, 1], cd[j, 2], cd[j, 3], x, y)
                if d < best:
                    best = d
    if best > search_m:
        return _INF
    return best


@numba.njit(**_KERNEL)
def incidence_rad(arr, seg, dx, dy):
    """Angle between the ray direction and the wall's normal: 0 head-on, pi/2 grazing.

    Either side of the wall, either direction along it: the result is in [0, pi/2].
    """
    ex = arr.segments[seg, 2] - arr.segments[seg, 0]
    ey = arr.segments[seg, 3] - arr.segments[seg, 1]
    along = abs(dx * ex + dy * ey)       # |d . e| = |e| sin(incidence)
    across = abs(dx * ey - dy * ex)      # |d x e| = |e| cos(incidence)
    return math.atan2(along, across)


@numba.njit(**_KERNEL)
def cast_rays(arr, ox, oy, dx, dy, max_t, t_out, seg_out):
    """Batch :func:`cast_ray` over 1-D arrays (same length); writes t_out and seg_out."""
    for i in range(ox.shape[0]):
        t, k = cast_ray(arr, ox[i], oy[i], dx[i], dy[i], max_t)
        t_out[i] = t
        seg_out[i] = k


@numba.njit(**_KERNEL)
def cast_rays_brute(arr, ox, oy, dx, dy, max_t, t_out, seg_out):
    """Batch :func:`cast_ray_brute` (tests, benchmarks)."""
    for i in range(ox.shape[0]):
        t, k = cast_ray_brute(arr, ox[i], oy[i], dx[i], dy[i], max_t)
        t_out[i] = t
        seg_out[i] = k


@numba.njit(**_KERNEL)
def walk_counts(arr, ox, oy, dx, dy, max_t, counts):
    """Cast rays as :func:`cast_rays` does, adding cells visited / segments tested to counts[0:2]."""
    for i in range(ox.shape[0]):
        _walk(arr, ox[i], oy[i], dx[i], dy[i], max_t, counts)


def cast(arr, ox, oy, dx, dy, max_t, brute=False):
    """Typed Python wrapper: cast many rays; returns (t float64[n], seg int64[n])."""
    ox, oy, dx, dy = (np.ascontiguousarray(np.broadcast_to(np.asarray(v, dtype=np.float64),
                                                           np.broadcast(ox, oy, dx, dy).shape)).ravel()
                      for v in (ox, oy, dx, dy))
    t = np.empty(ox.shape[0], dtype=np.float64)
    k = np.empty(ox.shape[0], dtype=np.int64)
    (cast_rays_brute if brute else cast_rays)(arr, ox, oy, dx, dy, float(max_t), t, k)
    return t, k
