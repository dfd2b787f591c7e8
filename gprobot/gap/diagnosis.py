"""The diagnosis behind ``gprobot diagnose``: where, which, how far.

:func:`diagnose` reads only the run logs, the environment file and the
controllers named in the logs' headers; it never imports
:mod:`gprobot.gap.truth`.
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
from tqdm import tqdm

from ..errors import UsageError
from ..sim import effects as fx_mod
from . import closure, fit, learn, replay, tolerance

MAX_FIT_ROWS = 12000   # steps replayed per sensing candidate evaluation (subsampled evenly)


@dataclass
class Diagnosis:
    """Everything the report needs: the JSON document plus arrays for figures."""

    doc: dict
    ls: replay.LogSet
    train: list
    held: list
    effects: tuple
    nominal_sonar: np.ndarray | None = None
    corrected_sonar: np.ndarray | None = None
    geometry: tuple | None = None
    beh_before: replay.Behaviour | None = None
    beh_after: replay.Behaviour | None = None
    motion_before: np.ndarray | None = None
    motion_after: np.ndarray | None = None
    extra: dict = field(default_factory=dict)


def split_runs(ls: replay.LogSet, weight: np.ndarray | None = None) -> tuple[list, list, str]:
    """Training and held-out logs: whole controllers or whole start poses held out.

    ``weight`` (per log, >= 0): how much gap each log shows under the nominal
    simulator (data only, no truth).  Among the candidate splits (by
    controller first, then by start pose) the one that keeps the most of it on
    *both* sides wins, so that the fit has the gap to learn from and the
    held-out runs have it to be judged on.
    """
    best, best_score = None, -1.0
    for by, key in (("controller", lambda lg: lg.controller),
                    ("start pose", lambda lg: tuple(np.round(lg.start_pose, 3)))):
        groups = sorted({key(lg) for lg in ls.logs}, key=str)
        if len(groups) < 2:
            continue
        options = [set(groups[2::3]) if len(groups) >= 3 else {groups[-1]}] + [{g} for g in groups]
        for opt in options:
            held = [j for j, lg in enumerate(ls.logs) if key(lg) in opt]
            train = [j for j in range(ls.n_logs) if j not in held]
            if not train or not held:
                continue
            score = 0.0 if weight is None else min(weight[train].sum(), weight[held].sum())
            if score > best_score * 1.05 + 1e-9:
                best, best_score = (train, held, by), score
    if best is None:
        raise UsageError(f"{ls.n_logs} usable log(s) with one controller and one start pose: the held-out "
                         "split needs at least 2 logs that differ in controller or start pose",
                         hint="record more runs (another start pose or another controller)")
    return best


def _fit_rows(ls: replay.LogSet, max_rows: int) -> np.ndarray:
    n = len(ls.steps)
    stride = max(1, int(math.ceil(n / max_rows)))
    return np.arange(0, n, stride)


def _per_log_floor(items: np.ndarray, sig_raw: np.ndarray, sig: np.ndarray) -> np.ndarray:
    """Expected excess of a correct Gaussian model whose spread was floored above the data's."""
    return items * 0.5 * float(np.mean((sig_raw / sig) ** 2) - 1.0)


def _motion_sigma(res: np.ndarray, part: str) -> tuple[np.ndarray, np.ndarray]:
    raw = np.array([fit.robust_sigma(res[:, c]) for c in range(res.shape[1])])
    return raw, np.maximum(raw, fit.MIN_SIGMA[part])


