"""Which: fit every library effect to the logs, rank on held-out runs, give a verdict.

Each part of the loop has a likelihood of the logs given a simulator:

* sensing: logged reading = simulated reading + Gaussian error of spread
  ``sqrt(floor^2 + (sigma_m + rel * range)^2)`` (the range-noise effect widens
  it), mixed with a small share ``PI_OUT`` of readings anywhere in the window
  (so one wrong reading costs a bounded amount);
* motion: the one-period along-track, lateral and heading residuals, Gaussian
  with the spread of the tracker's (or odometry's) own noise, same mixture;
* odometry (with a tracker only): tracker increments against odometry
  increments.

The **gap** of a part is its *excess*: the negative log-likelihood minus the
one expected if the model were right (0.5 log 2 pi s^2 + 0.5 per item), above
the excess of the **noise floor** - what a perfect model would still show
because the logged poses are noisy, measured by replaying the nominal
simulator at poses perturbed by that noise.  An effect *explains* the share
``(excess_nominal - excess_effect) / (excess_nominal - floor)`` of it.

Every candidate effect is fitted on the training runs (a bounded coarse grid
over its ``ranges``, then a fine grid around the best point, parabolic
interpolation), its uncertainty is a bootstrap over runs of the loss profile
(plus the grid step), and it is scored on held-out runs (another controller
or start pose).  Verdict: *identified* (one effect, or a combination found by
pair search, explains >= ``EXPLAINED`` of every part's gap and the runner-up
clearly less), *ambiguous* (two effects explain it equally: named, with the
experiment that would separate them), *unexplained* (the residual stays above
the noise floor: an effect outside the library), or *none* (no gap above the
noise floor).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Sequence

import numba
import numpy as np
from scipy import ndimage, stats

from ..sim import effects as fx_mod
from ..sim import kernel
from . import replay
from .tolerance import DEFAULT as DEFAULT_TOLERANCES
from .tolerance import Tolerances

PI_OUT = 1e-3          # share of readings / steps allowed to be anywhere (mixture)
EXPLAINED = 0.80       # share of a part's gap an explanation must remove
TIE = 0.05             # two explanations within this share of each other are a tie
#: a part shows a gap when its excess above the floor is at least this many nats per
#: item AND this many standard deviations of a correct model's excess (choice, set on
#: null pseudo-realities: see docs/gap.md)
GAP_PER_ITEM = {"sensing": 0.004, "motion": 0.02, "odometry": 0.02}
GAP_Z = {"sensing": 12.0, "motion": 6.0, "odometry": 6.0}
MIN_SIGMA = {"sensing": 1e-3, "motion": 2e-4, "odometry": 2e-4}
BOOTSTRAP = 200
#: a sonar is read as late (the per-sonar lag form) when the lag removes this share of its
#: misfit (choice: side sonars beside a parallel wall change little while turning, so their
#: lag removes only 15-30 % of a misfit that is mostly pose noise; a sonar that is not late
#: gains nothing or loses)
LAG_MIN_GAIN = 0.05
#: a pair replaces the single best effect when it gains this much more on held-out runs
PAIR_MIN_NATS = 20.0
PAIR_MIN_SHARE = 0.02


# --- likelihood kernels -----------------------------------------------------------
@numba.njit(cache=True)
def density_nll(L, S, log_of, n_logs, cls, dens, tail, r_max, h, maxr, both_skip):
    """Per-log NLL of residuals L - S under tabulated densities ``dens[class, bin]``
    (bins of width h over [-r_max, r_max]) and a uniform ``tail[class]`` beyond.
    Returns (nll per log, items per log, class counts)."""
    nll = np.zeros(n_logs)
    cnt = np.zeros(n_logs)
    ccount = np.zeros(dens.shape[0])
    nb = dens.shape[1]
    for k in range(L.shape[0]):
        j = log_of[k]
        for i in range(L.shape[1]):
            l = L[k, i]
            s = S[k, i]
            if both_skip and l >= maxr - 1e-6 and s >= maxr - 1e-6:
                continue
            c = cls[k, i]
            r = l - s
            if abs(r) < r_max:
                b = int((r + r_max) / h)
                if b >= nb:
                    b = nb - 1
                f = dens[c, b]
            else:
                f = tail[c]
            nll[j] -= math.log(f)
            cnt[j] += 1.0
            ccount[c] += 1.0
    return nll, cnt, ccount


@numba.njit(cache=True)
def gauss_nll(res, log_of, n_logs, sig, width, pi):
    """Per-log (observed NLL, expected NLL, items) of residual rows (NaN rows skipped)."""
    obs = np.zeros(n_logs)
    exp_ = np.zeros(n_logs)
    cnt = np.zeros(n_logs)
    c0 = 0.5 * math.log(2.0 * math.pi)
    for k in range(res.shape[0]):
        if math.isnan(res[k, 0]):
            continue
        j = log_of[k]
        for c in range(res.shape[1]):
            r = res[k, c]
            sd2 = sig[c] * sig[c]
            g = math.exp(-0.5 * r * r / sd2) / math.sqrt(2.0 * math.pi * sd2)
            obs[j] -= math.log((1.0 - pi) * g + pi / width[c])
            exp_[j] += c0 + 0.5 * math.log(sd2) + 0.5
            cnt[j] += 1.0
    return obs, exp_, cnt


class FloorDensity:
    """The sonar residual a perfect model still shows, tabulated (the noise floor).

    Built from the residuals of the nominal simulator at the logged poses
    against itself at poses perturbed by the estimated pose noise (heavy-tailed:
    an edge seen or missed), smoothed by ``smooth_m``.  Range noise widens it by
    convolution with a Gaussian whose spread depends on the reading's range
    class.  A share ``PI_OUT`` of residuals may fall anywhere.
    """

    R_MAX = 0.5
    H = 0.0005
    RANGE_EDGES = (0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0)

    #: smoothing kernels tried (weight, sd in m): the floor is a histogram of a finite
    #: sample, sparse in its heavy tails, so wider kernels for part of the mass keep an
    #: unlucky residual in an empty bin from looking like an effect
    SMOOTHINGS = (((1.0, 0.001),), ((0.8, 0.001), (0.2, 0.005)),
                  ((0.6, 0.001), (0.3, 0.005), (0.1, 0.02)), ((0.5, 0.002), (0.3, 0.008), (0.2, 0.03)))

    def __init__(self, d: np.ndarray, cls: np.ndarray, maxr: float, smooth_m):
        """``d``: null residuals; ``cls``: their range class (:meth:`classes` of the
        prediction): the residual of a far wall is wider than that of a near one."""
        self.maxr = maxr
        self.smooth_m = smooth_m
        nb = int(round(2 * self.R_MAX / self.H))
        nc = len(self.RANGE_EDGES) - 1
        self.x = -self.R_MAX + (np.arange(nb) + 0.5) * self.H
        kernels = ((1.0, float(smooth_m)),) if np.isscalar(smooth_m) else tuple(smooth_m)
        inside = np.abs(d) < self.R_MAX
        b = np.clip(((d + self.R_MAX) / self.H).astype(int), 0, nb - 1)
        pool = np.bincount(b[inside], minlength=nb) / max(len(d), 1)
        self.base = np.empty((nc, nb))
        for c in range(nc):
            mine = cls == c
            n = int(mine.sum())
            own = np.bincount(b[inside & mine], minlength=nb) / max(n, 1)
            m = (n * own + 50.0 * pool) / (n + 50.0)      # sparse classes lean on the pooled floor
            self.base[c] = sum(w * _convolve(m, sd, self.H) for w, sd in kernels)
        self.tail_mass = float((~inside).sum() / max(len(d), 1))

    @classmethod
    def calibrated(cls, a: tuple, b: tuple, maxr: float) -> "FloorDensity":
        """Choose the smoothing on a second null sample (built from ``a``, scored on
        ``b``; each a pair (residuals, classes)), then build the floor from both."""
        best, best_nll = None, np.inf
        for sm in cls.SMOOTHINGS:
            f = cls(a[0], a[1], maxr, sm)
            dens, tail, _, _ = f.tables(0.0, 0.0)
            d, c = b
            inside = np.abs(d) < cls.R_MAX
            k = np.clip(((d[inside] + cls.R_MAX) / cls.H).astype(int), 0, dens.shape[1] - 1)
            nll = -np.log(dens[c[inside], k]).sum() - np.log(tail[c[~inside]]).sum()
            if nll < best_nll:
                best, best_nll = sm, nll
        return cls(np.concatenate([a[0], b[0]]), np.concatenate([a[1], b[1]]), maxr, best)

    def tables(self, sig_a: float, sig_r: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(density per class and bin, tail density per class, entropy per class, variance per class)."""
        mids = 0.5 * (np.array(self.RANGE_EDGES[:-1]) + np.array(self.RANGE_EDGES[1:]))
        nc = len(mids)
        dens = np.empty((nc, len(self.x)))
        tail = np.empty(nc)
        ent = np.empty(nc)
        var = np.empty(nc)
        width_out = 2.0 * (self.maxr - self.R_MAX)
        for c in range(nc):
            sd = sig_a + sig_r * mids[c]
            m = _convolve(self.base[c], sd, self.H) if sd > 0 else self.base[c]
            t = max(1.0 - m.sum(), 0.0)                      # floor tail + noise leaking out
            f = (1 - PI_OUT) * m / self.H + PI_OUT / (2 * self.maxr)
            ft = (1 - PI_OUT) * t / width_out + PI_OUT / (2 * self.maxr)
            dens[c], tail[c] = f, ft
            pm = f * self.H                                   # probability of each bin
            pt = 1.0 - pm.sum()
            lf, lt = np.log(f), math.log(ft)
            ent[c] = -(pm * lf).sum() - pt * lt
            var[c] = (pm * lf ** 2).sum() + pt * lt ** 2 - ent[c] ** 2
        return dens, tail, ent, var

    @classmethod
    def range_classes(cls, S: np.ndarray, offset: float) -> np.ndarray:
        """Range class of each prediction (transducer range, ``RANGE_EDGES``)."""
        return (np.digitize(S - offset, cls.RANGE_EDGES[1:-1])).astype(np.int64)

    def classes(self, S: np.ndarray, offset: float) -> np.ndarray:
        return self.range_classes(S, offset)


