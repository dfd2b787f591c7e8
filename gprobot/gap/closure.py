"""How far: the gap before and after the chosen effects, at every level, on held-out runs.

Levels (item 3 of the issue): sonar residual, motion residual, odometry
residual, survival-time and fitness gap, path distance, and the rank
correlation of the runs between simulator and logs.  :func:`transfer` is the
proof that matters to a user: controllers evolved in the corrected simulator
against those evolved in the nominal one, both tested in the (pseudo-)reality.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np
from scipy import stats

from ..sim import effects as fx_mod
from . import replay


def spearman(a, b) -> float | None:
    """Spearman rank correlation (average ranks for ties); None when undefined."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) < 3 or np.all(a == a[0]) or np.all(b == b[0]):
        return None
    return float(stats.spearmanr(a, b).statistic)


#: seeds of :func:`transfer`'s test runs (choice: fixed, so that every transfer test of
#: every pseudo-reality uses the same start poses and noise draws)
TEST_POSE_SEED = 12345
TEST_NOISE_SEED = 777


def behaviour_gap_m(b: replay.Behaviour, speed_mps: float) -> float:
    """One number for a behavioural gap (m): survival missed, as distance at the
    nominal speed, plus the mean distance between logged and simulated paths."""
    return float((np.abs(b.sim_survival_s - b.log_survival_s) * speed_mps + b.path_distance_m).mean())


#: noise seeds of a stochastic simulator's predicted behaviour (choice: 5, the spread of the
#: mean over 5 draws is a fifth of one draw's variance at five times the cost of one re-run)
BEHAVIOUR_SEEDS = 5


def stochastic(fx: np.ndarray) -> bool:
    """Whether ``fx`` draws random numbers in the loop (range noise, cross-talk, a soft
    specular loss: ``effects.DRAWING_SLOTS``)."""
    s = fx_mod.DRAWING_SLOTS
    return bool(np.any(np.asarray(fx)[s] != fx_mod.NOMINAL[s]))


def mean_behaviour(ls: replay.LogSet, fx: np.ndarray, js: Sequence[int], seed: int = 0,
                   fitness: str = "sqrt", draws: int = BEHAVIOUR_SEEDS) -> tuple[replay.Behaviour, list]:
    """Closed-loop re-runs of logs ``js`` under ``fx``, ``draws`` noise seeds (seed, seed + 1,
    ...): a stochastic model's prediction of a run is its mean over draws, not one draw.
    Returns the behaviour with the simulated survival, fitness and path distance averaged,
    and the single draws."""
    bs = [replay.behaviour(ls, fx, js, seed=seed + q, fitness=fitness) for q in range(draws)]
    mean = dataclasses.replace(bs[0], sim_survival_s=np.mean([b.sim_survival_s for b in bs], axis=0),
                               sim_raw=np.mean([b.sim_raw for b in bs], axis=0),
                               path_distance_m=np.mean([b.path_distance_m for b in bs], axis=0))
    return mean, bs


def predicted_behaviour(ls: replay.LogSet, fx: np.ndarray, js: Sequence[int], seed: int = 0,
                        fitness: str = "sqrt", draws: int = BEHAVIOUR_SEEDS) -> tuple[replay.Behaviour, list]:
    """What a simulator predicts for the logged runs ``js``: one closed-loop re-run when
    ``fx`` is deterministic (bit for bit :func:`replay.behaviour`), the mean over
    BEHAVIOUR_SEEDS draws (:func:`mean_behaviour`) when it is :func:`stochastic`, since one
    draw against one logged realisation compares two random runs.  Returns the behaviour
    and its draws (one when deterministic)."""
    if stochastic(fx):
        return mean_behaviour(ls, fx, js, seed, fitness, draws)
    b = replay.behaviour(ls, fx, js, seed=seed, fitness=fitness)
    return b, [b]


def _beh_summary(b: replay.Behaviour) -> dict:
    return {"survival_gap_s": float(np.abs(b.sim_survival_s - b.log_survival_s).mean()),
            "fitness_gap": float(np.abs(b.sim_raw - b.log_raw).mean()),
            "path_distance_m": float(b.path_distance_m.mean()),
            "rank_correlation": spearman(b.sim_survival_s, b.log_survival_s),
            "paths_part_s": [None if not np.isfinite(v) else float(v) for v in b.part_time_s],
            "paths_part_xy": [None if not np.isfinite(p[0]) else [float(p[0]), float(p[1])] for p in b.part_place],
            "sim_survival_s": b.sim_survival_s.tolist(), "log_survival_s": b.log_survival_s.tolist(),
            # runs cut short from outside (outcome.CENSORING): compared up to their stop
            "censored_at_s": [None if not np.isfinite(v) else float(v) for v in b.censored_at_s]}


