"""Transfer: do controllers evolved in the diagnosed (corrected) simulator transfer better?

Issue 6's "proof that matters to the user".  For each pseudo-reality (the
nominal simulator plus hidden effects, at stated magnitudes drawn the way the
blind validation draws them):

1. record run logs in it with :func:`gprobot.gap.recorder.record` (the blind
   validation's 4 controllers x 2 start poses, tracker 5 mm / 5 mrad);
2. diagnose them WITHOUT the truth (:func:`gprobot.gap.diagnosis.diagnose`
   sees only the log directory) and build the corrected simulator from the
   diagnosis' identified effects and fitted magnitudes (``doc["spec"]``);
3. evolve with :func:`gprobot.evolve.run` in the nominal simulator (once per
   seed, shared by all pseudo-realities) and in each corrected simulator (same
   GP seeds: paired runs);
4. test the best individual of every run in the pseudo-reality over 10 test
   runs (10 jittered start poses that are not the 3 training poses, each with
   its own noise draw), as the paper tested its best individual 10 times (8 of
   10 survived, paper 4.3).

Reported per pseudo-reality: survivals out of (runs x 10), nominal-evolved
against corrected-evolved, Wilson 95 % intervals, a two-sided Fisher exact
test on the pooled test runs and, because the 10 tests of one controller are
not independent, an exact two-sided permutation test on the per-run survival
counts (the evolution run is the unit of replication); both from scipy.stats
(``experiments/_common.py``).

    python experiments/gap_transfer.py            # full (~15 min on 2 cores)
    python experiments/gap_transfer.py --quick    # CI smoke (< 30 s)

The diagnoses and GP runs are independent tasks on Dask (:mod:`gprobot.runner`): a local
cluster by default, ``--scheduler tcp://HOST:PORT`` for an existing one (docs/cluster.md),
in two phases (diagnoses + nominal runs, then the corrected runs that need the diagnoses);
each finished task is cached one file under ``--cache``, so a stopped run resumes.

Writes ``OUT/gap_transfer.json`` and ``OUT/gap_transfer.png`` (default figures/).
"""
from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402  (puts the repository on sys.path)

from gprobot.sim import effects as fx  # noqa: E402

#: the blind validation's controllers (experiments/gap_blind_validation.py PROGS)
PROGS = ["(IFLTE FR FL TL TR)",
         "(IFLTE FM MSD (IFLTE FR FL TL TR) (IFLTE BR EDG TR (IFLTE FR EDG TL RHALT)))",
         "(IFLTE FL EDG TR (IFLTE FR EDG TL RHALT))",
         "(IFLTE BL FL FL TL)"]
TEST_RUNS = 10          # paper 4.3: the best individual was tested 10 times


def realities(quick: bool, seed: int) -> list[dict]:
    """The pseudo-realities: blind-validation magnitude draws at a stated level of their interval.

    Singles at level 0.9 (the strong end of ``recorder.BLIND_MAGNITUDES``: a gap
    that should matter for behaviour), the pair at level 0.7.  The level is
    fixed before any result is seen; the alternative (e.g. gain below or above
    1) is drawn from ``seed``.
    """
    from gprobot.gap import recorder
    rng = np.random.default_rng([seed, 0x7A5F])
    names = ["latency", "turn_gain"] if quick else ["latency", "specular", "turn_gain", "speed"]
    out = [{"name": n, "effects": (recorder.draw_effect(n, rng, 0.9),)} for n in names]
    if not quick:
        out.append({"name": "specular+turn_gain",
                    "effects": (recorder.draw_effect("specular", rng, 0.7), recorder.draw_effect("turn_gain", rng, 0.7))})
    for r in out:
        r["spec"] = fx.format_spec(r["effects"])
    return out


