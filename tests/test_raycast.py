"""The numba ray caster against shapely (the geometric truth) and against its own brute force."""
from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import LineString, MultiLineString, Point

from gprobot.sim import raycast as rc
from gprobot.sim.world import load_world, make_arrays

TOL_M = 1e-9
MAX_T = 5.267


@pytest.fixture(scope="module", params=["corridor", "large"])
def world(request):
    return load_world(request.param)


def walls_of(segments: np.ndarray) -> MultiLineString:
    return MultiLineString([[(s[0], s[1]), (s[2], s[3])] for s in segments])


def shapely_first_hits(walls, ox, oy, dx, dy, max_t, via=None):
    """Distance to the nearest intersection of each ray with the walls (max_t if none).

    ``via`` optionally gives, per ray, an exact point the ray passes through (a vertex), which is
    inserted into the ray's polyline so that the reference does not depend on rounding there.
    """
    ox, oy, dx, dy = (np.broadcast_to(np.asarray(v, float), np.shape(ox)) for v in (ox, oy, dx, dy))
    ends = np.column_stack([ox + max_t * dx, oy + max_t * dy])
    lines = []
    for i in range(len(ox)):
        pts = [(ox[i], oy[i])]
        if via is not None:
            pts.append(tuple(via[i]))
        pts.append(tuple(ends[i]))
        lines.append(LineString(pts))
    inter = shapely.intersection(np.array(lines, dtype=object), walls)
    d = shapely.distance(shapely.points(np.column_stack([ox, oy])), inter)
    d = np.where(shapely.is_empty(inter), max_t, d)
    return np.minimum(d, max_t)


def random_rays(rng, bounds, n, margin=0.5):
    x0, y0, x1, y1 = bounds
    ox = rng.uniform(x0 - margin, x1 + margin, n)
    oy = rng.uniform(y0 - margin, y1 + margin, n)
    th = rng.uniform(-math.pi, math.pi, n)
    return ox, oy, np.cos(th), np.sin(th)


# ------------------------------------------------------------------ against shapely

def test_random_rays_match_shapely(world):
    rng = np.random.default_rng(11)
    ox, oy, dx, dy = random_rays(rng, world.bounds, 3000)
    walls = walls_of(world.segments)
    for max_t in (MAX_T, 20.0):
        t, k = rc.cast(world.arrays, ox, oy, dx, dy, max_t)
        ref = shapely_first_hits(walls, ox, oy, dx, dy, max_t)
        np.testing.assert_allclose(t, ref, rtol=0, atol=TOL_M)
        assert np.all(k[ref < max_t - TOL_M] >= 0)
        assert np.all(k[ref >= max_t] == -1)


def test_hit_segment_is_the_one_at_t(world):
    """The returned index names a segment that really passes through the hit point."""
    rng = np.random.default_rng(12)
    ox, oy, dx, dy = random_rays(rng, world.bounds, 2000, margin=0.0)
    t, k = rc.cast(world.arrays, ox, oy, dx, dy, 20.0)
    hit = k >= 0
    assert hit.mean() > 0.9
    seg = world.segments[k[hit]]
    lines = shapely.linestrings(np.stack([seg[:, :2], seg[:, 2:]], axis=1))
    pts = shapely.points(ox[hit] + t[hit] * dx[hit], oy[hit] + t[hit] * dy[hit])
    assert np.max(shapely.distance(pts, lines)) < TOL_M


def test_rays_from_far_outside_the_grid(world):
    """Origins outside the grid box: the ray is clipped to the box first."""
    rng = np.random.default_rng(13)
    x0, y0, x1, y1 = world.bounds
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    ang = rng.uniform(-math.pi, math.pi, 500)
    r = max(x1 - x0, y1 - y0) + 3.0
    ox, oy = cx + r * np.cos(ang), cy + r * np.sin(ang)
    aim = ang + math.pi + rng.uniform(-0.4, 0.4, 500)
    dx, dy = np.cos(aim), np.sin(aim)
    t, _ = rc.cast(world.arrays, ox, oy, dx, dy, 40.0)
    np.testing.assert_allclose(t, shapely_first_hits(walls_of(world.segments), ox, oy, dx, dy, 40.0),
                               rtol=0, atol=TOL_M)
    # pointing away: nothing
    t, k = rc.cast(world.arrays, ox, oy, -dx, -dy, 40.0)
    assert np.all(k == -1) and np.all(t == 40.0)


