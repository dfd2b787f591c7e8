"""The learned effect: what the effect library cannot explain, as tables fitted to run logs.

When the gap diagnosis calls a part *unexplained* (cross-talk, a dead sonar,
side lobes, materials), :mod:`gprobot.gap.learn` fits the *residual* of the
physics the simulator already models, from the training runs only, and stores
it in a file (``.npz``, :func:`save` / :func:`load`).  ``--effects
learned:FILE`` (or ``learned:file=FILE``) puts it into the simulator: the
``effects.Learned`` effect packs the file's tables at the END of the parameter
vector (``fx[N_PARAMS:]``), so no kernel signature changes, and with it off the
vector - and so the simulator - is exactly what it was.

Model class: binned empirical conditional distributions (docs/learned.md says why).

* **sensing** - for each sonar's reading, given the sonar, the simulated
  reading's range bin, the incidence of its axis on the wall it meets, and
  which neighbouring sonars (only i-1, only i+1, both; only +-2, i.e. +-15 and
  +-30 deg) simulate a much shorter range: the probabilities of seven *sources* (the sonar's own
  simulated reading, one of its four neighbours' - cross-talk, side lobes -, an
  absolute value - a dead or stuck sonar, a lost echo -, or its own reading plus
  a jump - the nearest ray's echo lost, a farther one heard) and the quantiles of
  the residual about the source, of the absolute value and of the jump.
  A reading is drawn with the project's counter-based hash
  (``pieces.hash_uniform``) of (seed, case, step, sonar) - or, for a cell whose
  source follows the place, of (seed, place, heading) - so runs do not depend
  on thread count.  A file may instead ask for *point readings*
  (``point_readings``): each reading from its cell's most probable source with the
  median residual, deterministic; a reality that is itself deterministic (a material,
  a dead sonar) is better matched so than by draws that flip single decisions.
* **actuation** - the mean residual motion per period (along-track, lateral,
  heading) given the command history: the sign of this period's and the
  previous period's turn command and how many periods the command has been in
  force.  It is deterministic (a mean, not a draw): one-period residuals carry
  the tracker's noise, which is not motion.

It conditions on the local sensing geometry and on the commands, never on the
robot's position, so it applies wherever the same geometry recurs.  This module
does not import ``effects`` (which holds the ``Learned`` class and imports it).
"""
from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numba
import numpy as np

from ..errors import UsageError
from . import pieces
from . import slots as _slots
from .raycast import cast_ray, incidence_rad

FORMAT = "gprobot-learned"
VERSION = 1
MAGIC = 14014.0        # fx[N_PARAMS + H_MAGIC]: the learned tables are there
#: where the tail starts: after the library's slots (``effects`` checks it equals its N_PARAMS;
#: this module does not import ``effects``, which holds the ``Learned`` effect class)
TAIL_START = 1 + max(v for k, v in vars(_slots).items() if k.isupper() and isinstance(v, int))
_N_PARAMS = TAIL_START

# --- header of the packed tail (offsets relative to the tail's start) -----------
H_MAGIC, H_VERSION, H_NS, H_NR, H_NI, H_NN, H_NQ, H_SENS, H_MOT, H_REDGES, H_IEDGES, H_NB_MARGIN, \
    H_NC, H_CEDGES, H_MAXR, H_NB_BINS, H_POINT = range(17)
N_HEADER = 17

N_MODES = 7            # sources of a reading: self, i-1, i+1, i-2, i+2, absolute, self + a jump
MODE_SELF, MODE_ABS, MODE_JUMP = 0, 5, 6
MODE_OFFSETS = (0, -1, 1, -2, 2)      # the sonar a source reads from, relative to i
N_TABLES = 3           # quantile tables per cell: the residual about a source, the absolute value, the jump


@numba.njit(cache=True, nogil=True)
def cell_stride(nq):
    """Floats per sensing cell: the source probabilities, three quantile tables, and the
    cell's persistence flag (1: the source follows the place, not the ping)."""
    return N_MODES + N_TABLES * nq + 1


#: the grain of the frozen random field that persistent cells draw from (m, rad)
FIELD_CELL_M = 0.05
FIELD_CELL_RAD = 5.0 * math.pi / 180.0


N_CMD = 3              # turn command sign: -, 0, +


