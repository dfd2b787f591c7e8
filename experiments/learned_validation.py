"""Validation of the learned effect (docs/learned.md).

Out-of-library pseudo-realities from both generators of the diagnosis's blind
validation - the foreign generator (cross-talk, a dead sonar, side-lobe echoes,
angle-dependent absorption) and gprobot's own simulator (cross-talk, and
whichever out-of-library effects its library holds) - plus a few library cases.
Each case is recorded, diagnosed from the logs alone (``diagnose(...,
learned_out=...)``: the diagnosis fits the learned effect when a part stays
*unexplained*), and scored against the sealed truth:

* held-out closure at every level (sonar, motion, survival, fitness, path, rank
  correlation) for the learned effect next to the best library fit;
* prediction quality in seed 000's terms: held-out R^2 of the next pose's
  displacement (world x, y; heading) over one window, and of the readings;
* library cases: the learned effect is never used where the library effect is
  identified;
* transfer: controllers evolved with the learned effect against controllers
  evolved nominally, both tested in the pseudo-reality (the paper's 8 of 10).

    python experiments/learned_validation.py                # the full run (docs/learned.md)
    python experiments/learned_validation.py --quick        # CI smoke: *_quick files

Cases and transfer runs are gprobot.runner tasks (``--workers``/``--scheduler``,
cached one file each under ``--cache``, so a stopped run resumes).  Results:
``OUT/learned_validation[_quick].json`` (default docs/learned/).
"""
from __future__ import annotations

import argparse
import base64
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gprobot.gap import closure, diagnosis, learn, recorder, replay, truth  # noqa: E402  (the scorer may read the truth)
from gprobot.sim import effects as fx  # noqa: E402

from gap_blind_validation import PROGS  # noqa: E402  (the blind validation's four controllers)

FOREIGN_OUTSIDE = ("crosstalk:p=0.25", "crosstalk:p=0.4",
                   "dead_sonar:index=16,stuck_m=0.6", "dead_sonar:index=8,stuck_m=0",
                   "side_lobe:angle_deg=30,range_m=1.0,p=0.5", "side_lobe:angle_deg=25,range_m=1.5,p=1",
                   "absorption:range_m=2.5,exponent=2", "absorption:range_m=3.5,exponent=4")
GPROBOT_OUTSIDE = ("crosstalk:p=0.25", "crosstalk:p=0.4")
#: gprobot's own out-of-library effects beyond cross-talk, used with their defaults where the library has them
GPROBOT_EXTRA = ("dead_sonar", "side_lobe", "absorption")
LIBRARY = (("gprobot", "specular:critical_deg=30"), ("gprobot", "turn_gain:gain=0.8"),
           ("foreign", "latency:latency_s=0.6"))


def cases(quick: bool) -> list[dict]:
    if quick:
        return [{"generator": "foreign", "kind": "outside", "spec": "dead_sonar:index=16,stuck_m=0.6"},
                {"generator": "gprobot", "kind": "outside", "spec": "crosstalk:p=0.4"},
                {"generator": "gprobot", "kind": "library", "spec": "specular:critical_deg=30"}]
    out = [{"generator": "foreign", "kind": "outside", "spec": s} for s in FOREIGN_OUTSIDE]
    out += [{"generator": "gprobot", "kind": "outside", "spec": s} for s in GPROBOT_OUTSIDE]
    out += [{"generator": "gprobot", "kind": "outside", "spec": n} for n in GPROBOT_EXTRA
            if n in fx.EFFECTS and not fx.EFFECTS[n].in_library]
    out += [{"generator": g, "kind": "library", "spec": s} for g, s in LIBRARY]
    return out


def _generate(case: dict, logs: Path, sealed: Path, runs: int, T: float, seed: int,
              noise_seed: int | None = None) -> None:
    extra = {"kind": case["kind"]}
    if case["generator"] == "gprobot":
        recorder.record(PROGS, fx.parse_spec(case["spec"]), runs, logs, seed=seed, time_limit_s=T,
                        truth_path=sealed, truth_extra=extra, noise_seed=noise_seed)
    else:
        from gprobot.foreign import generate
        generate(PROGS, case["spec"], runs, logs, seed=seed, time_limit_s=T, truth_path=sealed, truth_extra=extra,
                 noise_seed=noise_seed)