def _convolve(m: np.ndarray, sd: float, h: float) -> np.ndarray:
    """``m`` smoothed by a Gaussian of spread ``sd`` (m) on bins of width ``h``, zero outside."""
    if sd <= 0:
        return m
    half = int(min(math.ceil(4 * sd / h), len(m) - 1))
    return ndimage.gaussian_filter1d(m, sd / h, mode="constant", cval=0.0, radius=half)


# --- specular loss of a random, soft shape ---------------------------------------------
#: the softness grid (deg) of the soft specular form's fit (the foreign generator draws 1-5 deg)
SOFT_GRID = (1.5, 3.0, 5.0)
#: critical angles (deg, relative to the hard cut's fit) the soft form's coarse search tries:
#: a soft loss removes echoes below its critical angle, so the hard cut sits above it
SOFT_CRIT_OFFSETS = (-9.0, -6.0, -3.0, 0.0)
#: the rays of the fan over which the soft loss's likelihood samples each cone (every 1.9 deg
#: of the nominal +-15 deg: the nearest returning ray's range distribution needs more than
#: the simulator's 5)
SOFT_FAN_RAYS = 17
#: a grid search under a soft specular loss (the soft form's own, and a pair partner's beside
#: it) reads at most this many fit rows (evenly; its fit is then evaluated on all of them)
SOFT_SEARCH_ROWS = 2000
#: the mixture's sweep stops once P(no nearer echo) falls below this (the rest weighs less)
PROD_CUT = 1e-12
#: the soft form replaces the hard cut when it lowers the training NLL by this many nats per log
SOFT_MIN_NATS = 5.0


@numba.njit(cache=True, parallel=True)
def echoes_at_poses(world, poses, rays, rp, fx, T, A, B, A2, order):
    """:func:`kernel.ray_echoes` at every pose (rows of T, A, B, A2: (n, sonars, rays)), and
    per reading the order of its candidate echoes, nearest first (``order[k, i, z]``: ray j
    for z < 2 R, or R + j for ray j's bounce; -1 after the last)."""
    n_rays = rays.shape[1] - 1
    for k in numba.prange(poses.shape[0]):
        t = np.empty((rays.shape[0], n_rays))
        a = np.empty((rays.shape[0], n_rays))
        b = np.empty((rays.shape[0], n_rays))
        a2 = np.empty((rays.shape[0], n_rays))
        kernel.ray_echoes(world, poses[k, 0], poses[k, 1], poses[k, 2], rays, rp, fx, t, a, b, a2)
        val = np.empty(2 * n_rays)
        max_t = rp[kernel.RP_MAX_TR]
        for i in range(rays.shape[0]):
            nc = 0
            for c in range(2 * n_rays):
                v = t[i, c] if c < n_rays else b[i, c - n_rays]
                if v >= max_t:
                    continue
                z = nc
                while z > 0 and val[z - 1] > v:
                    val[z] = val[z - 1]
                    order[k, i, z] = order[k, i, z - 1]
                    z -= 1
                val[z] = v
                order[k, i, z] = c
                nc += 1
            for z in range(nc, 2 * n_rays):
                order[k, i, z] = -1
            for j in range(n_rays):
                T[k, i, j] = t[i, j]
                A[k, i, j] = a[i, j]
                B[k, i, j] = b[i, j]
                A2[k, i, j] = a2[i, j]


@numba.njit(cache=True, nogil=True)
def _logistic(a, crit, soft):
    z = (a - crit) / soft
    if z > 40.0:
        return 1.0
    if z < -40.0:
        return 0.0
    return 1.0 / (1.0 + math.exp(-z))


@numba.njit(cache=True, nogil=True)
def _range_class(t, edges):
    c = 0
    for e in edges:
        if t >= e:
            c += 1
    return c


@numba.njit(cache=True, nogil=True)
def _add_component(fev, w, val, l, offset, edges, dens, tail, ent, var, r_max, h):
    """Add weight ``w`` of a prediction ``val`` (transducer range) to (density, entropy, variance)."""
    c = _range_class(val, edges)
    r = l - (val + offset)
    if abs(r) < r_max:
        b = int((r + r_max) / h)
        if b >= dens.shape[1]:
            b = dens.shape[1] - 1
        fev[0] += w * dens[c, b]
    else:
        fev[0] += w * tail[c]
    fev[1] += w * ent[c]
    fev[2] += w * var[c]


@numba.njit(cache=True, parallel=True)
def soft_specular_rows(L, T, A, B, A2, order, crit, soft, power, multi, offset, maxr, edges, dens, tail, ent,
                       var, r_max, h):
    """Per reading (NLL, expected NLL, its variance, items) of logged readings ``L`` when each
    ray's echo is lost with probability p^power, p = 1 / (1 + exp(-(incidence - crit) / soft)),
    drawn anew per ray and ping (``power``: the echo trials per ray of ``T``'s fan), and the
    sonar reads its nearest returning ray: the exact mixture over the rays (ray k read with
    probability P(k returns at t_k) x P(no other ray returns nearer)), each component with
    the floor's density (``dens``/``tail`` as :func:`density_nll`); with ``multi`` a lost echo
    may come back after one bounce (range B, lost again by its own incidence A2).  A reading
    at the maximum with a no-echo prediction costs nothing, as in :func:`density_nll`; the
    expected NLL is the components' mean (a lower bound of the mixture's entropy, exact where
    they overlap).  ``order`` (:func:`echoes_at_poses`) sorts the candidates, so the sweep
    stops at the first echo that surely returns."""
    n, m, R = T.shape
    out = np.zeros((n, m, 4))
    max_t = maxr - offset
    for k in numba.prange(n):
        rem = np.empty(R)
        p = np.empty(R)
        fev = np.zeros(3)
        for i in range(m):
            l = L[k, i]
            for j in range(R):
                rem[j] = 1.0
                p[j] = -1.0
            fev[0] = 0.0
            fev[1] = 0.0
            fev[2] = 0.0
            prod = 1.0                         # P(no candidate so far returned) = prod of rem
            for z in range(2 * R):
                c = order[k, i, z]
                if c < 0:
                    break
                j = c if c < R else c - R
                if p[j] < 0.0:
                    p[j] = _logistic(A[k, i, j], crit, soft) ** power
                if c < R:
                    qv = 1.0 - p[j]
                    v = T[k, i, j]
                else:
                    if not multi:
                        continue
                    qv = p[j] * (1.0 - _logistic(A2[k, i, j], crit, soft) ** power)
                    v = B[k, i, j]
                if qv <= 0.0:
                    continue
                w = qv * prod / rem[j]
                _add_component(fev, w, v, l, offset, edges, dens, tail, ent, var, r_max, h)
                left = rem[j] - qv
                if left <= 1e-15:
                    prod = 0.0                 # this echo surely returns: nothing farther is read
                    break
                prod = prod / rem[j] * left
                rem[j] = left
                if prod < PROD_CUT:
                    prod = 0.0                 # what is farther weighs < PROD_CUT in all: dropped
                    break
            if l >= maxr - 1e-6:
                if prod >= 1.0 - 1e-12:
                    continue                   # both at the maximum: a perfect match, no item
                fev[0] += prod
                cnt = 1.0 - prod
            else:
                if prod > 0.0:
                    _add_component(fev, prod, max_t, l, offset, edges, dens, tail, ent, var, r_max, h)
                cnt = 1.0
            out[k, i, 0] = -math.log(fev[0])
            out[k, i, 1] = fev[1]
            out[k, i, 2] = fev[2]
            out[k, i, 3] = cnt
    return out