@numba.njit(cache=True, nogil=True)
def on(fx):
    """True when ``fx`` carries learned tables (the learned effect is switched on)."""
    return fx.shape[0] > _N_PARAMS and fx[_N_PARAMS + H_MAGIC] == MAGIC


@numba.njit(cache=True, nogil=True)
def sensing_on(fx):
    return on(fx) and fx[_N_PARAMS + H_SENS] > 0.0


@numba.njit(cache=True, nogil=True)
def motion_on(fx):
    return on(fx) and fx[_N_PARAMS + H_MOT] > 0.0


@numba.njit(cache=True, nogil=True)
def _bin(edges_at, n, fx, v):
    """Index of v among the n bins whose n-1 inner edges start at fx[edges_at]."""
    b = 0
    while b < n - 1 and v >= fx[edges_at + b]:
        b += 1
    return b


@numba.njit(cache=True, nogil=True)
def axis_incidence(world, x, y, c, s, rays, i, radius, max_tr):
    """Incidence (rad) of sonar i's axis on the wall it meets; -1 when it meets none."""
    na = rays.shape[1] - 1
    ax = rays[i, na, 0]
    ay = rays[i, na, 1]
    dx = c * ax - s * ay
    dy = s * ax + c * ay
    t, seg = cast_ray(world, x + radius * dx, y + radius * dy, dx, dy, max_tr)
    if seg < 0:
        return -1.0
    return incidence_rad(world, seg, dx, dy)


@numba.njit(cache=True, nogil=True)
def sensing_cell(fx, sim, i, inc):
    """The table cell of sonar i given the 24 simulated readings and its axis incidence."""
    b = _N_PARAMS
    ns = int(fx[b + H_NS])
    nr = int(fx[b + H_NR])
    ni = int(fx[b + H_NI])
    nn = int(fx[b + H_NN])
    s = sim[i]
    r = _bin(b + int(fx[b + H_REDGES]), nr, fx, s)
    q = ni - 1 if inc < 0.0 else _bin(b + int(fx[b + H_IEDGES]), ni - 1, fx, inc)
    margin = fx[b + H_NB_MARGIN]
    near_m = sim[(i + ns - 1) % ns] < s - margin
    near_p = sim[(i + 1) % ns] < s - margin
    near2 = min(sim[(i + ns - 2) % ns], sim[(i + 2) % ns]) < s - margin
    if nn >= 5:      # which of +-1 sees nearer: 1 only i-1, 2 only i+1, 3 both; 4 only +-2
        nb = (1 if near_m else 0) + (2 if near_p else 0)
        if nb == 0 and near2:
            nb = 4
    else:            # (files of 3 bins: +-1 either, only +-2, neither)
        nb = 1 if (near_m or near_p) else (2 if near2 and nn > 2 else 0)
    return ((i * nr + r) * ni + q) * nn + nb


@numba.njit(cache=True, nogil=True)
def _quantile(fx, at, nq, u):
    """The quantile function stored at fx[at:at+nq] (levels (k+0.5)/nq), at u, linearly."""
    p = u * nq - 0.5
    if p <= 0.0:
        return fx[at]
    if p >= nq - 1:
        return fx[at + nq - 1]
    k = int(p)
    f = p - k
    return fx[at + k] * (1.0 - f) + fx[at + k + 1] * f


@numba.njit(cache=True, nogil=True)
def point_u(fx, at):
    """The uniform that :func:`draw_reading` maps to the cell's most probable source (the
    centre of its share): with it and u_q = 0.5, the cell's point reading."""
    lo = 0.0
    acc = 0.0
    best = -1.0
    for m in range(N_MODES):
        p = fx[at + m]
        if p > best:
            best = p
            lo = acc
        acc += p
    return lo + 0.5 * best


@numba.njit(cache=True, nogil=True)
def draw_reading(fx, sim, i, cell, u_mode, u_q):
    """One reading of sonar i from its cell's distribution (two uniforms in (0, 1))."""
    b = _N_PARAMS
    ns = int(fx[b + H_NS])
    nq = int(fx[b + H_NQ])
    at = b + int(fx[b + H_SENS]) + cell * cell_stride(nq)
    maxr = fx[b + H_MAXR]
    m = 0
    acc = fx[at]
    while m < N_MODES - 1 and u_mode >= acc:
        m += 1
        acc += fx[at + m]
    if m == MODE_ABS:
        v = _quantile(fx, at + N_MODES + nq, nq, u_q)
    elif m == MODE_JUMP:
        v = sim[i] + _quantile(fx, at + N_MODES + 2 * nq, nq, u_q)
    else:
        if m == 0:
            src = sim[i]
        elif m == 1:
            src = sim[(i + ns - 1) % ns]
        elif m == 2:
            src = sim[(i + 1) % ns]
        elif m == 3:
            src = sim[(i + ns - 2) % ns]
        else:
            src = sim[(i + 2) % ns]
        v = src + _quantile(fx, at + N_MODES, nq, u_q)
    return min(max(v, 0.0), maxr)