def _gaussian_data(ls, data_cls, res0, part, names, rng):
    """The noise spread of a Gaussian-residual part (motion or odometry), and its data.

    The spread is the smallest robust spread left by any candidate fitted to
    all logs (a systematic effect inflates the nominal residual's spread); it is
    a nuisance parameter of the noise floor, not a choice of effect.
    """
    raw, sig = _motion_sigma(res0, part)
    data = data_cls(ls, sig)
    everyone = list(range(ls.n_logs))
    best = ()
    for name in names:
        f = fit.fit_candidate(data, fit.CANDIDATES[name], everyone, everyone, rng=rng)
        r2, s2 = _motion_sigma(data.residual(f.effects), part)
        if np.sum(s2 ** 2) < np.sum(sig ** 2):
            raw, sig, best = r2, s2, f.effects
    data = data_cls(ls, sig)
    data.best_effects = best
    ev0 = data.evaluate(())
    return data, ev0, _per_log_floor(ev0[3], np.minimum(raw, sig), sig)


def _weight(ev0, floor) -> np.ndarray:
    """Per-log nominal misfit in standard deviations (>= 0)."""
    return np.maximum(ev0[0] - ev0[1] - floor, 0.0) / np.sqrt(np.maximum(ev0[2], 1e-12))


def _trimmed_ms(x: np.ndarray, keep: float = 0.99) -> float:
    """Mean square of the finite values below their ``keep`` quantile (a bump or a
    reposition is one outlier window, not a motion model)."""
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return 0.0
    x2 = x ** 2
    return float(x2[x2 <= np.quantile(x2, keep)].mean())


def _survival_gap(b: replay.Behaviour) -> float:
    return float(np.abs(b.sim_survival_s - b.log_survival_s).mean())