def test_rays_through_vertices(world):
    """Rays aimed exactly at every vertex, from random free points: hit there or earlier."""
    rng = np.random.default_rng(14)
    verts = world.segments[:, :2]
    n = len(verts)
    reps = 8
    v = np.repeat(verts, reps, axis=0)
    free = world.free_space
    pts = []
    while len(pts) < n * reps:
        x = rng.uniform(world.bounds[0], world.bounds[2])
        y = rng.uniform(world.bounds[1], world.bounds[3])
        if free.contains(Point(x, y)):
            pts.append((x, y))
    o = np.array(pts)
    d = v - o
    dist = np.hypot(d[:, 0], d[:, 1])
    d /= dist[:, None]
    max_t = 20.0
    t, _ = rc.cast(world.arrays, o[:, 0], o[:, 1], d[:, 0], d[:, 1], max_t)
    ref = shapely_first_hits(walls_of(world.segments), o[:, 0], o[:, 1], d[:, 0], d[:, 1], max_t, via=v)
    np.testing.assert_allclose(t, ref, rtol=0, atol=TOL_M)
    assert np.all(t <= dist + TOL_M)          # never slips through the vertex


def test_axis_rays_along_walls_and_through_corners():
    """Hand cases in `large`, all exact: collinear walls, corners, inside corners, on-wall origins."""
    w = load_world("large")
    a = w.arrays
    # along y = 2.2 from the left corridor: collinear with the central block's bottom edge,
    # which starts at its corner (1.8, 2.2): the nearest point of that edge is the corner
    assert rc.cast_ray(a, 0.5, 2.2, 1.0, 0.0, 20.0)[0] == pytest.approx(1.3, abs=1e-12)
    # along x = 1.8 upward from below the block: through the corner, collinear with its left edge
    assert rc.cast_ray(a, 1.8, 1.0, 0.0, 1.0, 20.0)[0] == pytest.approx(1.2, abs=1e-12)
    # from the outer corner (0, 0), an inside corner of the free space: t = 0 whichever way
    for ang in (0.0, 0.3, math.pi / 4, 1.2, math.pi / 2):
        t, k = rc.cast_ray(a, 0.0, 0.0, math.cos(ang), math.sin(ang), 5.0)
        assert t == 0.0 and k >= 0
    # from a point on the bottom wall, pointing into the room, along the wall, and outwards
    for dx, dy in ((0.0, 1.0), (1.0, 0.0), (-1.0, 0.0), (0.0, -1.0), (0.6, 0.8)):
        t, k = rc.cast_ray(a, 5.0, 0.0, dx, dy, 5.0)
        assert t == 0.0 and k >= 0
    # from the free space along the bottom wall inside the door recess (y = -0.3, x 3.0..3.9)
    t, k = rc.cast_ray(a, 3.45, -0.3, 1.0, 0.0, 5.0)
    assert t == 0.0
    # just above that wall, the recess's right side at x = 3.9 is hit head-on
    t, k = rc.cast_ray(a, 3.45, -0.2, 1.0, 0.0, 5.0)
    assert t == pytest.approx(0.45, abs=1e-12)
    assert rc.incidence_rad(a, k, 1.0, 0.0) == pytest.approx(0.0, abs=1e-12)


def test_thin_board_end_on():
    """The 0.02 m end of the right-hand board is hit by a ray straight down the corridor."""
    w = load_world("large")
    t, k = rc.cast_ray(w.arrays, 9.9, 5.5, 0.0, -1.0, 5.0)
    assert t == pytest.approx(5.5 - 4.0, abs=1e-12)
    # 1.5 cm to the side, it passes the 2 cm board and meets the bottom wall
    t, k = rc.cast_ray(w.arrays, 9.915, 5.5, 0.0, -1.0, 10.0)
    assert t == pytest.approx(5.5, abs=1e-12)