@numba.njit(cache=True, nogil=True)
def sense(world, x, y, th, rays, rp_radius, rp_max_tr, fx, seed, case_key, step, readings):
    """The learned sensing piece: replace the 24 simulated ``readings`` (from the centre)
    in place by draws from their cells' distributions."""
    n = readings.shape[0]
    sim = readings.copy()
    c = math.cos(th)
    s = math.sin(th)
    b = _N_PARAMS
    stride = cell_stride(int(fx[b + H_NQ]))
    base = b + int(fx[b + H_SENS])
    # a persistent cell draws from a random field frozen over the place and heading (an
    # echo lost at this wall from here is lost at the next period too); the others per ping
    qx = np.uint64(int(math.floor(x / FIELD_CELL_M)) + (1 << 30))
    qy = np.uint64(int(math.floor(y / FIELD_CELL_M)) + (1 << 30))
    qt = int(math.floor((th % (2.0 * math.pi)) / FIELD_CELL_RAD))
    for i in range(n):
        inc = axis_incidence(world, x, y, c, s, rays, i, rp_radius, rp_max_tr)
        cell = sensing_cell(fx, sim, i, inc)
        if fx[b + H_POINT] > 0.5:          # point readings: the most probable source, the median
            readings[i] = draw_reading(fx, sim, i, cell, point_u(fx, base + cell * stride), 0.5)
            continue
        if fx[base + cell * stride + stride - 1] > 0.5:
            u1 = pieces.hash_uniform(seed, qx, qy, qt * n + i, 23)
            u2 = pieces.hash_uniform(seed, qx, qy, qt * n + i, 24)
        else:
            u1 = pieces.hash_uniform(seed, case_key, step, i, 21)
            u2 = pieces.hash_uniform(seed, case_key, step, i, 22)
        readings[i] = draw_reading(fx, sim, i, cell, u1, u2)


@numba.njit(cache=True, nogil=True)
def cmd_sign(turn):
    return 0 if turn < -1e-9 else (2 if turn > 1e-9 else 1)


@numba.njit(cache=True, nogil=True)
def motion_cell(fx, turn, prev_turn, periods_in_force):
    b = _N_PARAMS
    nc = int(fx[b + H_NC])
    k = _bin(b + int(fx[b + H_CEDGES]), nc, fx, periods_in_force)
    return (cmd_sign(turn) * N_CMD + cmd_sign(prev_turn)) * nc + k


@numba.njit(cache=True, nogil=True)
def history(turn, step, state):
    """Update the command history ``state`` (float64[2]: previous command, periods the
    current command has been in force) for this period's command; returns the cell inputs
    (previous command, periods in force)."""
    if step == 0:
        state[0] = turn
        state[1] = 0.0
    prev = state[0]
    if step > 0:
        state[1] = state[1] + 1.0 if turn == prev else 0.0
    state[0] = turn
    return prev, state[1]


@numba.njit(cache=True, nogil=True)
def shift(fx, pose, dth, cell):
    """Add motion cell ``cell``'s mean residual (along, lateral in the frame of the pose
    before the move, heading) to ``pose``, which ``kernel.move`` just turned by ``dth``."""
    b = _N_PARAMS
    at = b + int(fx[b + H_MOT]) + 3 * cell
    th0 = pose[2] - dth
    c = math.cos(th0)
    s = math.sin(th0)
    pose[0] += c * fx[at] - s * fx[at + 1]
    pose[1] += s * fx[at] + c * fx[at + 1]
    pose[2] += fx[at + 2]


@numba.njit(cache=True, nogil=True)
def move(fx, pose, dth, turn, step, state):
    """The learned actuation piece, called after ``kernel.move``: this period's command
    ``turn`` updates the history ``state`` (float64[2]), then :func:`shift`."""
    prev, k = history(turn, step, state)
    shift(fx, pose, dth, motion_cell(fx, turn, prev, k))


