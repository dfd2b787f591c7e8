"""Issue 15 item 3: the paper's counts as a calibration target across its simulator's unknowns.

The paper (Ebner & Zell) gives the counts that a simulator must reproduce -- Fig. 7: 2, 6 and 8
of 20 GP runs with a successful best individual for 1, 2 and 3 fitness cases; 4.4: 0 successful
among 3,750 random individuals and 1 among 75,000 -- but not the simulator's rays per sonar, beam
width, sonar origin or exact corridor.  This script measures those counts across the unknowns:

* rays per sonar (``--rays``, default 1 3 5 9; 1 = the axis only, so the half-angle is moot),
* beam half-angle (``--half-deg``, default 7.5 15 25),
* sonar origin (``--origins``: readings from the robot's centre or from the transducer),
* geometry (``--envs``: ``corridor`` and the readings ``corridor_narrow``, ``corridor_wide``, ``corridor_angled``,
  ``corridor_door``, ``corridor_walls`` in ``envs/``),
* control period (``--periods``, seconds; default only gprobot's 0.1 s, a choice the paper does not make).

Stages, each a set of independent tasks on Dask (``gprobot.runner``), cached one JSON file per task
under ``--cache`` (a stopped call resumes; ``--no-run`` only aggregates the cache):

1. **screen**: 3,750 random individuals (seed ``--seed``, the first seed of ``random_sampling.py``)
   per configuration;
2. **sample**: 75,000 (``--sample-seeds`` 20 seeds of 3,750) for the configurations of ``--finalists``
   (default: those the screen puts inside the paper's 0/3,750 interval and that have survivors, see
   :func:`screen_finalists`);
3. **fig7**: ``--fig7-runs`` GP runs (default 5: a screening size, the paper's is 20) per fitness-case
   count for the configurations of ``--fig7`` (default: as for ``sample``).

Every count is compared with the paper's by its exact 95 % interval and a two-sided Fisher test
(``experiments/_common.py``); "inside" means our rate lies within the paper's Clopper-Pearson interval.
Writes ``figures/paper_calibration.json`` and ``figures/paper_calibration.md`` (the tables).

    nice -n 10 python experiments/paper_calibration.py --workers 2         # screen + finalists
    python experiments/paper_calibration.py --quick                        # CI smoke test
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

RAYS = (1, 3, 5, 9)
HALF_DEG = (7.5, 15.0, 25.0)
ORIGINS = ("centre", "transducer")
ENVS = ("corridor", "corridor_narrow", "corridor_wide", "corridor_angled", "corridor_door", "corridor_walls")
CASES = (1, 2, 3)
PAPER_FIG7 = {1: 2, 2: 6, 3: 8}              # paper 4.2, of 20 runs each
PAPER_SAMPLE = {"first": (0, 3750), "all": (1, 75000)}   # paper 4.4
N_PER_SEED = 3750
KEPT_PROGRAMS = 20                           # strict programs kept per sampling task


# --------------------------------------------------------------------------- configurations
def configurations(rays=RAYS, halves=HALF_DEG, origins=ORIGINS, envs=ENVS, periods=(None,)) -> list[dict]:
    """The grid of unknowns; one ray per sonar has no half-angle (the axis only).  A control period
    of None (or gprobot's own 0.1 s) leaves the configuration's key as it was without the option."""
    from gprobot.config import RobotConfig
    out = []
    for env in envs:
        for origin in origins:
            for r in rays:
                for h in ([None] if r == 1 else halves):
                    for per in periods:
                        c = {"env": env, "origin": origin, "rays": int(r), "half_deg": None if h is None else float(h)}
                        if per is not None and float(per) != RobotConfig.control_period_s:
                            c["period_s"] = float(per)
                        if c not in out:
                            out.append(c)
    return out


def label(c: dict) -> str:
    """A configuration's name, e.g. ``corridor/centre/r5/h15`` (``r1``: no half-angle; ``/p0.5``: a
    control period other than 0.1 s)."""
    s = f"{c['env']}/{c['origin']}/r{c['rays']}"
    s = s if c["half_deg"] is None else f"{s}/h{c['half_deg']:g}"
    return s if c.get("period_s") is None else f"{s}/p{c['period_s']:g}"


def parse_label(text: str) -> dict:
    parts = text.split("/")
    period = None
    if len(parts) > 3 and parts[-1].startswith("p"):
        try:
            period = float(parts.pop().removeprefix("p"))
        except ValueError:
            raise argparse.ArgumentTypeError(f"bad control period in {text!r}") from None
    try:
        env, origin, r = parts[:3]
        rays = int(r.removeprefix("r"))
        half = float(parts[3].removeprefix("h")) if len(parts) > 3 else None
    except (ValueError, IndexError):
        raise argparse.ArgumentTypeError(f"expected ENV/ORIGIN/rN[/hDEG], got {text!r}") from None
    if origin not in ORIGINS or (rays == 1) != (half is None) or len(parts) > 4:
        raise argparse.ArgumentTypeError(f"bad configuration {text!r} (ORIGIN centre|transducer; rN/hDEG, r1 alone)")
    c = {"env": env, "origin": origin, "rays": rays, "half_deg": half}
    if period is not None:
        if not period > 0:
            raise argparse.ArgumentTypeError(f"control period must be positive in {text!r}")
        c["period_s"] = period
    return c


def sim_settings(c: dict, time_limit_s=None):
    """(RobotConfig, SonarConfig, env) of a configuration."""
    import math
    from gprobot.config import RobotConfig, SonarConfig
    extra = {} if time_limit_s is None else {"time_limit_s": time_limit_s}
    if c.get("period_s") is not None:
        extra["control_period_s"] = c["period_s"]
    robot = RobotConfig(sonar_origin=c["origin"], **extra)
    sonar = SonarConfig(rays=c["rays"]) if c["half_deg"] is None else \
        SonarConfig(rays=c["rays"], half_angle_rad=math.radians(c["half_deg"]))
    return robot, sonar, c["env"]


def _config_of(task: dict) -> dict:
    c = {k: task[k] for k in ("env", "origin", "rays", "half_deg")}
    if task.get("period_s") is not None:
        c["period_s"] = task["period_s"]
    return c


# --------------------------------------------------------------------------- tasks
def sample_task(task: dict) -> dict:
    """One seed of random individuals under one configuration (runs in a worker)."""
    import numpy as np
    from gprobot.fitness import strict_success
    from gprobot.sampling import sample
    robot, sonar, env = sim_settings(_config_of(task), task["time_limit_s"])
    c0, t0 = time.process_time(), time.perf_counter()
    res = sample(task["n"], task["seed"], env, 3, "sqrt", robot=robot, sonar=sonar, threads=1)
    cpu, wall = time.process_time() - c0, time.perf_counter() - t0
    strict = np.flatnonzero(res.success_strict)
    b = res.best()
    return {"task": task, "n": res.n, "success": int(res.success.sum()), "strict": int(len(strict)),
            "strict_at": {f"{t:g}": int(strict_success(res.success, res.rs, t).sum())
                          for t in (0.1, 0.25, 0.5, 0.75, 0.9)},
            "mean_survival_s": float(res.survival_s.mean()),
            "best_raw": float(res.raw[b]), "best_program": res.population.sexpr(b),
            "strict_programs": [res.population.sexpr(int(i)) for i in strict[:KEPT_PROGRAMS]],
            "cpu_s": cpu, "wall_s": wall, "code_fingerprint": C.code_fingerprint()}


def gp_task(task: dict) -> dict:
    """One GP run of Fig. 7 under one configuration (runs in a worker)."""
    from dataclasses import replace
    from gprobot import evolve
    from gprobot.config import GPConfig
    from gprobot.sim.simulator import Simulator
    robot, sonar, env = sim_settings(_config_of(task), task["time_limit_s"])
    sim = Simulator(env, cases=task["cases"], robot=robot, sonar=sonar, fitness="sqrt", threads=1)
    cfg = replace(GPConfig(), population=task["population"], generations=task["generations"],
                  fitness="sqrt", fitness_cases=task["cases"])
    c0, t0 = time.process_time(), time.perf_counter()
    res = evolve.run(cfg, sim, seed=task["seed"])
    cpu, wall = time.process_time() - c0, time.perf_counter() - t0
    return {"task": task, "best_program": res.best_program, "best_generation": res.best_generation,
            "best": C.describe_program(sim, res.best_program),
            "any_success": any(h.get("mean_success", 0) > 0 for h in res.history),
            "cpu_s": cpu, "wall_s": wall, "code_fingerprint": C.code_fingerprint()}


def sample_key(t: dict) -> str:
    return f"sample_{label(t).replace('/', '_')}_n{t['n']}_t{t['time_limit_s'] or 300:g}_s{t['seed']}"


def gp_key(t: dict) -> str:
    return (f"gp_{label(t).replace('/', '_')}_c{t['cases']}_p{t['population']}_g{t['generations']}"
            f"_t{t['time_limit_s'] or 300:g}_s{t['seed']}")


# --------------------------------------------------------------------------- statistics
def inside(k: int, n: int, paper_k: int, paper_n: int) -> bool:
    """Our rate k/n lies within the paper's exact 95 % interval."""
    lo, hi = C.clopper_pearson(paper_k, paper_n)
    return lo <= k / n <= hi if n else False


