"""Fig. 9-like: an evolution on the (emulated) B21r, best adjusted fitness and mean survival per generation.

Paper 4.3, Fig. 9: "Adjusted fitness of the best individual for each
generation for the experiment with the real mobile robot (left). Average
survival time of the individuals for every generation (right)."  Here the GP
engine (``gprobot.evolve.run``) evaluates every individual with
``gprobot.b21.robot_fitness`` - the real bridge over a pty against the
emulator, with the paper's reposition between cases and the append-only
evaluation journal, so the run can be stopped and resumed (``--resume``).

The paper's run (75 individuals, 50 generations, 2 cases of up to 300 s)
took 197 hours; the defaults here are far smaller, and ``--quick`` smaller
still (6 individuals, 3 generations, 1 case of 4 s).

    python experiments/robot_fig9.py --quick
    python experiments/robot_fig9.py --population 20 --generations 10 --cases 2 --time-limit 30

Writes ``figures/robot_fig9.png`` and ``figures/robot_fig9.json``; the run
(checkpoint, stats, journal, run logs) goes to ``figures/runs/robot_fig9/``.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--env", default="corridor")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--population", type=int, default=12)
    ap.add_argument("--generations", type=int, default=6)
    ap.add_argument("--cases", type=int, default=2)
    ap.add_argument("--time-limit", type=float, default=20.0)
    ap.add_argument("--time-scale", type=float, default=1.0)
    ap.add_argument("--resume", action="store_true", help="continue the run in the output directory")
    ap.add_argument("--out", default=str(ROOT / "figures" / "robot_fig9"))
    args = ap.parse_args(argv)
    if args.quick:
        args.population, args.generations, args.cases, args.time_limit = 6, 3, 1, 4.0
    sys.setswitchinterval(0.0005)

    import dataclasses

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gprobot import config, evolve
    from gprobot.b21.emulator import Emulator
    from gprobot.b21.guards import Clock
    from gprobot.b21.robot_fitness import make_robot_fitness
    from gprobot.sim.world import load_world

    world = load_world(args.env)
    out = Path(args.out)
    run_dir = out.parent / "runs" / out.name
    if run_dir.exists() and not args.resume:
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    cfg = dataclasses.replace(config.GPConfig(), population=args.population, generations=args.generations,
                              tournament_size=min(7, args.population), fitness_cases=args.cases)
    clock = Clock(args.time_scale)
    emu = Emulator(world, clock=clock, seed=args.seed)
    url = emu.start()
    fit = make_robot_fitness(url, run_dir, args.cases, args.env, cfg.fitness, time_scale=args.time_scale,
                             time_limit_s=args.time_limit,
                             progress=lambda s: print("  " + s, file=sys.stderr, flush=True))
    try:
        result = evolve.run(cfg, fit, args.seed, run_dir, resume=args.resume,
                            progress=lambda g, st: print(f"generation {g}: best adjusted "
                                                         f"{st['best_adjusted']:.3f}, mean survival "
                                                         f"{st.get('mean_survival_s', float('nan')):.1f} s",
                                                         file=sys.stderr, flush=True),
                            settings={"robot": url, "env": args.env, "time_limit_s": args.time_limit})
    finally:
        fit.close()
        emu.stop()
    stats = [json.loads(line) for line in (run_dir / "stats.jsonl").read_text().splitlines() if line.strip()]
    gens = [s["generation"] for s in stats]
    from matplotlib.ticker import MaxNLocator
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.2))
    for ax in (a, b):
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    a.plot(gens, [s["best_adjusted"] for s in stats], "o-")
    a.set_xlabel("generation")
    a.set_ylabel("adjusted fitness of the best")
    a.set_ylim(0.5, 1.0)
    b.plot(gens, [s.get("mean_survival_s", float("nan")) for s in stats], "o-", color="C1")
    b.set_xlabel("generation")
    b.set_ylabel("mean survival (s)")
    b.set_ylim(0, args.time_limit * 1.05)
    fig.suptitle(f"evolution on the emulated B21r: population {args.population}, {args.cases} case(s) of "
                 f"{args.time_limit:g} s", fontsize=9)
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=150)
    doc = {"schema": 1, "figure": "robot_fig9", "environment": world.name, "seed": args.seed,
           "population": args.population, "generations": args.generations, "cases": args.cases,
           "time_limit_s": args.time_limit, "time_scale": args.time_scale,
           "best_program": result.best_program, "evaluations_journaled": len(fit.journal.entries),
           "unsafe": len(emu.unsafe),
           "per_generation": [{"generation": s["generation"], "best_adjusted": s["best_adjusted"],
                               "mean_survival_s": s.get("mean_survival_s")} for s in stats],
           "command": " ".join(["python", "experiments/robot_fig9.py"] + (argv or sys.argv[1:]))}
    out.with_suffix(".json").write_text(json.dumps(doc, indent=1) + "\n")
    print(f"best {result.best_program[:80]} -> {out.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