# --------------------------------------------------------------------------- jobs (run in workers)
def diagnose_job(job: dict) -> dict:
    """Record logs in a pseudo-reality, then diagnose them from the log directory alone."""
    from gprobot.gap import diagnosis, recorder
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        logs = Path(tmp) / "logs"
        recorder.record(PROGS, fx.parse_spec(job["reality"]), job["log_runs"], logs, seed=job["seed"],
                        time_limit_s=job["log_s"], truth_path=Path(tmp) / "logs.truth.json")
        t1 = time.perf_counter()
        doc = diagnosis.diagnose([logs], seed=job["seed"]).doc     # sees the logs only, never the truth
    return {"key": job["key"], "verdict": doc["verdict"], "spec": doc["spec"],
            "diagnosed": [{"name": e["name"], "values": e["values"], "uncertainty": e["uncertainty"]}
                          for e in doc["effects"]],
            "ambiguous_with": doc["ambiguous_with"], "record_s": t1 - t0, "diagnose_s": time.perf_counter() - t1}


def _test(program: str, world, spec: str, poses, T: float, noise_seed: int) -> list[float]:
    from gprobot.config import RobotConfig
    from gprobot.sim.simulator import Simulator
    from gprobot.tree import Population
    sim = Simulator(world, cases=poses, robot=RobotConfig(time_limit_s=T), effects=fx.parse_spec(spec),
                    seed=noise_seed, threads=1)
    return sim.evaluate_cases(Population.from_sexprs([program])).survival_s[0].round(2).tolist()


def evolve_job(job: dict) -> dict:
    """One GP run in the (nominal or corrected) simulator; its best tested in the pseudo-realities."""
    from gprobot.config import GPConfig, RobotConfig
    from gprobot.evolve import run
    from gprobot.gap.recorder import start_poses
    from gprobot.sim.simulator import Simulator
    from gprobot.sim.world import load_world
    world = load_world("corridor")
    T = job["time_limit_s"]
    t0 = time.perf_counter()
    sim = Simulator(world, cases=job["cases"], robot=RobotConfig(time_limit_s=T),
                    effects=fx.parse_spec(job["sim_spec"]), seed=job["gp_seed"], threads=1)
    res = run(GPConfig(population=job["population"], generations=job["generations"],
                       fitness_cases=job["cases"]), sim, seed=job["gp_seed"])
    evolve_s = time.perf_counter() - t0
    n_base = len(world.start_poses)
    # jittered copies of the environment's poses, none of them a training pose
    poses = start_poses(world, n_base + TEST_RUNS, job["test_seed"])[n_base:]
    tests = {k: _test(res.best_program, world, spec, poses, T, job["test_seed"] + 1)
             for k, spec in job["test_in"].items()}
    own = _test(res.best_program, world, job["sim_spec"], poses, T, job["test_seed"] + 1)
    return {"key": job["key"], "gp_seed": job["gp_seed"], "best": res.best_program, "best_raw": res.best_raw,
            "best_generation": res.best_generation, "tests": tests, "own_sim_survival_s": own,
            "evolve_s": evolve_s}


# --------------------------------------------------------------------------- experiment
def settings(quick: bool) -> dict:
    if quick:
        return {"population": 20, "generations": 3, "cases": 3, "seeds": 2, "time_limit_s": 40.0,
                "log_runs": 2, "log_s": 40.0}
    return {"population": 75, "generations": 20, "cases": 3, "seeds": 8, "time_limit_s": 120.0,
            "log_runs": 2, "log_s": 120.0}


