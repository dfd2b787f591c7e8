"""Paper 4.2, Fig. 7 and the fitness-case count: 20 GP runs each with 1, 2 and 3 fitness cases.

Setting (paper 4.2): the small corridor, raw fitness 1 - D(1 - sqrt(R_s)), population 75,
50 generations, tournament 7, 85/10/5 % crossover/reproduction/mutation.  The paper reports
2, 6 and 8 successful individuals out of 20 runs for 1, 2 and 3 cases, shows the paths of the
8 and the adjusted fitness per generation (best run, mean over 20 runs), and names the best
individual of all 20 three-case runs: (IFLTE FR FL TL TR).

Run r (all three case counts) uses seed ``--seed + r``, so the three case counts start from
the same initial populations (a paired design).  Each finished run is cached as JSON under
``--cache``; a stopped full run resumes, and ``--no-run`` aggregates whatever is cached.
The runs are independent tasks on Dask (``gprobot.runner``): a local cluster by default,
``--scheduler tcp://HOST:PORT`` for an existing one (``docs/cluster.md``).

    python experiments/fig7_fitness_cases.py            # full: 60 runs (hours on 2 cores)
    python experiments/fig7_fitness_cases.py --quick    # CI smoke test
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

PAPER_SUCCESS = {1: 2, 2: 6, 3: 8}     # paper 4.2, of 20 runs each
PAPER_BEST = "(IFLTE FR FL TL TR)"
CASES = (1, 2, 3)


def main(argv=None) -> int:
    p = C.parser(__doc__.splitlines()[0], cluster=True)
    p.add_argument("--runs", type=int, default=20, help="runs per fitness-case count (paper: 20)")
    p.add_argument("--cache", type=Path, default=None, help="per-run JSON cache (default OUT/runs/fig7)")
    p.add_argument("--no-run", action="store_true", help="aggregate the cached runs only")
    args = p.parse_args(argv)
    quick = args.quick
    pop, gens, tlim = (12, 3, 20.0) if quick else (75, 50, None)
    runs = 2 if quick and args.runs == 20 else args.runs
    tag = "fig7_quick" if quick else "fig7"
    cache = args.cache or (args.out / "runs" / tag)
    jobs = [dict(seed=args.seed + r, world="corridor", cases=k, fitness="sqrt", population=pop,
                 generations=gens, time_limit_s=tlim) for r in range(runs) for k in CASES]
    t0 = time.perf_counter()
    if args.no_run:
        results = C.cached_results(jobs, cache)
    else:
        results = C.run_jobs(jobs, args.workers, cache, desc="fig7 GP runs", scheduler=args.scheduler)
    wall = time.perf_counter() - t0
    doc = aggregate(results, quick, tlim)
    doc.update(command=C.command_line(), base_seed=args.seed, runs_asked=runs, wall_s=wall,
               population=pop, generations=gens, time_limit_s=tlim or 300.0, cache=str(cache))
    paths_png = args.out / f"{tag}_paths.png"
    fit_png = args.out / f"{tag}_fitness.png"
    plot(doc, results, paths_png, fit_png, tlim)
    doc["figures"] = [paths_png.name, fit_png.name]
    C.write_json(args.out / f"{tag}.json", doc)
    for k in CASES:
        t = doc["table"][str(k)]
        print(f"{k} case(s): {t['runs']} runs; best-of-run successful (strict) "
              f"{t['best_success_strict']['k']}/{t['runs']} (paper {PAPER_SUCCESS[k]}/20); "
              f"survived (spec) {t['best_success']['k']}/{t['runs']}")
    print(f"wrote {args.out / (tag + '.json')}, {paths_png}, {fit_png}")
    return 0


def aggregate(results: list[dict], quick: bool, tlim) -> dict:
    from gprobot.config import RobotConfig
    from gprobot.sim.simulator import Simulator
    robot = RobotConfig() if tlim is None else RobotConfig(time_limit_s=tlim)
    table = {}
    all5 = Simulator("corridor", cases=5, robot=robot, threads=1)
    for k in CASES:
        rs = [r for r in results if r["job"]["cases"] == k]
        n = len(rs)
        n_spec = sum(r["best"]["success"] for r in rs)
        n_strict = sum(r["best"]["success_strict"] for r in rs)
        n_any = sum(r["any_success_strict"] for r in rs)
        n_any_spec = sum(r["any_success"] for r in rs)
        gen5 = [C.describe_program(all5, r["best_program"]) for r in rs]
        n_gen5 = sum(g["success_strict"] for g in gen5)
        paper_n = 20 if n else None
        table[str(k)] = {
            "runs": n, "seeds": [r["seed"] for r in rs],
            "best_success_strict": C.count_summary(n_strict, n, PAPER_SUCCESS[k], paper_n),
            "best_success": C.count_summary(n_spec, n, PAPER_SUCCESS[k], paper_n),
            "any_individual_success_strict": C.count_summary(n_any, n),
            "any_individual_success": C.count_summary(n_any_spec, n),
            "best_success_strict_all_5_starts": C.count_summary(n_gen5, n),
            "best_raw": [r["best"]["raw"] for r in rs],
            "best_size": [r["best"]["size"] for r in rs],
            "best_programs": [r["best_program"] for r in rs],
            "wall_s": [r["wall_s"] for r in rs],
            "simulated_fraction": [r["simulated"] / max(r["requested"], 1) for r in rs],
        }
    paper_best = {}
    for k in CASES:
        sim = Simulator("corridor", cases=k, robot=robot, threads=1)
        paper_best[str(k)] = C.describe_program(sim, PAPER_BEST)
    paper_best["all_5_starts"] = C.describe_program(all5, PAPER_BEST)
    three = [r for r in results if r["job"]["cases"] == 3]
    best_run = min(three, key=lambda r: r["best"]["raw"]) if three else None
    curves = {}
    for k in CASES:
        rs = [r for r in results if r["job"]["cases"] == k]
        if rs:
            curves[str(k)] = {
                "mean_best_adjusted": np.mean([[h["best_adjusted"] for h in r["history"]] for r in rs], axis=0).tolist(),
                "mean_best_so_far_adjusted": np.mean([[h["best_so_far_adjusted"] for h in r["history"]] for r in rs], axis=0).tolist(),
                "mean_mean_adjusted": np.mean([[h["mean_adjusted"] for h in r["history"]] for r in rs], axis=0).tolist(),
                "mean_success_fraction": np.mean([[h["mean_success_strict"] for h in r["history"]] for r in rs], axis=0).tolist(),
            }
    return {
        "experiment": "paper 4.2 / Fig. 7: 1, 2, 3 fitness cases, small corridor, fitness sqrt",
        "quick": quick,
        "success_definitions": {
            "success": "survived the full time limit in every fitness case (spec b21.md)",
            "success_strict": f"success and R_s <= {C.CIRCLING_RS} in every case (not a circler)",
        },
        "paper_success_of_20": PAPER_SUCCESS,
        "table": table,
        "paper_best_individual": paper_best,
        "best_run_3_cases": None if best_run is None else {
            "seed": best_run["seed"], "program": best_run["best_program"], "best": best_run["best"],
            "best_generation": best_run["best_generation"],
            "best_adjusted_per_generation": [h["best_adjusted"] for h in best_run["history"]],
            "best_so_far_adjusted_per_generation": [h["best_so_far_adjusted"] for h in best_run["history"]],
        },
        "curves": curves,
    }


def plot(doc, results, paths_png, fit_png, tlim):
    import matplotlib.pyplot as plt
    from gprobot import plot as gplot
    from gprobot.config import RobotConfig
    from gprobot.sim.simulator import Simulator
    robot = RobotConfig() if tlim is None else RobotConfig(time_limit_s=tlim)
    sim = Simulator("corridor", cases=3, robot=robot, threads=1)
    three = sorted([r for r in results if r["job"]["cases"] == 3], key=lambda r: r["best"]["raw"])
    shown = [r for r in three if r["best"]["success_strict"]]
    title_what = "successful (strict) best-of-run individuals, 3 cases"
    if not shown:
        shown, title_what = three[:4], "best-of-run individuals (none successful), 3 cases"
    ncol = 2
    nrow = max(1, (len(shown) + ncol - 1) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(12, 2.1 * nrow + 0.6), squeeze=False)
    for ax, r in zip(axes.flat, shown):
        trs = sim.trajectories(r["best_program"])
        gplot.paths_figure(sim.world, trs, ax=ax)
        ax.set_title(f"seed {r['seed']}: size {r['best']['size']}, raw {r['best']['raw']:.3f}", fontsize=8)
        ax.set_xlabel("")
        ax.set_ylabel("")
    for ax in list(axes.flat)[len(shown):]:
        ax.axis("off")
    fig.suptitle(f"Fig. 7 (left): {title_what}; {len(shown)} shown", fontsize=10)
    gplot.save(fig, paths_png)

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    ax = axes[0]
    br = doc["best_run_3_cases"]
    if br:
        g = np.arange(len(br["best_adjusted_per_generation"]))
        ax.plot(g, br["best_adjusted_per_generation"], label=f"best run (seed {br['seed']}): best of generation")
        c3 = doc["curves"]["3"]
        ax.plot(g, c3["mean_best_adjusted"], label=f"mean over {doc['table']['3']['runs']} runs: best of generation")
        ax.plot(g, c3["mean_mean_adjusted"], "--", label="mean over runs: population mean")
    ax.set_xlabel("generation")
    ax.set_ylabel("adjusted fitness 1/(1+raw)")
    ax.set_title("Fig. 7 (right): 3 fitness cases", fontsize=9)
    ax.legend(fontsize=7)
    ax = axes[1]
    for k in CASES:
        c = doc["curves"].get(str(k))
        if c:
            ax.plot(c["mean_best_so_far_adjusted"], label=f"{k} case(s): mean best-so-far")
    ax.set_xlabel("generation")
    ax.set_ylabel("adjusted fitness")
    ax.set_title("mean over runs, by number of fitness cases", fontsize=9)
    ax.legend(fontsize=7)
    gplot.save(fig, fit_png)


if __name__ == "__main__":
    sys.exit(main())
