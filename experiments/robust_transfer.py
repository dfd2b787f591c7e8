"""Robust transfer: do controllers evolved across simulator configurations survive pseudo-realities?

Issue 15 item 2.  Controller sets (one best-of-run per GP seed):

* ``nominal``: evolved in the nominal simulator;
* ``corrected``: evolved in the simulator the diagnosis corrected (one per pseudo-reality);
* ``robust-grid``: ``--robust`` over a grid of configurations (seed 003's form, 2 or 3 magnitudes
  of 3 effects);
* ``robust-random``: ``--robust`` over random draws from broad ranges (domain randomisation);
* ``robust-diagnosis``: ``--robust`` over draws from the diagnosis' fitted magnitudes and
  uncertainties (one per pseudo-reality).

Pseudo-realities from both generators: gprobot's recorder (``gprobot.gap.recorder.draw_blind``:
the nominal simulator plus hidden effects) and the foreign generator (``gprobot.foreign.draw_case``:
its own physics), of the kinds single, pair and outside (cross-talk / a dead sonar: outside the
diagnosis library, so *unexplained* by design).  For each: record logs with 4 fixed controllers,
diagnose them blind (logs only), evolve, and test every best individual 10 times in the
pseudo-reality (10 jittered start poses that are not training poses, as the paper tested its best
10 times, 8 of 10 surviving).

Champion validation (``--validate N``, ``docs/gp.md``): every GP run of every set, nominal
included, re-evaluates its best so far and its last generation's top 10 on N validation start
poses in its own training simulator (or robust set and rule) and its champion there is the set's
controller; the training best-of-run is tested too, so the two selections compare run by run.

Statistics: per pseudo-reality, robust against nominal, a two-sided Fisher exact test on the
pooled test runs and an exact permutation test on the per-run survival counts (the GP run is the
unit of replication; ``scipy.stats``); across pseudo-realities, a paired sign-flip permutation test
on the per-reality survival shares (the pseudo-reality is the unit).

    python experiments/robust_transfer.py --validate 10 --seeds 8   # the run committed (see docs/robust.md)
    python experiments/robust_transfer.py --validate 10 --seeds 16 --generations 30 --robust-poses per-configuration \
        --pose-control                                    # figures/robust_transfer_g30_pc*
    python experiments/robust_transfer.py --validate 10 --seeds 8 --generations 30 --robust-poses all \
        --pose-control                                    # figures/robust_transfer_g30_all*
    python experiments/robust_transfer.py --validate 10 --seeds 16 --generations 30 --robust-poses all \
        --sets robust-diagnosis --realities g2-outside,f2-outside --only-seeds 101,102,103,106,107,108
    python experiments/robust_transfer.py --merge figures/robust_transfer_g30_all16.json \
        figures/robust_transfer_g30_all16_learned.json      # figures/robust_transfer_g30_all16_learned_merged*
    python experiments/robust_transfer.py --merge figures/robust_transfer_g30_all16.json \
        figures/robust_transfer_g30_all16_learned.json figures/robust_transfer_g30_all16_learned_s104-116.json \
        --stem robust_transfer_g30_all16_learned16_merged  # the 16 seeds (the rest: --only-seeds 104,105,109,...,116)
    python experiments/robust_transfer.py --ceiling figures/robust_transfer_g30.json   # no reality gap
    python experiments/robust_transfer.py                 # the reduced run before champion validation
    python experiments/robust_transfer.py --full          # the issue's size (hours on 2 cores)
    python experiments/robust_transfer.py --quick         # CI smoke: *_quick files

Writes ``OUT/robust_transfer[_quick].json``, ``.png`` and ``_table.md`` (default figures/).
Finished tasks are cached one file each under ``runs/robust_transfer[_quick]/`` (``gprobot.runner``):
a rerun skips them.
"""
from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402  (puts the repository on sys.path)
from gprobot.config import ROBUST_POSES  # noqa: E402

TEST_RUNS = 10          # paper 4.3: the best individual was tested 10 times
PASS = 8                # ... and survived 8 of them
#: the fixed controllers whose logs the diagnosis reads (those of experiments/gap_transfer.py)
PROGS = ["(IFLTE FR FL TL TR)",
         "(IFLTE FM MSD (IFLTE FR FL TL TR) (IFLTE BR EDG TR (IFLTE FR EDG TL RHALT)))",
         "(IFLTE FL EDG TR (IFLTE FR EDG TL RHALT))",
         "(IFLTE BL FL FL TL)"]
BASE_METHODS = ("nominal", "corrected", "robust-grid", "robust-random", "robust-diagnosis")
#: ``--pose-control``: the nominal simulator 4 times, each copy on its own start poses (per-configuration
#: poses, rule q0.25): the robust sets' pose diversity without their configurations' variety
POSE_CONTROL = "nominal-poses"
POSE_CONTROL_N = 4
METHODS = BASE_METHODS        # main() adds POSE_CONTROL with --pose-control
ROBUST = ("robust-grid", "robust-random", "robust-diagnosis")
#: the margin rule checked beside the plain champion (docs/robust.md): switch from the best so far
#: only for a validation gain above this (raw fitness); fixed from seeds 101-108 before 109-116 ran
MARGIN_RAW = 0.05

#: the grids: 2 (3 in --full) magnitudes of the effects that cost the nominal bests most in
#: docs/gap.md's transfer experiment (the reduced run uses the 4 of latency x turn gain)
GRID = {"tiny": "grid:latency:latency_s=0.2|0.7",
        4: "grid:latency:latency_s=0.2|0.7;turn_gain:gain=0.75|1.25",
        2: "grid:latency:latency_s=0.2|0.7;turn_gain:gain=0.75|1.25;specular:critical_deg=20|45,multipath=1",
        3: "grid:latency:latency_s=0.1|0.4|0.8;turn_gain:gain=0.7|1|1.3;specular:critical_deg=15|30|60,multipath=1"}
#: domain randomisation over the blind-validation ranges of the behaviour-changing library effects
RANDOM_BODY = ("latency:latency_s=0..1;turn_gain:gain=0.6..1.4;speed:scale=0.7..1.3;"
               "specular:critical_deg=10..80,multipath=0..1;beam:half_deg=5..40;noise:sigma_m=0..0.05")


def settings(size: str) -> dict:
    if size == "tiny":        # the test suite's smoke run
        return {"population": 8, "generations": 2, "cases": 1, "seeds": 1, "time_limit_s": 10.0, "log_runs": 2,
                "log_s": 10.0, "grid": GRID["tiny"], "random_n": 2, "diag_n": 2, "kinds": ("single",),
                "rule": "q0.25"}
    if size == "quick":
        return {"population": 10, "generations": 2, "cases": 2, "seeds": 2, "time_limit_s": 30.0, "log_runs": 2,
                "log_s": 40.0, "grid": GRID["tiny"], "random_n": 2, "diag_n": 2, "kinds": ("single",),
                "rule": "q0.25"}
    if size == "full":
        return {"population": 75, "generations": 20, "cases": 3, "seeds": 8, "time_limit_s": 120.0, "log_runs": 2,
                "log_s": 120.0, "grid": GRID[3], "random_n": 27, "diag_n": 16,
                "kinds": ("single", "single", "pair", "pair", "outside"), "rule": "q0.25"}
    # reduced (the committed run): 4 grid configurations (2 latencies x 2 turn gains), 4 random, 2
    # diagnosis draws; pop 75 x 15 generations, 4 GP seeds, 120 s cases (a first try at pop 24 x 5
    # generations, 60 s cases found nothing better than programs that drive straight into a wall
    # after 13-47 s; pop 60 x 10, 3 seeds is in docs/robust.md)
    return {"population": 75, "generations": 15, "cases": 3, "seeds": 4, "time_limit_s": 120.0, "log_runs": 2,
            "log_s": 60.0, "grid": GRID[4], "random_n": 4, "diag_n": 2,
            "kinds": ("single", "pair", "outside"), "rule": "q0.25"}