def diagnose(paths: Sequence[str | Path], env: str | None = None, fitness: str = "sqrt", seed: int = 0,
             progress: bool = False, max_fit_rows: int = MAX_FIT_ROWS,
             tolerances: tolerance.Tolerances | None = None, learned: bool = True,
             learned_out: str | Path | None = None) -> Diagnosis:
    """Where the gap lies, which effect causes it and how far it shrinks, from the logs alone.

    ``tolerances`` (default :data:`tolerance.DEFAULT`) say what is material.  When a part
    stays *unexplained* and ``learned`` is on, the learned effect is fitted as the fallback
    (:func:`learn.fallback`, docs/learned.md) and written to ``learned_out`` (None: not kept).
    """
    tol = tolerances or tolerance.DEFAULT
    t0 = time.perf_counter()
    ls = replay.load_logs(paths, env)
    split_runs(ls)                      # fewer logs than a split needs: say so before any work
    rng = np.random.default_rng(seed)
    bar = tqdm(total=len(fit.CANDIDATES) + 6, desc="diagnose", file=sys.stderr, leave=False,
               disable=not progress)
    step = bar.update
    fx0 = fx_mod.pack(())

    # decision: THE interpreter on the logged sonar
    dres = replay.decision_residual(ls)
    step(1)

    # actuation and timing; odometry against the tracker
    mres0 = replay.motion_residual(ls, fx0)
    motion_names = [n for n, c in fit.CANDIDATES.items() if c.part == "motion"]
    mdata, mev0, mfloor = _gaussian_data(ls, fit.MotionData, mres0, "motion", motion_names, rng)
    if ls.tracker is not None:
        odata, oev0, ofloor = _gaussian_data(ls, fit.OdometryData, replay.odometry_residual(ls), "odometry",
                                             ["odometry"], rng)
    step(1)

    # sensing, with a noise floor from the pose noise
    rows = _fit_rows(ls, max_fit_rows)
    # the pose noise, from one-period motion residuals of the best motion model (every step)
    one = replay.motion_residual(ls, fx_mod.pack(mdata.best_effects), horizon=1)
    s1 = np.array([fit.robust_sigma(one[:, c]) for c in range(3)]) / math.sqrt(2.0)
    sig_xy, sig_th = float(np.mean(s1[:2])), float(s1[2])
    motion_noise = np.array([sig_xy, sig_xy, sig_th])
    if ls.pose_source == "odometry":
        sig_xy = sig_th = 0.0
    S_nom = replay.predict_sonar(ls, fx0, rows)
    scale = np.array([sig_xy, sig_xy, sig_th])
    pert = ls.poses[rows] + rng.normal(size=(len(rows), 3)) * scale
    pert_b = ls.poses[rows] + rng.normal(size=(len(rows), 3)) * scale
    maxr = ls.robot.sonar_limit_m

    cls_nom = fit.FloorDensity.range_classes(S_nom, ls.robot.sonar_offset_m)

    def null_residual(P):
        Sp = replay.predict_sonar_at(ls, fx0, rows, P)
        both = (S_nom >= maxr - 1e-6) & (Sp >= maxr - 1e-6)
        return (S_nom - Sp)[~both], cls_nom[~both], Sp
    na, nb = null_residual(pert), null_residual(pert_b)
    floor = fit.FloorDensity.calibrated(na[:2], nb[:2], maxr)
    S_all = replay.predict_sonar(ls, fx0)
    ring_period = fit.ring_period_hint(ls)
    schedule = replay.ring_schedule(ls, S_all, ring_period)
    sdata = fit.SensingData(ls, rows, floor, pert, schedule=schedule)
    sev0 = sdata.evaluate(())
    sfloor = np.zeros(ls.n_logs)
    # decisions the pose noise alone flips: the floor of the decision flips
    flip_floor = replay.decision_flips(ls, na[2], rows, reference=S_nom, margin_m=tol.decision_margin_m)["share"]
    step(1)

    def off_share(A, B):
        both = (A >= maxr - 1e-6) & (B >= maxr - 1e-6)
        r = np.where(both, 0.0, A - B)
        return float((np.abs(r) > tol.reading_error_m).mean()), float(np.abs(r).mean())
    off_floor = off_share(S_nom, na[2])[0]

    def sensing_left(effects, prediction=None) -> dict:
        """What a sensing model leaves, in the controller's terms (and the sonar's)."""
        S = replay.predict_sonar(ls, fx_mod.pack(effects), rows) if prediction is None else prediction
        fl = replay.decision_flips(ls, S, rows, margin_m=tol.decision_margin_m)
        off, mae = off_share(ls.sonar[rows], S)
        ex = fl["share"] - flip_floor
        ex_off = off - off_floor
        return {"model": fx_mod.format_spec(effects), "sonar_mean_abs_m": mae,
                "decision_flip_share": fl["share"], "pose_noise_flip_share": flip_floor,
                "excess_flip_share": ex, "tolerance_flip_share": tol.decision_flip_share,
                "share_off": off, "pose_noise_share_off": off_floor, "excess_share_off": ex_off,
                "tolerance_share_off": tol.reading_error_share, "off_by_m": tol.reading_error_m,
                "material": bool(ex > tol.decision_flip_share or ex_off > tol.reading_error_share),
                "terms": {"excess_flip_share": tol.decision_flip_share, "excess_share_off": tol.reading_error_share},
                "flips": fl}

    def motion_left(effects, prediction=None) -> dict:
        """What a motion model leaves: 1 s prediction error beyond the pose noise."""
        r = replay.motion_residual(ls, fx_mod.pack(effects))
        ex = [math.sqrt(max(_trimmed_ms(r[:, c]) - 2.0 * motion_noise[c] ** 2, 0.0)) for c in range(3)]
        material = max(ex[0], ex[1]) > tol.motion_xy_m or ex[2] > tol.motion_heading_rad
        return {"model": fx_mod.format_spec(effects), "excess_rms_along_m": ex[0], "excess_rms_lateral_m": ex[1],
                "excess_rms_heading_rad": ex[2], "tolerance_m": tol.motion_xy_m,
                "tolerance_rad": tol.motion_heading_rad, "material": bool(material),
                "terms": {"excess_rms_along_m": tol.motion_xy_m, "excess_rms_lateral_m": tol.motion_xy_m,
                          "excess_rms_heading_rad": tol.motion_heading_rad}}

    # behaviour of every logged case re-run in the nominal simulator
    beh_all = replay.behaviour(ls, fx0, seed=seed, fitness=fitness)
    surv_gap0 = _survival_gap(beh_all)
    beh_material = surv_gap0 > tol.survival_s

    # the held-out split, then each part's gap and its explanation
    weight = _weight(sev0, sfloor) + _weight(mev0, mfloor)
    if ls.tracker is not None:
        weight = weight + _weight(oev0, ofloor)
    train, held, split_by = split_runs(ls, weight)
    sensing_names = [n for n, c in fit.CANDIDATES.items() if c.part == "sensing"]

    def part(name, ev0, floor_, data, names, left):
        pg = fit.detect(fit.PartGap(name, ev0, floor_, list(train), list(held)),
                        None if left is None else left(()))
        if pg.has_gap:
            return fit.explain_part(pg, data, names, rng=rng, progress=step, tol=tol, residual=left)
        if pg.significant and beh_material and left is not None:
            # clear but flips nothing: material only if it is what changes the behaviour
            pg.has_gap = True
            pg = fit.explain_part(pg, data, names, rng=rng, progress=step, tol=tol, residual=left)
            ok = pg.status in ("identified", "ambiguous")
            if ok:
                b, _ = closure.predicted_behaviour(ls, fx_mod.pack(pg.explanation.effects), range(ls.n_logs),
                                                   seed, fitness)
                ok = _survival_gap(b) <= 0.5 * surv_gap0
            pg.material = {**pg.material, "behaviour_survival_gap_s": surv_gap0, "material": ok,
                           "why": "changes the behaviour" if ok else "flips no decisions and does not "
                           "explain the behavioural gap"}
            if not ok:
                pg.has_gap, pg.status, pg.explanation, pg.tied, pg.residual = False, "none", None, [], None
        return pg

    mpg = part("motion", mev0, mfloor, mdata, motion_names, motion_left)
    opg, per_run = None, None
    if ls.tracker is not None:
        opg = fit.detect(fit.PartGap("odometry", oev0, ofloor, list(train), list(held)))
        around = (0.0, 0.0)
        if opg.significant:
            opg = fit.explain_part(opg, odata, ["odometry"], rng=rng, progress=step, tol=tol)
            around = tuple(opg.fits[0].values["odometry"].values())
            if opg.status not in ("identified", "ambiguous"):
                # odometry errors matter for poses, not for the controller: reported, never unexplained
                opg.status = "nuisance"
        # scale errors per run (they differ from run to run on a real base): always reported
        per_run = fit.fit_odometry_per_run(odata, around=around)
        ev = per_run.pop("ev")
        per_run["excess_nats_per_item_left"] = float((ev[0].sum() - ev[1].sum() - ofloor.sum())
                                                      / max(ev[3].sum(), 1.0))
    spg = part("sensing", sev0, sfloor, sdata, sensing_names, sensing_left)
    parts = [p for p in (spg, mpg, opg) if p is not None]

    # verdict: odometry misfits are nuisances, never a gap of their own
    gapped = [p for p in parts if p.has_gap and p.status != "nuisance"]
    effects, named, tied, experiments = [], [], [], []
    for p in gapped:
        if p.explanation is not None and p.status != "unexplained":
            effects.extend(p.explanation.effects)
            for e in p.explanation.effects:
                named.append({"name": e.name, "part": p.part, "spec": e.spec(), "values": p.explanation.values[e.name],
                              "uncertainty": p.explanation.uncertainty[e.name]})
        for t in p.tied:
            tied.append(t.names[0])
            experiments.append(fit.separation(p.explanation.names[0], t.names[0]))
    statuses = {p.status for p in gapped}
    if not gapped or not statuses - {"none"}:
        verdict = "none"
    elif "unexplained" in statuses:
        verdict = "unexplained"
    elif "ambiguous" in statuses:
        verdict = "ambiguous"
    else:
        verdict = "identified"
    notes = []
    if ls.tracker is None and verdict == "identified":
        # without a tracker, odometry drift shows in the motion part as a turn gain or a
        # speed scale; it would also make the sonar disagree at the (drifting) odometry
        # poses, so a clean sensing part rules it out
        confound = {"turn_gain": "odometry", "speed": "odometry"}
        for e in list(effects):
            if e.name in confound and not spg.has_gap:
                notes.append(f"{e.name} rather than odometry drift: the sonar agrees at the odometry poses, "
                             "so the odometry follows the true motion")
            elif e.name in confound:
                verdict = "ambiguous"
                tied.append(confound[e.name])
                experiments.append(fit.separation(e.name, confound[e.name]))
    if beh_material and verdict == "none":
        notes.append(f"the re-run cases survive {surv_gap0:.1f} s apart from the logs on average, but no part "
                     "shows a material gap that explains it")
    after_effects = tuple(effects) if verdict != "unexplained" else tuple(
        e for p in gapped if p.explanation is not None for e in p.explanation.effects)
    step(1)

    # how far: every level, before and after, on the held-out runs
    clo, extra = closure.closure(ls, held, after_effects, rows, fitness=fitness, seed=seed)
    # one ranking across parts: how much of the held-out behavioural gap each effect explains
    v = ls.robot.speed_mps
    g0 = closure.behaviour_gap_m(extra["beh_before"], v)
    for e, entry in zip(effects, named):
        b, _ = closure.predicted_behaviour(ls, fx_mod.pack((e,)), held, seed, fitness)
        ge = closure.behaviour_gap_m(b, v)
        entry["behaviour_gap_explained_heldout"] = None if g0 <= 1e-12 else float(1.0 - ge / g0)
        entry["behaviour_gap_heldout_m"] = {"nominal": g0, "with_effect": ge}
    named.sort(key=lambda x: -(x.get("behaviour_gap_explained_heldout") or 0.0))
    for r, entry in enumerate(named):
        entry["rank"] = r + 1
    step(1)

    # where: the nominal breakdowns over every step
    rays = replay.kernel.ray_table(ls.bearings, ls.rp, fx0)
    rng_m = np.empty_like(S_all)
    inc = np.empty_like(S_all)
    replay.axis_geometry(ls.world.arrays, ls.poses, rays, ls.rp, rng_m, inc)
    where = {
        "sensing": replay.sensing_breakdown(ls, S_all, geometry=(rng_m, inc)),
        "decision": {"steps": int(len(dres)), "mismatches": int(np.count_nonzero(dres)),
                     "mean_abs_rps": float(np.abs(dres).mean()),
                     "note": "exactly zero unless the logged commands were not computed from the logged "
                             "readings at the logged time"},
        "actuation": {"rms_along_m": _rms(mres0[:, 0]), "rms_lateral_m": _rms(mres0[:, 1]),
                      "rms_heading_rad": _rms(mres0[:, 2]), "lag_steps": replay.lag_steps(ls),
                      "control_period_s": ls.robot.control_period_s},
        "behaviour": {**clo["behaviour"]["before"], "all_logs_survival_gap_s": surv_gap0,
                      "material": bool(beh_material), "tolerance_s": tol.survival_s},
        "timing": replay.step_timing(ls),
    }
    if ls.tracker is not None:
        ores = replay.odometry_residual(ls)
        drift = [float(np.hypot(*(ls.odometry[b - 1, :2] - ls.tracker[b - 1, :2]))) for b in ls.starts[1:]]
        where["odometry"] = {"rms_along_m": _rms(ores[:, 0]), "rms_heading_rad": _rms(ores[:, 2]),
                             "end_drift_m_mean": float(np.mean(drift)), "per_run_fit": per_run}
    pose_cost = _pose_source_cost(ls, rows, S_nom)
    residual = {p.part: (p.residual if p.residual is not None else p.material) for p in parts}
    if opg is not None:
        residual["odometry"] = {"per_run_fit": per_run, "material": False,
                                "note": "odometry errors move the logged poses, not the controller"}
    doc = {
        "verdict": verdict,
        "effects": named,
        "ambiguous_with": sorted(set(tied)),
        "separating_experiment": experiments,
        "spec": fx_mod.format_spec(after_effects),
        "parts": {p.part: p.to_json() for p in parts},
        "baseline_mismatch": {
            "material": any(bool(r and r.get("material")) for r in residual.values()),
            "per_part": residual,
            "note": "what remains after the best explanation of each part (the nominal simulator where no "
                    "part shows a gap); small and decision-irrelevant is no gap"},
        "structure": replay.structure(ls, S_all, rng_m, inc, ring_period, schedule),
        "tolerances": tol.to_json(),
        "where": where,
        "closure": clo,
        "logs": {"n": ls.n_logs, "steps": int(len(ls.steps)), "names": ls.names,
                 "train": [ls.names[j] for j in train], "heldout": [ls.names[j] for j in held],
                 "split_by": split_by, "skipped": ls.skipped,
                 "truncated": [lg.path.name for lg in ls.logs if not lg.complete]},
        "environment": {"name": ls.world.name, "sha256": ls.world.sha256},
        "pose_source": ls.pose_source,
        "pose_source_cost": pose_cost,
        "noise_floor": {"sensing_floor_tail_share": floor.tail_mass, "motion_sigma": mdata.sig.tolist(),
                        "tracker_sigma_est": [sig_xy, sig_th], "decision_flip_share": flip_floor},
        "notes": notes,
        "warnings": list(ls.warnings),
        "elapsed_s": round(time.perf_counter() - t0, 2),
    }
    # the fallback when the library leaves a part unexplained (docs/learned.md)
    doc["learned"] = learn.fallback(ls, parts, train, held, rows, after_effects, clo, out=learned_out,
                                    fitness=fitness, seed=seed, pose_sigma=(sig_xy, sig_th)) \
        if learned else {"used": False, "why": "off (--no-learned)", "file": None}
    doc["model_used"] = "learned" if doc["learned"]["used"] and doc["learned"].get("adopted", True) else "library"
    bar.close()
    d = Diagnosis(doc, ls, train, held, after_effects, S_all, extra.get("sonar_after"), (rng_m, inc),
                  extra.get("beh_before"), extra.get("beh_after"), mres0, extra.get("motion_after"), extra)
    return d


