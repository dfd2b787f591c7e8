"""Read a ``gprobot-env`` file on its own: JSON + shapely -> a flat segment list.

The format is ``docs/environments.md``: free space = ``outer`` minus the union
of the obstacles, circles as regular ``sides``-gons inscribed with the first
vertex at angle 0.  Unlike :mod:`gprobot.sim.world` this reader keeps every
vertex the boolean operations leave (no simplification, no grid): the ray
caster here tests every segment.  It checks only what it needs to build a
correct world; the full validation of a file is gprobot's loader's job.
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import Polygon
from shapely.geometry.polygon import orient

from ..errors import UsageError

ENVS_DIR = Path(__file__).resolve().parents[2] / "envs"


@dataclass(frozen=True, eq=False)
class Environment:
    """One environment: name, file, its hash, the free space and its walls."""

    name: str
    path: Path
    sha256: str
    free_space: Polygon
    segments: np.ndarray        # float64[N, 4]: x0, y0, x1, y1 of every ring edge
    start_poses: np.ndarray     # float64[K, 3] as listed in the file


def _resolve(name_or_path: str | Path) -> Path:
    s = str(name_or_path)
    if "/" not in s and not s.endswith(".json"):
        for d in (ENVS_DIR, Path.cwd() / "envs"):
            if (d / f"{s}.json").is_file():
                return d / f"{s}.json"
    p = Path(s)
    if not p.is_file():
        raise UsageError(f"no environment {s!r} (neither an id in {ENVS_DIR} nor a file)")
    return p


def _ring(points, where: str, path: Path) -> list:
    try:
        pts = [(float(x), float(y)) for x, y in points]
    except (TypeError, ValueError):
        raise UsageError(f"{path}: {where}: a ring must be a list of [x, y] points") from None
    if len(pts) < 4 or pts[0] != pts[-1]:
        raise UsageError(f"{path}: {where}: a ring must be closed (last point = first) with >= 3 points")
    return pts


def _circle(cx: float, cy: float, r: float, sides: int) -> list:
    pts = [(cx + r * math.cos(2.0 * math.pi * j / sides), cy + r * math.sin(2.0 * math.pi * j / sides))
           for j in range(sides)]
    # quarter-turn vertices exactly on the axes (the format says so)
    pts = [(cx + r, cy) if j == 0 else (cx, cy + r) if 4 * j == sides else
           (cx - r, cy) if 2 * j == sides else (cx, cy - r) if 4 * j == 3 * sides else p
           for j, p in enumerate(pts)]
    return pts + [pts[0]]


def load_environment(name_or_path: str | Path = "corridor") -> Environment:
    """The environment by id (``envs/<id>.json``) or path; bad input is a UsageError."""
    path = _resolve(name_or_path)
    data = path.read_bytes()
    try:
        doc = json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise UsageError(f"{path}: bad JSON: {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != "gprobot-env" or doc.get("version") != 1:
        raise UsageError(f"{path}: not a gprobot-env version 1 file")
    for key in ("name", "outer", "start_poses"):
        if key not in doc:
            raise UsageError(f"{path}: top level: missing {key!r}")
    outer = Polygon(_ring(doc["outer"], "outer", path))
    holes = []
    for i, ob in enumerate(doc.get("obstacles", [])):
        where = f"obstacle {i}"
        if not isinstance(ob, dict) or ("circle" in ob) == ("polygon" in ob):
            raise UsageError(f"{path}: {where}: needs exactly one of 'circle' or 'polygon'")
        if "circle" in ob:
            try:
                cx, cy, r = (float(v) for v in ob["circle"])
                sides = int(ob.get("sides", 16))
            except (TypeError, ValueError):
                raise UsageError(f"{path}: {where}: 'circle' must be [cx, cy, r]") from None
            holes.append(Polygon(_circle(cx, cy, r, sides)))
        else:
            holes.append(Polygon(_ring(ob["polygon"], where, path)))
    free = outer.difference(shapely.unary_union(holes)) if holes else outer
    if free.geom_type != "Polygon" or free.is_empty or not free.is_valid:
        raise UsageError(f"{path}: free space: not one valid connected polygon")
    free = orient(free, sign=1.0)    # exterior CCW, holes CW: free space on each edge's left
    segs = []
    for ring in (free.exterior, *free.interiors):
        c = np.asarray(ring.coords, dtype=np.float64)
        for a, b in zip(c[:-1], c[1:]):
            if a[0] != b[0] or a[1] != b[1]:
                segs.append((a[0], a[1], b[0], b[1]))
    try:
        starts = np.asarray(doc["start_poses"], dtype=np.float64).reshape(-1, 3)
    except (TypeError, ValueError):
        raise UsageError(f"{path}: start_poses: must be a list of [x, y, theta]") from None
    return Environment(name=str(doc["name"]), path=path.resolve(), sha256=hashlib.sha256(data).hexdigest(),
                       free_space=free, segments=np.ascontiguousarray(segs, dtype=np.float64),
                       start_poses=starts)