def realities(st: dict, seed: int) -> list[dict]:
    """Pseudo-realities of both generators, one per kind in ``st["kinds"]`` each, drawn from ``seed``."""
    from gprobot.foreign import draw_case
    from gprobot.gap import recorder
    from gprobot.sim import effects as fx
    out = []
    for i, kind in enumerate(st["kinds"]):
        s = seed * 1000 + i
        _, effs = recorder.draw_blind(s, kind)
        out.append({"key": f"g{i}-{kind}", "generator": "gprobot", "kind": kind, "spec": fx.format_spec(effs), "seed": s})
        _, spec = draw_case(s, kind)
        out.append({"key": f"f{i}-{kind}", "generator": "foreign", "kind": kind, "spec": spec, "seed": s})
    return out


# --------------------------------------------------------------------------- tasks (run on workers)
def diagnose_task(t: dict) -> dict:
    """Record logs in a pseudo-reality (either generator), then diagnose them from the logs alone.

    When the diagnosis adopts a learned effect (``model_used == "learned"``: the library left a part
    unexplained), the result carries its file's bytes (base64, ``learned_npz``) and its base
    (``learned_base``); :func:`keep_learned` writes the file into the task cache under a content-hashed name."""
    import base64
    from gprobot.gap import diagnosis, recorder
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        logs, truth = Path(tmp) / "logs", Path(tmp) / "logs.truth.json"
        if t["generator"] == "gprobot":
            recorder.record(PROGS, t["spec"], t["log_runs"], logs, seed=t["seed"], time_limit_s=t["log_s"],
                            truth_path=truth)
        else:
            from gprobot.foreign import generate
            generate(PROGS, t["spec"], t["log_runs"], logs, seed=t["seed"], time_limit_s=t["log_s"],
                     truth_path=truth, created="2026-01-01T00:00:00Z")
        learned = Path(tmp) / "learned.npz"
        doc = diagnosis.diagnose([logs], seed=t["seed"], learned_out=learned).doc    # never sees the truth file
        used = doc.get("model_used") == "learned"
        blob = base64.b64encode(learned.read_bytes()).decode("ascii") if used else None
    out = {"verdict": doc.get("verdict"), "spec": doc.get("spec") or "none",
           "effects": [{"name": e["name"], "values": e.get("values", {}), "uncertainty": e.get("uncertainty", {})}
                       for e in doc.get("effects", [])],
           "ambiguous_with": list(doc.get("ambiguous_with", [])), "seconds": time.perf_counter() - t0}
    if used:
        out.update({"model_used": "learned", "learned_npz": blob, "learned_base": doc["learned"].get("base", "none")})
    return out


def keep_learned(d: dict, folder: Path) -> dict:
    """A diagnosis result with its learned file (if any) written to ``folder/learned_<sha256[:16]>.npz``:
    the document ``robust.diagnosis_draws`` reads (``learned.file``), without the bytes.  The name
    follows the content, so the robust-diagnosis tasks that carry the path change key when the fit
    does.  A result without a learned effect is returned as it is."""
    import base64
    import hashlib
    if "learned_npz" not in d:
        return d
    data = base64.b64decode(d["learned_npz"])
    sha = hashlib.sha256(data).hexdigest()
    path = Path(folder).resolve() / f"learned_{sha[:16]}.npz"
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
    out = {k: v for k, v in d.items() if k not in ("learned_npz", "learned_base")}
    out["learned"] = {"file": str(path), "sha256": sha, "base": d.get("learned_base", "none")}
    return out


def test_poses(world, seed: int) -> np.ndarray:
    from gprobot.gap.recorder import start_poses
    n = len(world.start_poses)
    return start_poses(world, n + TEST_RUNS, seed)[n:]      # jittered, none of them a training pose


def test_in(program: str, reality: dict, T: float, seed: int) -> list[bool]:
    """Did ``program`` survive each of the 10 test runs in this pseudo-reality?"""
    from gprobot.sim.world import load_world
    world = load_world("corridor")
    poses = test_poses(world, seed)
    if reality["generator"] == "gprobot":
        from gprobot.config import RobotConfig
        from gprobot.sim import kernel
        from gprobot.sim.simulator import Simulator
        from gprobot.tree import Population
        sim = Simulator(world, cases=poses, robot=RobotConfig(time_limit_s=T), effects=reality["spec"],
                        seed=seed + 1, threads=1, memo=False)
        res = sim.evaluate_cases(Population.from_sexprs([program]))
        return [bool(x) for x in res.reason[0] == kernel.REASON_TIME]
    from gprobot.foreign import constants as C
    from gprobot.foreign import effects as E
    from gprobot.foreign import generator as G
    from gprobot.foreign.environment import load_environment
    from gprobot.interpreter import Program
    env = load_environment("corridor")
    prog = Program.parse(program)
    n_steps = int(round(T / C.CONTROL_PERIOD_S))
    out = []
    for r, pose in enumerate(poses):
        key = np.uint64(np.random.default_rng([seed, r, 0x7E57]).integers(0, 2 ** 63))
        out.append(G.simulate(prog, env, pose, E.parse_spec(reality["spec"]), n_steps, key)["reason"] == "time_limit")
    return out


def evolve_task(t: dict) -> dict:
    """One GP run (plain or robust); its best (and champion) tested in the pseudo-realities of ``t["test_in"]``."""
    from gprobot import robust
    from gprobot.config import GPConfig, RobotConfig
    from gprobot.evolve import run
    from gprobot.sim.simulator import Simulator
    from gprobot.sim.world import load_world
    world = load_world("corridor")
    T = t["time_limit_s"]
    robot = RobotConfig(time_limit_s=T)
    t0 = time.perf_counter()
    cfg = GPConfig(population=t["population"], generations=t["generations"], fitness_cases=t["cases"],
                   validation_cases=t.get("validate", 0),
                   validation_candidates=t.get("validate_candidates", GPConfig.validation_candidates))
    if t["configurations"] is None:
        fit = Simulator(world, cases=t["cases"], robot=robot, effects=t["sim_spec"], seed=t["gp_seed"], threads=1)
        run_settings = {"effects": t["sim_spec"]}
    else:
        cs = robust.from_json(t["method"], t["configurations"])
        fit = robust.RobustFitness(cs, t["rule"], world, cases=t["cases"], robot=robot, seed=t["gp_seed"], threads=1,
                                   poses=t.get("robust_poses"))
        run_settings = {"robust": t["method"], "robust_configurations": t["configurations"], "robust_rule": t["rule"]}
    validation = robust.validation_fitness(run_settings, world, cfg, t["gp_seed"], threads=1, robot=robot)
    res = run(cfg, fit, seed=t["gp_seed"], validation=validation)
    evolve_s = time.perf_counter() - t0
    tests = {r["key"]: test_in(res.best_program, r, T, t["test_seed"]) for r in t["test_in"]}
    out = {"best": res.best_program, "best_raw": res.best_raw, "tests": tests, "evolve_s": evolve_s,
           "configurations": 1 if t["configurations"] is None else len(t["configurations"])}
    if res.champion is not None:
        ch = res.champion
        same = ch.program == res.best_program
        out.update({"champion": ch.program, "champion_index": ch.index, "validation_s": ch.seconds,
                    "champion_validation_raw": ch.validation_raw, "best_validation_raw": float(ch.validation_raw_all[0]),
                    "best_tests": tests,
                    "tests": tests if same else {r["key"]: test_in(ch.program, r, T, t["test_seed"])
                                                 for r in t["test_in"]}})
    return out


