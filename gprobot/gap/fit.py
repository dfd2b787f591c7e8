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

from ..sim import effects as fx_mod
from . import replay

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
    if sd <= 0:
        return m
    half = int(min(math.ceil(4 * sd / h), len(m) - 1))
    k = np.exp(-0.5 * (np.arange(-half, half + 1) * h / sd) ** 2)
    k /= k.sum()
    return np.convolve(m, k, mode="full")[half:half + len(m)]


def robust_sigma(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return 0.0
    return float(1.4826 * np.median(np.abs(x - np.median(x))))


# --- candidates -----------------------------------------------------------------
def _lin(a, b, n):
    return tuple(np.round(np.linspace(a, b, n), 6))


@dataclass(frozen=True)
class Candidate:
    """A library effect as the fitter sees it: its part, parameters and search grids."""

    name: str
    part: str                     # sensing | motion | odometry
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


CANDIDATES: dict[str, Candidate] = {c.name: c for c in (
    Candidate("specular", "sensing", ("critical_deg", "multipath"), (_lin(5, 80, 16), (0, 1)),
              discrete=("multipath",)),
    Candidate("beam", "sensing", ("half_deg",), (_lin(3, 42, 14),)),
    Candidate("noise", "sensing", ("sigma_m", "rel"),
              ((0.0, 0.002, 0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.2),
               (0.0, 0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1))),
    Candidate("ring", "sensing", ("period_s",), (_lin(0.1, 2.0, 20),)),
    Candidate("blind", "sensing", ("min_m",), (_lin(0.02, 0.6, 15),)),
    Candidate("latency", "motion", ("latency_s",), (_lin(0.0, 1.5, 16),), discrete=("latency_s",),
              quantum=(("latency_s", 0.05),)),
    Candidate("turn_gain", "motion", ("gain",), (_lin(0.3, 1.7, 29),)),
    Candidate("speed", "motion", ("scale", "decay_per_min"), (_lin(0.3, 1.7, 29), (0.0, 0.02, 0.05, 0.1, 0.2))),
    Candidate("accel", "motion", ("rot_rps2", "trans_mps2"),
              ((0.0, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 5.0, 8.0, 12.0, 20.0),
               (0.0, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0))),
    Candidate("odometry", "odometry", ("distance", "heading"), (_lin(-0.2, 0.2, 21), _lin(-0.2, 0.2, 21))),
)}
assert set(CANDIDATES) == set(fx_mod.LIBRARY), "every library effect needs a candidate"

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


class SensingData(PartData):
    part = "sensing"

    def __init__(self, ls: replay.LogSet, rows: np.ndarray, floor: FloorDensity,
                 pert: np.ndarray | None = None):
        super().__init__(ls)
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
        f = fx.copy()
        f[fx_mod.NOISE_ABS] = f[fx_mod.NOISE_REL] = f[fx_mod.CROSSTALK_P] = 0.0
        key = tuple(np.round(f, 9))
        if key in self._cache:
            return self._cache[key]
        period = f[fx_mod.RING_PERIOD]
        if period > self.ls.robot.control_period_s:
            g = f.copy()
            g[fx_mod.RING_PERIOD] = 0.0
            gk = tuple(np.round(g, 9))
            if gk not in self._full:
                self._full = {gk: replay.predict_sonar(self.ls, g)}     # keep one full replay
            S = replay.apply_ring(self.ls, self._full[gk], period)[self.rows]
        else:
            S = replay.predict_sonar(self.ls, f, self.rows)
        if len(self._cache) > 64:
            self._cache.clear()
        self._cache[key] = S
        return S

    def evaluate(self, effects):
        fx = fx_mod.pack(effects)
        S = self.predict(fx)
        return self.evaluate_prediction(S, fx[fx_mod.NOISE_ABS], fx[fx_mod.NOISE_REL])

    def recheck(self, effects):
        """Pose noise near a model's own discontinuities (a critical angle, a blind range)
        flips readings too: rebuild the floor with the model before judging its misfit."""
        if self.pert is None:
            return self.evaluate(effects)
        fx = fx_mod.pack(effects)
        f = fx.copy()
        f[fx_mod.NOISE_ABS] = f[fx_mod.NOISE_REL] = f[fx_mod.CROSSTALK_P] = 0.0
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
                "train_excess_nats": round(self.excess(self.train), 3)}


