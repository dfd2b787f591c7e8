"""``gprobot eval PROGRAM``: fitness, survival, R_s and why each case ended."""
from __future__ import annotations

import argparse

from ..config import DEFAULT_ENV, DEFAULT_SIM, GPConfig
from . import common

SHOWN_PROGRAM_CHARS = 200      # a longer program is cut in the text summary (--json has it whole)
TITLE_PROGRAM_CHARS = 80       # ... and in the plot's title


def register(p: argparse.ArgumentParser) -> None:
    p.add_argument("program", metavar="PROGRAM",
                   help="an s-expression such as '(IFLTE FR FL TL TR)', or a file holding one")
    common.add_sim_options(p)
    p.add_argument("--seed", type=common.seed_int, default=0,
                   help="seed of the random effects (noise); the nominal simulator ignores it")
    p.add_argument("--plot", metavar="PATH", help="draw the environment and the path of every case (PNG)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def evaluate(program_text: str, env: str = DEFAULT_ENV, cases: int = GPConfig.fitness_cases,
             fitness: str = GPConfig.fitness, effects: str = "none", seed: int = 0, sim: str = DEFAULT_SIM):
    """Evaluate one program under the simulator preset ``sim``; returns (document, simulator, trajectories)."""
    from ..errors import UsageError
    from ..fitness import adjusted, unbalanced_turning
    from ..outcome import TIME_LIMIT
    from ..sim.effects import format_spec
    from ..sim.simulator import Simulator

    prog = common.parse_program(program_text)
    preset = common.sim_preset_or_fail(sim)
    world = common.load_world_or_fail(env)
    try:
        sim = Simulator(world, cases=cases, robot=preset.robot, sonar=preset.sonar, effects=effects,
                        fitness=fitness, seed=seed)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    trs = sim.trajectories(prog)
    T = sim.robot.time_limit_s
    w = sim.robot.turn_rate_rps
    per_case = []
    for c, tr in enumerate(trs):
        rs = float(unbalanced_turning(tr.survival_s, tr.rotation_sum_rad, w))
        per_case.append({"case": c, "start_pose": [float(v) for v in tr.start_pose],
                         "survival_s": round(tr.survival_s, 6), "R_s": rs, "raw": tr.raw,
                         "reason": tr.reason, "survived": tr.reason == TIME_LIMIT,
                         "end_pose": [float(v) for v in tr.pose[-1]]})
    raw = sum(c["raw"] for c in per_case) / len(per_case)
    doc = {"program": prog.sexpr, "size": prog.size, "depth": prog.depth,
           "simulator": preset.name, "environment": world.name, "fitness_function": fitness, "effects": format_spec(sim.effects),
           "time_limit_s": T, "raw_fitness": raw, "adjusted_fitness": float(adjusted(raw)),
           "successful": all(c["survived"] for c in per_case), "cases": per_case}
    return doc, sim, trs


def run(args: argparse.Namespace) -> int:
    preset = common.resolve_sim(args)
    doc, sim, trs = evaluate(common.read_program(args.program), args.env, args.fitness_cases,
                             args.fitness, args.effects, args.seed, preset.name)
    if args.plot:
        from .. import plot
        labels = [f"case {c['case']}: {c['survival_s']:.1f} s, {c['reason']}" for c in doc["cases"]]
        fig = plot.paths_figure(sim.world, trs, f"{doc['program'][:TITLE_PROGRAM_CHARS]}  raw {doc['raw_fitness']:.4f}",
                                labels)
        doc["plot"] = str(plot.save(fig, args.plot))
    if args.json:
        common.print_json(doc)
        return 0
    print(f"program   {common.shorten(doc['program'], SHOWN_PROGRAM_CHARS)}")
    print(f"          size {doc['size']}, depth {doc['depth']}")
    print(f"setting   {doc['environment']}, {len(doc['cases'])} fitness case(s), fitness {doc['fitness_function']}, "
          f"effects {doc['effects']}" + ("" if preset.name == DEFAULT_SIM else f", simulator {preset.name}"))
    print(f"fitness   raw {doc['raw_fitness']:.6f}   adjusted {doc['adjusted_fitness']:.6f}   "
          f"successful: {'yes' if doc['successful'] else 'no'}")
    print("case  survival_s    R_s     raw      reason")
    for c in doc["cases"]:
        print(f"{c['case']:>4}  {c['survival_s']:>10.1f}  {c['R_s']:.4f}  {c['raw']:.4f}   {c['reason']}")
    if args.plot:
        print(f"plot      {doc['plot']}")
    return 0