def task(t: dict) -> dict:
    import os
    import numba
    # a Dask worker's numba may already run its threads while the worker's environment names
    # another count; numba then refuses to compile ("Cannot set NUMBA_NUM_THREADS ...").  Keep
    # the environment at the count in force (results never depend on it).
    os.environ["NUMBA_NUM_THREADS"] = str(numba.config.NUMBA_NUM_THREADS)
    return diagnose_task(t) if t["task"] == "diagnose" else evolve_task(t)


# --------------------------------------------------------------------------- statistics
def cell(runs: list[list[bool]]) -> dict:
    per_run = [int(sum(r)) for r in runs]
    k, n = sum(per_run), TEST_RUNS * len(per_run)
    return {"survived": k, "tests": n, "wilson95": list(_common.wilson(k, n)), "per_run_survived": per_run,
            "runs_with_8_of_10": int(sum(c >= PASS for c in per_run))}


def summarise(reals: list[dict], diags: dict, runs: dict, st: dict) -> dict:
    """The table (each controller set across each pseudo-reality), per-reality tests, the targets."""
    seeds = range(st["seeds"])
    table = []
    for m in METHODS:
        cells = {r["key"]: cell([runs[(m, r["key"], s)]["tests"][r["key"]] for s in seeds]) for r in reals}
        shares = [c["runs_with_8_of_10"] / st["seeds"] for c in cells.values()]
        # per GP seed: in how many pseudo-realities its controller (set) survives >= 8 of 10
        per_seed = [sum(runs[(m, r["key"], s)]["tests"][r["key"]].count(True) >= PASS for r in reals) for s in seeds]
        table.append({"method": m, "cells": cells, "per_seed_realities_passed": per_seed,
                      "share_of_reality_runs_passing": float(np.mean(shares)),
                      "realities_where_most_runs_pass": int(sum(x > 0.5 for x in shares)),
                      "meets_target": bool(np.mean(shares) >= 0.8)})
    by = {row["method"]: row for row in table}
    nom = by["nominal"]
    tests = []
    for r in reals:
        a = nom["cells"][r["key"]]
        row = {"reality": r["key"], "generator": r["generator"], "kind": r["kind"], "spec": r["spec"],
               "verdict": diags[r["key"]]["verdict"], "diagnosed": diags[r["key"]]["spec"]}
        for m in METHODS[1:]:
            b = by[m]["cells"][r["key"]]
            row[m] = {"fisher_p_pooled": _common.fisher_exact(b["survived"], b["tests"] - b["survived"],
                                                       a["survived"], a["tests"] - a["survived"]),
                      "permutation_p_per_run": _common.permutation_p(b["per_run_survived"], a["per_run_survived"]),
                      "difference": (b["survived"] - a["survived"]) / a["tests"]}
        tests.append(row)
    across = {}
    for m in METHODS[1:]:
        d = [(by[m]["cells"][r["key"]]["survived"] - nom["cells"][r["key"]]["survived"]) / nom["cells"][r["key"]]["tests"]
             for r in reals]
        # (one reality, e.g. --realities KEY: no test across realities)
        across[m] = {"mean_difference_in_survival_share": float(np.mean(d)),
                     "paired_permutation_p": _common.paired_p(d) if len(d) > 1 else None,
                     "realities_better": int(sum(x > 0 for x in d)), "realities_worse": int(sum(x < 0 for x in d))}
    out = {"table": table, "per_reality": tests, "across_realities": across}
    if st.get("validate"):
        out["selection"] = selection(reals, runs, st)
    return out


def selection(reals: list[dict], runs: dict, st: dict) -> dict:
    """Champion (picked on validation) against the training best-of-run of the same GP runs, per set.

    Over the (pseudo-reality, run) pairs of a set: test runs survived and pairs with >= 8/10 for
    each; and, the GP run being the unit (a nominal run's one program is tested in every
    reality), a paired sign-flip permutation test on the per-run differences in survived tests.
    """
    out = {}
    for m in METHODS:
        ch, be, mg, per_run = [], [], [], {}
        for s in range(st["seeds"]):
            for r in reals:
                res = runs[(m, r["key"], s)]
                c, b = res["tests"][r["key"]].count(True), res["best_tests"][r["key"]].count(True)
                ch.append(c)
                be.append(b)
                mg.append(c if res["best_validation_raw"] - res["champion_validation_raw"] > MARGIN_RAW else b)
                key = (s, None if len(res["tests"]) > 1 else r["key"])
                v = per_run.setdefault(key, [0, res["champion"] != res["best"], 0])
                v[0] += c - b
                v[2] += mg[-1] - b
        d = [v[0] for v in per_run.values()]
        out[m] = {"champion_survived": int(sum(ch)), "best_survived": int(sum(be)), "tests": TEST_RUNS * len(ch),
                  "champion_pairs_with_8_of_10": int(sum(c >= PASS for c in ch)),
                  "best_pairs_with_8_of_10": int(sum(b >= PASS for b in be)), "pairs": len(ch),
                  "runs_where_champion_differs": int(sum(v[1] for v in per_run.values())), "runs": len(per_run),
                  "runs_better": int(sum(x > 0 for x in d)), "runs_worse": int(sum(x < 0 for x in d)),
                  "paired_permutation_p_per_run": _common.paired_p(d),
                  "margin_survived": int(sum(mg)), "margin_pairs_with_8_of_10": int(sum(x >= PASS for x in mg)),
                  "margin_vs_best_paired_p_per_run": _common.paired_p([v[2] for v in per_run.values()])}
    return out


# --------------------------------------------------------------------------- over-fitting check
FRESH_POSE_SEED = 555     # the check's fresh start poses (recorder.start_poses); neither training nor test poses


def training_configurations(doc: dict, method: str, reality: str | None) -> list:
    """The simulator configurations a set's GP run was evolved in (``()`` is the nominal simulator)."""
    from gprobot import robust
    from gprobot.sim import effects as fx
    st = doc["settings"]
    r = next((x for x in doc["realities"] if x["key"] == reality), None)
    if method in ("nominal", POSE_CONTROL):
        return [()]
    if method == "corrected":
        return [fx.parse_spec(r["diagnosis"]["spec"])]
    if method == "robust-grid":
        return list(robust.parse(st["grid"], st["seed"]).configurations)
    if method == "robust-random":
        return list(robust.parse(st["random"], st["seed"]).configurations)
    return robust.diagnosis_draws(r["diagnosis"], st["diag_n"], st["seed"])