#: the reality replicate's noise seed is the case's seed plus this (choice: any other value)
REPLICATE_NOISE_OFFSET = 7919


def reality_floor(logs: Path, replicate: Path, heldout: list, reality: dict) -> dict:
    """How far two realisations of one pseudo-reality already differ on the held-out runs
    (same controllers and start poses, every random draw redrawn): the behavioural gap that
    even a perfect stochastic model shows against one realisation, in the closure's terms.
    Survival and fitness are closure.reality_spread of the first two of ``reality``
    (:func:`realisations`: the logged one and the replicate); the path is compared here."""
    la, lb = replay.load_logs([logs]), replay.load_logs([replicate])
    path = []
    for a, b in zip((la.names.index(n) for n in heldout), (lb.names.index(n) for n in heldout)):
        pa = la.poses[la.starts[a]:la.starts[a + 1]]
        pb = lb.poses[lb.starts[b]:lb.starts[b + 1]]
        n = min(len(pa), len(pb))
        path.append(float(np.hypot(pa[:n, 0] - pb[:n, 0], pa[:n, 1] - pb[:n, 1]).mean()))
    return {"survival_gap_s": closure.reality_spread(np.asarray(reality["survival_s"][:2])),
            "fitness_gap": closure.reality_spread(np.asarray(reality["raw_fitness"][:2])),
            "path_distance_m": float(np.mean(path))}


#: realisations of each case's pseudo-reality for the expected gap (the logged one and R - 1
#: redrawn; choice: 5, as the model's draws, closure.BEHAVIOUR_SEEDS)
REALISATIONS = 5


def realisations(paths: list, heldout: list) -> dict:
    """Survival (s) and raw fitness of the held-out runs in each realisation of the reality:
    (R, held-out runs) arrays, row 0 the logged realisation."""
    f0 = fx.pack(())
    surv, raw = [], []
    for p in paths:
        ls = replay.load_logs([p])
        b = replay.behaviour(ls, f0, [ls.names.index(n) for n in heldout])
        surv.append(b.log_survival_s.tolist())
        raw.append(b.log_raw.tolist())
    return {"survival_s": surv, "raw_fitness": raw}


def model_draws(logs: Path, heldout: list, doc: dict, learned_file: Path | None, seed: int,
                draws: int = closure.BEHAVIOUR_SEEDS) -> dict:
    """Each simulator's draws of the held-out runs, as the diagnosis predicts them (nominal:
    one deterministic re-run; the library's correction and the learned effect: the mean over
    ``draws`` draws where they draw, the diagnosis's closure.BEHAVIOUR_SEEDS by default):
    (draws, held-out runs) arrays."""
    ls = replay.load_logs([logs])
    js = [ls.names.index(n) for n in heldout]
    sims = {"nominal": (replay.behaviour(ls, fx.pack(()), js, seed=seed),),
            "library": closure.predicted_behaviour(ls, fx.pack(fx.parse_spec(doc["closure"]["effects"] or "none")),
                                                   js, seed, draws=draws)[1]}
    lrn = doc.get("learned") or {}
    if learned_file is not None and lrn.get("used"):
        used = tuple(fx.parse_spec(lrn.get("base") or "none")) + (fx.Learned(file=str(learned_file)),)
        sims["learned"] = learn.mean_behaviour(ls, fx.pack(used), js, seed, draws=draws)[1]
    return {k: {"survival_s": [b.sim_survival_s.tolist() for b in bs], "raw_fitness": [b.sim_raw.tolist() for b in bs]}
            for k, bs in sims.items()}