def summarise(reality: dict, diag: dict, nominal: list, corrected: list, T: float) -> dict:
    key = reality["name"]

    def side(runs, label):
        surv = [r["tests"][key] for r in runs]
        per_run = [int(sum(s >= T - 1e-9 for s in ss)) for ss in surv]
        k, n = sum(per_run), len(per_run) * TEST_RUNS
        own = [int(sum(s >= T - 1e-9 for s in r["own_sim_survival_s"])) for r in runs]
        return {"label": label, "survived": k, "tests": n, "wilson95": _common.wilson(k, n),
                "per_run_survived": per_run, "runs_with_8_of_10": int(sum(c >= 8 for c in per_run)),
                "mean_survival_s": float(np.mean(surv)), "per_run_mean_survival_s": [float(np.mean(s)) for s in surv],
                "own_sim_survived_per_run": own, "best": [r["best"] for r in runs]}
    a, b = side(nominal, "nominal"), side(corrected, "corrected")
    truth_names = sorted(e.name for e in reality["effects"])
    diag = {k: v for k, v in diag.items() if not k.endswith("_s")}       # timings go to doc["timing"]
    row = {"reality": reality["spec"], "truth_effects": truth_names, "diagnosis": diag,
           "diagnosed_right": truth_names == sorted(e["name"] for e in diag["diagnosed"]),
           "nominal": a, "corrected": b}
    return {**row, **judge(row)}


def judge(row: dict) -> dict:
    """The tests and the verdict of one pseudo-reality, from its survival counts alone.

    ``nominal_transfer_loss``: the nominal-evolved bests in their own (nominal)
    simulator against the pseudo-reality, same test poses: when the reality
    costs them nothing, there is no gap in behaviour for a corrected simulator
    to close.
    """
    a, b = row["nominal"], row["corrected"]
    n = a["tests"]
    p_pool = _common.fisher_exact(b["survived"], n - b["survived"], a["survived"], n - a["survived"])
    p_run = _common.permutation_p(b["per_run_survived"], a["per_run_survived"])
    runs = len(a["per_run_survived"])
    p8 = _common.fisher_exact(b["runs_with_8_of_10"], runs - b["runs_with_8_of_10"],
                          a["runs_with_8_of_10"], runs - a["runs_with_8_of_10"])
    own = sum(a["own_sim_survived_per_run"])
    p_loss = _common.fisher_exact(own, n - own, a["survived"], n - a["survived"])
    loss = {"own_sim_survived": own, "reality_survived": a["survived"], "tests": n, "fisher_p": p_loss}
    diag_names = [e["name"] for e in row["diagnosis"]["diagnosed"]]
    better = "better" if b["survived"] > a["survived"] else "WORSE"
    if max(p_pool, p_run) < 0.05:
        finding = f"corrected simulator transfers {better}"
    elif p_pool < 0.05:
        finding = (f"{better.lower()} on the pooled test runs, but not significant per GP run "
                   "(the run is the unit of replication)")
    elif p_loss >= 0.05 and a["survived"] >= own - 0.1 * n:
        finding = (f"no help needed: the nominal-evolved bests survive this pseudo-reality as often as their own "
                   f"simulator ({a['survived']}/{n} against {own}/{n}): the gap does not matter for behaviour")
    elif not diag_names:
        finding = "no difference expected: the diagnosis found no effect, so corrected = nominal"
    elif sum(b["own_sim_survived_per_run"]) < 0.5 * n:
        finding = (f"no significant difference: the reality costs the nominal bests {own - a['survived']} of {n} "
                   f"survivals, but evolution in the corrected simulator rarely found controllers that survive even "
                   f"there ({sum(b['own_sim_survived_per_run'])}/{n}: a harder task for a small GP budget)")
    else:
        finding = "no significant difference"
    return {"fisher_p_pooled": p_pool, "permutation_p_per_run": p_run, "fisher_p_runs_8_of_10": p8,
            "nominal_transfer_loss": loss, "finding": finding}


def rescore(path: Path) -> int:
    """Recompute the tests and verdicts of a saved JSON (no new runs) and redo its figure."""
    import json
    doc = json.loads(path.read_text())
    for k in ("schema", "environment", "code_fingerprint"):
        doc.pop(k, None)
    doc["settings"].setdefault("quick", False)
    rows = []
    for r in doc["realities"]:
        r["diagnosis"] = {k: v for k, v in r["diagnosis"].items() if not k.endswith("_s")}
        rows.append({**r, **judge(r)})
    doc["realities"] = rows
    doc["rescored_by"] = _common.command_line()
    _common.write_json(path, doc)
    figure(rows, doc["settings"], path.with_suffix(".png"))
    report(rows, doc["elapsed_s"], doc["timing"]["evolve_s_median"])
    return 0