#: the slots the soft specular likelihood models itself (the rest must be nominal)
_SOFT_OWN = np.array(sorted({fx_mod.SPECULAR_ANGLE, fx_mod.SPECULAR_MODE, fx_mod.SPECULAR_SOFT,
                             fx_mod.SPECULAR_TRIALS, fx_mod.NOISE_ABS,
                             fx_mod.NOISE_REL, fx_mod.BLIND_MIN, fx_mod.BEAM_HALF}), dtype=np.int64)


def soft_specular_modelled(fx: np.ndarray) -> bool:
    """Whether ``fx`` is a soft specular loss (``soft_deg`` > 0) that the random-loss
    likelihood covers: besides it only range noise, the blind zone and the beam width."""
    f = fx_mod.strip_stochastic(fx)
    if len(f) != fx_mod.N_PARAMS or f[fx_mod.SPECULAR_ANGLE] >= 0.5 * math.pi or f[fx_mod.SPECULAR_SOFT] <= 0.0:
        return False
    rest = np.ones(fx_mod.N_PARAMS, dtype=bool)
    rest[_SOFT_OWN] = False
    return bool(np.all(f[rest] == fx_mod.NOMINAL[rest]))


def robust_sigma(x: np.ndarray) -> float:
    """The normal-consistent spread 1.4826 MAD of the finite values (0 when there are none)."""
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return 0.0
    return float(stats.median_abs_deviation(x, scale=1.0 / 1.4826))


# --- candidates -----------------------------------------------------------------
@dataclass(frozen=True)
class Candidate:
    """A library effect as the fitter sees it: its part, parameters and search grids
    (all read from the effect's class, :func:`candidate`)."""

    name: str
    part: str                     # one of effects.PARTS
    params: tuple                 # parameter names
    coarse: tuple                 # one tuple of grid values per parameter
    discrete: tuple = ()          # parameters that are not refined
    quantum: tuple = ()           # (param, smallest meaningful step) pairs

    def effect(self, values: Sequence[float]) -> fx_mod.Effect:
        cls = fx_mod.EFFECTS[self.name]
        kw = {}
        types = {f.name: f.type for f in dataclasses.fields(cls)}
        for p, v in zip(self.params, values):
            kw[p] = int(round(v)) if types[p] in (int, "int") else float(v)
        return cls(**kw)


def candidate(cls: type[fx_mod.Effect]) -> Candidate:
    """The fitter's view of an effect class: its part, parameters, fit grid (not the
    parameters of its form, read from the logs: ``Effect.form_params``)."""
    params = tuple(p for p in cls.params() if p not in cls.form_params)
    return Candidate(cls.name, cls.part, params, tuple(cls.grid[p] for p in params), tuple(cls.discrete),
                     tuple(cls.quantum.items()))


CANDIDATES: dict[str, Candidate] = {n: candidate(fx_mod.EFFECTS[n]) for n in fx_mod.LIBRARY
                                    if fx_mod.EFFECTS[n].grid is not None}

#: how to tell two effects apart when the logs cannot
SEPARATE = {
    frozenset({"latency", "accel"}): "step the rotation command 0 -> +40 deg/s with a tracker: latency shows "
    "a dead time followed by a full step, an acceleration limit an immediate ramp",
    frozenset({"turn_gain", "odometry"}): "log a run with an external tracker (or turn on the spot by a marked "
    "angle): a turn-rate gain changes the tracked heading, odometry drift only the odometry",
    frozenset({"speed", "odometry"}): "drive a straight run of known length with a tracker or a tape: a speed "
    "scale changes the tracked distance, odometry drift only the odometry",
    frozenset({"specular", "blind"}): "approach a wall head-on (incidence 0) slowly: a blind zone loses the echo "
    "close up, specular reflection does not; then pass a wall at 45 deg and 1 m",
    frozenset({"specular", "beam"}): "rotate on the spot 1 m from a flat wall and log one sonar: specular "
    "loss depends on incidence, beam width on the wall's distance to the cone's edge",
    frozenset({"ring", "latency"}): "turn on the spot with a tracker: ring timing delays each sonar by its own "
    "phase, latency delays the motion",
    frozenset({"noise", "specular"}): "park the robot and log 100 readings: noise spreads them, specular loss "
    "repeats at the same incidence",
}
GENERIC_SEPARATION = ("record runs of a controller that drives through the situations where the two fitted "
                      "models' predictions differ most (see the per-incidence and per-place residuals)")


def separation(a: str, b: str) -> str:
    return SEPARATE.get(frozenset({a, b}), GENERIC_SEPARATION)


# --- the per-part evaluators --------------------------------------------------------
class PartData:
    """Evaluate the likelihood of one part of the loop under a list of effects."""

    part: str = ""

    def __init__(self, ls: replay.LogSet):
        self.ls = ls
        self.n_logs = ls.n_logs

    def evaluate(self, effects: Sequence[fx_mod.Effect]) -> np.ndarray:
        """(4, n_logs): observed NLL, expected NLL under the model, its variance, items."""
        raise NotImplementedError

    def recheck(self, effects):
        """The same at the fitted values (sensing: with a floor specific to the model)."""
        return self.evaluate(effects)

    def evaluate_search(self, effects: Sequence[fx_mod.Effect]) -> np.ndarray:
        """:meth:`evaluate` for one point of a grid search (the fit is then evaluated in
        full by :meth:`recheck`); sensing reads fewer rows where the likelihood is costly."""
        return self.evaluate(effects)

    def variants(self, name: str, context=(), train=None, fitted=None) -> list:
        """Fits of effect ``name`` in a form read from the logs rather than the library's
        (``fitted``: the library form's fit)."""
        return []


def ring_period_hint(ls: replay.LogSet) -> float | None:
    """The ring period read off the logs: a sonar that did not fire repeats its last
    reading bit for bit, so the steps where a reading changes are its firings.

    The likelihood of the ring period is a comb of narrow spikes (a period off by
    a millisecond drifts the firing phase by a period in a few minutes), so a grid
    alone misses it; this estimate (least squares of firing times against firing
    count, per sonar) tells the fit where to look.
    """
    dt = ls.robot.control_period_s
    maxr = ls.robot.sonar_limit_m
    est = []
    for j in range(ls.n_logs):
        a, b = ls.starts[j], ls.starts[j + 1]
        L = ls.sonar[a:b]
        if len(L) < 30:
            continue
        ch = (L[1:] != L[:-1]) & (L[1:] < maxr - 1e-6) & (L[:-1] < maxr - 1e-6)
        for i in range(L.shape[1]):
            k = np.flatnonzero(ch[:, i]) + 1
            if len(k) < 8:
                continue
            gaps = np.diff(k)
            g0 = float(np.median(gaps))
            if g0 < 1.5:                       # fires every period: no ring timing here
                continue
            n = np.concatenate([[0], np.cumsum(np.maximum(np.round(gaps / g0), 1))])
            slope = np.polyfit(n, k * dt, 1)[0]
            est.append(slope)
    if len(est) < 3:
        return None
    return float(np.median(est))


def ring_forms(n: int = 24) -> list:
    """Every form of the ring (groups, interleave, order_step), the library's first; forms
    that fire alike (interleave with 1 or n groups) are listed once."""
    out = [{"groups": n, "interleave": 1, "order_step": 1}]
    for g in sorted(d for d in range(1, n + 1) if n % d == 0):
        for inter in ((1,) if g in (1, n) else (1, 0)):
            for k in range(1, max(g, 2)):
                f = {"groups": g, "interleave": inter, "order_step": k}
                if math.gcd(k, g) == 1 and f not in out:
                    out.append(f)
    return out


