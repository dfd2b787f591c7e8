"""Environments: load, validate and flatten ``envs/NAME.json`` into arrays for the ray caster.

An environment file describes the free space the robot lives in: the arena's ``outer``
boundary minus the union of its ``obstacles`` (format: ``docs/environments.md``).  Shapely is
used only here, at load time, to check the geometry and to turn every ring of the free-space
polygon into wall segments; the numba kernels in :mod:`gprobot.sim.raycast` see only the
:class:`WorldArrays` built from them.

Every problem in a file raises :class:`gprobot.errors.UsageError` with a one-line message
``<file>: <polygon or key>: <what is wrong>``.
"""
from __future__ import annotations

import hashlib
import json
import math
from collections import namedtuple
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely.geometry import Point, Polygon
from shapely.geometry.polygon import orient
from shapely.validation import explain_validity

from gprobot.config import RobotConfig
from gprobot.errors import UsageError

FORMAT = "gprobot-env"
VERSION = 1

# Start poses need this much room to the nearest wall: the robot's radius plus the paper's
# 0.40 m abort distance (sonar readings are measured from the centre, docs/conventions.md), so no case
# ends at t = 0.  0.267 + 0.40 = 0.667 m.
START_CLEARANCE_M = RobotConfig().radius_m + RobotConfig().abort_range_m

DEFAULT_SIDES = 16          # circle shorthand -> regular 16-gon (vertices on the circle)
MAX_SIDES = 256

# Grid cell size, chosen per map by a cost model, not a formula: for each candidate edge, cast a
# fixed, deterministic sample of rays (TUNE_ORIGINS points spread over the free space, 24
# directions each) and count the cells visited and the segments tested (raycast.walk_counts);
# keep the edge with the least CELL_STEP_COST * cells + tests.  Why: stepping into a cell costs
# a few segment tests (mostly a branch the CPU mispredicts), and where the walls are, not how many
# there are, decides the counts.  The weight 3 is a ranking fit: over 30 measured map x size pairs
# (5 maps x 6 sizes), weights 3-3.5 pick the fastest or a near-fastest size on every map, while a
# least-squares fit of time on the two counts is poor (each map has its own offset).  Fixed
# formulas of area and segment count missed the corridor's best size by 12 %; the model picks,
# on corridor, large and large with 25/100/400 random boxes, sizes within 0 / 2 / 4 / 4 / 9 % of
# the fastest candidate (docs/benchmarks.md, "Ray casting").  Deterministic: the same file
# always gives the same grid.
CELL_CANDIDATES_M = (0.25, 0.35, 0.5, 0.75, 1.0, 1.5)
CELL_STEP_COST = 3.0
TUNE_ORIGINS = 200
TUNE_MAX_T_M = RobotConfig().sonar_limit_m   # the sonar's reach from the centre, 5.267 m
# A segment is binned into every cell whose box, grown by this margin, it touches, so that a
# wall lying on a cell boundary (or crossing a corner) is found from both sides whatever the
# rounding in the DDA (which is ~1e-14 m).
BIN_PAD_M = 1e-7

_TOP_KEYS = {"format", "version", "name", "description", "outer", "obstacles", "start_poses"}
_TOP_REQUIRED = ("format", "version", "name", "outer", "start_poses")
_OBST_KEYS = {"name", "circle", "polygon", "sides"}

WorldArrays = namedtuple(
    "WorldArrays",
    ["segments", "normals", "grid_x0", "grid_y0", "cell_m", "nx", "ny", "cell_start", "cell_items",
     "cell_segs"],
)
WorldArrays.__doc__ = """Everything the numba kernels need, as one namedtuple (numba takes it as an argument).

segments    float64[N, 4]  x0, y0, x1, y1 of every wall segment; free space lies on the LEFT
                           of (x0, y0) -> (x1, y1) (outer ring CCW, holes CW)
normals     float64[N, 2]  unit normals pointing into free space (left of the segment)
grid_x0/y0  float          lower-left corner of the uniform grid (m)
cell_m      float          cell edge (m)
nx, ny      int            cells along x and y; cell (ix, iy) has index iy * nx + ix
cell_start  int32[nx*ny+1] CSR row pointers: cell c holds cell_items[cell_start[c]:cell_start[c+1]]
cell_items  int32[M]       segment indices binned per cell (every cell a segment touches)
cell_segs   float64[M, 4]  the same entries as x0, y0, ex, ey (start point, start-to-end vector):
                           the ray caster's per-cell data, contiguous, no indirection
"""