def overfit_check(doc: dict, programs: str = "best_programs") -> dict:
    """Each controller's survival share on the training poses and on 10 fresh poses in its own training
    simulator(s), beside its test survivals in the pseudo-realities; Spearman correlations with the tests."""
    from gprobot.config import RobotConfig
    from gprobot.gap.recorder import start_poses
    from gprobot.sim import kernel
    from gprobot.sim.simulator import Simulator
    from gprobot.sim.world import load_world
    from gprobot.tree import Population
    st = doc["settings"]
    world = load_world("corridor")
    robot = RobotConfig(time_limit_s=st["time_limit_s"])
    n = len(world.start_poses)
    poses = {"train": world.start_poses[:st["cases"]], "fresh": start_poses(world, n + TEST_RUNS, FRESH_POSE_SEED)[n:]}
    cells = {row["method"]: row["cells"] for row in doc["table"]}
    rows = []
    for key, prog in doc[programs].items():
        m, rk, s = key.split("|")
        confs = training_configurations(doc, m, None if rk == "*" else rk)
        share = {}
        for name, ps in poses.items():
            share[name] = float(np.mean([np.mean(Simulator(world, cases=ps, robot=robot, effects=c, seed=int(s), threads=1,
                                                           memo=False).evaluate_cases(Population.from_sexprs([prog]))
                                                 .reason[0] == kernel.REASON_TIME) for c in confs]))
        if programs == "best_of_run_programs":      # the training best of a run that tested its champion
            tests = list(doc["best_of_run_tests"][key].values())
        else:
            tests = [cells[m][r["key"]]["per_run_survived"][st["gp_seeds"].index(int(s))] for r in doc["realities"]
                     if rk == "*" or r["key"] == rk]
        rows.append({"run": key, **share, "test": float(np.mean(tests)) / TEST_RUNS})
    a = {k: np.array([r[k] for r in rows]) for k in ("train", "fresh", "test")}
    full = a["train"] == 1
    return {"rows": rows, "mean_train": float(a["train"].mean()), "mean_fresh": float(a["fresh"].mean()),
            "mean_test": float(a["test"].mean()), "train_all_survived": int(full.sum()),
            "fresh_when_train_all_survived": float(a["fresh"][full].mean()) if full.any() else None,
            "spearman_fresh_test": _spearman(a["fresh"], a["test"]),
            "spearman_train_test": _spearman(a["train"], a["test"])}


def ceiling_check(doc: dict) -> dict:
    """The ceiling without a reality gap: every controller on the SAME 10 test start poses (and test noise
    seed) as its tests, in its own training simulator(s) and in the nominal simulator.

    A controller that fails the test poses here fails them for want of pose generalisation, not of
    robustness; the share of runs passing (>= 8/10) here bounds what any reality can show."""
    from gprobot.config import RobotConfig
    from gprobot.sim import kernel
    from gprobot.sim.simulator import Simulator
    from gprobot.sim.world import load_world
    from gprobot.tree import Population
    st = doc["settings"]
    world = load_world("corridor")
    robot = RobotConfig(time_limit_s=st["time_limit_s"])
    test_seed = st["seed"] * 1000 + 17                 # as main(): the tests' poses and noise seed
    poses = test_poses(world, test_seed)
    cells = {row["method"]: row["cells"] for row in doc["table"]}

    def survived(prog, conf) -> int:
        sim = Simulator(world, cases=poses, robot=robot, effects=conf, seed=test_seed + 1, threads=1, memo=False)
        return int(np.sum(sim.evaluate_cases(Population.from_sexprs([prog])).reason[0] == kernel.REASON_TIME))

    rows = []
    for key, prog in doc["best_programs"].items():
        m, rk, s = key.split("|")
        confs = training_configurations(doc, m, None if rk == "*" else rk)
        own = [survived(prog, c) for c in confs]
        nominal = own[0] if m == "nominal" else survived(prog, ())
        tests = {r["key"]: cells[m][r["key"]]["per_run_survived"][st["gp_seeds"].index(int(s))]
                 for r in doc["realities"] if rk == "*" or r["key"] == rk}
        rows.append({"run": key, "method": m, "own": own, "nominal": nominal, "tests": tests})
    summary = {}
    for m in [row["method"] for row in doc["table"]]:
        rs = [r for r in rows if r["method"] == m]
        if not rs:
            continue
        pairs = [(r, t) for r in rs for t in r["tests"].values()]
        own_all = [x for r in rs for x in r["own"]]
        summary[m] = {
            "controllers": len(rs),
            "own_configurations_passing": float(np.mean([x >= PASS for x in own_all])),
            "own_all_configurations_passing": float(np.mean([min(r["own"]) >= PASS for r in rs])),
            "own_survival_share": float(np.mean(own_all)) / TEST_RUNS,
            "nominal_passing": float(np.mean([r["nominal"] >= PASS for r in rs])),
            "nominal_survival_share": float(np.mean([r["nominal"] for r in rs])) / TEST_RUNS,
            "pairs_passing_tests": float(np.mean([t >= PASS for _, t in pairs])),
            "pairs_passing_nominal": float(np.mean([r["nominal"] >= PASS for r, _ in pairs])),
            "pairs_passing_tests_when_nominal_passes":
                float(np.mean([t >= PASS for r, t in pairs if r["nominal"] >= PASS]))
                if any(r["nominal"] >= PASS for r, _ in pairs) else None,
            "pairs_passing_tests_when_nominal_fails":
                float(np.mean([t >= PASS for r, t in pairs if r["nominal"] < PASS]))
                if any(r["nominal"] < PASS for r, _ in pairs) else None,
            "spearman_nominal_test": _spearman(np.array([r["nominal"] for r, _ in pairs], float),
                                               np.array([t for _, t in pairs], float))}
    return {"rows": rows, "summary": summary, "test_seed": test_seed}


def ceiling_markdown(out: dict) -> str:
    lines = ["| controller set | own training simulator(s): (config, run) >= 8/10, all configs >= 8/10, survival | "
             "nominal simulator: runs >= 8/10, survival | (reality, run) pairs >= 8/10: tests, nominal sim | "
             "tests pass when nominal passes / fails | Spearman nominal-tests |",
             "|---|---|---|---|---|---|"]
    for m, v in out["summary"].items():
        f = (lambda x: "-" if x is None else f"{100 * x:.0f} %")
        sp = "-" if v["spearman_nominal_test"] is None else f"{v['spearman_nominal_test']:.2f}"
        lines.append(f"| {m} | {f(v['own_configurations_passing'])}, {f(v['own_all_configurations_passing'])}, "
                     f"{f(v['own_survival_share'])} | {f(v['nominal_passing'])}, {f(v['nominal_survival_share'])} | "
                     f"{f(v['pairs_passing_tests'])}, {f(v['pairs_passing_nominal'])} | "
                     f"{f(v['pairs_passing_tests_when_nominal_passes'])} / {f(v['pairs_passing_tests_when_nominal_fails'])} | {sp} |")
    return "\n".join(lines) + "\n"