def fit_ring_schedule(ls: replay.LogSet, sim: np.ndarray, period_s: float, rows=None,
                      min_change_m: float = 0.03) -> tuple[dict, float, float]:
    """The ring form whose firings best match the logs: ``(form, agreement, library's)``.

    Where the simulator without ring timing (``sim``, one row per step) says a reading
    changes by more than ``min_change_m`` (both ends echoes), the logged reading changes
    exactly when its sonar fired (an unfired one repeats bit for bit).  Each form of
    :func:`ring_forms` predicts which sonars fire in which step (``pieces.ring_fires``'s
    rule, the simulator's); the agreement is the share of those (step, sonar) pairs it
    gets right.  Groups that fire within one control period look like one group in the
    logs, so this fits the schedule rather than reading its groups off one by one.
    """
    dt = ls.robot.control_period_s
    maxr = ls.robot.sonar_limit_m
    n = ls.sonar.shape[1]
    same = np.zeros(len(ls.steps), dtype=bool)
    same[1:] = ls.log_of[1:] == ls.log_of[:-1]
    if rows is not None:
        keep = np.zeros(len(ls.steps), dtype=bool)
        keep[rows] = True
        same &= keep
    k = np.flatnonzero(same)
    L0, L1, S0, S1 = ls.sonar[k - 1], ls.sonar[k], sim[k - 1], sim[k]
    inf = (np.abs(S1 - S0) > min_change_m) & (S1 < maxr - 1e-6) & (S0 < maxr - 1e-6) & \
        (L1 < maxr - 1e-6) & (L0 < maxr - 1e-6)
    changed = (L1 != L0)[inf]
    idx = np.empty(ls.sonar.shape, dtype=np.int64)
    best, lib = None, 0.0
    for form in ring_forms(n):
        timing = fx_mod.pack((fx_mod.RingFiring(period_s=period_s, **form),))
        replay.timing_index(ls.steps, ls.starts, timing, dt, n, idx)      # the kernel's firing rule
        fires = idx[k] == k[:, None]
        a = float((fires[inf] == changed).mean()) if changed.size else 0.0
        if best is None:
            lib = a
        if best is None or a > best[1] + 1e-9:
            best = (form, a)
    return best[0], best[1], lib