@dataclass(frozen=True)
class Grid:
    """The uniform grid over the walls (the same numbers as in :class:`WorldArrays`)."""

    x0: float
    y0: float
    cell_m: float
    nx: int
    ny: int
    cell_start: np.ndarray
    cell_items: np.ndarray

    @property
    def mean_items_per_nonempty_cell(self) -> float:
        nonempty = np.count_nonzero(np.diff(self.cell_start))
        return float(len(self.cell_items)) / max(nonempty, 1)


@dataclass(frozen=True, eq=False)
class World:
    """A loaded, validated environment (all arrays read-only)."""

    name: str
    path: Path
    sha256: str                 # of the file's bytes
    description: str
    free_space: Polygon         # oriented: exterior CCW, holes CW
    segments: np.ndarray        # float64[N, 4], contiguous
    start_poses: np.ndarray     # float64[K, 3]: x, y, theta (the fitness cases, in order)
    bounds: tuple               # (xmin, ymin, xmax, ymax) of the free space
    grid: Grid
    arrays: WorldArrays

    @property
    def n_segments(self) -> int:
        return int(self.segments.shape[0])


# ------------------------------------------------------------------ locating files

def envs_dirs() -> list[Path]:
    """Where env ids are looked up, in order: the repository's ``envs/``, then ``./envs``."""
    dirs = [Path(__file__).resolve().parents[2] / "envs", Path.cwd() / "envs"]
    out: list[Path] = []
    for d in dirs:
        if d.is_dir() and d.resolve() not in [o.resolve() for o in out]:
            out.append(d)
    return out


def list_worlds() -> list[str]:
    """The available env ids (file stems of ``envs/*.json``), sorted."""
    return sorted({p.stem for d in envs_dirs() for p in d.glob("*.json")})


def resolve_world(name_or_path: str | Path) -> Path:
    """An env id ("corridor") or a path -> the JSON file's path; UsageError if neither."""
    s = str(name_or_path)
    if isinstance(name_or_path, str) and "/" not in s and "\\" not in s and not s.endswith(".json"):
        for d in envs_dirs():
            p = d / f"{s}.json"
            if p.is_file():
                return p
    p = Path(s)
    if p.is_file():
        return p
    raise UsageError(f"{s}: no such environment id or file (available ids: "
                     f"{', '.join(list_worlds()) or 'none'})")


# ------------------------------------------------------------------ loading

def load_world(name_or_path: str | Path) -> World:
    """Load and validate an environment given by id or path; raises UsageError on any problem."""
    path = resolve_world(name_or_path)
    raw = path.read_bytes()
    label = str(path)
    try:
        doc = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise UsageError(f"{label}: bad JSON: not UTF-8 ({e.reason})") from None
    except json.JSONDecodeError as e:
        raise UsageError(f"{label}: bad JSON: {e.msg} at line {e.lineno} column {e.colno}") from None
    return _build(doc, label, path.resolve(), hashlib.sha256(raw).hexdigest())