def compare(k: int, n: int, paper_k: int, paper_n: int) -> dict:
    s = C.count_summary(k, n, paper_k, paper_n)
    s["inside_paper_ci"] = inside(k, n, paper_k, paper_n)
    return s


def screen_finalists(screen: dict[str, dict]) -> list[str]:
    """Configurations worth 75,000 samples and Fig. 7 runs: inside the paper's 0/3,750 interval
    (at most 3 strict successes) and not dead (some individual survives every case, so
    evolution has something to find)."""
    hi = C.clopper_pearson(*PAPER_SAMPLE["first"])[1]
    return [lab for lab, r in screen.items()
            if r["strict"] / r["n"] <= hi and r["success"] > 0]


# --------------------------------------------------------------------------- main
def main(argv=None) -> int:
    p = C.parser(__doc__.splitlines()[0], cluster=True)
    p.add_argument("--rays", type=int, nargs="+", default=list(RAYS), help="rays per sonar (default 1 3 5 9)")
    p.add_argument("--half-deg", type=float, nargs="+", default=list(HALF_DEG),
                   help="beam half-angles in degrees (default 7.5 15 25)")
    p.add_argument("--origins", nargs="+", choices=ORIGINS, default=list(ORIGINS), help="sonar origins")
    p.add_argument("--envs", nargs="+", default=list(ENVS), help="environments (default: corridor and its readings)")
    p.add_argument("--periods", type=float, nargs="+", default=[None],
                   help="control periods in seconds (default: gprobot's 0.1 s only)")
    p.add_argument("--stages", nargs="+", choices=("screen", "sample", "fig7"), default=["screen", "sample"],
                   help="what to run (default: screen sample; fig7 is the expensive one)")
    p.add_argument("--finalists", type=parse_label, nargs="+", default=None, metavar="CONFIG",
                   help="configurations for the 75,000 samples (ENV/ORIGIN/rN[/hDEG]; default: from the screen)")
    p.add_argument("--fig7", type=parse_label, nargs="+", default=None, metavar="CONFIG",
                   help="configurations for the Fig. 7 runs (default: the finalists)")
    p.add_argument("--sample-seeds", type=int, default=20, help="seeds of 3,750 for a finalist (paper: 20 = 75,000)")
    p.add_argument("--fig7-runs", type=int, default=5, help="GP runs per fitness-case count (paper: 20)")
    p.add_argument("--cache", type=Path, default=None, help="per-task cache (default OUT/runs/paper_calibration)")
    p.add_argument("--no-run", action="store_true", help="aggregate the cached tasks only")
    args = p.parse_args(argv)
    quick = args.quick
    n, tlim, pop, gens = (40, 20.0, 10, 2) if quick else (N_PER_SEED, None, 75, 50)
    if quick and args.rays == list(RAYS) and args.envs == list(ENVS):
        args.rays, args.half_deg, args.envs = [1, 3], [15.0], ["corridor"]
    seeds = 2 if quick and args.sample_seeds == 20 else args.sample_seeds
    runs = 1 if quick and args.fig7_runs == 5 else args.fig7_runs
    tag = "paper_calibration_quick" if quick else "paper_calibration"
    cache = args.cache or (args.out / "runs" / tag)
    grid = configurations(args.rays, args.half_deg, args.origins, args.envs, args.periods)
    t0 = time.perf_counter()

    def run(tasks, fn, key, desc):
        if args.no_run or not tasks:
            return C.cached_results(tasks, cache, key=key)
        return C.run_jobs(tasks, args.workers, cache, desc=desc, fn=fn, key=key, scheduler=args.scheduler)

    screen_tasks = [{**c, "seed": args.seed, "n": n, "time_limit_s": tlim} for c in grid]
    screen = {label(r["task"]): r for r in
              run(screen_tasks if "screen" in args.stages else [], sample_task, sample_key, "screen (3,750 each)")}
    if "screen" not in args.stages:
        screen = {label(r["task"]): r for r in C.cached_results(screen_tasks, cache, key=sample_key)}
    finalists = [label(c) for c in args.finalists] if args.finalists else screen_finalists(screen)
    fig7_cfgs = [label(c) for c in args.fig7] if args.fig7 else finalists

    sample_tasks = [{**parse_label(lab), "seed": args.seed + s, "n": n, "time_limit_s": tlim}
                    for lab in finalists for s in range(seeds)]
    sampled = run(sample_tasks if "sample" in args.stages else [], sample_task, sample_key, "finalists (75,000 each)")
    if "sample" not in args.stages:
        sampled = C.cached_results(sample_tasks, cache, key=sample_key)
    gp_tasks = [{**parse_label(lab), "seed": args.seed + r, "cases": k, "population": pop, "generations": gens,
                 "time_limit_s": tlim} for lab in fig7_cfgs for r in range(runs) for k in CASES]
    gps = run(gp_tasks if "fig7" in args.stages else [], gp_task, gp_key, "fig7 GP runs")
    if "fig7" not in args.stages:
        gps = C.cached_results(gp_tasks, cache, key=gp_key)
    wall = time.perf_counter() - t0

    doc = aggregate(screen, sampled, gps, seeds)
    doc.update(command=C.command_line(), quick=quick, base_seed=args.seed, individuals_per_seed=n,
               time_limit_s=tlim or 300.0, population=pop, generations=gens, fig7_runs_asked=runs,
               sample_seeds_asked=seeds, finalists=finalists, fig7_configurations=fig7_cfgs, wall_s=wall,
               cache=str(cache))
    C.write_json(args.out / f"{tag}.json", doc)
    (args.out / f"{tag}.md").write_text(tables(doc))
    print(tables(doc))
    print(f"wrote {args.out / (tag + '.json')} and {args.out / (tag + '.md')}")
    return 0