def compare_runs(a: dict, b: dict) -> dict:
    """Two finished runs of the same GP seeds and realities (e.g. shared against per-configuration start
    poses), set by set: test runs survived, (reality, run) pairs >= 8/10, and a paired sign-flip test on
    the per-run differences in survived tests (the GP run the unit: a run of a set evolved once for all
    realities counts its tests in all of them)."""
    ta, tb = {r["method"]: r for r in a["table"]}, {r["method"]: r for r in b["table"]}
    n = min(a["settings"]["seeds"], b["settings"]["seeds"])
    out = {}
    for m in [x for x in ta if x in tb]:
        keys = list(ta[m]["cells"])
        A = np.array([ta[m]["cells"][k]["per_run_survived"][:n] for k in keys])
        B = np.array([tb[m]["cells"][k]["per_run_survived"][:n] for k in keys])
        per_reality = m in ("corrected", "robust-diagnosis")        # one GP run per (reality, seed)
        d = (B - A).ravel() if per_reality else (B - A).sum(axis=0)
        out[m] = {"seeds": n, "a_survived": int(A.sum()), "b_survived": int(B.sum()), "tests": int(A.size * TEST_RUNS),
                  "a_pairs_with_8_of_10": float((A >= PASS).mean()), "b_pairs_with_8_of_10": float((B >= PASS).mean()),
                  "runs": int(d.size), "runs_better": int((d > 0).sum()), "runs_worse": int((d < 0).sum()),
                  "paired_permutation_p_per_run": _common.paired_p([int(x) for x in d]) if np.any(d) else 1.0}
    return out


def compare_markdown(out: dict, a: str, b: str) -> str:
    lines = [f"| controller set | {a}: survived, pairs >= 8/10 | {b}: survived, pairs >= 8/10 | runs better / worse | "
             "paired permutation p (per run) |", "|---|---|---|---|---|"]
    for m, v in out.items():
        lines.append(f"| {m} | {v['a_survived']}/{v['tests']}, {100 * v['a_pairs_with_8_of_10']:.0f} % | "
                     f"{v['b_survived']}/{v['tests']}, {100 * v['b_pairs_with_8_of_10']:.0f} % | "
                     f"{v['runs_better']} / {v['runs_worse']} | {v['paired_permutation_p_per_run']:.3g} |")
    return "\n".join(lines) + "\n"


def _tests_of(k: int) -> list[bool]:
    """A controller's 10 tests from its survival count (the merges keep counts, not the test order)."""
    return [True] * k + [False] * (TEST_RUNS - k)


def join_parts(parts: list[dict]) -> dict:
    """One part from several runs of the same robust sets and realities on disjoint GP seeds (e.g. two
    sessions' ``--only-seeds`` shares, whose caches are gone): each cell's runs put together in seed
    order, so :func:`merge_runs` sees one part.  Only the table and the settings are joined (the
    per-reality statistics are recomputed by the merge); the diagnoses are the first part's."""
    if len(parts) == 1:
        return parts[0]
    seeds = [s for p in parts for s in p["settings"]["gp_seeds"]]
    if len(set(seeds)) < len(seeds) or len({p["settings"]["seed"] for p in parts}) > 1:
        raise SystemExit("--merge: the PARTs must hold disjoint GP seeds of one --seed")
    shape = [{row["method"]: sorted(row["cells"]) for row in p["table"] if row["method"] in ROBUST} for p in parts]
    if any(x != shape[0] for x in shape):
        raise SystemExit("--merge: the PARTs must hold the same robust sets in the same realities")
    order = sorted(seeds)
    where = {s: (i, p["settings"]["gp_seeds"].index(s)) for i, p in enumerate(parts) for s in p["settings"]["gp_seeds"]}
    rows = {i: {row["method"]: row["cells"] for row in p["table"]} for i, p in enumerate(parts)}
    table = [{"method": m, "cells": {k: cell([_tests_of(rows[where[s][0]][m][k]["per_run_survived"][where[s][1]])
                                              for s in order]) for k in keys}} for m, keys in shape[0].items()]
    return {**parts[0], "settings": {**parts[0]["settings"], "gp_seeds": order, "seeds": len(order)},
            "table": table, "command": " + ".join(str(p.get("command")) for p in parts)}


def merge_runs(base: dict, part: dict) -> dict:
    """``base`` (a finished run) with the cells of ``part`` (a rerun of some robust sets in some
    realities, same test seed, some or all of BASE's GP seeds: BASE is then cut to those) put in, and
    the statistics recomputed from the per-run counts.

    The table, per-reality and across-reality tests are :func:`summarise`'s (the champion/best-of-run
    selection is left out: it needs both programs' tests).  ``replaced`` gives, per reality rerun, the
    new cell beside the old one with paired sign-flip tests per GP run (new against old, new against
    nominal: the same seed's nominal run) and :func:`summarise`'s unpaired per-run test against nominal;
    ``pairs`` the share of (reality, run) pairs passing >= 8/10 per set with its Wilson interval."""
    global METHODS
    st = dict(base["settings"])
    pseeds = part["settings"]["gp_seeds"]
    if not set(pseeds) <= set(st["gp_seeds"]) or part["settings"]["seed"] != st["seed"]:
        raise SystemExit("--merge: PART's GP seeds must be some of BASE's, with the same --seed")
    at = [st["gp_seeds"].index(x) for x in pseeds]           # BASE's runs of PART's seeds, in PART's order
    n = len(pseeds)
    st.update({"seeds": n, "gp_seeds": list(pseeds)})
    new = {row["method"]: row["cells"] for row in part["table"] if row["method"] in ROBUST}
    pdiag = {r["key"]: r["diagnosis"] for r in part["realities"]}
    reals = [{**r, "diagnosis": pdiag.get(r["key"], r["diagnosis"])} for r in base["realities"]]
    # BASE on PART's seeds: its cells recomputed from those runs
    old = {row["method"]: {k: cell([_tests_of(c["per_run_survived"][i]) for i in at]) for k, c in row["cells"].items()}
           for row in base["table"]}
    METHODS = tuple(old)
    seeds = range(n)
    cells = {m: {k: (new[m][k] if k in new.get(m, {}) else c) for k, c in cs.items()} for m, cs in old.items()}
    runs = {(m, k, s): {"tests": {k: _tests_of(c["per_run_survived"][s])}} for m, cs in cells.items()
            for k, c in cs.items() for s in seeds}
    out = summarise(reals, {r["key"]: r["diagnosis"] for r in reals}, runs, {**st, "validate": 0})
    nom = old["nominal"]
    replaced = {}
    for m, cs in new.items():
        for k, c in cs.items():
            o, n0 = old[m][k]["per_run_survived"], nom[k]["per_run_survived"]
            x = c["per_run_survived"]
            replaced[f"{m}|{k}"] = {
                "new": c, "old": old[m][k], "nominal": nom[k],
                "paired_p_new_vs_old": _common.paired_p([a - b for a, b in zip(x, o)]),
                "paired_p_new_vs_nominal": _common.paired_p([a - b for a, b in zip(x, n0)]),
                "permutation_p_new_vs_nominal": _common.permutation_p(x, n0),
                "runs_better_worse_than_old": [int(sum(a > b for a, b in zip(x, o))), int(sum(a < b for a, b in zip(x, o)))],
                "runs_better_worse_than_nominal": [int(sum(a > b for a, b in zip(x, n0))),
                                                   int(sum(a < b for a, b in zip(x, n0)))]}
    pairs = {}
    for row in out["table"]:
        k = sum(c["runs_with_8_of_10"] for c in row["cells"].values())
        n = sum(len(c["per_run_survived"]) for c in row["cells"].values())
        pairs[row["method"]] = {"passing": k, "pairs": n, "share": k / n, "wilson95": list(_common.wilson(k, n))}
    return {"command": _common.command_line(), "settings": st, "realities": reals, **out, "replaced": replaced,
            "pairs": pairs, "merged_from": {"base": base.get("command"), "part": part.get("command")}}