def _build(doc: Any, label: str, path: Path, sha: str) -> World:
    if not isinstance(doc, dict):
        raise UsageError(f"{label}: top level: expected a JSON object, got {type(doc).__name__}")
    unknown = sorted(set(doc) - _TOP_KEYS)
    if unknown:
        raise UsageError(f"{label}: top level: unknown key(s) {', '.join(map(repr, unknown))} "
                         f"(allowed: {', '.join(sorted(_TOP_KEYS))})")
    for key in _TOP_REQUIRED:
        if key not in doc:
            raise UsageError(f"{label}: top level: missing key {key!r}")
    if doc["format"] != FORMAT:
        raise UsageError(f"{label}: format: expected {FORMAT!r}, got {doc['format']!r}")
    if doc["version"] != VERSION or isinstance(doc["version"], bool):
        raise UsageError(f"{label}: version: expected {VERSION}, got {doc['version']!r}")
    name = doc["name"]
    if not isinstance(name, str) or not name:
        raise UsageError(f"{label}: name: expected a non-empty string, got {name!r}")
    description = doc.get("description", "")
    if not isinstance(description, str):
        raise UsageError(f"{label}: description: expected a string")

    outer = _ring(doc["outer"], label, "outer")
    obstacles_doc = doc.get("obstacles", [])
    if not isinstance(obstacles_doc, list):
        raise UsageError(f"{label}: obstacles: expected a list")
    obstacles = [_obstacle(o, i, label, outer) for i, o in enumerate(obstacles_doc)]

    free = outer.difference(shapely.unary_union([g for _, g in obstacles])) if obstacles else outer
    if free.is_empty:
        raise UsageError(f"{label}: free space: empty (the obstacles cover the whole arena)")
    if not isinstance(free, Polygon):
        parts = [g for g in getattr(free, "geoms", [free]) if g.area > 0]
        areas = ", ".join(f"{g.area:.3g}" for g in sorted(parts, key=lambda g: -g.area))
        raise UsageError(f"{label}: free space: not one connected polygon ({len(parts)} pieces, "
                         f"areas {areas} m^2); move the obstacles so no region is cut off")
    free = orient(shapely.simplify(free, 0.0), sign=1.0)   # drop collinear vertices; CCW outside
    if not free.is_valid:
        raise UsageError(f"{label}: free space: invalid ({explain_validity(free)})")

    poses = _poses(doc["start_poses"], label, free)
    segments = _segments(free)
    arrays = make_arrays(segments, bounds=free.bounds, free=free)
    grid = Grid(arrays.grid_x0, arrays.grid_y0, arrays.cell_m, arrays.nx, arrays.ny,
                arrays.cell_start, arrays.cell_items)
    return World(name=name, path=path, sha256=sha, description=description, free_space=free,
                 segments=segments, start_poses=poses, bounds=tuple(float(b) for b in free.bounds),
                 grid=grid, arrays=arrays)


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _ring(pts: Any, label: str, where: str) -> Polygon:
    """A closed ring of [x, y] points (GeoJSON rule: first == last) -> a valid Polygon."""
    if not isinstance(pts, list) or not all(isinstance(p, list) and len(p) == 2 for p in pts):
        raise UsageError(f"{label}: {where}: expected a list of [x, y] points")
    for i, p in enumerate(pts):
        if not all(_finite(v) for v in p):
            raise UsageError(f"{label}: {where}: point {i} {p!r} is not two finite numbers")
    if len(pts) < 2 or pts[0] != pts[-1]:
        raise UsageError(f"{label}: {where}: ring not closed (the last point must repeat the first, "
                         f"got {pts[0] if pts else None} ... {pts[-1] if pts else None})")
    distinct = {tuple(p) for p in pts}
    if len(distinct) < 3:
        raise UsageError(f"{label}: {where}: fewer than 3 distinct points ({len(distinct)})")
    poly = Polygon([tuple(map(float, p)) for p in pts])
    if not poly.is_valid:
        raise UsageError(f"{label}: {where}: invalid polygon: {explain_validity(poly)}")
    if poly.area <= 0.0:
        raise UsageError(f"{label}: {where}: polygon has zero area")
    return poly


def _obstacle(o: Any, i: int, label: str, outer: Polygon) -> tuple[str, Polygon]:
    if not isinstance(o, dict):
        raise UsageError(f"{label}: obstacle {i}: expected a JSON object")
    oname = o.get("name", None)
    where = f"obstacle {i} {oname!r}" if isinstance(oname, str) else f"obstacle {i}"
    unknown = sorted(set(o) - _OBST_KEYS)
    if unknown:
        raise UsageError(f"{label}: {where}: unknown key(s) {', '.join(map(repr, unknown))} "
                         f"(allowed: {', '.join(sorted(_OBST_KEYS))})")
    if "name" in o and not isinstance(oname, str):
        raise UsageError(f"{label}: {where}: name must be a string")
    if ("circle" in o) == ("polygon" in o):
        raise UsageError(f"{label}: {where}: needs exactly one of 'circle' or 'polygon'")
    if "polygon" in o:
        if "sides" in o:
            raise UsageError(f"{label}: {where}: 'sides' applies only to 'circle'")
        poly = _ring(o["polygon"], label, where)
    else:
        c = o["circle"]
        if not (isinstance(c, list) and len(c) == 3 and all(_finite(v) for v in c)):
            raise UsageError(f"{label}: {where}: circle must be [cx, cy, r], three finite numbers")
        cx, cy, r = map(float, c)
        if r <= 0:
            raise UsageError(f"{label}: {where}: circle radius must be > 0, got {r}")
        sides = o.get("sides", DEFAULT_SIDES)
        if not (isinstance(sides, int) and not isinstance(sides, bool) and 3 <= sides <= MAX_SIDES):
            raise UsageError(f"{label}: {where}: sides must be an integer in 3..{MAX_SIDES}, got {sides!r}")
        poly = Polygon(circle_points(cx, cy, r, sides))
    if not poly.intersects(outer) or poly.intersection(outer).area <= 0.0:
        raise UsageError(f"{label}: {where}: lies entirely outside the arena ('outer')")
    return (oname or f"obstacle {i}", poly)