def aggregate(screen: dict, sampled: list, gps: list, seeds: int) -> dict:
    rows = {}
    for lab, r in screen.items():
        rows[lab] = {"config": _config_of(r["task"]),
                     "screen": {"n": r["n"], "success": compare(r["success"], r["n"], *PAPER_SAMPLE["first"]),
                                "strict": compare(r["strict"], r["n"], *PAPER_SAMPLE["first"]),
                                "strict_at": r["strict_at"], "mean_survival_s": r["mean_survival_s"],
                                "best_raw": r["best_raw"], "cpu_s": r["cpu_s"]}}
    by_cfg: dict[str, list] = {}
    for r in sampled:
        by_cfg.setdefault(label(r["task"]), []).append(r)
    for lab, rs in by_cfg.items():
        row = rows.setdefault(lab, {"config": _config_of(rs[0]["task"])})
        nn = sum(r["n"] for r in rs)
        ks, kt = sum(r["success"] for r in rs), sum(r["strict"] for r in rs)
        row["sample"] = {"seeds": sorted(r["task"]["seed"] for r in rs), "complete": len(rs) == seeds, "n": nn,
                         "success": compare(ks, nn, *PAPER_SAMPLE["all"]),
                         "strict": compare(kt, nn, *PAPER_SAMPLE["all"]),
                         "strict_programs": [q for r in rs for q in r["strict_programs"]][:KEPT_PROGRAMS],
                         "cpu_s": sum(r["cpu_s"] for r in rs)}
    g_by: dict[str, list] = {}
    for r in gps:
        g_by.setdefault(label(r["task"]), []).append(r)
    for lab, rs in g_by.items():
        row = rows.setdefault(lab, {"config": _config_of(rs[0]["task"])})
        three = three_case_check(rs)
        f7 = {}
        for k in CASES:
            rk = [r for r in rs if r["task"]["cases"] == k]
            if not rk:
                continue
            m = len(rk)
            in3 = [three[r["best_program"]] for r in rk]
            f7[str(k)] = {"runs": m, "seeds": [r["task"]["seed"] for r in rk],
                          "strict": compare(sum(r["best"]["success_strict"] for r in rk), m, PAPER_FIG7[k], 20),
                          "success": compare(sum(r["best"]["success"] for r in rk), m, PAPER_FIG7[k], 20),
                          "strict_in_3_cases": compare(sum(d["success_strict"] for d in in3), m, PAPER_FIG7[k], 20),
                          "success_in_3_cases": compare(sum(d["success"] for d in in3), m, PAPER_FIG7[k], 20),
                          "best_raw": [r["best"]["raw"] for r in rk],
                          "best_programs": [r["best_program"] for r in rk],
                          "cpu_s": sum(r["cpu_s"] for r in rk)}
        row["fig7"] = f7
    for row in rows.values():
        row["verdict"] = verdict(row)
    return {"experiment": "issue 15 item 3: the paper's counts across the simulator's unknowns",
            "paper": {"fig7_of_20": PAPER_FIG7, "random_sampling": PAPER_SAMPLE},
            "inside_means": "our rate within the paper's exact (Clopper-Pearson) 95 % interval",
            "success_definitions": {"success": "survived 300 s in every case (spec; the paper's words)",
                                    "strict": f"success and R_s <= {C.CIRCLING_RS} in every case (not circling)"},
            "rows": rows}