def merge_markdown(doc: dict) -> str:
    lines = [table_markdown(doc), "| set, reality | new: survived, runs >= 8/10 | old | nominal | new vs old: runs "
             "better / worse, paired p | new vs nominal: runs better / worse, paired p, unpaired p |",
             "|---|---|---|---|---|---|"]
    for key, v in doc["replaced"].items():
        f = (lambda c: f"{c['survived']}/{c['tests']}, {c['runs_with_8_of_10']}/{len(c['per_run_survived'])}")
        bo, bn = v["runs_better_worse_than_old"], v["runs_better_worse_than_nominal"]
        lines.append(f"| {key.replace('|', ', ')} | {f(v['new'])} | {f(v['old'])} | {f(v['nominal'])} | {bo[0]} / {bo[1]}, "
                     f"{v['paired_p_new_vs_old']:.3g} | {bn[0]} / {bn[1]}, {v['paired_p_new_vs_nominal']:.3g}, "
                     f"{v['permutation_p_new_vs_nominal']:.3g} |")
    lines += ["", "| set | (reality, run) pairs >= 8/10 | Wilson 95 % |", "|---|---|---|"]
    for m, v in doc["pairs"].items():
        lines.append(f"| {m} | {v['passing']}/{v['pairs']} ({100 * v['share']:.0f} %) | "
                     f"{100 * v['wilson95'][0]:.0f}-{100 * v['wilson95'][1]:.0f} % |")
    return "\n".join(lines) + "\n"


def _spearman(x, y) -> float | None:
    """Spearman's rho, None where one side is constant (undefined)."""
    from scipy.stats import spearmanr
    return None if np.ptp(x) == 0 or np.ptp(y) == 0 else float(spearmanr(x, y).statistic)


