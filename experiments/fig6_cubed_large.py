"""Paper 4.2, Fig. 6: a GP run with raw fitness 1 - D(1 - R_s)^3 in the large environment.

Setting: the large environment, 3 fitness cases, population 75, 50 generations.  The paper's
run produced a "very successful" individual of 131 nodes that keeps turning right and left,
which lets it see thin obstacles that might otherwise be almost invisible; Fig. 6 shows its
paths and the adjusted fitness per generation.  We report the best-of-run individual's paths
(the 3 fitness cases and the other start poses), its size, whether it is successful, how it
turns (fractions of time turning left / right, direction switches per minute), and the best and
mean adjusted fitness per generation.  ``--runs R`` runs seeds ``--seed .. --seed+R-1`` (the
paper shows one run) and plots the best of them; every run is listed in the JSON.  The runs
are independent tasks on Dask (``gprobot.runner``, ``--scheduler``), cached one file each.

    python experiments/fig6_cubed_large.py [--quick] [--seed 1] [--runs 1]
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

PAPER = {"size": 131, "behaviour": "keeps turning right and left, to see the thin obstacles"}


def main(argv=None) -> int:
    p = C.parser(__doc__.splitlines()[0], cluster=True)
    p.add_argument("--runs", type=int, default=1, help="independent runs (paper: 1)")
    p.add_argument("--cache", type=Path, default=None, help="per-run JSON cache (default OUT/runs/fig6)")
    args = p.parse_args(argv)
    quick = args.quick
    pop, gens, tlim = (12, 3, 20.0) if quick else (75, 50, None)
    tag = "fig6_cubed_large_quick" if quick else "fig6_cubed_large"
    cache = args.cache or (args.out / "runs" / ("fig6_quick" if quick else "fig6"))
    jobs = [dict(seed=args.seed + r, world="large", cases=3, fitness="cubed", population=pop,
                 generations=gens, time_limit_s=tlim) for r in range(args.runs)]
    t0 = time.perf_counter()
    results = C.run_jobs(jobs, args.workers, cache, desc="fig6 GP runs", scheduler=args.scheduler)
    wall = time.perf_counter() - t0

    from gprobot.config import RobotConfig
    from gprobot.sim.simulator import Simulator
    robot = RobotConfig() if tlim is None else RobotConfig(time_limit_s=tlim)
    sim5 = Simulator("large", cases=5, robot=robot, fitness="cubed", threads=1)
    best = min(results, key=lambda r: r["best"]["raw"])
    trs = sim5.trajectories(best["best_program"])
    turning = [C.turning_behaviour(t) for t in trs]
    all5 = C.describe_program(sim5, best["best_program"])
    doc = {
        "experiment": "paper 4.2 / Fig. 6: fitness 1 - D(1 - R_s)^3, large environment, 3 cases",
        "command": C.command_line(), "base_seed": args.seed, "seeds": [r["seed"] for r in results],
        "quick": quick, "population": pop, "generations": gens, "time_limit_s": robot.time_limit_s,
        "wall_s": wall, "paper": PAPER,
        "runs": [{"seed": r["seed"], "best_raw": r["best"]["raw"], "best_size": r["best"]["size"],
                  "success": r["best"]["success"], "success_strict": r["best"]["success_strict"],
                  "any_success_strict": r["any_success_strict"], "wall_s": r["wall_s"],
                  "program": r["best_program"]} for r in results],
        "best": {"seed": best["seed"], "generation_found": best["best_generation"], **best["best"],
                 "all_5_starts": {k: all5[k] for k in ("survival_s", "reason", "rs", "success", "success_strict")},
                 "turning_per_start": turning,
                 "switches_per_min_fitness_cases": float(np.mean([t["switches_per_min"] for t in turning[:3]]))},
        "per_generation": {
            "best_adjusted": [h["best_adjusted"] for h in best["history"]],
            "best_so_far_adjusted": [h["best_so_far_adjusted"] for h in best["history"]],
            "mean_adjusted": [h["mean_adjusted"] for h in best["history"]],
            "mean_size": [h["mean_size"] for h in best["history"]],
            "mean_survival_s": [h["mean_survival_s"] for h in best["history"]],
        },
    }
    png = args.out / f"{tag}.png"
    plot(doc, sim5, trs, png)
    doc["figure"] = png.name
    C.write_json(args.out / f"{tag}.json", doc)
    b = doc["best"]
    print(f"best of {len(results)} run(s): seed {b['seed']}, size {b['size']} (paper 131), raw {b['raw']:.4f}, "
          f"successful (strict) {b['success_strict']}, {doc['best']['switches_per_min_fitness_cases']:.1f} "
          f"turn-direction switches per minute")
    print(f"wrote {png} and {png.with_suffix('.json')}")
    return 0


def plot(doc, sim, trs, png):
    import matplotlib.pyplot as plt
    from gprobot import plot as gplot
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.8), gridspec_kw={"width_ratios": [1.2, 1.2, 1]})
    b = doc["best"]
    gplot.paths_figure(sim.world, trs[:3], ax=axes[0],
                       labels=[f"case {k + 1}: {t.survival_s:.0f} s {t.reason}" for k, t in enumerate(trs[:3])])
    axes[0].set_title(f"best individual (seed {b['seed']}): size {b['size']}, raw {b['raw']:.3f}; fitness cases",
                      fontsize=9)
    axes[0].legend(fontsize=6, loc="upper right")
    gplot.paths_figure(sim.world, trs[3:], ax=axes[1],
                       labels=[f"start {k + 4}: {t.survival_s:.0f} s {t.reason}" for k, t in enumerate(trs[3:])])
    axes[1].set_title("the same individual from the other start poses", fontsize=9)
    axes[1].legend(fontsize=6, loc="upper right")
    ax = axes[2]
    g = doc["per_generation"]
    ax.plot(g["best_adjusted"], label="best of generation")
    ax.plot(g["mean_adjusted"], "--", label="population mean")
    ax.set_xlabel("generation")
    ax.set_ylabel("adjusted fitness 1/(1+raw)")
    ax.set_title("Fig. 6 (right): adjusted fitness, fitness 1 - D(1 - R_s)^3", fontsize=9)
    ax.legend(fontsize=7)
    gplot.save(fig, png)


if __name__ == "__main__":
    sys.exit(main())