def _reduction(before, after):
    if before is None or after is None or not np.isfinite(before) or before <= 1e-12:
        return None
    return float(1.0 - after / before)


def closure(ls: replay.LogSet, held: Sequence[int], effects: Sequence[fx_mod.Effect], rows: np.ndarray,
            fitness: str = "sqrt", seed: int = 0) -> tuple[dict, dict]:
    """Before (nominal) and after (``effects`` added) on the held-out logs."""
    fx0, fx1 = fx_mod.pack(()), fx_mod.pack(effects)
    hset = set(held)
    hrows = rows[np.isin(ls.log_of[rows], list(hset))]
    L = ls.sonar[hrows]
    maxr = ls.robot.sonar_limit_m
    levels = {}

    def sonar_stats(S):
        both = (L >= maxr - 1e-6) & (S >= maxr - 1e-6)
        r = np.where(both, 0.0, L - S)
        return float(np.abs(r).mean()), float((np.abs(r) > 0.05).mean())
    S0 = replay.predict_sonar(ls, fx0, hrows)
    S1 = replay.predict_sonar(ls, fx1, hrows) if effects else S0
    (m0, o0), (m1, o1) = sonar_stats(S0), sonar_stats(S1)
    levels["sonar_mean_abs_m"] = (m0, m1)
    levels["sonar_share_off_5cm"] = (o0, o1)
    mask = np.isin(ls.log_of, list(hset))
    r0 = replay.motion_residual(ls, fx0)
    r1 = replay.motion_residual(ls, fx1) if effects else r0
    for c, name in enumerate(("along_m", "lateral_m", "heading_rad")):
        levels[f"motion_rms_{name}"] = (_rms(r0[mask, c]), _rms(r1[mask, c]))
    if ls.tracker is not None:
        o0r = replay.odometry_residual(ls)
        o1r = replay.odometry_residual(ls, fx1[fx_mod.ODO_DIST], fx1[fx_mod.ODO_HEAD])
        levels["odometry_rms_along_m"] = (_rms(o0r[mask, 0]), _rms(o1r[mask, 0]))
        levels["odometry_rms_heading_rad"] = (_rms(o0r[mask, 2]), _rms(o1r[mask, 2]))
    b0 = replay.behaviour(ls, fx0, held, seed=seed, fitness=fitness)
    b1, draws = predicted_behaviour(ls, fx1, held, seed, fitness) if effects else (b0, [b0])
    s0, s1 = _beh_summary(b0), _beh_summary(b1)
    for k in ("survival_gap_s", "fitness_gap", "path_distance_m"):
        levels[k] = (s0[k], s1[k])
    levels["rank_correlation"] = (s0["rank_correlation"], s1["rank_correlation"])
    doc = {"heldout_logs": [ls.names[j] for j in held], "effects": fx_mod.format_spec(effects),
           "levels": {k: {"before": v[0], "after": v[1],
                          "reduction": None if k == "rank_correlation" else _reduction(*v)}
                      for k, v in levels.items()},
           "behaviour": {"before": s0, "after": s1, "after_draws": len(draws)}}
    return doc, {"beh_before": b0, "beh_after": b1, "sonar_after": S1, "motion_after": r1, "heldout_rows": hrows}


def _rms(x) -> float:
    x = x[np.isfinite(x)]
    return float(np.sqrt((x ** 2).mean())) if len(x) else 0.0