def case_task(t: dict) -> dict:
    """Record, diagnose (with the learned fallback) and score one case; the learned file
    travels back inside the result (base64), so workers need no shared file system."""
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        logs, sealed = tmp / "logs", tmp / "logs.truth.json"
        _generate(t, logs, sealed, t["runs"], t["time_limit_s"], t["seed"])
        t0 = time.perf_counter()
        d = diagnosis.diagnose([logs], seed=t["seed"], learned_out=tmp / "learned.npz")
        dt = time.perf_counter() - t0
        tr = truth.unseal(sealed)
        doc = d.doc
        rep = tmp / "replicate"
        _generate(t, rep, tmp / "replicate.truth.json", t["runs"], t["time_limit_s"], t["seed"],
                  noise_seed=t["seed"] + REPLICATE_NOISE_OFFSET)
        reps = [logs, rep]
        for k in range(2, t.get("realisations", REALISATIONS)):
            reps.append(tmp / f"replicate{k}")
            _generate(t, reps[-1], tmp / f"replicate{k}.truth.json", t["runs"], t["time_limit_s"], t["seed"],
                      noise_seed=t["seed"] + k * REPLICATE_NOISE_OFFSET)
        held = doc["closure"]["heldout_logs"]
        reality = realisations(reps, held)
        floor = reality_floor(logs, rep, held, reality)
        lrn = doc.get("learned") or {"used": False}
        expected = {"reality": reality, "draws": t.get("model_draws", closure.BEHAVIOUR_SEEDS),
                    "models": model_draws(logs, held, doc, Path(lrn["file"]) if lrn.get("file") else None, t["seed"],
                                          t.get("model_draws", closure.BEHAVIOUR_SEEDS))}
        blob = None
        if lrn.get("used") and lrn.get("file"):
            blob = base64.b64encode(Path(lrn["file"]).read_bytes()).decode()
            lrn = {k: v for k, v in lrn.items() if k not in ("file", "spec")}
    r = {"generator": t["generator"], "kind": t["kind"], "spec": t["spec"], "truth_effects": tr.get("effects"),
         "verdict": doc["verdict"], "model_used": doc.get("model_used"),
         "named": [e["name"] for e in doc["effects"]], "library_spec": doc["spec"],
         "parts": {k: v["status"] for k, v in doc["parts"].items()},
         "library_closure": doc["closure"]["levels"], "learned": lrn, "learned_npz_b64": blob,
         "diagnosis_s": dt, "steps": doc["logs"]["steps"], "reality_floor": floor, "expected": expected}
    return json.loads(json.dumps(r, default=float))


# --- transfer -----------------------------------------------------------------------
TEST_POSE_SEED = 12345
TEST_NOISE_SEED = 777


def _reality_survivals(generator: str, spec: str, program: str, n: int, T: float) -> list:
    """Survival (s) of ``program`` over n fixed test starts in the pseudo-reality itself."""
    if generator == "foreign":
        from gprobot.foreign import effects as FE
        from gprobot.foreign import generator as G
        from gprobot.foreign.environment import load_environment
        from gprobot.interpreter import Program
        env = load_environment("corridor")
        prog = Program.parse(program)
        steps = int(round(T / 0.1))
        out = []
        for r in range(n):
            pose = G.start_pose(env, TEST_POSE_SEED, r)
            res = G.simulate(prog, env, pose, FE.parse_spec(spec), steps, G._run_key(TEST_NOISE_SEED, 0, r))
            out.append(round(float(res["t_end"]), 1))
        return out
    from gprobot.config import RobotConfig
    from gprobot.sim.simulator import Simulator
    from gprobot.sim.world import load_world
    from gprobot.tree import Population
    world = load_world("corridor")
    robot = RobotConfig(time_limit_s=T)
    tests = recorder.start_poses(world, n, TEST_POSE_SEED, robot.radius_m)
    sim = Simulator(world, cases=tests, robot=robot, effects=spec, seed=TEST_NOISE_SEED)
    return sim.evaluate_cases(Population.from_sexprs([program])).survival_s[0].round(1).tolist()