def report(rows, elapsed, median_s) -> None:
    for r in rows:
        n, c = r["nominal"], r["corrected"]
        print(f"{r['reality']:<48} diagnosed {r['diagnosis']['spec'] or '-':<44} nominal {n['survived']:>3}/{n['tests']} "
              f"({n['mean_survival_s']:.0f} s)  corrected {c['survived']:>3}/{c['tests']} ({c['mean_survival_s']:.0f} s)  "
              f"Fisher p={r['fisher_p_pooled']:.3g}  per-run p={r['permutation_p_per_run']:.3g}  {r['finding']}")
    print(f"elapsed {elapsed:.0f} s; GP run median {median_s:.1f} s")


def task(t: dict) -> dict:
    """What a runner worker does with one task: a diagnosis or a GP run (``t["task"]``)."""
    job = {k: v for k, v in t.items() if k != "task"}
    return diagnose_job(job) if t["task"] == "diagnose" else evolve_job(job)


def main(argv=None) -> int:
    ap = _common.parser(__doc__.splitlines()[0], cluster=True)
    ap.add_argument("--rescore", type=Path, default=None, metavar="JSON",
                    help="recompute the tests and verdicts of a saved gap_transfer.json (no new runs)")
    ap.add_argument("--cache", type=Path, default=None, metavar="DIR",
                    help="one file per finished diagnosis or GP run, so a stopped run resumes "
                         "(default runs/gap_transfer[_quick]_cache)")
    a = ap.parse_args(argv)
    if a.rescore:
        return rescore(a.rescore)
    from gprobot import runner
    st = settings(a.quick)
    T = st["time_limit_s"]
    reals = realities(a.quick, a.seed)
    gp_seeds = [a.seed * 100 + k + 1 for k in range(st["seeds"])]
    name = "gap_transfer_quick" if a.quick else "gap_transfer"
    cache = a.cache or _common.ROOT / "runs" / f"{name}_cache"
    scheduler = a.scheduler or (runner.INLINE if a.workers == 1 else None)
    t0 = time.perf_counter()

    def ev_job(key, spec, s, test_in):
        return {"task": "evolve", "key": key, "sim_spec": spec, "gp_seed": s, "test_seed": a.seed * 1000 + 17,
                "test_in": test_in, "population": st["population"], "generations": st["generations"],
                "cases": st["cases"], "time_limit_s": T}
    # phase 1: the diagnoses and the nominal runs (shared by every pseudo-reality) are independent
    dtasks = [{"task": "diagnose", "key": r["name"], "reality": r["spec"], "seed": a.seed * 1000 + i,
               "log_runs": st["log_runs"], "log_s": st["log_s"]} for i, r in enumerate(reals)]
    test_all = {r["name"]: r["spec"] for r in reals}
    ntasks = [ev_job("nominal", "", s, test_all) for s in gp_seeds]
    first = runner.run_tasks(task, dtasks + ntasks, cache=cache, desc="diagnoses + nominal GP runs",
                             scheduler=scheduler, workers=a.workers, threads=1)
    diags = {d["key"]: d for d in first[:len(dtasks)]}
    # phase 2: the corrected runs, in the simulators the diagnoses built
    ctasks = [ev_job(r["name"], diags[r["name"]]["spec"], s, {r["name"]: r["spec"]}) for r in reals for s in gp_seeds]
    second = runner.run_tasks(task, ctasks, cache=cache, desc="corrected GP runs", unit="run",
                              scheduler=scheduler, workers=a.workers, threads=1)
    evo = {(res["key"], res["gp_seed"]): res for res in first[len(dtasks):] + second}
    elapsed = time.perf_counter() - t0
    nominal = [evo[("nominal", s)] for s in gp_seeds]
    rows = [summarise(r, diags[r["name"]], nominal, [evo[(r["name"], s)] for s in gp_seeds], T) for r in reals]
    evolve_s = [v["evolve_s"] for v in evo.values()]
    doc = {"command": _common.command_line(), "settings": {**st, "quick": a.quick, "seed": a.seed, "gp_seeds": gp_seeds,
                                                           "test_runs": TEST_RUNS, "workers": a.workers,
                                                           "controllers_logged": PROGS},
           "realities": rows, "elapsed_s": elapsed,
           "timing": {"evolve_s_median": float(np.median(evolve_s)), "evolve_s_max": float(np.max(evolve_s)),
                      "diagnose_s": {k: v["diagnose_s"] for k, v in diags.items()},
                      "record_s": {k: v["record_s"] for k, v in diags.items()}}}
    _common.write_json(a.out / f"{name}.json", doc)
    figure(rows, st, a.out / f"{name}.png")
    report(rows, elapsed, float(np.median(evolve_s)))
    return 0