def transfer(world, reality: Sequence[fx_mod.Effect], corrected: Sequence[fx_mod.Effect], seeds: Sequence[int],
             population: int = 40, generations: int = 8, cases: int = 3, test_runs: int = 10,
             time_limit_s: float = 300.0, test_pose_seed: int = TEST_POSE_SEED,
             test_noise_seed: int = TEST_NOISE_SEED) -> dict:
    """Evolve in the nominal and in the corrected simulator; test the best of each in ``reality``.

    Returns, per simulator, the survivals (s) of each best controller over
    ``test_runs`` start poses in the reality and how many survived the full time
    (the paper's "8 of 10").  ``test_pose_seed`` draws the test start poses
    (:func:`recorder.start_poses`), ``test_noise_seed`` the reality's random
    effects during the tests; both are fixed so that every call tests on the
    same starts, whatever the GP seeds.
    """
    from ..config import GPConfig, RobotConfig
    from ..evolve import run
    from ..sim.simulator import Simulator
    from ..tree import Population
    from .recorder import start_poses
    robot = RobotConfig(time_limit_s=time_limit_s)
    tests = start_poses(world, test_runs, test_pose_seed, robot.radius_m)
    test_sim = Simulator(world, cases=tests, robot=robot, effects=tuple(reality), seed=test_noise_seed)
    out = {}
    for label, fxs in (("nominal", ()), ("corrected", tuple(corrected))):
        runs = []
        for s in seeds:
            sim = Simulator(world, cases=cases, robot=robot, effects=fxs, seed=int(s))
            res = run(GPConfig(population=population, generations=generations), sim, seed=int(s))
            tr = test_sim.evaluate_cases(Population.from_sexprs([res.best_program]))
            surv = tr.survival_s[0]
            runs.append({"seed": int(s), "best": res.best_program, "test_survival_s": surv.round(1).tolist(),
                         "survived": int((surv >= time_limit_s - 1e-9).sum())})
        out[label] = {"runs": runs, "mean_survived": float(np.mean([r["survived"] for r in runs])),
                      "mean_survival_s": float(np.mean([np.mean(r["test_survival_s"]) for r in runs]))}
    out["test_runs"] = test_runs
    return out


# --- the expected behavioural gap: many realisations of a random reality --------------
# One held-out log is ONE realisation of a random reality; a stochastic model's prediction is
# its mean over draws.  Scored against the reality's mean over R realisations of the same runs
# (same controllers and start poses, every random draw redrawn), the gap measures the model,
# not the luck of one realisation.  The arrays are (draws or realisations) x (held-out runs);
# row 0 of ``reality`` is the logged realisation itself.

def expected_gap(model_draws, reality) -> float:
    """The expected behavioural gap: |model's mean over its draws - the reality's mean over
    its realisations|, averaged over the held-out runs."""
    m, r = np.atleast_2d(np.asarray(model_draws, float)), np.atleast_2d(np.asarray(reality, float))
    return float(np.abs(m.mean(axis=0) - r.mean(axis=0)).mean())


def single_gap(model_draws, reality) -> float:
    """The single-realisation gap (the closure's own): the model's mean against the logged
    realisation (``reality[0]``), averaged over the held-out runs."""
    m, r = np.atleast_2d(np.asarray(model_draws, float)), np.atleast_2d(np.asarray(reality, float))
    return float(np.abs(m.mean(axis=0) - r[0]).mean())


def reality_spread(reality) -> float:
    """The reality's own spread, in the single-realisation gap's terms (issue 9's "the
    reality against its own logs", ``experiments/closure_spread.py``): mean |realisation r -
    the logged one| over the redrawn realisations r >= 1 and the runs.  A perfect model's
    single-realisation gap is this on average; with two realisations it is the validation's
    "reality floor"."""
    r = np.atleast_2d(np.asarray(reality, float))
    if len(r) < 2:
        raise ValueError("reality_spread needs the logged realisation and at least one more")
    return float(np.abs(r[1:] - r[0]).mean())


def expected_floor(spread: float, realisations: int, draws: int) -> float:
    """What a perfect model's expected gap still is (about): two independent means, of
    ``realisations`` and of ``draws`` samples, differ by ``spread`` x sqrt((1/R + 1/D) / 2)
    on average (the spread is E|X - X'|; the normal approximation, exact for Gaussian
    outcomes, a guide for survival, which is capped at the time limit)."""
    return float(spread * np.sqrt((1.0 / realisations + 1.0 / draws) / 2.0))


def closable_closed(before: float, after: float, floor: float) -> float | None:
    """Issue 9's "% of what can be closed": (before - after) / (before - floor), None when
    the floor leaves nothing to close (before - floor <= 1e-12)."""
    return None if before - floor <= 1e-12 else float((before - after) / (before - floor))