def circle_points(cx: float, cy: float, r: float, sides: int) -> list[tuple[float, float]]:
    """A regular polygon inscribed in the circle, first vertex at angle 0 (CCW)."""
    a = 2.0 * math.pi * np.arange(sides) / sides
    c, s = np.cos(a), np.sin(a)
    c[np.abs(c) < 1e-12] = 0.0      # exact zeros at quarter turns: a tube centred on a wall
    s[np.abs(s) < 1e-12] = 0.0      # then meets it in one point, not in a 1e-17 m sliver
    return [(cx + r * float(u), cy + r * float(v)) for u, v in zip(c, s)]


def _poses(poses: Any, label: str, free: Polygon) -> np.ndarray:
    if not isinstance(poses, list) or not poses:
        raise UsageError(f"{label}: start_poses: expected a non-empty list of [x, y, theta]")
    boundary = free.boundary
    out = np.empty((len(poses), 3), dtype=np.float64)
    for i, p in enumerate(poses):
        where = f"start pose {i}"
        if not (isinstance(p, list) and len(p) == 3 and all(_finite(v) for v in p)):
            raise UsageError(f"{label}: {where}: expected [x, y, theta], three finite numbers, got {p!r}")
        pt = Point(float(p[0]), float(p[1]))
        if not free.contains(pt):
            raise UsageError(f"{label}: {where} {p!r}: outside the free space")
        d = boundary.distance(pt)
        if d < START_CLEARANCE_M:
            raise UsageError(f"{label}: {where} {p!r}: {d:.3f} m from the nearest wall, needs >= "
                             f"{START_CLEARANCE_M:.3f} m (robot radius + 0.40 m abort distance)")
        out[i] = p
    out.setflags(write=False)
    return out


def _segments(free: Polygon) -> np.ndarray:
    """Every edge of every ring of an oriented polygon: float64[N, 4], free space on the left."""
    rows = []
    for ring in [free.exterior, *free.interiors]:
        c = np.asarray(ring.coords, dtype=np.float64)
        seg = np.hstack([c[:-1], c[1:]])
        keep = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1]) > 0.0
        rows.append(seg[keep])
    segs = np.ascontiguousarray(np.vstack(rows))
    segs.setflags(write=False)
    return segs


# ------------------------------------------------------------------ the grid

def tune_origins(bounds: tuple, free: Polygon | None = None, n: int = TUNE_ORIGINS) -> np.ndarray:
    """About n points on a lattice over the free space (or the bounds): the tuning sample."""
    x0, y0, x1, y1 = bounds
    area = free.area if free is not None else (x1 - x0) * (y1 - y0)
    step = math.sqrt(max(area, 1e-9) / n)
    xs = np.arange(x0 + step / 2, x1, step)
    ys = np.arange(y0 + step / 2, y1, step)
    gx, gy = (g.ravel() for g in np.meshgrid(xs, ys))
    if free is not None:
        keep = shapely.contains_xy(free, gx, gy)
        if np.count_nonzero(keep) >= 10:
            gx, gy = gx[keep], gy[keep]
    return np.column_stack([gx, gy])


def choose_cell_m(segments: np.ndarray, bounds: tuple, origins: np.ndarray) -> tuple[float, dict]:
    """The candidate cell edge of least modelled cost (see CELL_* above); also all the costs."""
    from gprobot.sim import raycast       # here: raycast is numba, world is imported lightly
    n = len(origins)
    k = np.arange(24)
    golden = math.pi * (3.0 - math.sqrt(5.0))
    th = (2.0 * math.pi * k[None, :] / 24 + golden * np.arange(n)[:, None]).ravel()
    ox = np.repeat(origins[:, 0], 24)
    oy = np.repeat(origins[:, 1], 24)
    dx, dy = np.cos(th), np.sin(th)
    costs = {}
    for cell in CELL_CANDIDATES_M:
        arr = _grid_arrays(segments, bounds, cell)
        c = np.zeros(2, dtype=np.int64)
        raycast.walk_counts(arr, ox, oy, dx, dy, TUNE_MAX_T_M, c)
        costs[cell] = (CELL_STEP_COST * c[0] + c[1]) / max(len(ox), 1)
    best = min(CELL_CANDIDATES_M, key=lambda cm: (costs[cm], cm))
    return best, costs