def test_ray_leaving_a_wall_does_not_see_it():
    """A bounce re-cast from 1e-9 m off the hit point (as the sensing kernel does) misses that wall."""
    a = make_arrays(np.array([[0.0, 0.0, 3.0, 1.0], [0.0, 5.0, 3.0, 5.0]]))
    wall = math.atan2(1.0, 3.0)
    for ang, expect in ((1.3, 1), (1.6, 1), (1.85, 1), (wall + 0.01, -1), (math.pi + wall - 0.01, -1)):
        hx, hy = 1.5, 0.5                                   # on the first segment (exactly)
        dx, dy = math.cos(ang), math.sin(ang)               # leaving it, into y > x / 3
        t, k = rc.cast_ray(a, hx + 1e-9 * dx, hy + 1e-9 * dy, dx, dy, 20.0)
        assert k == expect
        t, k = rc.cast_ray(a, hx, hy, dx, dy, 20.0)          # from the wall itself: t = 0
        assert (t, k) == (0.0, 0) and math.copysign(1.0, t) == 1.0     # +0.0


def test_max_t_edge_cases():
    w = load_world("corridor")
    a = w.arrays
    # wall straight ahead at exactly 0.78 (corridor centre line to the bottom wall)
    assert rc.cast_ray(a, 3.0, 0.78, 0.0, -1.0, 0.78)[1] >= 0
    t, k = rc.cast_ray(a, 3.0, 0.78, 0.0, -1.0, 0.7)
    assert (t, k) == (0.7, -1)
    t, k = rc.cast_ray(a, 3.0, 0.78, 0.0, -1.0, 0.0)
    assert (t, k) == (0.0, -1)


# ------------------------------------------------------------------ synthetic segment sets

def synthetic_segments(rng, n):
    """Random segments in a 10 m box, a fifth axis-aligned, some collinear overlaps, some crossings."""
    a = rng.uniform(0, 10, (n, 2))
    ang = rng.uniform(-math.pi, math.pi, n)
    length = rng.uniform(0.05, 3.0, n)
    axis = rng.random(n) < 0.2
    ang[axis] = np.round(ang[axis] / (math.pi / 2)) * (math.pi / 2)
    b = a + length[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])
    b[axis] = np.round(b[axis], 6)
    a[axis] = np.round(a[axis], 6)
    segs = np.hstack([a, b])
    # collinear overlapping pair on y = 5 and a shared-endpoint chain
    extra = np.array([[1.0, 5.0, 4.0, 5.0], [3.0, 5.0, 6.0, 5.0], [6.0, 5.0, 7.0, 6.0], [7.0, 6.0, 8.0, 5.0]])
    return np.vstack([segs, extra])


@pytest.mark.parametrize("cell_m", [None, 0.1, 0.37, 2.0, 50.0])
def test_synthetic_segments_match_shapely(cell_m):
    rng = np.random.default_rng(21)
    segs = synthetic_segments(rng, 60)
    arr = make_arrays(segs, cell_m=cell_m)
    ox, oy, dx, dy = random_rays(rng, (0, 0, 10, 10), 1500, margin=2.0)
    # a few rays exactly along the collinear pair, from before it, inside it and beyond its end
    ox = np.concatenate([ox, [0.0, 2.0, 5.0, 9.0, 3.0]])
    oy = np.concatenate([oy, [5.0, 5.0, 5.0, 5.0, 5.0]])
    dx = np.concatenate([dx, [1.0, 1.0, -1.0, -1.0, 1.0]])
    dy = np.concatenate([dy, [0.0, 0.0, 0.0, 0.0, 0.0]])
    t, _ = rc.cast(arr, ox, oy, dx, dy, 12.0)
    ref = shapely_first_hits(walls_of(segs), ox, oy, dx, dy, 12.0)
    np.testing.assert_allclose(t, ref, rtol=0, atol=TOL_M)
    assert t[-5] == pytest.approx(1.0) and t[-4] == 0.0 and t[-3] == 0.0 and t[-2] == pytest.approx(1.0)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 40),
       cell=st.sampled_from([None, 0.05, 0.3, 1.0, 5.0]))
def test_property_grid_equals_shapely(seed, n, cell):
    rng = np.random.default_rng(seed)
    segs = synthetic_segments(rng, n)
    arr = make_arrays(segs, cell_m=cell)
    ox, oy, dx, dy = random_rays(rng, (0, 0, 10, 10), 200, margin=3.0)
    t, _ = rc.cast(arr, ox, oy, dx, dy, 9.0)
    np.testing.assert_allclose(t, shapely_first_hits(walls_of(segs), ox, oy, dx, dy, 9.0),
                               rtol=0, atol=TOL_M)