def transfer_task(t: dict) -> dict:
    """Evolve one GP run in the nominal or the corrected simulator; test its best in the reality."""
    from gprobot.config import GPConfig, RobotConfig
    from gprobot.evolve import run
    from gprobot.sim.simulator import Simulator
    with tempfile.TemporaryDirectory() as tmp:
        spec = "none"
        if t["label"] == "corrected":
            f = Path(tmp) / "learned.npz"
            f.write_bytes(base64.b64decode(t["learned_npz_b64"]))
            spec = ";".join(s for s in (t["base"], f"learned:file={f}") if s and s != "none")
        robot = RobotConfig(time_limit_s=t["time_limit_s"])
        sim = Simulator("corridor", cases=3, robot=robot, effects=spec, seed=int(t["seed"]))
        res = run(GPConfig(population=t["population"], generations=t["generations"]), sim, seed=int(t["seed"]))
        surv = _reality_survivals(t["generator"], t["spec"], res.best_program, t["test_runs"], t["time_limit_s"])
    T = t["time_limit_s"]
    return {"label": t["label"], "seed": t["seed"], "case": t["case"], "best": res.best_program,
            "test_survival_s": surv, "survived": int(sum(s >= T - 0.05 for s in surv))}


#: the behaviour levels of the expected gap: survival (s) and raw fitness
EXPECTED_LEVELS = (("survival_gap_s", "survival_s"), ("fitness_gap", "raw_fitness"))


def expected_case(r: dict, adopted: bool) -> dict | None:
    """One case's single-realisation and expected gaps (closure.single_gap, expected_gap) for
    the nominal simulator, the library's correction, the learned effect and the adopted
    correction (learned where the diagnosis adopted it, else the library's), with the
    reality's own spread (closure.reality_spread) and the expected gap's floor."""
    e = r.get("expected")
    if not e:
        return None
    models = dict(e["models"])
    models["corrected"] = models["learned"] if adopted and "learned" in models else models["library"]
    out = {"realisations": len(e["reality"]["survival_s"])}
    for level, key in EXPECTED_LEVELS:
        real = np.asarray(e["reality"][key])
        spread = closure.reality_spread(real)
        row = {"reality_spread": spread,
               "expected_floor": closure.expected_floor(spread, len(real), e.get("draws", closure.BEHAVIOUR_SEEDS))}
        for name, m in models.items():
            d = np.asarray(m[key])
            row[name] = {"single": closure.single_gap(d, real), "expected": closure.expected_gap(d, real)}
        out[level] = row
    return out


def pooled_expected(rows: list[dict]) -> dict:
    """Sums over the cases of the single and expected gaps, nominal and corrected, their
    closure, the share of the single gap that is the reality's own spread, and issue 9's
    "% of what can be closed" for both measures."""
    out = {}
    for level, _ in EXPECTED_LEVELS:
        rs = [c[level] for c in rows]
        sm = {w: {m: float(sum(c[w][m] for c in rs)) for m in ("single", "expected")} for w in ("nominal", "corrected")}
        spread = float(sum(c["reality_spread"] for c in rs))
        floor = float(sum(c["expected_floor"] for c in rs))
        nom, cor = sm["nominal"], sm["corrected"]
        out[level] = {"sums": sm, "reality_spread_sum": spread, "expected_floor_sum": floor,
                      "single_closed": closure._reduction(nom["single"], cor["single"]),
                      "expected_closed": closure._reduction(nom["expected"], cor["expected"]),
                      "spread_share_of_single_gap": None if nom["single"] <= 1e-12 else spread / nom["single"],
                      "single_closed_of_closable": closure.closable_closed(nom["single"], cor["single"], spread),
                      "expected_closed_of_closable": closure.closable_closed(nom["expected"], cor["expected"], floor)}
    return out


