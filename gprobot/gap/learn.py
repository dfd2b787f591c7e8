"""Fitting the learned effect from run logs, and judging it on held-out runs.

:func:`fit` builds the tables of :mod:`gprobot.sim.learned` from the TRAINING
logs only, against a *base* simulator (the nominal one plus whatever library
effects the diagnosis identified), with the diagnosis's own replay
(:func:`replay.predict_sonar` at the logged poses, :func:`replay.motion_residual`
one period ahead).  :func:`fallback` is what ``gprobot diagnose`` calls when a
part stays *unexplained*: fit, write the file, and report the held-out closure at
every level next to the best library fit.  :func:`prediction_quality` scores
predictions in the terms of seed 000 (R^2 of the next pose's displacement and of
the readings).
"""
from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path
from typing import Sequence

import numba
import numpy as np
from numba import prange

from ..sim import effects as fx_mod
from ..sim import kernel
from ..sim import learned as L
from . import closure, replay

#: bins of the sensing tables (choices, docs/learned.md): the simulated reading (m, from the
#: centre; the last bin is "no echo"), the axis incidence (rad; then "no wall"), and the
#: periods a command has been in force
RANGE_EDGES_M = (0.6, 0.9, 1.3, 1.8, 2.5, 3.5)
INCIDENCE_EDGES_DEG = (20.0, 40.0, 60.0)
IN_FORCE_EDGES = (1.0, 2.0, 3.0, 5.0, 8.0)
#: a neighbour "sees nearer" when its simulated reading is shorter by this much: SUB_JUMP_MIN_M,
#: where readings 3-10 cm off are told (0.10 m before: a cell with a neighbour 3-10 cm nearer,
#: where side lobes and cross-talk shorten readings, was pooled with cells with none nearer)
NEIGHBOUR_MARGIN_M = 0.03
#: the neighbour condition's bins: neither, only i-1 nearer, only i+1 nearer, both, only +-2
#: nearer (3 before: +-1 either way, which let a cell draw the FARTHER of the two neighbours
#: where an echo arrives only from a nearer one: foreign cross-talk 0.25, 0.017 per reading)
NEIGHBOUR_BINS = 5
N_QUANTILES = 16
#: a reading within this of its own simulated reading comes from it; within NB_TOL of a
#: neighbour's (and not its own), from that neighbour; else it is off every source (per cell:
#: an absolute value - dead sonar, lost echo - or its own reading plus a jump).  Before, only
#: beyond 0.30 m of its own: one 0.10-0.30 m off was the own source, with the cell's median
#: offset, and gprobot's side lobes put 5.3 % of all readings there (0.07 % without them)
SELF_TOL_M = 0.10
NB_TOL_M = 0.05
#: a reading SUB_JUMP_MIN_M..SELF_TOL_M off its own simulated reading is a neighbour's when it
#: lies within NB_SUB_TOL_M of that neighbour's reading; what is left of such readings beyond
#: the pose-noise null's share and the neighbour sources' draws (by SUB_JUMP_Z standard errors,
#: per sensing geometry) is drawn as the own reading plus a *sub-tolerance jump*.  gprobot's side lobes shorten 5 % of all readings by 3-10 cm (6.8 % short, 1.2 % long;
#: 1.5 % and 1.4 % without side lobes), and one such echo 5.8 cm short turns the robot in a
#: held-out run (docs/learned.md, Rerun 3).  Below SUB_JUMP_MIN_M the pose noise moves many
#: readings (5 mm, 0.5 deg: 6.5 % by more than 3 cm), and a cell's shift there is its median
#: offset.  The neighbour margin is the same value
SUB_JUMP_MIN_M = 0.03
NB_SUB_TOL_M = 0.5 * SUB_JUMP_MIN_M
MIN_CELL = 40                 # samples a cell needs before it stands on its own (else backs off)
MIN_MOTION_CELL = 100
PERSIST_RATIO = 3.0           # a source that repeats this many times more often than chance follows the place
MIN_BREAKS = 5                # periods' worth of prior on each persistence rate (the cell's share)
MIN_SEEN = 10                 # readings where a source can be seen before its share is taken there
#: point readings replace the draws, and the learned effect replaces the base simulator, only
#: when better on the training runs by this many standard errors of the draws' own gaps
MARGIN_SE = 2.0
EFFICIENCY_MIN = 0.5          # a neighbour's share is divided by at most 1 / this for echoes the pose noise hides
MOTION_Z = 3.0                # a cell's mean residual motion is kept when |mean| > z * its s.e.
#: a sensing cell's median offset about its source is kept on the same rule: when, less the
#: offset the pose noise alone gives there (the null's), it is beyond this many standard errors
OFFSET_Z = MOTION_Z
#: ... counting one reading per this many periods of a log: a sonar's consecutive readings see the
#: same wall from nearly the same pose and are not independent (the replay's window, 1 s)
OFFSET_BLOCK = replay.HORIZON
SUB_JUMP_Z = OFFSET_Z
#: ... counting one reading per this many periods: a sonar's 3-10 cm readings are nearly
#: independent from ping to ping (side lobes and cross-talk are drawn per ping), and their
#: indicator's variance inflation over 1 s, 1 + 2 sum of its autocorrelations at lags 1-10, was
#: 1.7 (side lobe), 1.9 (cross-talk) and 2.9 (dead sonar, the null) in the test suite's logs
SUB_JUMP_BLOCK = 3
#: closed-loop re-runs of each held-out case under the learned effect (noise seeds seed..seed+K-1):
#: the behaviour levels compare their mean with the log (closure's, one number for both)
BEHAVIOUR_SEEDS = closure.BEHAVIOUR_SEEDS


@numba.njit(cache=True, parallel=True)
def _cells(world, poses, sim, rays, radius, max_tr, fx, out):
    """The learned sensing cell of every (row, sonar), as the kernel computes it."""
    n, m = sim.shape
    for k in prange(n):
        c = math.cos(poses[k, 2])
        s = math.sin(poses[k, 2])
        for i in range(m):
            inc = L.axis_incidence(world, poses[k, 0], poses[k, 1], c, s, rays, i, radius, max_tr)
            out[k, i] = L.sensing_cell(fx, sim[k], i, inc)


@numba.njit(cache=True)
def _motion_cells(cmd, starts, fx, out):
    """The learned motion cell of every row, from the command history (the kernel's rule)."""
    state = np.zeros(2)
    for j in range(starts.shape[0] - 1):
        for k in range(starts[j], starts[j + 1]):
            prev, inforce = L.history(cmd[k], k - starts[j], state)
            out[k] = L.motion_cell(fx, cmd[k], prev, inforce)


