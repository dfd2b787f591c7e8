"""``gprobot sample``: the random-sampling baseline of paper 4.4 (see :mod:`gprobot.sampling`)."""
from __future__ import annotations

import argparse

from . import common


def register(p: argparse.ArgumentParser) -> None:
    p.add_argument("-n", "--individuals", type=common.positive_int, default=3750, metavar="N",
                   help="random individuals per seed (default 3750 = one GP run's 75 x 50, paper 4.4)")
    p.add_argument("--seed", type=common.seed_int, default=0, help="first seed (default 0)")
    p.add_argument("--seeds", type=common.positive_int, default=1, metavar="K",
                   help="sample K consecutive seeds, N individuals each (paper: 20 x 3750 = 75000)")
    common.add_sim_options(p)
    p.add_argument("--min-depth", type=common.positive_int, default=2, help="ramped half-and-half minimum depth (2)")
    p.add_argument("--max-depth", type=common.positive_int, default=6, help="ramped half-and-half maximum depth (6)")
    p.add_argument("--threads", type=common.positive_int, default=None,
                   help="simulator threads per seed (default: 1 per worker on a cluster, all cores for one seed)")
    p.add_argument("--workers", type=common.positive_int, default=None, metavar="N",
                   help="worker processes of the local Dask cluster for --seeds K (default: one per core)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="an existing Dask cluster (tcp://HOST:PORT; default $GPROBOT_SCHEDULER, else a local "
                        "cluster; 'inline': no Dask); see docs/cluster.md")
    p.add_argument("--cache", default=None, metavar="DIR",
                   help="keep each finished seed as a JSON file in DIR; a rerun skips them")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def run(args: argparse.Namespace) -> int:
    from .. import runner
    from ..errors import UsageError
    from ..fitness import CIRCLING_RS
    from ..sampling import sample_task
    from ..sim.effects import format_spec, parse_spec
    from ..sim.simulator import Simulator
    if args.min_depth > args.max_depth:
        raise UsageError(f"--min-depth {args.min_depth} exceeds --max-depth {args.max_depth}")
    preset = common.resolve_sim(args)
    world = common.load_world_or_fail(args.env)
    try:      # bad settings fail here, in one line, before any cluster starts
        Simulator(world, cases=args.fitness_cases, robot=preset.robot, sonar=preset.sonar, fitness=args.fitness,
                  effects=args.effects)
        effects = format_spec(parse_spec(args.effects))
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    tasks = [{"n": args.individuals, "seed": s, "env": args.env, "cases": args.fitness_cases,
              "fitness": args.fitness, "min_depth": args.min_depth, "max_depth": args.max_depth,
              "effects": effects, "time_limit_s": None, "sim": preset.name}
             for s in range(args.seed, args.seed + args.seeds)]
    key = (lambda t: f"{world.name}_c{t['cases']}_{t['fitness']}_d{t['min_depth']}-{t['max_depth']}"
                     f"_n{t['n']}_s{t['seed']}_{runner.task_key(t)[:8]}")
    per_seed = runner.run_tasks(sample_task, tasks, cache=args.cache, key=key, desc="random individuals",
                                unit="ind", weight=lambda t: t["n"], scheduler=args.scheduler,
                                workers=args.workers, threads=args.threads, progress=not args.no_progress)
    best = min(per_seed, key=lambda d: d["best"]["raw"])
    doc = {"individuals": sum(d["n"] for d in per_seed), "seeds": [d["seed"] for d in per_seed],
           "simulator": preset.name, "environment": per_seed[0]["world"], "fitness_cases": args.fitness_cases,
           "fitness_function": args.fitness, "depths": [args.min_depth, args.max_depth],
           "circling_rs": CIRCLING_RS,
           "successful": sum(d["successful"] for d in per_seed),
           "successful_strict": sum(d["successful_strict"] for d in per_seed),
           "strict_programs": [p for d in per_seed for p in d["strict_programs"]],
           "best": {**best["best"], "seed": best["seed"]}, "per_seed": per_seed}
    if args.json:
        common.print_json(doc)
        return 0
    b = doc["best"]
    prog = b["program"] if len(b["program"]) <= 200 else b["program"][:197] + "..."
    print(f"sampled   {doc['individuals']} ramped half-and-half individuals (depths {args.min_depth}-{args.max_depth}), "
          f"seeds {doc['seeds'][0]}..{doc['seeds'][-1]}")
    print(f"setting   {doc['environment']}, {args.fitness_cases} fitness case(s), fitness {args.fitness}"
          + ("" if preset.name == "default" else f", simulator {preset.name}"))
    print(f"survived  {doc['successful']} survived every case (spec success); "
          f"{doc['successful_strict']} of them with R_s <= {CIRCLING_RS} in every case (not circling)")
    print(f"best      raw {b['raw']:.6f}  adjusted {b['adjusted']:.6f}  size {b['size']}  seed {b['seed']}  "
          f"successful: {'yes' if b['success_strict'] else 'no'}")
    print(f"          {prog}")
    return 0