# --------------------------------------------------------------------------- the run
def main(argv=None) -> int:
    ap = _common.parser(__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="the issue's size: 8 seeds, pop 75, 20 generations, ...")
    ap.add_argument("--tiny", action="store_true", help=argparse_suppress())
    ap.add_argument("--validate", type=int, default=0, metavar="N",
                    help="champion validation on N start poses in every set's GP runs (docs/gp.md; default 0: off)")
    ap.add_argument("--validate-candidates", type=int, default=None, metavar="K",
                    help="with --validate: the last generation's top K re-evaluated (default: GPConfig's, 10)")
    ap.add_argument("--seeds", type=int, default=None, metavar="K",
                    help="GP runs per set (default: the size's, 4 reduced, 8 full)")
    ap.add_argument("--generations", type=int, default=None, metavar="G",
                    help="GP generations per run (default: the size's, 15 reduced, 20 full)")
    ap.add_argument("--robust-poses", choices=ROBUST_POSES, default="shared",
                    help="the robust sets' fitness cases: the same start poses in every configuration (shared, "
                         "the default), each configuration its own jittered ones (per-configuration) or every "
                         "configuration on all of those (all); gprobot evolve --robust-poses, docs/robust.md")
    ap.add_argument("--sets", default=",".join(ROBUST), metavar="SET,SET",
                    help="the robust sets to run (default: all three); nominal and corrected always run (from the "
                         "cache when they ran before), e.g. --sets robust-grid,robust-diagnosis to fit a budget")
    ap.add_argument("--realities", default=None, metavar="KEY,KEY",
                    help="run in these pseudo-realities only (e.g. g2-outside,f2-outside; default: all); the "
                         "nominal runs are then tested in these only, so their tasks are not those of a full run")
    ap.add_argument("--only-seeds", default=None, metavar="S,S",
                    help="only these of the run's GP seeds (e.g. 108,107,106): their GP tasks run in this order, one "
                         "at a time and inline, each looking in --cache just before it runs (so a second process can "
                         "share the cache with another order), then the results on these seeds are summarised")
    ap.add_argument("--merge", type=Path, nargs="+", default=None, metavar="JSON",
                    help="BASE.json PART.json [PART.json ...]: no runs: BASE's results with PART's cells put in for "
                         "the robust sets and realities PART ran (some or all of BASE's seeds; e.g. a --realities "
                         "rerun; several PARTs on disjoint seeds are joined first), statistics recomputed; writes "
                         "OUT/<last PART stem>_merged.json, _table.md and .png (--stem names them)")
    ap.add_argument("--stem", default=None, metavar="NAME",
                    help="with --merge: write OUT/NAME.json, OUT/NAME_table.md and OUT/NAME.png")
    ap.add_argument("--compare", type=Path, nargs=2, default=None, metavar=("A.json", "B.json"),
                    help="no runs: compare two finished runs of the same seeds set by set (B against A, paired per "
                         "GP run); writes OUT/<B stem>_vs_<A stem>.json and .md")
    ap.add_argument("--pose-control", action="store_true",
                    help=f"add the set {POSE_CONTROL!r}: the nominal simulator {POSE_CONTROL_N} times, each on its own "
                         "start poses (per-configuration), to tell pose diversity from configuration variety")
    ap.add_argument("--check-overfit", type=Path, default=None, metavar="JSON",
                    help="no runs: test the controllers of a finished run's JSON on 10 fresh start poses in their own "
                         "training simulator and compare with their training cases and tests")
    ap.add_argument("--ceiling", type=Path, default=None, metavar="JSON",
                    help="no runs: test the controllers of a finished run's JSON on the same 10 test start poses in "
                         "their own training simulator(s) and in the nominal simulator (no reality gap); writes "
                         "OUT/<JSON stem>_ceiling.json and .md")
    ap.add_argument("--cache", type=Path, default=None, metavar="DIR",
                    help="task cache (default: runs/robust_transfer_<size>[_v<N>]_cache)")
    if not any(a.dest == "scheduler" for a in ap._actions):
        ap.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="an existing Dask cluster (tcp://HOST:PORT), or 'inline' (no Dask)")
    a = ap.parse_args(argv)
    global METHODS
    chosen = [x.strip() for x in a.sets.split(",") if x.strip()]
    if not chosen or any(x not in ROBUST for x in chosen):
        ap.error(f"--sets takes a comma-separated list of {', '.join(ROBUST)}, got {a.sets!r}")
    METHODS = BASE_METHODS[:2] + tuple(m for m in ROBUST if m in chosen) + ((POSE_CONTROL,) if a.pose_control else ())
    if a.merge:
        import json
        if len(a.merge) < 2:
            ap.error("--merge takes BASE.json and at least one PART.json")
        docs = [json.loads(x.read_text()) for x in a.merge]
        out = merge_runs(docs[0], join_parts(docs[1:]))
        md = merge_markdown(out)
        print(md)
        stem = a.stem or f"{a.merge[-1].stem}_merged"
        _common.write_json(a.out / f"{stem}.json", out)
        (a.out / f"{stem}_table.md").write_text(md)
        figure(out, a.out / f"{stem}.png")
        return 0
    if a.compare:
        import json
        A, B = (json.loads(x.read_text()) for x in a.compare)
        out = compare_runs(A, B)
        md = compare_markdown(out, a.compare[0].stem, a.compare[1].stem)
        print(md)
        stem = f"{a.compare[1].stem}_vs_{a.compare[0].stem}"
        _common.write_json(a.out / f"{stem}.json", out)
        (a.out / f"{stem}.md").write_text(md)
        return 0
    if a.ceiling:
        import json
        out = ceiling_check(json.loads(a.ceiling.read_text()))
        md = ceiling_markdown(out)
        print(md)
        _common.write_json(a.out / f"{a.ceiling.stem}_ceiling.json", out)
        (a.out / f"{a.ceiling.stem}_ceiling.md").write_text(md)
        return 0
    if a.check_overfit:
        import json
        doc = json.loads(a.check_overfit.read_text())
        out = {k: overfit_check(doc, k) for k in ("best_programs", "best_of_run_programs") if k in doc}
        for k, v in out.items():
            print(f"{k}: training cases survived {v['mean_train']:.2f}, fresh poses {v['mean_fresh']:.2f}, "
                  f"tests {v['mean_test']:.2f}; all training cases survived by {v['train_all_survived']} of "
                  f"{len(v['rows'])} (fresh {v['fresh_when_train_all_survived']}); Spearman with the tests: "
                  f"fresh {v['spearman_fresh_test']}, training {v['spearman_train_test']}")
        _common.write_json(a.out / "robust_transfer_overfit.json", out)
        return 0
    size = "tiny" if a.tiny else "quick" if a.quick else "full" if a.full else "reduced"
    st = settings(size)
    if a.validate < 0 or (a.seeds is not None and a.seeds < 1):
        ap.error("--validate takes N >= 0 and --seeds K >= 1")
    st["validate"] = a.validate
    if a.validate_candidates is not None:
        if a.validate_candidates < 1 or not a.validate:
            ap.error("--validate-candidates takes K >= 1 and goes with --validate N")
        st["validate_candidates"] = a.validate_candidates
    if a.seeds is not None:
        st["seeds"] = a.seeds
    if a.generations is not None:
        if a.generations < 1:
            ap.error("--generations takes G >= 1")
        st["generations"] = a.generations
    reals = realities(st, a.seed)
    if a.realities:
        chosen_r = [x.strip() for x in a.realities.split(",") if x.strip()]
        bad = [x for x in chosen_r if x not in {r["key"] for r in reals}]
        if bad or not chosen_r:
            ap.error(f"--realities takes a comma-separated list of {', '.join(r['key'] for r in reals)}, "
                     f"got {a.realities!r}")
        reals = [r for r in reals if r["key"] in chosen_r]
    gp_seeds = [a.seed * 100 + k + 1 for k in range(st["seeds"])]
    order = None
    if a.only_seeds:                  # a share of the run's seeds (another process may run others into the cache)
        order = list(dict.fromkeys(int(x) for x in a.only_seeds.split(",") if x.strip()))
        if not order or not set(order) <= set(gp_seeds):
            ap.error(f"--only-seeds takes GP seeds of this run ({gp_seeds[0]}-{gp_seeds[-1]}), got {a.only_seeds!r}")
        gp_seeds = sorted(order)
        st["seeds"] = len(gp_seeds)
    test_seed = a.seed * 1000 + 17
    name = "robust_transfer_quick" if size in ("tiny", "quick") else "robust_transfer"
    cache = a.cache or Path(a.out if size == "tiny" else _common.ROOT / "runs") / \
        f"{name}_{size}{f'_v{a.validate}' if a.validate else ''}{f'k{a.validate_candidates}' if a.validate_candidates else ''}" \
        f"{ {'shared': '', 'per-configuration': '_pc'}.get(a.robust_poses, '_' + a.robust_poses)}_cache"
    scheduler = a.scheduler or ("inline" if (a.workers or 2) == 1 else None)
    from gprobot import robust, runner
    t0 = time.perf_counter()
    st["robust_poses"] = a.robust_poses
    common = {k: st[k] for k in ("population", "generations", "cases", "time_limit_s", "rule")}
    # only the robust sets' tasks name it, and only when not shared: the other tasks keep their cache keys
    rposes = {} if a.robust_poses == "shared" else {"robust_poses": a.robust_poses}
    if st["validate"]:                # only then: the tasks of runs without validation keep their cache keys
        common["validate"] = st["validate"]
    if st.get("validate_candidates"):
        common["validate_candidates"] = st["validate_candidates"]
    # "learned": the task's result carries an adopted learned effect's file (a result cached before that did
    # not; 2: and its base)
    dtasks = [{"task": "diagnose", **{k: r[k] for k in ("generator", "spec", "seed")},
               "log_runs": st["log_runs"], "log_s": st["log_s"], "learned": 2} for r in reals]
    dres = runner.run_tasks(task, dtasks, cache=cache, desc="diagnoses", scheduler=scheduler, workers=a.workers)
    diags = {r["key"]: keep_learned(d, cache) for r, d in zip(reals, dres)}

    grid_conf = robust.to_json(robust.parse(st["grid"], a.seed))
    rand = robust.parse(f"random:{st['random_n']}:{RANDOM_BODY}", a.seed)
    etasks, keys = [], []
    for s in gp_seeds:
        base = {"task": "evolve", **common, "gp_seed": s, "test_seed": test_seed}
        for m, conf in (("nominal", None), ("robust-grid", grid_conf), ("robust-random", robust.to_json(rand))):
            if m not in METHODS:
                continue
            etasks.append({**base, "method": m, "sim_spec": "none", "configurations": conf, "test_in": reals,
                           **(rposes if conf is not None else {})})
            keys.append((m, None, s))
        if a.pose_control:
            etasks.append({**base, "method": POSE_CONTROL, "sim_spec": "none", "configurations": [[]] * POSE_CONTROL_N,
                           "test_in": reals, "robust_poses": "per-configuration"})
            keys.append((POSE_CONTROL, None, s))
        for r in reals:
            d = diags[r["key"]]
            draws = robust.diagnosis_draws(d, st["diag_n"], a.seed, spec=f"diagnosis of {r['key']}")
            etasks.append({**base, "method": "corrected", "sim_spec": d["spec"], "configurations": None, "test_in": [r]})
            keys.append(("corrected", r["key"], s))
            if "robust-diagnosis" not in METHODS:
                continue
            etasks.append({**base, "method": "robust-diagnosis", "sim_spec": "none",
                           "configurations": [[{"effect": e.name, **e.magnitudes()} for e in c] for c in draws],
                           "test_in": [r], **rposes})
            keys.append(("robust-diagnosis", r["key"], s))
    if order is not None:             # one task at a time, in the order given: each looks in the cache just
        for s in order:               # before it runs, so two processes can share a cache and a list
            for t in (t for t in etasks if t["gp_seed"] == s):
                runner.run_tasks(task, [t], cache=cache, desc=f"GP run {t['method']} {s}", unit="run",
                                 scheduler="inline", workers=1)
    eres = runner.run_tasks(task, etasks, cache=cache, desc="GP runs", unit="run", scheduler=scheduler,
                            workers=a.workers, weight=lambda t: 1 if t["configurations"] is None else len(t["configurations"]))
    elapsed = time.perf_counter() - t0
    runs = {}
    for (m, rk, s), res in zip(keys, eres):
        for r in reals if rk is None else [next(x for x in reals if x["key"] == rk)]:
            runs[(m, r["key"], gp_seeds.index(s))] = res
    doc = {"command": _common.command_line(),
           "settings": {**st, "size": size, "seed": a.seed, "gp_seeds": gp_seeds, "test_runs": TEST_RUNS,
                        "pass": PASS, "workers": a.workers, "controllers_logged": PROGS,
                        "grid_configurations": len(grid_conf),
                        "random": f"random:{st['random_n']}:{RANDOM_BODY}", "kinds": list(st["kinds"]),
                        "sets": list(METHODS)},
           "realities": [{**r, "diagnosis": diags[r["key"]]} for r in reals],
           **summarise(reals, diags, runs, st),
           "best_programs": {f"{m}|{rk or '*'}|{s}": res["best"] for (m, rk, s), res in zip(keys, eres)},
           "elapsed_s": elapsed,
           "timing": {m: float(np.median([res["evolve_s"] for (mm, _, _), res in zip(keys, eres) if mm == m]))
                      for m in METHODS}}
    if st["validate"]:
        doc["validation_timing"] = {m: float(np.median([res["validation_s"] for (mm, _, _), res in zip(keys, eres)
                                                        if mm == m])) for m in METHODS}
        doc["best_of_run_programs"] = {f"{m}|{rk or '*'}|{s}": res["best"] for (m, rk, s), res in zip(keys, eres)}
        doc["best_of_run_tests"] = {f"{m}|{rk or '*'}|{s}": {k: v.count(True) for k, v in res["best_tests"].items()}
                                    for (m, rk, s), res in zip(keys, eres)}
        doc["best_programs"] = {f"{m}|{rk or '*'}|{s}": res["champion"] for (m, rk, s), res in zip(keys, eres)}
    _common.write_json(a.out / f"{name}.json", doc)
    md = table_markdown(doc)
    (a.out / f"{name}_table.md").write_text(md)
    figure(doc, a.out / f"{name}.png")
    print(md)
    print(f"elapsed {elapsed:.0f} s")
    return 0