# ------------------------------------------------------------------ grid == brute force

def _assert_grid_equals_brute(arr, ox, oy, dx, dy, max_t):
    ox, oy, dx, dy = np.broadcast_arrays(*(np.asarray(v, float) for v in (ox, oy, dx, dy)))
    t, k = rc.cast(arr, ox, oy, dx, dy, max_t)
    tb, kb = rc.cast(arr, ox, oy, dx, dy, max_t, brute=True)
    np.testing.assert_allclose(t, tb, rtol=0, atol=1e-12)
    assert np.all((k >= 0) == (kb >= 0))
    # where the indices differ, the ray hits both at the same t (a shared vertex)
    for i in np.flatnonzero(k != kb):
        for kk in (k[i], kb[i]):
            s = arr.segments[kk]
            ex, ey = s[2] - s[0], s[3] - s[1]
            tk = rc._hit_t(s[0], s[1], ex, ey, ox[i], oy[i], dx[i], dy[i])
            assert tk == pytest.approx(t[i], abs=1e-12)


def test_grid_equals_brute_force(world):
    rng = np.random.default_rng(31)
    _assert_grid_equals_brute(world.arrays, *random_rays(rng, world.bounds, 30000), MAX_T)
    # axis-aligned rays from a lattice that lands on cell boundaries and walls
    xs, ys = np.meshgrid(np.arange(world.bounds[0], world.bounds[2], 0.05),
                         np.arange(world.bounds[1], world.bounds[3], 0.05))
    for dx, dy in ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)):
        _assert_grid_equals_brute(world.arrays, xs.ravel(), ys.ravel(), dx, dy, 20.0)


@pytest.mark.parametrize("cell_m", [0.05, 0.25, 1.0])
def test_grid_equals_brute_force_any_cell_size(world, cell_m):
    rng = np.random.default_rng(32)
    arr = make_arrays(world.segments, bounds=world.free_space.bounds, cell_m=cell_m)
    _assert_grid_equals_brute(arr, *random_rays(rng, world.bounds, 5000), 20.0)


def test_walk_counts():
    """One cell: every ray visits it once and tests every segment; a fine grid tests far fewer."""
    rng = np.random.default_rng(33)
    segs = synthetic_segments(rng, 30)
    box = (segs[:, [0, 2]].min(), segs[:, [1, 3]].min(), segs[:, [0, 2]].max(), segs[:, [1, 3]].max())
    ox, oy, dx, dy = random_rays(rng, box, 400, margin=0.0)     # all inside the grid
    c = np.zeros(2, dtype=np.int64)
    rc.walk_counts(make_arrays(segs, cell_m=50.0), ox, oy, dx, dy, 5.0, c)
    assert c.tolist() == [400, 400 * len(segs)]
    c[:] = 0
    rc.walk_counts(make_arrays(segs, cell_m=0.5), ox, oy, dx, dy, 5.0, c)
    assert c[0] > 400 and c[1] < 400 * len(segs) / 4


# ------------------------------------------------------------------ nearest wall, incidence

def test_nearest_wall_matches_shapely(world):
    rng = np.random.default_rng(41)
    x0, y0, x1, y1 = world.bounds
    xs = rng.uniform(x0 - 0.5, x1 + 0.5, 3000)
    ys = rng.uniform(y0 - 0.5, y1 + 0.5, 3000)
    walls = walls_of(world.segments)
    ref = shapely.distance(shapely.points(np.column_stack([xs, ys])), walls)
    for search_m in (0.267, 1.0, 50.0):
        got = np.array([rc.nearest_wall_m(world.arrays, x, y, search_m) for x, y in zip(xs, ys)])
        near = ref <= search_m
        np.testing.assert_allclose(got[near], ref[near], rtol=0, atol=1e-12)
        assert np.all(np.isinf(got[~near]))