def score(results: list[dict], transfers: list[dict]) -> dict:
    def red(lv, key):
        v = lv.get(key) or {}
        return v.get("reduction")
    out = {"cases": []}
    for i, r in enumerate(results):
        lrn = r["learned"]
        row = {"case": i, "generator": r["generator"], "kind": r["kind"], "spec": r["spec"], "verdict": r["verdict"],
               "named": r["named"], "learned_fitted": bool(lrn.get("used")),
               # adopted: the diagnosis made it the correction (it helped the training runs' behaviour)
               "learned_used": bool(lrn.get("used") and lrn.get("adopted", True)),
               "reality_floor": r.get("reality_floor")}
        lib = r["library_closure"]
        row["library"] = {k: red(lib, k) for k in ("survival_gap_s", "fitness_gap", "sonar_mean_abs_m",
                                                   "path_distance_m")}
        row["library"]["rank_correlation"] = (lib.get("rank_correlation") or {}).get("after")
        row["before"] = {k: (lib.get(k) or {}).get("before") for k in ("survival_gap_s", "fitness_gap",
                                                                       "sonar_mean_abs_m", "path_distance_m",
                                                                       "rank_correlation")}
        if lrn.get("used"):
            row["readings"] = (lrn.get("fit") or {}).get("readings")
            lv = lrn["closure_heldout"]
            row["learned"] = {k: red(lv, k) for k in ("survival_gap_s", "fitness_gap", "sonar_mean_abs_m",
                                                      "sonar_share_off_5cm", "path_distance_m",
                                                      "motion_rms_along_m", "motion_rms_lateral_m",
                                                      "motion_rms_heading_rad")}
            row["learned"]["rank_correlation"] = (lv.get("rank_correlation") or {}).get("after")
            row["after_learned"] = {k: (lv.get(k) or {}).get("after") for k in ("survival_gap_s", "fitness_gap",
                                                                                "sonar_mean_abs_m")}
            row["prediction"] = lrn["prediction_heldout"]
            draws = (lrn.get("behaviour_heldout") or {}).get("after_mean_over_draws") or {}
            row["learned_draw_spread_survival_s"] = draws.get("draw_spread_survival_s")
            row["base"] = lrn.get("base")
        row["expected"] = expected_case(r, row["learned_used"])
        out["cases"].append(row)
    outside = [c for c in out["cases"] if c["kind"] == "outside"]
    used = [c for c in outside if c["learned_fitted"]]
    out["outside_n"] = len(outside)
    out["outside_learned_fitted"] = len(used)
    out["outside_learned_used"] = sum(c["learned_used"] for c in used)

    def before(c, key):
        """The nominal simulator's value (the diagnosis's closure before any effect)."""
        return (results[c["case"]]["library_closure"].get(key) or {}).get("before") or 0.0

    def after(c, key):
        """The corrected simulator's value: the learned one where the diagnosis adopted it,
        else the library's (what a user would evolve in)."""
        r = results[c["case"]]
        lv = r["learned"]["closure_heldout"] if c["learned_used"] else r["library_closure"]
        return (lv.get(key) or {}).get("after") or 0.0

    def pooled(key):
        b = sum(before(c, key) for c in used)
        a = sum(after(c, key) for c in used)
        return None if b <= 1e-12 else 1.0 - a / b
    out["pooled_gap_closed_learned"] = {k: pooled(k) for k in ("survival_gap_s", "fitness_gap", "sonar_mean_abs_m")}

    def pooled_reducible(key):
        """Closure of the part of the gap a model can close: (before - after) / (before - floor),
        the floor being the gap between two realisations of the reality (:func:`reality_floor`)."""
        b = sum(before(c, key) for c in used)
        a = sum(after(c, key) for c in used)
        f = sum((results[c["case"]].get("reality_floor") or {}).get(key, 0.0) for c in used)
        return {"before_sum": b, "after_sum": a, "floor_sum": f,
                "reducible_closed": None if b - f <= 1e-12 else (b - a) / (b - f)}
    out["pooled_reducible_gap_closed_learned"] = {k: pooled_reducible(k) for k in ("survival_gap_s", "fitness_gap")}
    # the expected gap (many realisations of the reality) beside the single-realisation one
    with_e = [c["expected"] for c in used if c.get("expected")]
    out["pooled_expected_learned"] = pooled_expected(with_e) if with_e else None
    material = [c for c in used if (c["before"]["survival_gap_s"] or 0.0) > 1.0]
    out["cases_with_survival_gap_over_1s"] = len(material)

    def reduction(c, key):
        b = before(c, key)
        return None if b <= 1e-12 else 1.0 - after(c, key) / b
    out["median_closed_material"] = {k: (None if not material else float(np.median(
        [v for c in material if (v := reduction(c, k)) is not None]))) for k in ("survival_gap_s", "fitness_gap")}
    lib = [c for c in out["cases"] if c["kind"] == "library"]
    out["library_cases"] = [{"spec": c["spec"], "verdict": c["verdict"], "named": c["named"],
                             "learned_used": c["learned_used"]} for c in lib]
    out["learned_over_identified_library"] = sum(1 for c in lib if c["learned_used"] and c["verdict"] == "identified")
    r2 = {}
    for who in ("nominal", "library", "learned"):
        for k in ("r2_next_world_dx", "r2_next_world_dy", "r2_next_pose_heading", "r2_next_pose_x_along",
                  "r2_next_pose_y_lateral", "r2_readings"):
            vals = [c["prediction"][who][k] for c in used if c["prediction"][who].get(k) is not None]
            r2[f"{who}.{k}"] = None if not vals else float(np.median(vals))
    out["r2_median_heldout"] = r2
    if transfers:
        from scipy import stats
        tr = {}
        for tt in transfers:
            tr.setdefault(tt["case"], {}).setdefault(tt["label"], []).append(tt)
        rows = []
        for ci, lab in sorted(tr.items()):
            nom, cor = lab.get("nominal", []), lab.get("corrected", [])
            sn = [s for x in nom for s in x["test_survival_s"]]
            sc = [s for x in cor for s in x["test_survival_s"]]
            p = None
            if sn and sc and (np.ptp(sn + sc) > 0):
                p = float(stats.mannwhitneyu(sc, sn, alternative="greater").pvalue)
            rows.append({"case": ci, "spec": results[ci]["spec"], "generator": results[ci]["generator"],
                         "nominal_survived": [x["survived"] for x in nom],
                         "corrected_survived": [x["survived"] for x in cor],
                         "nominal_mean_survival_s": float(np.mean(sn)) if sn else None,
                         "corrected_mean_survival_s": float(np.mean(sc)) if sc else None,
                         "mann_whitney_p_corrected_greater": p})
        out["transfer"] = rows
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="CI smoke: 3 cases, short runs (*_quick files)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time-limit", type=float, default=None, help="seconds per logged run (default 120; quick 40)")
    ap.add_argument("--runs", "--log-runs", type=int, default=2,
                    help="runs per controller and case (4 controllers; more runs, more held-out logs)")
    ap.add_argument("--realisations", type=int, default=REALISATIONS,
                    help="realisations of each pseudo-reality for the expected gap, the logged one included "
                         f"(default {REALISATIONS}; at least 2)")
    ap.add_argument("--model-draws", type=int, default=None,
                    help="draws of each stochastic simulator for the expected gap (default the diagnosis's "
                         f"{closure.BEHAVIOUR_SEEDS}; the single-realisation gap is then of these draws' mean)")
    ap.add_argument("--population", type=int, default=None, help="transfer GP population (default 30; quick 10)")
    ap.add_argument("--generations", type=int, default=None, help="transfer GP generations (default 8; quick 2)")
    ap.add_argument("--transfer-seeds", type=int, default=None, help="GP runs per simulator (default 2; quick 1)")
    ap.add_argument("--no-transfer", action="store_true", help="skip the evolve-and-transfer test")
    ap.add_argument("--out", default=str(ROOT / "docs" / "learned"))
    ap.add_argument("--workers", type=int, default=None, help="local Dask workers (default: one per core; 1: inline)")
    ap.add_argument("--scheduler", default=None, metavar="ADDRESS", help="an existing Dask cluster (docs/cluster.md)")
    ap.add_argument("--cache", default=None, metavar="DIR",
                    help="one file per finished task (default runs/learned_validation[_quick]_cache)")
    a = ap.parse_args(argv)
    if a.workers is not None and a.workers < 1:
        ap.error(f"--workers must be at least 1, got {a.workers}")
    if a.realisations < 2:
        ap.error(f"--realisations must be at least 2, got {a.realisations}")
    if a.model_draws is not None and a.model_draws < 1:
        ap.error(f"--model-draws must be at least 1, got {a.model_draws}")
    from gprobot import runner
    q = a.quick
    T = a.time_limit or (40.0 if q else 120.0)
    suffix = "_quick" if q else ""
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cache = Path(a.cache) if a.cache else ROOT / "runs" / f"learned_validation{suffix}_cache"
    scheduler = a.scheduler or (runner.INLINE if a.workers == 1 else None)
    t0 = time.perf_counter()
    cs = cases(q)
    tasks = [{**c, "case": i, "seed": a.seed * 1000 + i, "runs": a.runs, "time_limit_s": T,
              "realisations": a.realisations, **({"model_draws": a.model_draws} if a.model_draws else {})}
             for i, c in enumerate(cs)]
    results = runner.run_tasks(case_task, tasks, cache=cache / "cases", desc="learned validation cases", unit="case",
                               scheduler=scheduler, workers=a.workers, threads=1)
    transfers = []
    if not a.no_transfer:
        pop, gens = a.population or (10 if q else 30), a.generations or (2 if q else 8)
        seeds = range(a.seed + 1, a.seed + 1 + (a.transfer_seeds or (1 if q else 2)))
        ttasks = []
        for i, r in enumerate(results):
            if r["kind"] != "outside" or not r["learned"].get("used") or not r["learned"].get("adopted", True) \
                    or not r["learned_npz_b64"]:
                continue
            for label in ("nominal", "corrected"):
                for s in seeds:
                    ttasks.append({"case": i, "label": label, "seed": int(s), "generator": r["generator"],
                                   "spec": r["spec"], "base": r["learned"].get("base", "none"),
                                   "learned_npz_b64": r["learned_npz_b64"] if label == "corrected" else None,
                                   "population": pop, "generations": gens, "test_runs": 10, "time_limit_s": T})
        transfers = runner.run_tasks(transfer_task, ttasks, cache=cache / "transfer", desc="transfer GP runs",
                                     unit="run", scheduler=scheduler, workers=a.workers, threads=1)
    sc = score(results, transfers)
    sc["settings"] = {"quick": q, "seed": a.seed, "time_limit_s": T, "runs_per_controller": a.runs,
                      "realisations": a.realisations, "model_draws": a.model_draws or closure.BEHAVIOUR_SEEDS,
                      "controllers": PROGS, "transfer": None if a.no_transfer else
                      {"population": a.population or (10 if q else 30), "generations": a.generations or (2 if q else 8),
                       "seeds": a.transfer_seeds or (1 if q else 2), "test_runs": 10}}
    sc["elapsed_s"] = time.perf_counter() - t0
    slim = [{k: v for k, v in r.items() if k != "learned_npz_b64"} for r in results]
    (out / f"learned_validation{suffix}.json").write_text(
        json.dumps({"score": sc, "cases": slim, "transfer_runs": transfers}, indent=1, default=float) + "\n")
    for c in sc["cases"]:
        print(c["generator"], c["kind"], c["spec"], c["verdict"], "learned" if c["learned_used"] else "library",
              json.dumps(c.get("learned", c["library"])))
    for c in sc["cases"]:
        e = c.get("expected")
        if e:
            print(f"  case {c['case']} {c['generator']} {c['spec']}: " + "; ".join(
                f"{lv} single {e[lv]['nominal']['single']:.3g} -> {e[lv]['corrected']['single']:.3g}, "
                f"expected {e[lv]['nominal']['expected']:.3g} -> {e[lv]['corrected']['expected']:.3g} "
                f"(spread {e[lv]['reality_spread']:.3g}, floor {e[lv]['expected_floor']:.3g})"
                for lv, _ in EXPECTED_LEVELS))
    for k in ("outside_n", "outside_learned_used", "pooled_gap_closed_learned", "pooled_reducible_gap_closed_learned",
              "pooled_expected_learned",
              "median_closed_material",
              "learned_over_identified_library", "r2_median_heldout"):
        print(f"{k}: {json.dumps(sc.get(k))}")
    for t in sc.get("transfer", []):
        print("transfer:", t["generator"], t["spec"], "nominal", t["nominal_survived"], "corrected",
              t["corrected_survived"], "p", t["mann_whitney_p_corrected_greater"])
    print(f"elapsed {sc['elapsed_s']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