def argparse_suppress():
    import argparse
    return argparse.SUPPRESS


def table_markdown(doc: dict) -> str:
    """Seed 003's form: each controller set (rows) across each pseudo-reality (columns)."""
    reals = doc["realities"]
    head = "| controller set | " + " | ".join(f"{r['key']}<br>{r['diagnosis']['verdict']}" for r in reals) + \
           " | share of (reality, run) with >= 8/10 |"
    lines = [head, "|---|" + "---|" * (len(reals) + 1)]
    for row in doc["table"]:
        cells = [f"{row['cells'][r['key']]['survived']}/{row['cells'][r['key']]['tests']} "
                 f"({row['cells'][r['key']]['runs_with_8_of_10']}/{len(row['cells'][r['key']]['per_run_survived'])})"
                 for r in reals]
        lines.append(f"| {row['method']} | " + " | ".join(cells) + f" | {100 * row['share_of_reality_runs_passing']:.0f} % |")
    lines.append("")
    lines.append("Cells: test runs survived / tests (GP runs whose best survives >= 8 of 10 / runs).")
    lines.append("")
    lines.append("| pseudo-reality | generator | truth | diagnosis | " +
                 " | ".join(f"{m} vs nominal: Fisher p, run p" for m in METHODS[1:]) + " |")
    lines.append("|---|---|---|---|" + "---|" * (len(METHODS) - 1))
    for t in doc["per_reality"]:
        lines.append(f"| {t['reality']} | {t['generator']} | `{t['spec']}` | {t['verdict']}: `{t['diagnosed']}` | " +
                     " | ".join(f"{t[m]['difference']:+.2f}: {t[m]['fisher_p_pooled']:.2g}, {t[m]['permutation_p_per_run']:.2g}"
                                for m in METHODS[1:]) + " |")
    lines.append("")
    lines.append("| controller set | mean survival-share difference to nominal | realities better / worse | "
                 "paired permutation p |")
    lines.append("|---|---|---|---|")
    for m, v in doc["across_realities"].items():
        lines.append(f"| {m} | {v['mean_difference_in_survival_share']:+.3f} | {v['realities_better']} / "
                     f"{v['realities_worse']} | {'-' if v['paired_permutation_p'] is None else format(v['paired_permutation_p'], '.3g')} |")
    if doc.get("selection"):
        lines.append("")
        lines.append("| controller set | champion: survived, pairs >= 8/10 | best-of-run: survived, pairs >= 8/10 | "
                     "runs where they differ | runs better / worse | paired permutation p (per run) |")
        lines.append("|---|---|---|---|---|---|")
        for m, v in doc["selection"].items():
            lines.append(f"| {m} | {v['champion_survived']}/{v['tests']}, {v['champion_pairs_with_8_of_10']}/{v['pairs']} | "
                         f"{v['best_survived']}/{v['tests']}, {v['best_pairs_with_8_of_10']}/{v['pairs']} | "
                         f"{v['runs_where_champion_differs']}/{v['runs']} | {v['runs_better']} / {v['runs_worse']} | "
                         f"{v['paired_permutation_p_per_run']:.3g} |")
    return "\n".join(lines) + "\n"


def figure(doc: dict, path: Path) -> None:
    from gprobot import plot
    plt = plot.plt
    reals = doc["realities"]
    M = np.array([[row["cells"][r["key"]]["survived"] / row["cells"][r["key"]]["tests"] for r in reals]
                  for row in doc["table"]])
    fig, ax = plt.subplots(figsize=(1.4 + 1.1 * len(reals), 3.4))
    im = ax.imshow(100 * M, vmin=0, vmax=100, cmap="RdYlGn", aspect="auto")
    for i, row in enumerate(doc["table"]):
        for j, r in enumerate(reals):
            c = row["cells"][r["key"]]
            ax.text(j, i, f"{c['survived']}/{c['tests']}\n({c['runs_with_8_of_10']} run{'s' if c['runs_with_8_of_10'] != 1 else ''} 8/10)",
                    ha="center", va="center", fontsize=6)
    ax.set_yticks(range(len(doc["table"])), [row["method"] for row in doc["table"]], fontsize=7)
    ax.set_xticks(range(len(reals)), [f"{r['key']}\n{r['diagnosis']['verdict']}" for r in reals], fontsize=6)
    st = doc["settings"]
    ax.set_title(f"test runs survived in each pseudo-reality ({st['seeds']} GP runs x {TEST_RUNS} tests; pop "
                 f"{st['population']}, {st['generations']} gen, {st['time_limit_s']:.0f} s cases"
                 + (f"; champions validated on {st['validate']} poses" if st.get("validate") else "") + ")", fontsize=7)
    fig.colorbar(im, ax=ax, label="% survived")
    fig.tight_layout()
    plot.save(fig, path)


if __name__ == "__main__":
    sys.exit(main())