def _predict_at(ls, fx, rows, poses):
    f = fx.copy()
    rays = replay.kernel.ray_table(ls.bearings, ls.rp, f)
    out = np.empty((len(rows), len(ls.bearings)))
    replay.sense_at_poses(ls.world.arrays, np.ascontiguousarray(poses), np.ascontiguousarray(ls.steps[rows]),
                          rays, ls.rp, f, out)
    return out


def _pose_source_cost(ls, rows, S_nom) -> dict:
    if ls.tracker is None:
        return {"source": "odometry",
                "note": "no tracker: poses come from odometry, so odometry drift cannot be told apart from "
                        "turn-rate gain or speed scale, and sensing residuals include the drift of the pose"}
    S_odo = _predict_at(ls, fx_mod.pack(()), rows, ls.odometry[rows])
    L = ls.sonar[rows]
    maxr = ls.robot.sonar_limit_m

    def mae(S):
        both = (L >= maxr - 1e-6) & (S >= maxr - 1e-6)
        return float(np.abs(np.where(both, 0.0, L - S)).mean())
    return {"source": "tracker", "sensing_mean_abs_m_at_tracker": mae(S_nom),
            "sensing_mean_abs_m_at_odometry": mae(S_odo),
            "note": "what using odometry instead of the tracker would add to the sonar residual"}


def _rms(x) -> float:
    x = x[np.isfinite(x)]
    return float(np.sqrt((x ** 2).mean())) if len(x) else 0.0