def figure(rows: list[dict], st: dict, path: Path) -> None:
    from gprobot import plot
    plt = plot.plt
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.6))
    x = np.arange(len(rows))
    for j, (lab, col) in enumerate((("nominal", "tab:gray"), ("corrected", "tab:blue"))):
        frac = np.array([r[lab]["survived"] / r[lab]["tests"] for r in rows])
        lo = np.array([r[lab]["wilson95"][0] for r in rows])
        hi = np.array([r[lab]["wilson95"][1] for r in rows])
        xx = x + (j - 0.5) * 0.38
        ax1.bar(xx, 100 * frac, 0.36, color=col, label=f"evolved in {lab} sim",
                yerr=100 * np.vstack([frac - lo, hi - frac]), capsize=3)
        for i, r in enumerate(rows):
            ax1.scatter(np.full(len(r[lab]["per_run_survived"]), xx[i]) + np.linspace(-0.12, 0.12, len(r[lab]["per_run_survived"])),
                        10 * np.array(r[lab]["per_run_survived"]), s=8, color="k", zorder=3)
            ax2.scatter(np.full(len(r[lab]["per_run_mean_survival_s"]), xx[i]),
                        r[lab]["per_run_mean_survival_s"], s=12, color=col, alpha=0.7)
        ax2.bar(xx, [r[lab]["mean_survival_s"] for r in rows], 0.36, color=col, alpha=0.35)
    labels = [r["reality"].replace(";", "\n+ ").replace(":", "\n").replace(",decay_per_min=0", "").replace(",", "\n")
              for r in rows]
    for ax in (ax1, ax2):
        ax.set_xticks(x, labels, fontsize=6)
    for i, r in enumerate(rows):
        ax1.text(i, 103, f"p={min(r['fisher_p_pooled'], 1):.2g}\nrun p={r['permutation_p_per_run']:.2g}",
                 ha="center", fontsize=6)
    ax1.set_ylim(0, 132)
    ax1.set_ylabel("test runs survived in pseudo-reality (%)")
    ax1.set_title(f"Best of each GP run, {TEST_RUNS} tests each (dots: per run; bars: Wilson 95 %)", fontsize=8)
    ax2.set_ylabel("mean survival time (s)")
    ax2.axhline(st["time_limit_s"], color="k", lw=0.5, ls="--")
    ax2.set_title(f"pop {st['population']}, {st['generations']} gen, {st['cases']} cases x {st['time_limit_s']:.0f} s, "
                  f"{st['seeds']} seeds", fontsize=8)
    ax1.legend(loc="upper center", ncol=2, fontsize=7)
    fig.tight_layout()
    plot.save(fig, path)


if __name__ == "__main__":
    sys.exit(main())