def excess(ev: np.ndarray, js: Sequence[int]) -> float:
    js = list(js)
    return float(ev[0, js].sum() - ev[1, js].sum())


def _grid_points(cand: Candidate, grids: Sequence[Sequence[float]]) -> tuple:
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
        pts, shape = _grid_points(cand, grids)
        per_log = np.full((len(pts), data.n_logs), np.inf)
        for g, v in enumerate(pts):
            if _valid(cand, v):
                per_log[g] = data.evaluate(tuple(context) + (cand.effect(v),))[0]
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
    return Fit((cand.name,), data.part, (eff,), {cand.name: values}, {cand.name: unc}, ev, train, held)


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


def fit_pair(data: PartData, a: Fit, b: Fit, train, held, rng=None) -> Fit:
    """Two effects of one part together: refit each with the other fixed (one round)."""
    ca, cb = CANDIDATES[a.names[0]], CANDIDATES[b.names[0]]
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
    status: str = "none"            # none | identified | ambiguous | unexplained
    tied: list = field(default_factory=list)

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


def detect(pg: PartGap) -> PartGap:
    pg.has_gap = significant(pg.part, pg.gap(pg.all), float(pg.ev0[2].sum()), pg.items)
    return pg


def explain_part(pg: PartGap, data: PartData, candidates: Sequence[str], rng=None, progress=None) -> PartGap:
    """Fit the part's candidates, rank them by held-out likelihood, search pairs if needed."""
    train, held = pg.train, pg.held
    nom_h = float(pg.ev0[0, held].sum())
    fits = []
    for name in candidates:
        f = fit_candidate(data, CANDIDATES[name], train, held, rng=rng)
        _score(pg, f, nom_h)
        fits.append(f)
        if progress:
            progress(1)
    fits.sort(key=lambda f: f.nll(held))
    pg.fits = fits
    if not pg.has_gap or not fits:
        pg.status = "none"
        return pg
    best = fits[0]
    if _explains(pg, best):
        pg.explanation = best
        gain = nom_h - best.nll(held)
        pg.tied = [f for f in fits[1:] if _explains(pg, f) and f.nll(held) - best.nll(held) < TIE * gain]
        pg.status = "ambiguous" if pg.tied else "identified"
        if not pg.tied:
            # a second effect hiding under the first: forward selection on held-out runs
            for other in [f for f in fits[1:3] if f.nll_gain_heldout > PAIR_MIN_SHARE * gain]:
                p = fit_pair(data, best, other, train, held, rng=rng)
                _score(pg, p, nom_h)
                pg.fits.append(p)
                if best.nll(held) - p.nll(held) > max(PAIR_MIN_NATS, PAIR_MIN_SHARE * gain) \
                        and p.nll(train) < best.nll(train) and (pg.explanation is best or
                                                                 p.nll(held) < pg.explanation.nll(held)):
                    pg.explanation = p
        return pg
    pairs = []
    top = fits[:3]
    for i in range(len(top)):
        for j in range(i + 1, len(top)):
            p = fit_pair(data, top[i], top[j], train, held, rng=rng)
            _score(pg, p, nom_h)
            pairs.append(p)
    pairs.sort(key=lambda f: f.nll(held))
    pg.fits = fits + pairs
    if pairs and _explains(pg, pairs[0]) and pairs[0].nll(held) < best.nll(held):
        pg.explanation = pairs[0]
        pg.status = "identified"
        return pg
    pg.explanation = min([best] + pairs, key=lambda f: f.nll(held))
    pg.status = "unexplained"
    return pg


def _score(pg: PartGap, f: Fit, nom_h: float) -> None:
    f.share_heldout = pg.share(f, pg.held)
    f.share_train = pg.share(f, pg.train)
    f.nll_gain_heldout = nom_h - f.nll(pg.held)


def _explains(pg: PartGap, f: Fit) -> bool:
    """Removes enough of the gap on held-out runs AND leaves no significant misfit."""
    return f.share_heldout >= EXPLAINED and f.nll_gain_heldout > 0