class SensingData(PartData):
    part = "sensing"

    def __init__(self, ls: replay.LogSet, rows: np.ndarray, floor: FloorDensity,
                 pert: np.ndarray | None = None, schedule: dict | None = None):
        """``schedule``: the ring schedule read off the logs (:func:`replay.ring_schedule`);
        when observed, ring timing is also fitted in that form."""
        super().__init__(ls)
        self.schedule = schedule if schedule and schedule.get("observed") else None
        self.pert = pert               # the perturbed poses the floor was built from
        self.rows = rows
        self.L = np.ascontiguousarray(ls.sonar[rows])
        self.log_of = np.ascontiguousarray(ls.log_of[rows])
        self.floor = floor
        self._cache: dict = {}
        self._full: dict = {}
        self._tables: dict = {}
        p = ring_period_hint(ls)
        self.hints = {} if p is None else {"ring": tuple(p + np.arange(-0.03, 0.0305, 0.001))}

    def predict(self, fx: np.ndarray) -> np.ndarray:
        f = fx_mod.strip_stochastic(fx)
        key = tuple(np.round(f, 9))
        if key in self._cache:
            return self._cache[key]
        g, timing = replay.at_pose(f)
        if replay.timed(self.ls, timing):
            # keep one full replay (its ring fired at the firing poses); lags gather from it
            gk = tuple(np.round(np.concatenate([g, timing[replay.RING_SLOTS]]), 9))
            if gk not in self._full:
                self._full = {gk: replay.timed_base(self.ls, g, timing, self.ls.poses)}
            S = replay.apply_timing(self.ls, self._full[gk], timing)[self.rows]
        else:
            S = replay.predict_sonar(self.ls, f, self.rows)
        if len(self._cache) > 64:
            self._cache.clear()
        self._cache[key] = S
        return S

    def evaluate(self, effects):
        fx = fx_mod.pack(effects)
        if soft_specular_modelled(fx):
            return self.evaluate_soft(fx)
        S = self.predict(fx)
        return self.evaluate_prediction(S, fx[fx_mod.NOISE_ABS], fx[fx_mod.NOISE_REL])

    def search_stride(self) -> int:
        """Every how many fit rows a grid search under a soft specular loss reads (at most
        :data:`SOFT_SEARCH_ROWS` rows, evenly over the logs)."""
        return max(1, -(-len(self.rows) // SOFT_SEARCH_ROWS))

    def evaluate_search(self, effects):
        """A grid point under a soft specular loss (its mixture likelihood costs ~0.1 s per
        20 logs x 300 s) reads every :meth:`search_stride`-th row, as the soft form's own
        search does, e.g. range noise fitted beside a soft loss in a pair; the fit's
        values are then evaluated on all rows."""
        fx = fx_mod.pack(effects)
        if soft_specular_modelled(fx):
            return self.evaluate_soft(fx, stride=self.search_stride())
        return self.evaluate(effects)

    def echoes(self, fx: np.ndarray, stride: int = 1) -> tuple:
        """Per ray of each sonar at the logged poses of every ``stride``-th fit row, what a
        specular loss acts on (:func:`echoes_at_poses`: range, incidence, bounce range and
        incidence, the candidates' order), for the geometry of ``fx`` (beam, blind zone)
        over a fan of :data:`SOFT_FAN_RAYS` rays; the last one per stride is kept."""
        f = fx_mod.strip_stochastic(fx)
        own = [fx_mod.SPECULAR_ANGLE, fx_mod.SPECULAR_MODE, fx_mod.SPECULAR_SOFT, fx_mod.SPECULAR_TRIALS]
        rp = self.ls.rp.copy()
        rp[kernel.RP_N_RAYS] = SOFT_FAN_RAYS
        f[own] = fx_mod.NOMINAL[own]
        key = tuple(np.round(f, 9)) + (rp[kernel.RP_N_RAYS],)
        kept = getattr(self, "_echoes", None) or {}
        got = kept.get(stride)
        if got is None or got[0] != key:
            rows = self.rows[::stride]
            rays = kernel.ray_table(self.ls.bearings, rp, f)
            shape = (len(rows), rays.shape[0], rays.shape[1] - 1)
            arrs = tuple(np.empty(shape, dtype=np.float32) for _ in range(4))
            order = np.empty(shape[:2] + (2 * shape[2],), dtype=np.int8)
            echoes_at_poses(self.ls.world.arrays, np.ascontiguousarray(self.ls.poses[rows]), rays,
                            rp, f, *arrs, order)
            kept[stride] = got = (key, arrs + (order,))
            self._echoes = kept
        return got[1]

    def evaluate_soft(self, fx: np.ndarray, soft_rad: float | None = None, stride: int = 1) -> np.ndarray:
        """:meth:`evaluate` of a soft specular loss (:func:`soft_specular_modelled`): the
        likelihood of a loss drawn per echo trial and ping, :func:`soft_specular_rows`
        (``soft_rad``: another softness, e.g. ~0 for the hard cut over the same fan;
        ``stride``: every stride-th fit row only, for a search)."""
        T, A, B, A2, order = self.echoes(fx, stride)
        L, log_of = self.L[::stride], self.log_of[::stride]
        sig = (round(float(fx[fx_mod.NOISE_ABS]), 9), round(float(fx[fx_mod.NOISE_REL]), 9))
        if sig not in self._tables:
            if len(self._tables) > 256:
                self._tables.clear()
            self._tables[sig] = self.floor.tables(*sig)
        dens, tail, ent, var = self._tables[sig]
        rob = self.ls.robot
        # the slot holds the trials per ray of the simulator's fan; per ray of this fan:
        power = max(float(fx[fx_mod.SPECULAR_TRIALS]), 1.0) * self.ls.rp[kernel.RP_N_RAYS] / T.shape[2]
        soft = float(fx[fx_mod.SPECULAR_SOFT]) if soft_rad is None else soft_rad
        out = soft_specular_rows(L, T, A, B, A2, order, float(fx[fx_mod.SPECULAR_ANGLE]), soft,
                                 1.0 if abs(power - 1.0) < 1e-9 else power, fx[fx_mod.SPECULAR_MODE] >= 0.5,
                                 rob.sonar_offset_m, rob.sonar_limit_m,
                                 np.array(FloorDensity.RANGE_EDGES[1:-1]), dens, tail, ent, var,
                                 FloorDensity.R_MAX, FloorDensity.H)
        per_row = out.sum(axis=1)
        return np.stack([np.bincount(log_of, per_row[:, q], minlength=self.n_logs) for q in range(4)])

    def _soft_specular_variant(self, context, train, fitted) -> list:
        """The specular loss in the soft form (``soft_deg`` > 0), fitted by the likelihood of
        a loss drawn per echo trial and ping (:meth:`evaluate_soft`, one trial per ray of a
        :data:`SOFT_FAN_RAYS`-ray fan): critical angle and softness on a grid below the hard
        cut's fit (``fitted``: :data:`SOFT_CRIT_OFFSETS` x :data:`SOFT_GRID`, then a finer
        5 x 5 around the best, parabolic interpolation), its multipath as fitted; the
        uncertainty a bootstrap over runs, as :func:`fit_candidate`'s.  Kept only where it
        fits the training runs better than the hard cut over the same fan by
        :data:`SOFT_MIN_NATS` per log (so a finer fan alone is not a soft loss)."""
        if fitted is None or "specular" not in fitted.values or len(fitted.names) != 1 or not \
                soft_specular_modelled(fx_mod.pack(tuple(context) + (fx_mod.SpecularReflection(soft_deg=1.0),))):
            return []
        v0 = fitted.values["specular"]
        c0, mp = float(v0["critical_deg"]), int(v0["multipath"])
        if c0 >= 80.0:
            return []
        train = list(range(self.n_logs)) if train is None else list(train)
        trials = round(SOFT_FAN_RAYS / float(self.ls.rp[kernel.RP_N_RAYS]), 6)

        def eff(c, s):
            return fx_mod.SpecularReflection(critical_deg=float(c), multipath=mp, soft_deg=float(s), trials=trials)

        def grid(crits, softs):
            pts = [(c, s) for c in crits for s in softs]
            return pts, np.array([self.evaluate_search(tuple(context) + (eff(c, s),))[0]
                                  for c, s in pts])
        try:
            crits = [c for c in c0 + np.array(SOFT_CRIT_OFFSETS) if 5.0 <= c <= 80.0]
            pts, per_log = grid(crits, SOFT_GRID)
            cb, sb = pts[int(np.argmin(per_log[:, train].sum(axis=1)))]
            crits = np.linspace(max(cb - 3.0, 5.0), min(cb + 3.0, 80.0), 5)
            k = SOFT_GRID.index(sb)
            softs = np.linspace(SOFT_GRID[max(k - 1, 0)], SOFT_GRID[min(k + 1, len(SOFT_GRID) - 1)], 5)
            pts, per_log = grid(crits, softs)
            cand = Candidate("specular", self.part, ("critical_deg", "soft_deg"), (tuple(crits), tuple(softs)))
            est = _interp_min(pts, per_log[:, train].sum(axis=1), cand, (5, 5))
            rng = np.random.default_rng(0)
            boots = np.array([_interp_min(pts, per_log[:, rng.choice(train, size=len(train))].sum(axis=1), cand,
                                          (5, 5)) for _ in range(BOOTSTRAP)]) if len(train) >= 2 else np.zeros((0, 2))
            steps = (crits[1] - crits[0], softs[1] - softs[0])
            unc = [math.sqrt((float(boots[:, q].std()) if len(boots) else 0.0) ** 2 + (steps[q] / 2.0) ** 2)
                   for q in range(2)]
            e = eff(round(float(est[0]), 6), round(float(max(est[1], 0.05)), 6))
            ev = self.evaluate(tuple(context) + (e,))
            hard = self.evaluate_soft(fx_mod.pack(tuple(context) + (e,)), soft_rad=1e-6)
        finally:
            self._echoes = None              # (its arrays are large)
        gain = float(hard[0, train].sum() - ev[0, train].sum())
        if gain < SOFT_MIN_NATS * len(train):
            return []
        values = {"critical_deg": e.critical_deg, "multipath": mp, "soft_deg": e.soft_deg, "trials": trials}
        uncertainty = {"critical_deg": round(unc[0], 6), "multipath": 0.0, "soft_deg": round(unc[1], 6), "trials": 0.0}
        fit = Fit(("specular",), self.part, (e,), {"specular": values}, {"specular": uncertainty}, ev, train, [])
        fit.form = {"shape": "soft", "loss_probability": "1 / (1 + exp(-(incidence - critical_deg) / soft_deg)) "
                    "per echo trial and ping", "echo_trials_per_cone": SOFT_FAN_RAYS,
                    "width_10_90_deg": round(2 * math.log(9) * e.soft_deg, 3),
                    "train_nll_gain_over_hard_cut_nats": round(gain, 3)}
        return [fit]

    def variants(self, name, context=(), train=None, fitted=None):
        """Ring timing with the firing schedule the logs show (which sonars fire together,
        in what order): every reading is the simulated one at the step where the logged
        reading last changed, taken at the pose of its group's firing (groups fire one
        every ``group_interval_s``; the phase is fitted on ``train``)."""
        if name == "specular":
            return self._soft_specular_variant(context, train, fitted)
        if name != "ring":
            return []
        f = fx_mod.pack(tuple(context))
        f[replay.TIMING_SLOTS] = fx_mod.NOMINAL[replay.TIMING_SLOTS]      # the form replaces the ring
        if self.schedule is None:
            return self._stale_variant(f, train)
        sc = self.schedule
        gi = float(sc["group_interval_s"])
        train = list(range(self.n_logs)) if train is None else list(train)
        every = np.arange(len(self.ls.steps))
        best, best_nll = None, np.inf
        at_steps = None
        for t0 in [None] + list(np.arange(8) * gi / 8):
            P = self.ls.poses if t0 is None else replay.fire_poses(self.ls, gi, float(t0))
            base = replay.predict_sonar_at(self.ls, f, every, P)
            at_steps = base if t0 is None else at_steps
            S = replay.gather_observed(self.ls, base)[self.rows]
            ev = self.evaluate_prediction(S, f[fx_mod.NOISE_ABS], f[fx_mod.NOISE_REL])
            nll = float(ev[0, train].sum())
            if nll < best_nll:
                best, best_nll = (t0, ev, S), nll
        t0, ev, S_best = best
        # the schedule as the ring effect's form, so the corrected simulator fires the same way:
        # the form whose firings match the logged repeats best (on train), if it beats the
        # library's sequence; else the groups as read, when they are one of the forms
        period = float(min(max(sc["cycle_s"], 0.1), 2.0))
        form, agree, agree_lib = fit_ring_schedule(self.ls, at_steps, period, self.ls.rows(train))
        eff = fx_mod.EFFECTS["ring"](period_s=period, **form)
        own = eff.spec() != fx_mod.RingFiring(period_s=period).spec()
        vals = {"period_s": round(float(sc["cycle_s"]), 6), "groups": int(sc["n_groups"]),
                "group_interval_s": round(gi, 6)}
        unc = {"period_s": 0.5 * self.ls.robot.control_period_s, "groups": 0.0, "group_interval_s": 0.0}
        if own:         # not the library's sequence: say which (what tells schedules apart only)
            vals["groups"] = form["groups"]
            vals["group_interval_s"] = round(period / form["groups"], 6)
            if 1 < form["groups"] < len(self.ls.bearings):
                vals["interleave"], unc["interleave"] = form["interleave"], 0.0
            if form["groups"] > 2:
                vals["order_step"], unc["order_step"] = form["order_step"], 0.0
        fit = Fit(("ring",), self.part, (eff,), {"ring": vals}, {"ring": unc}, ev, [], [])
        fit.prediction = S_best
        fit.form = {"schedule": "read from the logs", "groups_in_firing_order": sc["groups_in_firing_order"],
                    "sensed_at": "the step's pose" if t0 is None else f"the group's firing, phase {t0:.3f} s"}
        if own:
            fit.form["simulator_form"] = {**{k: int(v) for k, v in form.items()},
                                          "firing_agreement": round(agree, 4),
                                          "library_sequence_agreement": round(agree_lib, 4)}
        return [fit]

    def _stale_variant(self, f, train) -> list:
        """Sonars read whole control periods late: each sonar's reading is the simulated one
        at the pose ``lag`` steps back (0, 1 or 2, fitted per sonar on ``train``), as when a
        base fires its sonar groups out of step with the control loop and some groups'
        echoes were taken before the latest motion."""
        train = list(range(self.n_logs)) if train is None else list(train)
        ls = self.ls
        base = replay.predict_sonar(ls, f)
        trows = ls.rows(train)
        maxr = ls.robot.sonar_limit_m
        lags = np.zeros(base.shape[1], dtype=np.int64)
        cost = []
        for lag in (0, 1, 2):
            S = replay.lagged(ls, base, np.full(base.shape[1], lag))
            both = (ls.sonar[trows] >= maxr - 1e-6) & (S[trows] >= maxr - 1e-6)
            cost.append(np.abs(np.where(both, 0.0, ls.sonar[trows] - S[trows])).sum(axis=0))
        cost = np.array(cost)
        lags = np.argmin(cost, axis=0)
        better = cost[0] - cost[lags, np.arange(len(lags))]
        lags[better < LAG_MIN_GAIN * cost[0]] = 0    # a lag must remove this share of the sonar's misfit
        if not lags.any():
            return []
        dt = ls.robot.control_period_s
        if lags.max() <= 1:
            # one period late: the library's sonar lag, predicted by the simulator itself
            eff = fx_mod.SonarLag(mask=fx_mod.sonar_mask(np.flatnonzero(lags) + 1))
            g = f.copy()
            eff.apply(g)
            S = self.predict(g)
            ev = self.evaluate_prediction(S, f[fx_mod.NOISE_ABS], f[fx_mod.NOISE_REL])
            fit = Fit((eff.name,), self.part, (eff,), {eff.name: {"mask": eff.mask}}, {eff.name: {"mask": 0.0}},
                      ev, [], [])
            fit.prediction = S
            fit.form = {"schedule": "per-sonar lag read from the logs", "late_sonars": list(eff.sonars()),
                        "late_by_periods": {str(i + 1): int(v) for i, v in enumerate(lags) if v},
                        "note": "these sonars report the range of the previous control period: the base fires "
                                "its sonar groups out of step with the control loop (the library's sonar_lag)"}
            return [fit]
        S = replay.lagged(ls, base, lags)[self.rows]
        ev = self.evaluate_prediction(S, f[fx_mod.NOISE_ABS], f[fx_mod.NOISE_REL])
        eff = fx_mod.EFFECTS["ring"](period_s=float(dt * (1 + lags.max())))
        vals = {"period_s": round(float(dt * (1 + lags.max())), 6), "late_sonars": int((lags > 0).sum()),
                "max_lag_periods": int(lags.max())}
        unc = {"period_s": 0.5 * dt, "late_sonars": 0.0, "max_lag_periods": 0.0}
        fit = Fit(("ring",), self.part, (eff,), {"ring": vals}, {"ring": unc}, ev, [], [])
        fit.prediction = S
        fit.form = {"schedule": "per-sonar lag read from the logs",
                    "late_by_periods": {str(i + 1): int(v) for i, v in enumerate(lags) if v},
                    "note": "these sonars' readings were taken whole control periods before the logged pose: "
                            "the base fires its sonar groups out of step with the control loop; the library's "
                            "ring period is only the nearest form"}
        return [fit]

    def recheck(self, effects):
        """Pose noise near a model's own discontinuities (a critical angle, a blind range)
        flips readings too: rebuild the floor with the model before judging its misfit."""
        if self.pert is None or soft_specular_modelled(fx_mod.pack(effects)):
            return self.evaluate(effects)     # (a soft loss has no sharp edge for pose noise to flip)
        fx = fx_mod.pack(effects)
        f = fx_mod.strip_stochastic(fx)
        S = self.predict(fx)
        Sp = replay.predict_sonar_at(self.ls, f, self.rows, self.pert)
        maxr = self.ls.robot.sonar_limit_m
        both = (S >= maxr - 1e-6) & (Sp >= maxr - 1e-6)
        c = self.floor.classes(S, self.ls.robot.sonar_offset_m)
        own = SensingData(self.ls, self.rows, FloorDensity((S - Sp)[~both], c[~both], maxr, self.floor.smooth_m))
        return own.evaluate_prediction(S, fx[fx_mod.NOISE_ABS], fx[fx_mod.NOISE_REL])

    def evaluate_prediction(self, S, sig_a=0.0, sig_r=0.0, L=None, log_of=None):
        key = (round(float(sig_a), 9), round(float(sig_r), 9))
        if key not in self._tables:
            if len(self._tables) > 256:
                self._tables.clear()
            self._tables[key] = self.floor.tables(sig_a, sig_r)
        dens, tail, ent, var = self._tables[key]
        rob = self.ls.robot
        L = self.L if L is None else L
        log_of = self.log_of if log_of is None else log_of
        cls = self.floor.classes(S, rob.sonar_offset_m)
        nll, cnt, _ = density_nll(L, S, log_of, self.n_logs, cls, dens, tail, FloorDensity.R_MAX,
                                  FloorDensity.H, rob.sonar_limit_m, True)
        # expected NLL and its variance under the model, per log
        skip = (L >= rob.sonar_limit_m - 1e-6) & (S >= rob.sonar_limit_m - 1e-6)
        w = np.where(skip, 0, 1)
        e = np.zeros(self.n_logs)
        v = np.zeros(self.n_logs)
        np.add.at(e, log_of, (ent[cls] * w).sum(axis=1))
        np.add.at(v, log_of, (var[cls] * w).sum(axis=1))
        return np.stack([nll, e, v, cnt])


class MotionData(PartData):
    part = "motion"

    def __init__(self, ls: replay.LogSet, sig: np.ndarray):
        super().__init__(ls)
        self.sig = np.asarray(sig, dtype=np.float64)

    def residual(self, effects) -> np.ndarray:
        return replay.motion_residual(self.ls, fx_mod.pack(effects))

    def evaluate(self, effects):
        o, e, c = gauss_nll(self.residual(effects), self.ls.log_of, self.n_logs, self.sig,
                            np.array([1.0, 1.0, math.pi]), PI_OUT)
        return np.stack([o, e, 0.5 * c, c])


class OdometryData(PartData):
    part = "odometry"

    def __init__(self, ls: replay.LogSet, sig: np.ndarray):
        super().__init__(ls)
        self.sig = np.asarray(sig, dtype=np.float64)

    def residual(self, effects) -> np.ndarray:
        fx = fx_mod.pack(effects)
        return replay.odometry_residual(self.ls, fx[fx_mod.ODO_DIST], fx[fx_mod.ODO_HEAD])

    def evaluate(self, effects):
        o, e, c = gauss_nll(self.residual(effects), self.ls.log_of, self.n_logs, self.sig,
                            np.array([1.0, 1.0, math.pi]), PI_OUT)
        return np.stack([o, e, 0.5 * c, c])

    def evaluate_per_log(self, values: np.ndarray) -> np.ndarray:
        """As :meth:`evaluate`, with log j's odometry de-scaled by its own ``values[j]``."""
        res = np.full((len(self.ls.steps), 3), np.nan)
        for j in range(self.n_logs):
            a, b = self.ls.starts[j], self.ls.starts[j + 1]
            r = replay.odometry_residual(self.ls, values[j, 0], values[j, 1])
            res[a:b] = r[a:b]
        o, e, c = gauss_nll(res, self.ls.log_of, self.n_logs, self.sig, np.array([1.0, 1.0, math.pi]), PI_OUT)
        return np.stack([o, e, 0.5 * c, c])


# --- fitting ------------------------------------------------------------------------
@dataclass
class Fit:
    """One candidate (or combination) fitted on the training runs."""

    names: tuple                   # effect names
    part: str
    effects: tuple                 # the fitted Effect instances
    values: dict                   # name -> {param: value}
    uncertainty: dict              # name -> {param: 1-sigma}
    ev: np.ndarray                 # (4, n_logs) at the fitted values
    train: list
    held: list
    share_heldout: float = 0.0
    share_train: float = 0.0
    nll_gain_heldout: float = 0.0
    form: dict | None = None       # the effect's form where it was read from the logs
    prediction: np.ndarray | None = None   # its readings on the fit rows, where no library effect gives them
    nominal: bool = False          # every fitted magnitude within its nominal band: not an effect
    residual: dict | None = None   # what the fit leaves, in the controller's terms (if measured)

    def nll(self, js) -> float:
        return float(self.ev[0, list(js)].sum())

    def excess(self, js) -> float:
        return excess(self.ev, js)

    def to_json(self) -> dict:
        return {"effects": list(self.names), "part": self.part, "spec": fx_mod.format_spec(self.effects),
                "values": self.values, "uncertainty": self.uncertainty,
                "share_explained_heldout": round(self.share_heldout, 4),
                "share_explained_train": round(self.share_train, 4),
                "nll_gain_heldout_nats": round(self.nll_gain_heldout, 3),
                "heldout_excess_nats": round(self.excess(self.held), 3),
                "train_excess_nats": round(self.excess(self.train), 3),
                "within_nominal_tolerance": self.nominal, "residual": self.residual, "form": self.form}


def excess(ev: np.ndarray, js: Sequence[int]) -> float:
    js = list(js)
    return float(ev[0, js].sum() - ev[1, js].sum())


def _grid_points(grids: Sequence[Sequence[float]]) -> tuple:
    mesh = np.meshgrid(*[np.asarray(g, dtype=float) for g in grids], indexing="ij")
    return [tuple(m.flat[i] for m in mesh) for i in range(mesh[0].size)], mesh[0].shape


def _valid(cand: Candidate, values) -> bool:
    try:
        cand.effect(values)
        return True
    except ValueError:
        return False


def fit_candidate(data: PartData, cand: Candidate, train: Sequence[int], held: Sequence[int],
                  context: Sequence[fx_mod.Effect] = (), rng: np.random.Generator | None = None) -> Fit:
    """Fit one candidate's parameters on ``train`` by maximum likelihood (``context`` fixed)."""
    rng = rng or np.random.default_rng(0)
    train, held = list(train), list(held)

    def losses(grids):
        pts, shape = _grid_points(grids)
        per_log = np.full((len(pts), data.n_logs), np.inf)
        for g, v in enumerate(pts):
            if _valid(cand, v):
                per_log[g] = data.evaluate_search(tuple(context) + (cand.effect(v),))[0]
        return pts, shape, per_log

    coarse = cand.coarse
    hint = getattr(data, "hints", {}).get(cand.name)
    if hint is not None:        # a data-driven estimate: search densely around it too
        coarse = (tuple(sorted(set(coarse[0]) | set(np.round(hint, 6)))),) + tuple(coarse[1:])
    pts, shape, per_log = losses(coarse)
    best = int(np.argmin(per_log[:, train].sum(axis=1)))
    centre = pts[best]
    fine, steps = [], {}
    for p, grid, v in zip(cand.params, coarse, centre):
        grid = np.asarray(grid, dtype=float)
        if p in cand.discrete or len(grid) < 2:
            fine.append((v,))
            steps[p] = 0.0
            continue
        i = int(np.argmin(np.abs(grid - v)))
        lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
        fine.append(tuple(np.linspace(lo, hi, 9)))
        steps[p] = (hi - lo) / 8.0
    pts, shape, per_log = losses(fine)
    est = _interp_min(pts, per_log[:, train].sum(axis=1), cand, shape)
    boots = []
    if len(train) >= 2:
        for _ in range(BOOTSTRAP):
            pick = rng.choice(train, size=len(train), replace=True)
            boots.append(_interp_min(pts, per_log[:, pick].sum(axis=1), cand, shape))
    boots = np.array(boots) if boots else np.zeros((0, len(cand.params)))
    values, unc = {}, {}
    quantum = dict(cand.quantum)
    for q, p in enumerate(cand.params):
        s_boot = float(boots[:, q].std()) if len(boots) else 0.0
        s = math.sqrt(s_boot ** 2 + (steps[p] / 2.0) ** 2)
        if p in quantum:
            s = max(s, quantum[p])
        values[p] = round(float(est[q]), 6)
        unc[p] = round(s, 6)
    try:
        eff = cand.effect([values[p] for p in cand.params])
    except ValueError:
        eff = cand.effect(pts[int(np.argmin(per_log[:, train].sum(axis=1)))])
        values = {p: float(getattr(eff, p)) for p in cand.params}
    ev = data.recheck(tuple(context) + (eff,))
    out = Fit((cand.name,), data.part, (eff,), {cand.name: values}, {cand.name: unc}, ev, train, held)
    for var in data.variants(cand.name, context, train, fitted=out):
        # a form of the effect read from the logs (e.g. the ring's own firing schedule)
        if var.nll(train) < out.nll(train):
            var.train, var.held = train, held
            out = var
    return out


def _interp_min(pts, tot, cand, shape):
    """Grid minimum, refined by a parabola through its neighbours along each continuous axis."""
    g = int(np.argmin(tot))
    v = np.array(pts[g], dtype=float)
    idx = np.unravel_index(g, shape)
    for q, p in enumerate(cand.params):
        if p in cand.discrete or shape[q] < 3:
            continue
        i = idx[q]
        if not 0 < i < shape[q] - 1:
            continue

        def at(d):
            j = list(idx)
            j[q] = i + d
            f = int(np.ravel_multi_index(tuple(j), shape))
            return tot[f], pts[f][q]
        (ym, _), (y0, x0), (yp, xp) = at(-1), at(0), at(1)
        den = ym - 2 * y0 + yp
        if np.isfinite(den) and den > 0:
            v[q] = x0 + 0.5 * (xp - x0) * (ym - yp) / den
    return v


def candidate_of(f: Fit) -> Candidate:
    """The candidate a fit came from (an effect without a grid, such as the sonar lag,
    is a form read by its ``form_of`` effect's fit)."""
    name = f.names[0]
    return CANDIDATES[name] if name in CANDIDATES else CANDIDATES[fx_mod.EFFECTS[name].form_of]


def fit_pair(data: PartData, a: Fit, b: Fit, train, held, rng=None) -> Fit:
    """Two effects of one part together: refit each with the other fixed (one round)."""
    ca, cb = candidate_of(a), candidate_of(b)
    fb = fit_candidate(data, cb, train, held, context=a.effects, rng=rng)
    fa = fit_candidate(data, ca, train, held, context=fb.effects, rng=rng)
    return Fit(fa.names + fb.names, data.part, fa.effects + fb.effects, {**fa.values, **fb.values},
               {**fa.uncertainty, **fb.uncertainty}, fa.ev, list(train), list(held))


# --- the verdict ------------------------------------------------------------------
@dataclass
class PartGap:
    """One part of the loop: its gap under the nominal simulator, and what explains it."""

    part: str
    ev0: np.ndarray                 # (4, n_logs) nominal
    floor: np.ndarray               # (n_logs,) excess a right model would still show
    train: list
    held: list
    has_gap: bool = False
    fits: list = field(default_factory=list)
    explanation: Fit | None = None
    status: str = "none"            # none | identified | ambiguous | unexplained | nuisance
    tied: list = field(default_factory=list)
    significant: bool = False       # the misfit is statistically clear
    material: dict | None = None    # the nominal misfit in the controller's terms, and whether it matters
    residual: dict | None = None    # what remains after the best explanation (baseline mismatch)

    def gap(self, js) -> float:
        return excess(self.ev0, js) - float(self.floor[list(js)].sum())

    @property
    def items(self) -> float:
        return float(self.ev0[3].sum())

    @property
    def all(self) -> list:
        return list(range(self.ev0.shape[1]))

    def rest(self, f: Fit, js) -> float:
        """The fitted model's own misfit: its excess above the floor (either sign)."""
        return f.excess(js) - float(self.floor[list(js)].sum())

    def share(self, f: Fit, js) -> float:
        """Share of the gap the fit removes: its likelihood gain against what misfit it leaves."""
        gain = float(self.ev0[0, list(js)].sum()) - f.nll(js)
        if gain <= 0:
            return 0.0
        return float(gain / (gain + max(self.rest(f, js), 0.0)))

    def to_json(self) -> dict:
        return {"part": self.part, "has_gap": self.has_gap, "status": self.status,
                "statistically_clear": self.significant, "material": self.material,
                "residual_after_explanation": self.residual,
                "gap_nats": round(self.gap(self.all), 3),
                "gap_nats_per_item": self.gap(self.all) / max(self.items, 1.0),
                "gap_z": self.gap(self.all) / math.sqrt(max(float(self.ev0[2].sum()), 1e-12)),
                "items": self.items,
                "nominal_excess": {"train": excess(self.ev0, self.train), "heldout": excess(self.ev0, self.held)},
                "candidates": [f.to_json() for f in self.fits],
                "explanation": None if self.explanation is None else self.explanation.to_json(),
                "tied_with": [f.to_json() for f in self.tied]}


def significant(part: str, gap: float, var: float, items: float) -> bool:
    """A misfit of ``gap`` nats is above the noise floor (per item AND in standard deviations)."""
    if items <= 0:
        return False
    return gap / items > GAP_PER_ITEM[part] and gap > GAP_Z[part] * math.sqrt(max(var, 1e-12))


def detect(pg: PartGap, material: dict | None = None) -> PartGap:
    """A part shows a gap when its misfit is statistically clear AND material.

    ``material`` (None: material whenever clear) is the nominal misfit measured in
    the controller's terms, with ``"material": bool`` (see :mod:`gprobot.gap.tolerance`).
    """
    pg.significant = significant(pg.part, pg.gap(pg.all), float(pg.ev0[2].sum()), pg.items)
    pg.material = material
    pg.has_gap = pg.significant and (material is None or bool(material.get("material")))
    return pg


#: an explanation that removes this share of every material term of the nominal misfit
#: (in the controller's terms) explains the part even where what it leaves is still above
#: the tolerance: the rest is the baseline mismatch, or the effect's form differs a little
#: from the library's (a soft specular loss against a hard cut)
MATERIAL_REMOVED = 0.75


def removes_material(nominal: dict | None, left: dict) -> bool:
    """What a fit ``left`` is immaterial, or it removed :data:`MATERIAL_REMOVED` of the
    ``nominal`` misfit above the tolerances (each term in units of its tolerance)."""
    if not left["material"]:
        return True
    if not nominal:
        return False

    def above(d):
        return sum(max(d.get(k, 0.0) / t - 1.0, 0.0) for k, t in left.get("terms", {}).items() if t > 0)
    a0 = above(nominal)
    return a0 > 0 and above(left) <= (1.0 - MATERIAL_REMOVED) * a0


def explain_part(pg: PartGap, data: PartData, candidates: Sequence[str], rng=None, progress=None,
                 tol: Tolerances = DEFAULT_TOLERANCES, residual=None) -> PartGap:
    """Fit the part's candidates, rank them by held-out likelihood, search pairs if needed.

    A fit whose every magnitude lies within its nominal band (``tol``) is not an
    effect.  A fit *explains* the part when it gains on held-out runs and either
    removes ``EXPLAINED`` of the gap or leaves a misfit that is not material:
    ``residual(effects) -> dict`` with ``"material": bool`` measures what a fit
    leaves in the controller's terms (None: the share rule alone).  What the
    best explanation leaves is kept in ``pg.residual``: the baseline mismatch.
    """
    train, held = pg.train, pg.held
    nom_h = float(pg.ev0[0, held].sum())
    fits = []
    for name in candidates:
        f = fit_candidate(data, CANDIDATES[name], train, held, rng=rng)
        _score(pg, f, nom_h, tol)
        fits.append(f)
        if progress:
            progress(1)
    fits.sort(key=lambda f: f.nll(held))
    pg.fits = fits
    if not pg.has_gap or not fits:
        pg.status = "none"
        return pg
    real = [f for f in fits if not f.nominal]

    def left(f):
        if f.residual is None and residual is not None:
            f.residual = residual(f.effects, f.prediction)
        return f.residual

    def explains(f):
        if not (f.nll_gain_heldout > 0):
            return False
        if f.share_heldout >= EXPLAINED:
            return True
        return residual is not None and removes_material(pg.material, left(f))

    if fits[0].nominal and explains(fits[0]):
        # the best explanation lies within its nominal band: no effect, a small difference
        pg.status = "none"
        pg.residual = {**left(fits[0]), "explained_within_tolerance_by": fx_mod.format_spec(fits[0].effects)} \
            if residual is not None else {"explained_within_tolerance_by": fx_mod.format_spec(fits[0].effects)}
        return pg
    if residual is not None and real and pg.material:
        # in the controller's terms first: a fit that removes the material misfit beats one
        # that only widens the likelihood (range noise "explaining" a timing error)
        removing = [f for f in real[:3] if f.nll_gain_heldout > 0 and removes_material(pg.material, left(f))]
        if removing and removing[0] is not real[0]:
            real.remove(removing[0])
            real.insert(0, removing[0])
    if real and explains(real[0]):
        best = real[0]
        pg.explanation = best
        gain = nom_h - best.nll(held)
        pg.tied = [f for f in real[1:] if f.nll(held) - best.nll(held) < TIE * gain and explains(f)]
        pg.status = "ambiguous" if pg.tied else "identified"
        if not pg.tied and (residual is None or left(best)["material"]):
            # a second effect hiding under the first (only where what the first leaves is
            # still material): forward selection on held-out runs
            for other in [f for f in real[1:3] if f.nll_gain_heldout > PAIR_MIN_SHARE * gain]:
                p = fit_pair(data, best, other, train, held, rng=rng)
                _score(pg, p, nom_h, tol)
                pg.fits.append(p)
                if not p.nominal and best.nll(held) - p.nll(held) > max(PAIR_MIN_NATS, PAIR_MIN_SHARE * gain) \
                        and p.nll(train) < best.nll(train) and (pg.explanation is best or
                                                                 p.nll(held) < pg.explanation.nll(held)) \
                        and not any(tol.is_nominal(e) for e in p.effects):
                    pg.explanation = p
        pg.residual = left(pg.explanation)
        return pg
    pairs = []
    top = real[:3]
    for i in range(len(top)):
        for j in range(i + 1, len(top)):
            p = fit_pair(data, top[i], top[j], train, held, rng=rng)
            _score(pg, p, nom_h, tol)
            if not any(tol.is_nominal(e) for e in p.effects):
                pairs.append(p)
    pairs.sort(key=lambda f: f.nll(held))
    pg.fits = fits + pairs
    if pairs and (not real or pairs[0].nll(held) < real[0].nll(held)) and explains(pairs[0]):
        pg.explanation = pairs[0]
        pg.status = "identified"
        pg.residual = left(pg.explanation)
        return pg
    cands = real[:1] + pairs
    pg.explanation = min(cands, key=lambda f: f.nll(held)) if cands else None
    pg.status = "unexplained"
    pg.residual = left(pg.explanation) if pg.explanation is not None else None
    return pg


def _score(pg: PartGap, f: Fit, nom_h: float, tol: Tolerances = DEFAULT_TOLERANCES) -> None:
    f.share_heldout = pg.share(f, pg.held)
    f.share_train = pg.share(f, pg.train)
    f.nll_gain_heldout = nom_h - f.nll(pg.held)
    f.nominal = f.form is None and all(tol.is_nominal(e) for e in f.effects)


def fit_odometry_per_run(data: "OdometryData", around: Sequence[float] = (0.0, 0.0), half: float = 0.06,
                         n: int = 49) -> dict:
    """Odometry scale errors (distance, heading) fitted per run: a nuisance of the poses.

    Real odometry drifts differently from run to run (tyre wear, a recalibration),
    so one scale for every run can leave a misfit that matters for nothing the
    controller does.  Each run gets its own pair, by one coordinate sweep per
    parameter (``n`` values over +-``half`` around ``around``, parabolic refinement),
    evaluated for every run at once.  Returns the per-run values and their spread.
    """
    odo = CANDIDATES["odometry"]
    vals = np.tile(np.asarray(around, dtype=float), (data.n_logs, 1))
    for q in range(2):
        lo, hi = fx_mod.EFFECTS[odo.name].ranges[odo.params[q]][:2]
        grid = np.clip(around[q] + np.linspace(-half, half, n), lo, hi)
        per_log = np.empty((n, data.n_logs))
        for g, v in enumerate(grid):
            x = list(around)
            x[q] = float(v)
            per_log[g] = data.evaluate((odo.effect(x),))[0]
        for j in range(data.n_logs):
            k = int(np.argmin(per_log[:, j]))
            v = grid[k]
            if 0 < k < n - 1:
                ym, y0, yp = per_log[k - 1, j], per_log[k, j], per_log[k + 1, j]
                den = ym - 2 * y0 + yp
                if np.isfinite(den) and den > 0 and grid[k + 1] > grid[k - 1]:
                    v = v + 0.25 * (grid[k + 1] - grid[k - 1]) * (ym - yp) / den
            vals[j, q] = v
    fitted = data.evaluate_per_log(vals)
    return {"distance": vals[:, 0].round(5).tolist(), "heading": vals[:, 1].round(5).tolist(),
            "distance_mean": float(vals[:, 0].mean()), "distance_sd": float(vals[:, 0].std()),
            "heading_mean": float(vals[:, 1].mean()), "heading_sd": float(vals[:, 1].std()),
            "ev": fitted}