def three_case_check(rs: list) -> dict[str, dict]:
    """Each best-of-run program in the first three start poses of its configuration (the paper
    presents its simulation results for 3 fitness cases; a 1- or 2-case run's best may fail there)."""
    from gprobot.sim.simulator import Simulator
    t = rs[0]["task"]
    robot, sonar, env = sim_settings(_config_of(t), t["time_limit_s"])
    sim = Simulator(env, cases=3, robot=robot, sonar=sonar, fitness="sqrt", threads=1)
    return {q: C.describe_program(sim, q) for q in {r["best_program"] for r in rs}}


def verdict(row: dict) -> dict:
    """Which of the paper's counts this configuration reproduces (strict and spec), where measured."""
    out = {}
    for kind in ("strict", "success"):
        checks = {}
        if "screen" in row:
            checks["3750"] = row["screen"][kind]["inside_paper_ci"]
        if "sample" in row and row["sample"]["complete"]:
            checks["75000"] = row["sample"][kind]["inside_paper_ci"]
        for k, f in row.get("fig7", {}).items():
            checks[f"fig7_{k}"] = f[kind]["inside_paper_ci"]
        out[kind] = {"checks": checks, "all_inside": bool(checks) and all(checks.values()),
                     "complete": len(checks) == 5}
    return out