# --- the tables, as arrays and as a file ------------------------------------------------
def pack_tail(t: dict) -> np.ndarray:
    """The packed tail (header + tables) from the table dict (see :func:`empty_tables`)."""
    redges = np.asarray(t["range_edges_m"], float)
    iedges = np.asarray(t["incidence_edges_rad"], float)
    cedges = np.asarray(t["in_force_edges"], float)
    sens = np.asarray(t["sensing"], float) if t.get("sensing") is not None else None
    mot = np.asarray(t["motion"], float) if t.get("motion") is not None else None
    parts = [np.zeros(N_HEADER)]
    h = parts[0]
    h[H_MAGIC] = MAGIC
    h[H_VERSION] = VERSION
    h[H_NS] = t["n_sonars"]
    h[H_NR] = len(redges) + 1
    h[H_NI] = len(iedges) + 2          # the inner bins, the last angle bin, and "no wall"
    h[H_NN] = t["neighbour_bins"]
    h[H_NQ] = t["n_quantiles"]
    h[H_NB_MARGIN] = t["neighbour_margin_m"]
    h[H_NC] = len(cedges) + 1
    h[H_MAXR] = t["max_reading_m"]
    h[H_NB_BINS] = t["neighbour_bins"]
    h[H_POINT] = float(t.get("point_readings", 0))
    n = N_HEADER

    def put(a):
        nonlocal n
        parts.append(np.asarray(a, float).ravel())
        at = n
        n += parts[-1].size
        return at
    h[H_REDGES] = put(redges)
    h[H_IEDGES] = put(iedges)
    h[H_CEDGES] = put(cedges)
    h[H_SENS] = put(sens) if sens is not None else 0.0
    h[H_MOT] = put(mot) if mot is not None else 0.0
    return np.concatenate(parts)


def save(path: str | Path, tables: dict, meta: dict) -> Path:
    """Write the learned effect's file (``.npz``: the tables plus a JSON metadata string)."""
    import json
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {k: np.asarray(v, float) for k, v in tables.items()
              if k in ("range_edges_m", "incidence_edges_rad", "in_force_edges", "sensing", "motion")
              and v is not None}
    scal = {k: tables[k] for k in ("n_sonars", "neighbour_bins", "n_quantiles", "neighbour_margin_m",
                                   "max_reading_m")}
    scal["point_readings"] = int(tables.get("point_readings", 0))
    doc = {"format": FORMAT, "version": VERSION, **scal, "meta": meta}
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, __doc__=np.array(json.dumps(doc)), **arrays)
    tmp.replace(path)
    return path


def load(path: str | Path) -> tuple[dict, dict]:
    """Read a learned effect's file: ``(tables, meta)``; a clear error on anything else."""
    import json
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"learned effect file {str(path)!r} not found",
                         hint="gprobot diagnose writes one (--learned-out FILE) when the library leaves a residual")
    try:
        with np.load(path, allow_pickle=False) as z:
            doc = json.loads(str(z["__doc__"]))
            arrays = {k: z[k] for k in z.files if k != "__doc__"}
    except Exception as exc:  # noqa: BLE001 - any unreadable file is one message
        raise UsageError(f"{path}: not a learned effect file ({type(exc).__name__}: {exc})") from None
    if doc.get("format") != FORMAT or doc.get("version") != VERSION:
        raise UsageError(f"{path}: not a {FORMAT} version {VERSION} file "
                         f"(format {doc.get('format')!r}, version {doc.get('version')!r})")
    t = {k: doc[k] for k in ("n_sonars", "neighbour_bins", "n_quantiles", "neighbour_margin_m",
                             "max_reading_m")}
    t["point_readings"] = int(doc.get("point_readings", 0))     # files before it: draws
    t.update({"sensing": None, "motion": None, **arrays})
    return t, doc.get("meta", {})


_TAIL_CACHE: dict = {}


def tail_of_file(path: str | Path) -> np.ndarray:
    """The packed tail of a file (cached by path, size and modification time)."""
    p = Path(path).resolve()
    st = p.stat() if p.is_file() else None
    key = (str(p), st.st_size if st else None, st.st_mtime_ns if st else None)
    if key not in _TAIL_CACHE:
        t, _ = load(p)
        _TAIL_CACHE.clear()
        _TAIL_CACHE[key] = pack_tail(t)
    return _TAIL_CACHE[key]


def file_sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()