def test_nearest_wall_on_wall_and_far_away():
    a = load_world("corridor").arrays
    assert rc.nearest_wall_m(a, 3.0, 0.0, 0.267) == 0.0
    assert rc.nearest_wall_m(a, 3.0, 0.78, 0.5) == math.inf
    assert rc.nearest_wall_m(a, 3.0, 0.78, 0.78) == pytest.approx(0.78)
    assert rc.nearest_wall_m(a, 100.0, 100.0, 1.0) == math.inf


def test_incidence_hand_cases():
    segs = np.array([[0.0, 0.0, 2.0, 0.0],      # horizontal
                     [5.0, 5.0, 6.0, 6.0]])     # 45 degrees
    a = make_arrays(segs)
    c30, s30 = math.cos(math.pi / 6), math.sin(math.pi / 6)
    assert rc.incidence_rad(a, 0, 0.0, -1.0) == pytest.approx(0.0, abs=1e-15)     # head-on
    assert rc.incidence_rad(a, 0, 0.0, 1.0) == pytest.approx(0.0, abs=1e-15)      # other side
    assert rc.incidence_rad(a, 0, s30, -c30) == pytest.approx(math.pi / 6)        # 30 deg off
    assert rc.incidence_rad(a, 0, -s30, -c30) == pytest.approx(math.pi / 6)
    assert rc.incidence_rad(a, 0, 1.0, 0.0) == pytest.approx(math.pi / 2)         # grazing
    r = math.sqrt(0.5)
    assert rc.incidence_rad(a, 1, r, -r) == pytest.approx(0.0, abs=1e-15)
    assert rc.incidence_rad(a, 1, 1.0, 0.0) == pytest.approx(math.pi / 4)
    # a real cast: head-on at the corridor's upper wall
    w = load_world("corridor")
    t, k = rc.cast_ray(w.arrays, 3.0, 0.78, c30, s30, 5.0)
    assert rc.incidence_rad(w.arrays, k, c30, s30) == pytest.approx(math.pi / 3)


def test_normals_point_into_free_space(world):
    seg = world.segments
    mid = (seg[:, :2] + seg[:, 2:]) / 2
    probe = mid + 1e-4 * world.arrays.normals
    assert np.all(shapely.contains_xy(world.free_space, probe[:, 0], probe[:, 1]))
    np.testing.assert_allclose(np.hypot(*world.arrays.normals.T), 1.0)


# --- the exact cone sonar (gprobot/sim/cone.py, a measured option) ----------------------
def test_cone_range_matches_shapely(world):
    from shapely.geometry import Polygon

    from gprobot.sim import cone
    rng = np.random.default_rng(11)
    walls = walls_of(world.arrays.segments)
    inner = world.free_space.buffer(-0.3)
    half = math.radians(15.0)
    checked = 0
    while checked < 150:
        x, y = rng.uniform(*inner.bounds[0::2]), rng.uniform(*inner.bounds[1::2])
        if not inner.contains(Point(x, y)):
            continue
        a = rng.uniform(-math.pi, math.pi)
        got = cone.cone_range(world.arrays.segments, x, y, math.cos(a), math.sin(a), math.cos(half),
                              math.sin(half), MAX_T)
        arc = [(x + 1.2 * MAX_T * math.cos(a + t), y + 1.2 * MAX_T * math.sin(a + t))
               for t in np.linspace(-half, half, 64)]
        hit = walls.intersection(Polygon([(x, y)] + arc))
        want = min(Point(x, y).distance(hit), MAX_T) if not hit.is_empty else MAX_T
        assert got == pytest.approx(want, abs=TOL_M)
        checked += 1


def test_cone_reads_no_longer_than_the_ray_fan(world):
    from gprobot.config import RobotConfig, SonarConfig, sonar_bearings_rad
    from gprobot.sim import cone, kernel
    from gprobot.sim.simulator import robot_params
    rp = robot_params(RobotConfig(), SonarConfig())
    fx = kernel.fx_.NOMINAL.copy()
    rays = kernel.ray_table(sonar_bearings_rad(), rp, fx)
    fan, scratch = np.empty(24), np.empty(24)
    for pose in world.start_poses:
        kernel.sense(world.arrays, pose[0], pose[1], pose[2], rays, rp, fx, 0, 0, 0, fan, scratch)
        exact = cone.cone_readings(world, pose, SonarConfig().half_angle_rad, rp)
        assert np.all(exact <= fan + 1e-12) and np.any(exact < fan - 1e-6)