def _count(s: dict) -> str:
    mark = "" if s["inside_paper_ci"] else " ✗"
    return f"{s['k']}/{s['n']}{mark}"


def tables(doc: dict) -> str:
    rows = doc["rows"]
    out = ["| configuration | 3,750: survived | 3,750: strict | mean survival s | 75,000: survived | 75,000: strict | "
           "Fig. 7 strict 1 / 2 / 3 cases | Fig. 7 survived 1 / 2 / 3 | Fig. 7 strict in 3 cases | all inside (strict) |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for lab in sorted(rows, key=lambda s: (rows[s]["config"]["env"], rows[s]["config"]["origin"],
                                           rows[s]["config"]["rays"], rows[s]["config"]["half_deg"] or 0,
                                           rows[s]["config"].get("period_s") or 0)):
        r = rows[lab]
        sc, sa, f7 = r.get("screen"), r.get("sample"), r.get("fig7", {})
        f7s = " / ".join(_count(f7[str(k)]["strict"]) if str(k) in f7 else "-" for k in CASES) if f7 else "-"
        f7p = " / ".join(_count(f7[str(k)]["success"]) if str(k) in f7 else "-" for k in CASES) if f7 else "-"
        f73 = " / ".join(_count(f7[str(k)]["strict_in_3_cases"]) if str(k) in f7 else "-" for k in CASES) if f7 else "-"
        v = r["verdict"]["strict"]
        out.append(f"| {lab} | {_count(sc['success']) if sc else '-'} | {_count(sc['strict']) if sc else '-'} | "
                   f"{sc['mean_survival_s']:.0f} | " if sc else f"| {lab} | - | - | - | ")
        part = "" if not sa or sa["complete"] else f" ({len(sa['seeds'])} seed(s) so far)"
        out[-1] += (f"{_count(sa['success']) + part if sa else '-'} | {_count(sa['strict']) + part if sa else '-'} | "
                    f"{f7s} | {f7p} | {f73} | "
                    f"{'yes' if v['all_inside'] and v['complete'] else ('so far' if v['all_inside'] else 'no')} |")
    out.append("")
    out.append("Paper: 0/3,750 and 1/75,000 random; Fig. 7 2, 6, 8 of 20. ✗: outside the paper's exact 95 % interval.")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    sys.exit(main())