def make_arrays(segments: np.ndarray, bounds: tuple | None = None,
                cell_m: float | None = None, free: Polygon | None = None) -> WorldArrays:
    """Bin wall segments into a uniform grid; works on any segment set (tests, benchmarks).

    ``bounds`` defaults to the segments' bounding box; the grid covers it plus a 1 um margin so
    that every segment lies strictly inside.  ``cell_m`` defaults to :func:`choose_cell_m`, tuned
    on rays from the free space ``free`` when given, else from the whole bounds.
    """
    # a private copy: it is made read-only below, and the caller's array must not be
    segs = np.array(segments, dtype=np.float64, order="C", copy=True).reshape(-1, 4)
    if len(segs) == 0:
        raise ValueError("make_arrays: no segments")
    if not np.all(np.isfinite(segs)):
        raise ValueError("make_arrays: non-finite segment coordinates")
    sx = np.concatenate([segs[:, 0], segs[:, 2]])
    sy = np.concatenate([segs[:, 1], segs[:, 3]])
    if bounds is None:
        bounds = (sx.min(), sy.min(), sx.max(), sy.max())
    bounds = (min(bounds[0], sx.min()), min(bounds[1], sy.min()),
              max(bounds[2], sx.max()), max(bounds[3], sy.max()))
    if cell_m is None:
        cell_m, _ = choose_cell_m(segs, bounds, tune_origins(bounds, free))
    return _grid_arrays(segs, bounds, float(cell_m))


def _grid_arrays(segs: np.ndarray, bounds: tuple, cell_m: float) -> WorldArrays:
    """The CSR grid of edge cell_m over bounds (which contain every segment)."""
    if not (math.isfinite(cell_m) and cell_m > 0):
        raise ValueError(f"make_arrays: cell_m must be a positive number, got {cell_m!r}")
    margin = 1e-6 + 1e-9 * max(abs(v) for v in bounds)
    x0, y0 = float(bounds[0] - margin), float(bounds[1] - margin)
    nx = max(1, int(math.ceil((bounds[2] + margin - x0) / cell_m)))
    ny = max(1, int(math.ceil((bounds[3] + margin - y0) / cell_m)))

    cells_of = []
    for k, (ax, ay, bx, by) in enumerate(segs):
        ix0 = max(int(math.floor((min(ax, bx) - BIN_PAD_M - x0) / cell_m)), 0)
        ix1 = min(int(math.floor((max(ax, bx) + BIN_PAD_M - x0) / cell_m)), nx - 1)
        iy0 = max(int(math.floor((min(ay, by) - BIN_PAD_M - y0) / cell_m)), 0)
        iy1 = min(int(math.floor((max(ay, by) + BIN_PAD_M - y0) / cell_m)), ny - 1)
        for iy in range(iy0, iy1 + 1):
            for ix in range(ix0, ix1 + 1):
                bx0 = x0 + ix * cell_m - BIN_PAD_M
                by0 = y0 + iy * cell_m - BIN_PAD_M
                if _segment_touches_box(ax, ay, bx, by, bx0, by0,
                                        bx0 + cell_m + 2 * BIN_PAD_M, by0 + cell_m + 2 * BIN_PAD_M):
                    cells_of.append((iy * nx + ix, k))
    cells_of.sort()
    cell_ids = np.array([c for c, _ in cells_of], dtype=np.int64)
    items = np.array([k for _, k in cells_of], dtype=np.int32)
    start = np.zeros(nx * ny + 1, dtype=np.int64)
    np.add.at(start, cell_ids + 1, 1)
    start = np.cumsum(start).astype(np.int32)
    s_ = segs[items]
    cell_segs = np.ascontiguousarray(
        np.column_stack([s_[:, 0], s_[:, 1], s_[:, 2] - s_[:, 0], s_[:, 3] - s_[:, 1]]))

    ex = segs[:, 2] - segs[:, 0]
    ey = segs[:, 3] - segs[:, 1]
    length = np.hypot(ex, ey)
    length[length == 0] = 1.0
    normals = np.ascontiguousarray(np.column_stack([-ey / length, ex / length]))
    for a in (segs, normals, start, items, cell_segs):
        a.setflags(write=False)
    return WorldArrays(segs, normals, x0, y0, cell_m, nx, ny, start, items, cell_segs)


def _segment_touches_box(ax, ay, bx, by, x0, y0, x1, y1) -> bool:
    """Liang-Barsky: does the closed segment a-b meet the closed box [x0, x1] x [y0, y1]?"""
    t0, t1 = 0.0, 1.0
    dx, dy = bx - ax, by - ay
    for p, q in ((-dx, ax - x0), (dx, x1 - ax), (-dy, ay - y0), (dy, y1 - ay)):
        if p == 0.0:
            if q < 0.0:
                return False
        else:
            r = q / p
            if p < 0.0:
                t0 = max(t0, r)
            else:
                t1 = min(t1, r)
            if t0 > t1:
                return False
    return True