@numba.njit(cache=True)
def _windows_learned(poses, wv, cells, starts, dt, horizon, fx, out):
    """As :func:`replay.motion_residuals`, with the learned motion piece after each move
    (``cells``: each row's motion cell, :func:`_motion_cells`)."""
    p = np.empty(3)
    for k in range(out.shape[0]):
        out[k, 0] = np.nan
        out[k, 1] = np.nan
        out[k, 2] = np.nan
    for j in range(starts.shape[0] - 1):
        k = starts[j]
        while k + horizon <= starts[j + 1] - 1:
            p[0] = poses[k, 0]
            p[1] = poses[k, 1]
            p[2] = poses[k, 2]
            for t in range(k, k + horizon):
                kernel.move(p, wv[t, 0], wv[t, 1], dt)
                L.shift(fx, p, wv[t, 0] * dt, cells[t])
            e = k + horizon
            replay._frame_residual(poses, k, e, p, poses[e, 2] - p[2], out)
            k += horizon


@numba.njit(cache=True, parallel=True)
def _expected(world, poses, sim, rays, radius, max_tr, fx, out):
    """The learned model's expected reading of every (row, sonar) (its point prediction)."""
    n, m = sim.shape
    b = L._N_PARAMS
    nq = int(fx[b + L.H_NQ])
    base = b + int(fx[b + L.H_SENS])
    maxr = fx[b + L.H_MAXR]
    for k in prange(n):
        c = math.cos(poses[k, 2])
        s = math.sin(poses[k, 2])
        for i in range(m):
            inc = L.axis_incidence(world, poses[k, 0], poses[k, 1], c, s, rays, i, radius, max_tr)
            cell = L.sensing_cell(fx, sim[k], i, inc)
            at = base + cell * L.cell_stride(nq)
            mr = 0.0
            ma = 0.0
            mj = 0.0
            for q in range(nq):
                mr += fx[at + L.N_MODES + q] / nq
                ma += fx[at + L.N_MODES + nq + q] / nq
                mj += fx[at + L.N_MODES + 2 * nq + q] / nq
            v = fx[at + L.MODE_ABS] * ma + fx[at + L.MODE_JUMP] * (sim[k, i] + mj)
            for mode in range(5):
                o = (0, -1, 1, -2, 2)[mode]
                v += fx[at + mode] * (sim[k, (i + o + m) % m] + mr)
            out[k, i] = min(max(v, 0.0), maxr)


def _header_tables(n_sonars: int, max_reading_m: float) -> dict:
    return {"n_sonars": n_sonars, "neighbour_bins": NEIGHBOUR_BINS, "n_quantiles": N_QUANTILES,
            "neighbour_margin_m": NEIGHBOUR_MARGIN_M, "max_reading_m": float(max_reading_m),
            "range_edges_m": np.array(RANGE_EDGES_M + (max_reading_m - 1e-6,)),
            "incidence_edges_rad": np.radians(INCIDENCE_EDGES_DEG),
            "in_force_edges": np.array(IN_FORCE_EDGES), "sensing": None, "motion": None}


def _fx_with(base_fx: np.ndarray, tables: dict) -> np.ndarray:
    return np.concatenate([base_fx[:fx_mod.N_PARAMS], L.pack_tail(tables)])


def _dims(t: dict) -> tuple[int, int, int, int]:
    return (t["n_sonars"], len(t["range_edges_m"]) + 1, len(t["incidence_edges_rad"]) + 2, t["neighbour_bins"])


def _weighted_quantiles(key: np.ndarray, val: np.ndarray, w: np.ndarray, n_keys: int, nq: int) -> np.ndarray:
    """Per key: the nq quantiles (levels (k+0.5)/nq) of its values weighted by ``w`` (the
    weighted CDF at each value's mid-weight, interpolated linearly); 0 where a key has none.
    Values of weight 0 are left out."""
    pos = w > 0.0
    key, val, w = key[pos], val[pos], w[pos]
    order = np.lexsort((val, key))
    k, v, ww = key[order], val[order], w[order]
    out = np.zeros((n_keys, nq))
    bounds = np.flatnonzero(np.diff(np.concatenate([[-1], k, [n_keys]])))
    lev = (np.arange(nq) + 0.5) / nq
    for a, b in zip(bounds[:-1], bounds[1:]):
        tot = ww[a:b].sum()
        if tot <= 0.0:
            continue
        cdf = (np.cumsum(ww[a:b]) - 0.5 * ww[a:b]) / tot
        out[k[a]] = np.interp(lev, cdf, v[a:b])
    return out


def _group_quantiles(key: np.ndarray, val: np.ndarray, n_keys: int, nq: int) -> tuple[np.ndarray, np.ndarray]:
    """Per key: the count and the nq quantiles (levels (k+0.5)/nq, linear) of its values."""
    order = np.lexsort((val, key))
    k, v = key[order], val[order]
    counts = np.bincount(k, minlength=n_keys)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    lev = (np.arange(nq) + 0.5) / nq
    out = np.zeros((n_keys, nq))
    has = np.flatnonzero(counts)
    pos = lev[None, :] * (counts[has, None] - 1)
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, counts[has, None] - 1)
    f = pos - lo
    a = first[has, None]
    out[has] = v[a + lo] * (1.0 - f) + v[a + hi] * f
    return counts, out


def _sources(Lg: np.ndarray, S: np.ndarray, maxr: float) -> tuple[np.ndarray, np.ndarray]:
    """The source of each reading (0 self, 1-4 a neighbour, 5 off every source: beyond
    SELF_TOL_M of its own reading and NB_TOL_M of every neighbour's) and its residual about
    the source (about its own reading for 5)."""
    ns = S.shape[1]
    idx = np.arange(ns)
    E = np.stack([Lg - S[:, (idx + o) % ns] for o in L.MODE_OFFSETS], axis=0)     # (5, n, 24)
    both_max = (Lg >= maxr - 1e-6) & (S >= maxr - 1e-6)
    E[0][both_max] = 0.0
    a = np.abs(E)
    nb = 1 + np.argmin(a[1:], axis=0)
    nb_err = np.take_along_axis(a, nb[None], axis=0)[0]
    mode = np.full(Lg.shape, L.MODE_ABS, dtype=np.int64)
    mode[a[0] <= SELF_TOL_M] = 0
    from_nb = (a[0] > SELF_TOL_M) & (nb_err <= NB_TOL_M)
    # ... and one 3-10 cm off its own that lies within half that of a neighbour's (so nearer the
    # neighbour's than its own): cross-talk from a neighbour that reads nearly what the sonar reads
    from_nb |= (a[0] > SUB_JUMP_MIN_M) & (a[0] <= SELF_TOL_M) & (nb_err <= NB_SUB_TOL_M)
    mode[from_nb] = nb[from_nb]
    resid = np.take_along_axis(E, np.minimum(mode, 4)[None], axis=0)[0]
    resid[mode == L.MODE_ABS] = E[0][mode == L.MODE_ABS]
    return mode, resid


def _distinguishable(S: np.ndarray, tol_m: float = SUB_JUMP_MIN_M + NB_SUB_TOL_M) -> np.ndarray:
    """(n, sonars, N_MODES): whether a reading from each source would be told apart from the
    sonar's own: a neighbour's simulated reading more than ``tol_m`` from the own one
    (:func:`_sources` gives a neighbour a reading 3-10 cm off within 1.5 cm of its reading, so
    one 4.5 cm off can be told; absolute values and jumps always count).  A source's share is
    its share where it can be seen: cross-talk from a neighbour that reads what the sonar reads
    is there but invisible."""
    ns = S.shape[1]
    idx = np.arange(ns)
    D = np.ones(S.shape + (L.N_MODES,), dtype=bool)
    for m, o in enumerate(L.MODE_OFFSETS[1:], start=1):
        D[:, :, m] = np.abs(S[:, (idx + o) % ns] - S) > tol_m
    return D


def _median_se(key: np.ndarray, val: np.ndarray, n_keys: int, nq: int) -> tuple[np.ndarray, np.ndarray]:
    """Per key: the median of its values (the mean of the two middle of nq quantiles, the
    offset the tables kept before) and its standard error, 1.2533 sigma / sqrt(n / OFFSET_BLOCK)
    with sigma from the spread between the 1/8 and 7/8 quantiles (2.30 sigma for a normal
    law); inf where a key has fewer than 2 values."""
    cnt, q = _group_quantiles(key, val, n_keys, nq)
    med = 0.5 * (q[:, nq // 2 - 1] + q[:, nq // 2])
    _, spread = _iqr(key, val, n_keys)
    se = np.where(cnt >= 2, 1.2533 * (spread / 2.3007) / np.sqrt(np.maximum(cnt, 1) / OFFSET_BLOCK), np.inf)
    return med, se


def _iqr(key: np.ndarray, val: np.ndarray, n_keys: int) -> tuple[np.ndarray, np.ndarray]:
    cnt, q = _group_quantiles(key, val, n_keys, 4)           # levels 1/8, 3/8, 5/8, 7/8
    return cnt, q[:, 3] - q[:, 0]


def _own_takes_the_rest(other: np.ndarray) -> np.ndarray:
    """A cell's source probabilities from the shares of the sources other than the own reading
    (scaled down where they sum over 1); the own reading takes what is left."""
    other = other / np.maximum(other.sum(axis=1, keepdims=True), 1.0)
    return np.concatenate([1.0 - other.sum(axis=1, keepdims=True), other], axis=1)


def _in_sub_band(resid: np.ndarray) -> np.ndarray:
    a = np.abs(resid)
    return (a > SUB_JUMP_MIN_M) & (a <= SELF_TOL_M)


def _sub_jumps(key: np.ndarray, own: np.ndarray, off_own: np.ndarray, off_own_n: np.ndarray, cnt: np.ndarray,
               nk: int, nb_delta: list, nb_probs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per cell: the share of its readings that are sub-tolerance jumps (:data:`SUB_JUMP_MIN_M`),
    short and long apart.  Each is the logs' share of readings 3-10 cm off their own simulated
    one (``off_own``, any source) less the pose-noise null's (``off_own_n``) and less what the
    cell's neighbour sources already draw there (``nb_probs``: per cell, the shares of sources
    1-4; ``nb_delta``: per reading, each neighbour's simulated reading less the own one), kept
    beyond SUB_JUMP_Z standard errors (SUB_JUMP_BLOCK).  Also the weight of each own-source
    reading in the band, per cell and side (0 short, 1 long): its side's excess over its side's
    own-source share, for the jump table."""
    n = np.maximum(cnt, 1).astype(float)
    n_eff = np.maximum(cnt / SUB_JUMP_BLOCK, 1.0)
    sub = np.zeros(nk)
    w = np.zeros((nk, 2))
    for side, sign in enumerate((-1.0, 1.0)):
        band = _in_sub_band(off_own) & (sign * off_own > 0.0)
        band_n = _in_sub_band(off_own_n) & (sign * off_own_n > 0.0)
        s_log = np.bincount(key[band], minlength=nk) / n
        s_own = np.bincount(key[band & own], minlength=nk) / n
        s_null = np.bincount(key[band_n], minlength=nk) / n
        drawn = sum(nb_probs[key, m] * (_in_sub_band(d) & (sign * d > 0.0)) for m, d in enumerate(nb_delta))
        s_nb = np.bincount(key, weights=drawn, minlength=nk) / n
        se = np.sqrt((s_log * (1.0 - s_log) + s_null * (1.0 - s_null)) / n_eff)
        ex = np.minimum(s_log - s_null - s_nb, s_own)
        keep = ex > SUB_JUMP_Z * se
        sub += np.where(keep, ex, 0.0)
        w[:, side] = np.where(keep, ex / np.maximum(s_own, 1e-12), 0.0)
    return sub, w


def _add_sub_jumps(out: np.ndarray, c: np.ndarray, geo: np.ndarray, geo_of_cell: np.ndarray, own: np.ndarray,
                   off_own: np.ndarray, off_own_n: np.ndarray, nb_delta: list, n_geo: int, nq: int,
                   eligible: np.ndarray) -> np.ndarray:
    """Add the sub-tolerance jumps to the fitted cells ``out`` (in place); returns each cell's
    added share.  They are estimated per sensing geometry (``geo``, per reading: range,
    incidence and neighbours, pooled over the healthy sonars), where a side lobe or a near
    neighbour's echo shows; a cell's own counts are too few (gprobot side lobe: the cell that
    turns a held-out run holds 54 training readings, a third of them 3-10 cm short, below
    3 s.e.).  A cell's jump table becomes the mixture of its far jumps and its geometry's 3-10 cm
    readings, each weighted by its share.  Only ``eligible`` cells get them (not the odd sonars')."""
    nb_probs = out[c, 1:L.MODE_ABS]                    # per reading: its cell's neighbour shares
    cnt = np.bincount(geo, minlength=n_geo)
    sub_g, w_g = _sub_jumps(geo, own, off_own, off_own_n, cnt, n_geo, nb_delta, nb_probs)
    w = np.where(own & _in_sub_band(off_own), w_g[geo, (off_own > 0.0).astype(np.int64)], 0.0)
    band_q = _weighted_quantiles(geo, off_own, w, n_geo, nq)         # (weight 0: left out)
    sub = np.where(eligible, sub_g[geo_of_cell], 0.0)
    has = np.flatnonzero(sub > 0.0)
    jt = slice(L.N_MODES + 2 * nq, L.N_MODES + 3 * nq)
    p_far = out[has, L.MODE_JUMP]
    vals = np.concatenate([out[has, jt], band_q[geo_of_cell[has]]], axis=1)          # (cells, 2 nq)
    wts = np.concatenate([np.repeat(p_far[:, None], nq, axis=1), np.repeat(sub[has, None], nq, axis=1)], axis=1)
    rows = np.repeat(np.arange(len(has)), 2 * nq)
    out[has, jt] = _weighted_quantiles(rows, vals.ravel(), wts.ravel(), len(has), nq)
    out[has, L.MODE_JUMP] += sub[has]
    out[has, :L.N_MODES] = _own_takes_the_rest(out[has, 1:L.N_MODES])
    return sub


def fit_sensing(ls: replay.LogSet, rows: np.ndarray, base_fx: np.ndarray, tables: dict,
                pose_sigma: tuple[float, float] = (0.0, 0.0), seed: int = 0) -> tuple[np.ndarray, dict]:
    """The sensing tables from the logged readings at ``rows`` against the base simulator.

    Each reading is given a source (:func:`_sources`).  One far from every source is an
    *absolute* value (a dead sonar, a lost echo) or its own reading plus a *jump* (the
    nearest ray lost, a farther one heard): per cell, whichever of the two spreads less.
    Off every source means beyond SELF_TOL_M of its own reading (a side lobe's nearer echo
    10-30 cm short is one too).
    The residual about a source is kept as the cell's median offset only: the white
    range noise is the library's ``noise`` effect, and the rest of the spread follows the
    geometry (a cone sampled differently, pose noise), so drawing it at random would
    flip decisions the real sensor takes the same way every time.

    A reading 3-10 cm off its own that lies within 1.5 cm of a neighbour's is that
    neighbour's; the rest of such readings beyond the pose-noise null's share become
    sub-tolerance jumps (:func:`_add_sub_jumps`, only with a null: ``pose_sigma`` > 0).

    ``pose_sigma`` (m, rad): the noise of the logged poses (the diagnosis's tracker
    estimate).  Edges make pose noise look like neighbours' or absolute readings; the same
    assignment on a *null* (the simulator against itself at poses perturbed by that noise)
    measures how often, and its source shares are taken off each cell's.
    """
    maxr = tables["max_reading_m"]
    S = replay.predict_sonar(ls, base_fx, rows)
    Lg = ls.sonar[rows]
    ns, nr, ni, nn = _dims(tables)
    fx = _fx_with(base_fx, tables)
    rays = kernel.ray_table(ls.bearings, ls.rp, base_fx)
    cells = np.empty(S.shape, dtype=np.int64)
    _cells(ls.world.arrays, np.ascontiguousarray(ls.poses[rows]), np.ascontiguousarray(S), rays,
           ls.rp[kernel.RP_RADIUS], ls.rp[kernel.RP_MAX_TR], fx, cells)
    mode, resid = _sources(Lg, S, maxr)
    seen = _distinguishable(S).reshape(-1, L.N_MODES)      # per flat reading and source
    # (persistence counts a neighbour only where it reads otherwise by more than the own tolerance:
    # whether a reading 3-10 cm off lies within 1.5 cm of a neighbour's follows the geometry, so
    # those readings repeat from period to period as the geometry does, not the place)
    seen_far = _distinguishable(S, SELF_TOL_M).reshape(-1, L.N_MODES)
    null = pose_sigma[0] > 0.0 or pose_sigma[1] > 0.0
    pose_spread = None
    if null:
        rng = np.random.default_rng([seed, 0x1EA2])
        P = ls.poses[rows] + rng.normal(size=(len(rows), 3)) * np.array([pose_sigma[0], pose_sigma[0], pose_sigma[1]])
        S_null = replay.predict_sonar_at(ls, base_fx, rows, P)
        mode_n, resid_n = _sources(S, S_null, maxr)
        # ... and how often a neighbour's echo is still told as that neighbour's under the pose
        # noise (a reading of neighbour i+o at the pose, against the simulator at the noisy pose)
        seen_n = _distinguishable(S_null).reshape(-1, L.N_MODES)
        idx = np.arange(ns)
        heard_n = [(_sources(S[:, (idx + o) % ns], S_null, maxr)[0].ravel() == m) & seen_n[:, m]
                   for m, o in enumerate(L.MODE_OFFSETS[1:], start=1)]
        pose_spread = (S_null - S).ravel()        # what the pose noise alone does to a reading
        nb_delta = [(S[:, (idx + o) % ns] - S).ravel() for o in L.MODE_OFFSETS[1:]]
        off_own, off_own_n = (Lg - S).ravel(), (S - S_null).ravel()
    # back off from (sonar, range, incidence, neighbours) to (sonar, range, neighbours), (sonar, range),
    # then over all sonars (range, incidence, neighbours), (range): never across range bins, since
    # a residual means something only at its range
    c = cells.ravel()
    i_of = c // (nr * ni * nn)
    r_of = (c // (ni * nn)) % nr
    q_of = (c // nn) % ni
    n_of = c % nn
    # ... except a sonar that is not like the others (most of its readings far from every
    # source: dead, stuck), which backs off to itself: what is wrong with it is wrong at every range
    levels = [c, (i_of * nr + r_of) * nn + n_of, i_of * nr + r_of, i_of, (r_of * ni + q_of) * nn + n_of, r_of]
    sizes = [ns * nr * ni * nn, ns * nr * nn, ns * nr, ns, nr * ni * nn, nr]
    full = np.arange(sizes[0])
    fi, fr, fq, fn = full // (nr * ni * nn), (full // (ni * nn)) % nr, (full // nn) % ni, full % nn
    full_keys = [full, (fi * nr + fr) * nn + fn, fi * nr + fr, fi, (fr * ni + fq) * nn + fn, fr]
    n_levels = len(levels)
    own = mode == 0
    spread_L = np.array([np.subtract(*np.quantile(Lg[own[:, i], i], [0.875, 0.125])) if own[:, i].sum() > 10
                         else np.inf for i in range(ns)])
    spread_r = np.array([np.subtract(*np.quantile(resid[own[:, i], i], [0.875, 0.125])) if own[:, i].sum() > 10
                         else 0.0 for i in range(ns)])
    odd_sonar = ((mode == L.MODE_ABS).mean(axis=0) > 0.5) | (spread_L < 0.5 * spread_r)
    m_flat, res_flat, L_flat, S_flat = mode.ravel(), resid.ravel(), Lg.ravel(), S.ravel()
    lost = L_flat >= maxr - 1e-6
    # consecutive periods of one log (flat index k and k - 24: the same sonar, the step before)
    n_sonar_shift = ns
    same = np.zeros(len(rows), dtype=bool)
    same[1:] = (ls.log_of[rows][1:] == ls.log_of[rows][:-1]) & (rows[1:] == rows[:-1] + 1)
    prev_ok = np.repeat(same, ns)
    prev2_ok = prev_ok & np.roll(prev_ok, ns)
    nq = tables["n_quantiles"]
    out = np.zeros((sizes[0], L.cell_stride(nq)))
    chosen = np.full(sizes[0], -1)
    for lev in range(n_levels):
        # the levels pooled over sonars leave the odd sonars out (their own bin, ``nk - 1``,
        # never read): a dead sonar's readings say nothing about its healthy neighbours
        nk = sizes[lev] + 1
        key = levels[lev] if lev < 4 else np.where(odd_sonar[i_of], sizes[lev], levels[lev])
        cnt = np.bincount(key, minlength=nk)
        far = m_flat == L.MODE_ABS
        # far from every source: absolute or a jump, whichever spreads less in this cell
        _, iqr_abs = _iqr(key[far & ~lost], L_flat[far & ~lost], nk)
        _, iqr_jump = _iqr(key[far & ~lost], res_flat[far & ~lost], nk)
        jump_cell = iqr_jump < iqr_abs
        m_lev = m_flat.copy()
        m_lev[far & ~lost & jump_cell[key]] = L.MODE_JUMP
        # a cell whose readings spread much less than the simulated ones, which themselves spread
        # beyond what the pose noise does to them, does not follow the geometry (a stuck sonar):
        # its own-source readings are absolute too.  Where the geometry hardly changes (a sonar
        # square to a wall the robot drives along) the simulated readings at the noisy logged
        # poses spread only by the pose noise, and the cell is not stuck.
        own = m_flat == 0
        _, iqr_L = _iqr(key[own], L_flat[own], nk)
        _, iqr_S = _iqr(key[own], S_flat[own], nk)
        _, iqr_p = _iqr(key[own], (res_flat if pose_spread is None else pose_spread)[own], nk)
        stuck = (iqr_L < 0.5 * iqr_S) & (iqr_S > 2.0 * iqr_p)
        m_lev[own & stuck[key]] = L.MODE_ABS
        # a source's share where it can be seen (:func:`_distinguishable`): a neighbour whose
        # reading is the sonar's own hides its echoes among the own ones, and the share over
        # all readings would dilute it where it does show (gprobot's cross-talk p = 0.4: 0.18 of
        # all readings, 0.36 of those where it shows); too few readings where it can be seen:
        # the share over all readings
        n_seen = np.bincount(np.repeat(key, L.N_MODES) * L.N_MODES + np.tile(np.arange(L.N_MODES), len(key)),
                             weights=seen.ravel(), minlength=nk * L.N_MODES).reshape(nk, L.N_MODES)
        ar = np.arange(len(m_lev))
        use_seen = n_seen >= MIN_SEEN
        div = np.where(use_seen, n_seen, np.maximum(cnt, 1)[:, None])

        def share(m):
            """Per cell and source: the readings from it, among those where it can be seen."""
            c_all = np.bincount(key * L.N_MODES + m, minlength=nk * L.N_MODES).reshape(nk, L.N_MODES)
            c_seen = np.bincount(key * L.N_MODES + m, weights=seen[ar, m],
                                 minlength=nk * L.N_MODES).reshape(nk, L.N_MODES)
            return np.where(use_seen, c_seen, c_all) / div
        probs_lev = share(m_lev)
        if null:
            mn = mode_n.ravel()
            pn = share(mn)
            pn[:, L.MODE_JUMP] = pn[:, L.MODE_ABS] * jump_cell            # the null's far readings, split alike
            pn[:, L.MODE_ABS] *= ~jump_cell
            probs_lev = np.concatenate([probs_lev[:, :1], np.maximum(probs_lev[:, 1:] - pn[:, 1:], 0.0)], axis=1)
            # a neighbour's share over the share of its echoes the pose noise leaves recognisable
            # (at least EFFICIENCY_MIN: a cell where the noise hides most echoes says little)
            for m in range(1, len(L.MODE_OFFSETS)):
                n_m = np.bincount(key[seen_n[:, m]], minlength=nk)
                h_m = np.bincount(key[heard_n[m - 1]], minlength=nk)
                eff = np.where(n_m >= MIN_SEEN, h_m / np.maximum(n_m, 1), 1.0)
                probs_lev[:, m] /= np.clip(eff, EFFICIENCY_MIN, 1.0)
        probs_lev = _own_takes_the_rest(probs_lev[:, 1:])       # shares of seen sources may sum > 1
        near = m_lev < L.MODE_ABS
        med, med_se = _median_se(key[near], res_flat[near], nk, nq)
        if null:
            # the offset the pose noise alone gives (the minimum over a cone at a noisy pose is
            # biased) is not the reality's: taken off, and what is left is kept only where it
            # stands out of both medians' errors.  Else every cell's few-mm offset shifts the
            # readings a controller compares: on gprobot's dead sonar, offsets of -3 and -2.7 mm
            # on sonars 9 and 16 broke the tie of a robot square in the corridor, and a training
            # run that the reality and the base end at 57 s ran to 107 s
            near_n = mn < L.MODE_ABS
            med_n, se_n = _median_se(key[near_n], resid_n.ravel()[near_n], nk, nq)
            med = med - med_n
            med_se = np.sqrt(med_se ** 2 + se_n ** 2)
        med = np.where(np.abs(med) > OFFSET_Z * med_se, med, 0.0)
        qr = np.repeat(med[:, None], nq, axis=1)
        ab = m_lev == L.MODE_ABS
        na, qa = _group_quantiles(key[ab], L_flat[ab], nk, nq)
        qa[na == 0] = maxr
        jm = m_lev == L.MODE_JUMP
        _, qj = _group_quantiles(key[jm], res_flat[jm], nk, nq)
        # persistence: a source other than the own reading that, seen at one period, comes back
        # at the next far more often than after a period without it (a place, not a ping).
        # Both rates are taken where the source can be seen at those periods, and the second
        # right after it was seen (two periods back): independent draws in a slowly changing
        # geometry come back at the same rate either way, and a source that shows only where
        # the geometry lets it (cross-talk from a neighbour that reads otherwise) repeats
        # because the geometry does, not the place.
        key_p, key_p2 = np.roll(key, n_sonar_shift), np.roll(key, 2 * n_sonar_shift)
        m_prev, m_prev2 = np.roll(m_lev, n_sonar_shift), np.roll(m_lev, 2 * n_sonar_shift)
        seen_p = np.roll(seen_far, n_sonar_shift, axis=0)
        pair = prev_ok & (key == key_p)
        npair = np.bincount(key[pair], minlength=nk)
        st = pair & (m_prev != 0) & seen_far[ar, m_prev]
        # (each rate shrunk towards the cell's share of those sources by MIN_BREAKS periods'
        # worth: a persistent source breaks rarely, so its second rate rests on few periods)
        p_other = probs_lev[:, 1:].sum(axis=1)
        n_st = np.bincount(key[st], minlength=nk)
        stay = (np.bincount(key[st & (m_lev == m_prev)], minlength=nk) + MIN_BREAKS * p_other) / (n_st + MIN_BREAKS)
        br = pair & prev2_ok & (key_p == key_p2) & (m_prev2 != 0) & (m_prev != m_prev2) \
            & seen_far[ar, m_prev2] & seen_p[ar, m_prev2]
        n_br = np.bincount(key[br], minlength=nk)
        back = (np.bincount(key[br & (m_lev == m_prev2)], minlength=nk) + MIN_BREAKS * p_other) / (n_br + MIN_BREAKS)
        persistent = (npair >= MIN_CELL) & (stay > PERSIST_RATIO * back) & (p_other > 0.01)
        take = (chosen < 0) & ((cnt[full_keys[lev]] >= MIN_CELL) | (lev == n_levels - 1))
        if lev == 3:
            take &= odd_sonar[fi]
        g = full_keys[lev][take]
        probs = probs_lev[g].copy()
        probs[cnt[g] == 0] = 0.0
        probs[cnt[g] == 0, 0] = 1.0            # a sonar never seen: its own reading
        out[take, :L.N_MODES] = probs
        out[take, L.N_MODES:L.N_MODES + nq] = qr[g]
        out[take, L.N_MODES + nq:L.N_MODES + 2 * nq] = qa[g]
        out[take, L.N_MODES + 2 * nq:L.N_MODES + 3 * nq] = qj[g]
        out[take, -1] = persistent[g]
        chosen[take] = lev
    sub_out = np.zeros(sizes[0])
    if null:
        # sub-tolerance jumps, per geometry (range, incidence, neighbours) over the healthy sonars
        # (:func:`_add_sub_jumps`)
        geo = np.where(odd_sonar[i_of], sizes[4], levels[4])
        sub_out = _add_sub_jumps(out, c, geo, full_keys[4], m_flat == 0, off_own, off_own_n, nb_delta,
                                 sizes[4] + 1, nq, ~odd_sonar[fi])
    names = ("self", "sonar-1", "sonar+1", "sonar-2", "sonar+2", "far")
    sv = seen.reshape(-1, L.N_MODES)
    info = {"samples": int(len(c)), "source_share": {name: float((m_flat == q).mean()) for q, name in enumerate(names)},
            "source_share_where_seen": {name: float(((m_flat == q) & sv[:, q]).sum() / max(sv[:, q].sum(), 1))
                                        for q, name in enumerate(names)},
            "cells": int(sizes[0]), "cells_by_level": {name: int((chosen == q).sum()) for q, name in
                                                        enumerate(("sonar,range,incidence,neighbours",
                                                                   "sonar,range,neighbours", "sonar,range",
                                                                   "sonar (odd sonars only)",
                                                                   "range,incidence,neighbours", "range"))},
            "odd_sonars": [int(i) + 1 for i in np.flatnonzero(odd_sonar)],
            "pose_sigma": [float(pose_sigma[0]), float(pose_sigma[1])],
            "persistent_cells": int(out[:, -1].sum()),
            "sub_jump_cells": int((sub_out > 0.0).sum()),
            "sub_jump_share": float(sub_out[c].mean()),       # over the training readings
            "null_source_share": None if not null else
            {name: float((mode_n.ravel() == q).mean()) for q, name in enumerate(names)}}
    return out.ravel(), info


def fit_motion(ls: replay.LogSet, rows_mask: np.ndarray, base_fx: np.ndarray, tables: dict) -> tuple[np.ndarray, dict]:
    """The mean residual motion per period and command history from the training rows.

    A cell with too few training periods backs off to (this and the previous command),
    then (this command), then every period: a command history the training runs did not
    drive still gets the residual the others share (a speed scale applies to all)."""
    r1 = replay.motion_residual(ls, base_fx, horizon=1)
    fx = _fx_with(base_fx, tables)
    cells = np.empty(len(ls.steps), dtype=np.int64)
    _motion_cells(np.ascontiguousarray(ls.cmd[:, 0]), ls.starts, fx, cells)
    nc = len(tables["in_force_edges"]) + 1
    n_cells = L.N_CMD * L.N_CMD * nc
    out = np.zeros((n_cells, 3))
    ok = rows_mask & np.all(np.isfinite(r1), axis=1)
    full = np.arange(n_cells)
    # keys of each level for the rows and for the cells: (cmd, prev, in force), (cmd, prev), (cmd), ()
    row_keys = [cells, cells // nc, cells // (nc * L.N_CMD), np.zeros_like(cells)]
    cell_keys = [full, full // nc, full // (nc * L.N_CMD), np.zeros_like(full)]
    level = np.full(n_cells, -1)
    kept = 0
    for lev in range(4):
        for q in np.unique(cell_keys[lev][level < 0]):
            sel = ok & (row_keys[lev] == q)
            if sel.sum() < MIN_MOTION_CELL:
                continue
            mine = (cell_keys[lev] == q) & (level < 0)
            level[mine] = lev
            for comp in range(3):
                v = r1[sel, comp]
                lo, hi = np.quantile(v, [0.05, 0.95])
                v = v[(v >= lo) & (v <= hi)]
                mu, se = float(v.mean()), float(v.std(ddof=1) / math.sqrt(len(v)))
                if abs(mu) > MOTION_Z * se:
                    out[mine, comp] = mu
                    kept += int(mine.sum())
    return out.ravel(), {"cells": n_cells, "values_kept": kept,
                         "cells_by_level": {name: int((level == q).sum()) for q, name in
                                            enumerate(("command,previous,in force", "command,previous", "command",
                                                       "all"))}}


def fit(ls: replay.LogSet, train: Sequence[int], base_effects: Sequence[fx_mod.Effect] = (),
        parts: Sequence[str] = ("sensing", "motion"), pose_sigma: tuple[float, float] = (0.0, 0.0),
        seed: int = 0) -> tuple[dict, dict]:
    """The learned tables from the training logs ``train``: ``(tables, info)``;
    ``pose_sigma`` is the logged poses' noise (see :func:`fit_sensing`)."""
    base_fx = fx_mod.pack(tuple(base_effects))
    tables = _header_tables(len(ls.bearings), ls.robot.sonar_limit_m)
    rows = ls.rows(list(train))
    info = {"train_logs": [ls.names[j] for j in train], "base": fx_mod.format_spec(base_effects),
            "parts": list(parts)}
    if "sensing" in parts:
        tables["sensing"], info["sensing"] = fit_sensing(ls, rows, base_fx, tables, pose_sigma, seed)
    if "motion" in parts:
        mask = np.zeros(len(ls.steps), dtype=bool)
        mask[rows] = True
        tables["motion"], info["motion"] = fit_motion(ls, mask, base_fx, tables)
    return tables, info


def write(path: str | Path, tables: dict, info: dict, ls: replay.LogSet) -> Path:
    meta = {**info, "environment": {"name": ls.world.name, "sha256": ls.world.sha256}}
    return L.save(path, tables, meta)


# --- judging it -----------------------------------------------------------------
def r2(y: np.ndarray, pred: np.ndarray) -> float | None:
    y, pred = np.asarray(y, float).ravel(), np.asarray(pred, float).ravel()
    ok = np.isfinite(y) & np.isfinite(pred)
    y, pred = y[ok], pred[ok]
    if len(y) < 3:
        return None
    sst = float(((y - y.mean()) ** 2).sum())
    return None if sst <= 0 else float(1.0 - ((y - pred) ** 2).sum() / sst)


def motion_residual(ls: replay.LogSet, fx: np.ndarray, horizon: int = replay.HORIZON) -> np.ndarray:
    """:func:`replay.motion_residual` with the learned motion piece when ``fx`` carries it."""
    if not L.motion_on(fx):
        return replay.motion_residual(ls, fx, horizon=horizon)
    wv = replay.predict_velocities(ls, fx)
    cells = np.empty(len(ls.steps), dtype=np.int64)
    _motion_cells(np.ascontiguousarray(ls.cmd[:, 0]), ls.starts, fx, cells)
    out = np.empty((len(ls.steps), 3))
    _windows_learned(ls.poses, wv, cells, ls.starts, ls.robot.control_period_s, horizon, fx, out)
    return out


def logged_displacement(ls: replay.LogSet, horizon: int = replay.HORIZON) -> np.ndarray:
    """Logged pose k+H minus pose k in the robot frame of pose k (NaN where no window starts)."""
    out = np.full((len(ls.steps), 3), np.nan)
    for j in range(ls.n_logs):
        a, b = int(ls.starts[j]), int(ls.starts[j + 1])
        k = np.arange(a, b - horizon, horizon)
        if not len(k):
            continue
        d = ls.poses[k + horizon] - ls.poses[k]
        c, s = np.cos(ls.poses[k, 2]), np.sin(ls.poses[k, 2])
        out[k, 0] = c * d[:, 0] + s * d[:, 1]
        out[k, 1] = -s * d[:, 0] + c * d[:, 1]
        out[k, 2] = np.arctan2(np.sin(d[:, 2]), np.cos(d[:, 2]))
    return out


def expected_readings(ls: replay.LogSet, fx: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """The point prediction of the readings at ``rows``: the learned model's expectation when
    ``fx`` carries learned sensing, else the simulated reading (noise off)."""
    base = fx[:fx_mod.N_PARAMS].copy()
    S = replay.predict_sonar(ls, base, rows)
    if not L.sensing_on(fx):
        return S
    rays = kernel.ray_table(ls.bearings, ls.rp, base)
    out = np.empty_like(S)
    _expected(ls.world.arrays, np.ascontiguousarray(ls.poses[rows]), np.ascontiguousarray(S), rays,
              ls.rp[kernel.RP_RADIUS], ls.rp[kernel.RP_MAX_TR], fx, out)
    return out


def prediction_quality(ls: replay.LogSet, held: Sequence[int], fx: np.ndarray, rows: np.ndarray | None = None) -> dict:
    """Held-out R^2 in seed 000's terms: the displacement over one window (1 s) in the world
    frame (x, y, as seed 000's tracked markers), along and across the robot's heading, and
    of the heading; and of the readings (the point prediction: :func:`expected_readings`)."""
    mask = np.isin(ls.log_of, list(held))
    d = logged_displacement(ls)
    res = motion_residual(ls, fx)
    pred = d - res
    out = {}
    ok = mask & np.all(np.isfinite(d), axis=1) & np.all(np.isfinite(res), axis=1)
    for c, name in enumerate(("x_along", "y_lateral", "heading")):
        out[f"r2_next_pose_{name}"] = r2(d[ok, c], pred[ok, c])
    # the same windows in the world (tracker) frame, as seed 000 plots its markers' displacement
    c_, s_ = np.cos(ls.poses[ok, 2]), np.sin(ls.poses[ok, 2])
    wd = np.stack([c_ * d[ok, 0] - s_ * d[ok, 1], s_ * d[ok, 0] + c_ * d[ok, 1]], 1)
    wr = np.stack([c_ * res[ok, 0] - s_ * res[ok, 1], s_ * res[ok, 0] + c_ * res[ok, 1]], 1)
    out["r2_next_world_dx"] = r2(wd[:, 0], wd[:, 0] - wr[:, 0])
    out["r2_next_world_dy"] = r2(wd[:, 1], wd[:, 1] - wr[:, 1])
    hrows = ls.rows(list(held)) if rows is None else rows[np.isin(ls.log_of[rows], list(held))]
    out["r2_readings"] = r2(ls.sonar[hrows], expected_readings(ls, fx, hrows))
    out["window_s"] = replay.HORIZON * ls.robot.control_period_s
    return out


#: a stochastic model's predicted behaviour: the mean over draws, closure's one definition
mean_behaviour = closure.mean_behaviour


def levels(ls: replay.LogSet, held: Sequence[int], effects: Sequence[fx_mod.Effect], rows: np.ndarray,
           fitness: str = "sqrt", seed: int = 0) -> dict:
    """:func:`closure.closure` with the motion levels recomputed through the learned motion
    piece (the closure's replay predicts motion without it)."""
    doc, _ = closure.closure(ls, held, effects, rows, fitness=fitness, seed=seed)
    fx1 = fx_mod.pack(tuple(effects))
    if L.on(fx1):
        bm, bs = mean_behaviour(ls, fx1, held, seed, fitness)
        surv = bm.sim_survival_s
        after = closure._beh_summary(bm)          # the closure's own levels, of the mean over draws
        for k in ("survival_gap_s", "fitness_gap", "path_distance_m"):
            lv = doc["levels"][k]
            lv["after"] = after[k]
            lv["reduction"] = closure._reduction(lv["before"], after[k])
        doc["levels"]["rank_correlation"]["after"] = after["rank_correlation"]
        # the gap a perfect model would still show against one realisation of a random reality:
        # its own draws' mean absolute deviation from their mean (here: the learned model's)
        floor = float(np.mean([np.abs(b.sim_survival_s - surv).mean() for b in bs]))
        doc["behaviour"]["after_mean_over_draws"] = {"draws": BEHAVIOUR_SEEDS, "sim_survival_s": surv.tolist(),
                                                     "log_survival_s": bm.log_survival_s.tolist(),
                                                     "draw_spread_survival_s": floor}
    if L.motion_on(fx1):
        mask = np.isin(ls.log_of, list(held))
        r1 = motion_residual(ls, fx1)
        for c, name in enumerate(("along_m", "lateral_m", "heading_rad")):
            lv = doc["levels"][f"motion_rms_{name}"]
            x = r1[mask, c]
            x = x[np.isfinite(x)]
            lv["after"] = float(np.sqrt((x ** 2).mean())) if len(x) else 0.0
            lv["reduction"] = closure._reduction(lv["before"], lv["after"])
    return doc


LEARNABLE = ("sensing", "motion")


def _choose_readings(ls: replay.LogSet, train: Sequence[int], base: Sequence[fx_mod.Effect], tables: dict,
                     fitness: str, seed: int) -> tuple[int, dict]:
    """``(point_readings, info)``: draws (0) or point readings (1), by the training runs'
    behavioural gap (:func:`closure.behaviour_gap_m`, mean over draws); the base
    simulator's gap beside them says whether either helps the behaviour at all.

    The draws are the model as fitted (a distribution); point readings simplify it and are
    kept only where they are better by more than MARGIN_SE standard errors of the
    draws' own gaps, and either helps the behaviour only when better than the base by as
    much (foreign absorption 3.5 m: draws 0.048 m against the base's 0.052 m, adopted, and
    the held-out survival gap went 0.1 -> 7.2 s): with a handful of training runs, each one realisation of the reality,
    a deterministic variant can match those realisations by luck (gprobot cross-talk 0.4:
    point 0.059 m against draws 0.085 m, and the point variant then survived every
    held-out draw that the reality survives in a third)."""
    v = ls.robot.speed_mps
    fb = fx_mod.pack(tuple(base))
    gap = {"base": closure.behaviour_gap_m(mean_behaviour(ls, fb, train, seed, fitness)[0], v)}
    se = 0.0
    for name, point in (("draws", 0), ("point", 1)):
        if tables.get("sensing") is None and point:
            continue                    # no sensing tables: the two are the same
        fx1 = _fx_with(fb, {**tables, "point_readings": point})
        mean, draws = mean_behaviour(ls, fx1, train, seed, fitness)
        gap[name] = closure.behaviour_gap_m(mean, v)
        if not point:
            g = [closure.behaviour_gap_m(b, v) for b in draws]
            se = float(np.std(g, ddof=1) / math.sqrt(len(g))) if len(g) > 1 else 0.0
    point = int(gap.get("point", np.inf) < gap["draws"] - MARGIN_SE * se)
    chosen = "point" if point else "draws"
    return point, {"chosen": chosen, "training_behaviour_gap_m": gap, "draws_gap_se_m": se,
                   "helps_training_behaviour": bool(gap[chosen] < gap["base"] - MARGIN_SE * se)}


def fallback(ls: replay.LogSet, parts: Sequence, train: Sequence[int], held: Sequence[int], rows: np.ndarray,
             library_effects: Sequence[fx_mod.Effect], library_closure: dict, out: str | Path | None = None,
             fitness: str = "sqrt", seed: int = 0, pose_sigma: tuple[float, float] = (0.0, 0.0)) -> dict:
    """What ``gprobot diagnose`` adds when a part stays *unexplained*: the learned effect.

    ``parts`` are the diagnosis's :class:`fit.PartGap`; only the unexplained learnable
    parts are learned, the base is every identified (or ambiguous) library explanation,
    so an identified library effect still wins.  Writes the file to ``out`` (None: a
    temporary file, not kept) and returns the JSON section.
    """
    t0 = time.perf_counter()
    unexplained = [p.part for p in parts if p.has_gap and p.status == "unexplained" and p.part in LEARNABLE]
    if not unexplained:
        return {"used": False, "why": "no part is unexplained: the library's explanation (or the nominal "
                                      "simulator) is used", "file": None}
    base = tuple(e for p in parts if p.has_gap and p.status in ("identified", "ambiguous")
                 and p.explanation is not None for e in p.explanation.effects)
    # the residual of which physics: the identified effects alone, or with the best (partial)
    # library fit of the unexplained sensing part too; the training runs choose (R^2 of the readings)
    bases = [base]
    for p in parts:
        if p.part == "sensing" and p.part in unexplained and p.fits:
            bases.append(base + tuple(p.fits[0].effects))
    trows = ls.rows(list(train))
    best = None
    for b in bases:
        t, i = fit(ls, train, b, parts=unexplained, pose_sigma=pose_sigma, seed=seed)
        score = r2(ls.sonar[trows], expected_readings(ls, _fx_with(fx_mod.pack(b), t), trows))
        i["training_r2_readings"] = score
        if best is None or (score or -np.inf) > (best[3] or -np.inf) + 1e-3:
            best = (b, t, i, score)
    base, tables, info = best[0], best[1], best[2]
    info["bases_tried"] = [fx_mod.format_spec(b) for b in bases]
    # draws or point readings: whichever brings the closed loop of the TRAINING runs closer to
    # their logs (a reading model can be right on average and still flip single decisions)
    tables["point_readings"], info["readings"] = _choose_readings(ls, train, base, tables, fitness, seed)
    keep = out is not None
    tmpdir = None
    if not keep:
        tmpdir = tempfile.TemporaryDirectory(prefix="gprobot-learned-")
        out = Path(tmpdir.name) / "learned.npz"
    try:
        path = write(out, tables, info, ls)
        eff = fx_mod.Learned(file=str(path))
        used = base + (eff,)
        lv = levels(ls, held, used, rows, fitness=fitness, seed=seed)
        lib_fx = fx_mod.pack(tuple(library_effects))
        adopted = info["readings"]["helps_training_behaviour"]
        doc = {"used": True, "why": f"the library leaves the {' and '.join(unexplained)} part(s) unexplained",
               # the corrected simulator is the learned one only where it brings the training runs'
               # closed loop closer to their logs than the base simulator does
               "adopted": adopted,
               "why_not_adopted": None if adopted else
               "it does not bring the training runs' behaviour closer than the base simulator "
               f"({fx_mod.format_spec(base)}); the base stays the correction",
               "parts_learned": unexplained, "base": fx_mod.format_spec(base),
               "file": str(path) if keep else None,
               "spec": fx_mod.format_spec(used) if keep else None,
               "fit": info,
               "closure_heldout": lv["levels"], "behaviour_heldout": lv["behaviour"],
               "library_closure_heldout": library_closure["levels"],
               "prediction_heldout": {"nominal": prediction_quality(ls, held, fx_mod.pack(()), rows),
                                      "library": prediction_quality(ls, held, lib_fx, rows),
                                      "learned": prediction_quality(ls, held, fx_mod.pack(used), rows)}}
        if not keep:
            doc["note"] = "the learned file was not kept: give --learned-out FILE or --report DIR"
        doc["elapsed_s"] = round(time.perf_counter() - t0, 2)
        return doc
    finally:
        if tmpdir is not None:
            L._TAIL_CACHE.clear()
            tmpdir.cleanup()


def summary_lines(doc: dict) -> list[str]:
    """The report's lines on which model was used and, for the learned one, how far it closes."""
    lrn = doc.get("learned")
    if not lrn:
        return []
    if not lrn.get("used"):
        return [f"  model used: library ({lrn.get('why')})"]
    if lrn.get("adopted", True):
        out = [f"  model used: learned ({lrn['why']}; base {lrn['base']})"]
    else:
        out = [f"  model used: library (a learned effect was fitted, not adopted: {lrn['why_not_adopted']})"]
    out.append(f"  learned effect: {lrn['spec'] or lrn.get('note')}")
    rd = (lrn.get("fit") or {}).get("readings")
    if rd:
        g = rd["training_behaviour_gap_m"]
        out.append(f"  learned readings: {rd['chosen']} (training behavioural gap, m: "
                   + ", ".join(f"{k} {v:.3g}" for k, v in g.items()) + ")")
    lv, lib = lrn["closure_heldout"], lrn["library_closure_heldout"]
    for k in ("survival_gap_s", "fitness_gap", "path_distance_m", "sonar_mean_abs_m"):
        if k in lv:
            red, red_l = lv[k]["reduction"], (lib.get(k) or {}).get("reduction")
            out.append(f"  held-out {k} with learned: {lv[k]['before']:.4g} -> {lv[k]['after']:.4g}"
                       + ("" if red is None else f" ({100 * red:+.0f} %")
                       + ("" if red_l is None else f"; best library fit {100 * red_l:+.0f} %")
                       + ("" if red is None else ")"))
    p = lrn["prediction_heldout"]
    out.append("  held-out R^2 (nominal / library / learned): readings "
               + " / ".join("-" if p[w]["r2_readings"] is None else f"{p[w]['r2_readings']:.3f}"
                            for w in ("nominal", "library", "learned")))
    return out
