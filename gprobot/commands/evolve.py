"""``gprobot evolve``: a GP run in the simulator (or on a robot), checkpointed every generation."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from ..config import ROBUST_POSES, GPConfig, RobotConfig, RobustConfig
from . import common

DEFAULT_SEED = 1          # the seed of a run given none
SHOWN_PROGRAM_CHARS = 300  # a longer best program is cut in the summary (best.sexpr has it whole)


def register(p: argparse.ArgumentParser) -> None:
    p.description = ("Evolve a corridor-following controller with Koza-style tree GP. The defaults are "
                     f"the paper's simulated setup: the small corridor, {GPConfig.fitness_cases} fitness cases, "
                     f"population {GPConfig.population}, {GPConfig.generations} generations, "
                     "fitness 1 - D(1 - sqrt(R_s)).")
    common.add_sim_options(p)
    p.add_argument("--population", type=common.positive_int, default=None, metavar="N",
                   help=f"population size (default: {GPConfig.population}, the paper's)")
    p.add_argument("--generations", type=common.positive_int, default=None, metavar="N",
                   help=f"number of generations (default: {GPConfig.generations}, the paper's)")
    p.add_argument("--elitism", type=int, default=None, metavar="K",
                   help=f"copy the best K unchanged into each generation (default: {GPConfig.elitism}, as the paper)")
    p.add_argument("--seed", type=common.seed_int, default=None,
                   help=f"one seed fixes the whole run (default: {DEFAULT_SEED})")
    p.add_argument("--out", metavar="DIR", help="run directory (default: runs/evolve-<time>-seed<seed>)")
    p.add_argument("--threads", type=common.positive_int, default=None, metavar="N",
                   help="worker threads for the simulator (default: all cores); never changes results")
    p.add_argument("--robust", metavar="SPEC", default=None,
                   help="evaluate every individual across a set of simulator configurations: "
                        "grid:EFFECT:param=a|b|c;..., random:N:EFFECT:param=lo..hi;... or DIAGNOSIS.json[:N] "
                        "(N draws of the fitted magnitudes; a diagnosis that used a learned effect adds its "
                        "file, relative to the diagnosis, to every draw) (docs/robust.md)")
    p.add_argument("--robust-rule", metavar="RULE", default=None,
                   help="with --robust: aggregate the configurations' fitness by mean, worst or qP "
                        "(default: q0.25: good in 3 of 4 configurations)")
    p.add_argument("--robust-poses", choices=ROBUST_POSES, default=None,
                   help="with --robust: every configuration on the same fitness cases (shared, the default); "
                        "each configuration on its own jittered start poses from the seed, cycling through all "
                        "the environment's start positions (per-configuration); or every configuration on the "
                        "union of those poses, at least RobustConfig.all_min_poses = "
                        f"{RobustConfig.all_min_poses} of them (all: K times the cost; docs/robust.md)")
    p.add_argument("--validate", type=int, default=None, metavar="N",
                   help="champion validation: re-evaluate the last generation's top "
                        f"{GPConfig.validation_candidates} and the best so far on N fresh start poses "
                        "(never training ones; same simulator or robust set) and report the best there as the "
                        f"champion (default: {GPConfig.validation_cases}, off; docs/gp.md)")
    p.add_argument("--validate-candidates", type=int, default=None, metavar="K",
                   help=f"with --validate: how many of the last generation to re-evaluate "
                        f"(default: {GPConfig.validation_candidates})")
    p.add_argument("--resume", metavar="DIR",
                   help="continue the run in DIR with the settings stored there (give no other settings)")
    p.add_argument("--robot", metavar="URL",
                   help="evaluate on a B21r (or the emulator) at this serial URL instead of the simulator")
    p.add_argument("--robot-time-limit", type=float, default=None, metavar="S",
                   help=f"with --robot: length of a fitness case in seconds (default: {RobotConfig.time_limit_s:g}, "
                        "the paper's)")
    p.add_argument("--robot-time-scale", type=float, default=None, metavar="X",
                   help="with --robot: the emulator's time scale (1 for a real robot)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-memo", action="store_true",
                   help="simulate every period (no behavioural memo; same results, slower: for benchmarks)")


_SETTING_FLAGS = ("sim", "env", "fitness_cases", "fitness", "effects", "population", "generations", "elitism",
                  "seed", "out", "robot", "robot_time_limit", "robot_time_scale", "robust", "robust_rule",
                  "robust_poses", "validate", "validate_candidates")


def _check_resume_alone(args) -> None:
    from ..errors import UsageError
    defaults = argparse.ArgumentParser()
    register(defaults)
    given = [f"--{k.replace('_', '-')}" for k in _SETTING_FLAGS
             if getattr(args, k) != defaults.get_default(k)]
    if given:
        raise UsageError(f"--resume continues a run with its stored settings; do not also give {', '.join(given)}")


def _settings_from(args) -> tuple:
    import dataclasses
    from ..sim.effects import format_spec, parse_spec
    from ..errors import UsageError
    cfg = GPConfig()
    overrides = {"fitness": args.fitness, "fitness_cases": args.fitness_cases}
    if args.population is not None:
        overrides["population"] = args.population
    if args.generations is not None:
        overrides["generations"] = args.generations
    if args.elitism is not None:
        overrides["elitism"] = args.elitism
    from ..config import MAX_VALIDATION_CASES
    if args.validate is not None and not 0 <= args.validate <= MAX_VALIDATION_CASES:
        raise UsageError(f"--validate N takes 0 (off) to {MAX_VALIDATION_CASES} validation cases, got {args.validate}")
    if args.validate_candidates is not None and args.validate_candidates < 1:
        raise UsageError(f"--validate-candidates K must be at least 1, got {args.validate_candidates}")
    if args.validate_candidates is not None and not args.validate:
        raise UsageError("--validate-candidates goes with --validate N (N >= 1)")
    if args.validate is not None:
        overrides["validation_cases"] = args.validate
    if args.validate_candidates is not None:
        overrides["validation_candidates"] = args.validate_candidates
    try:
        cfg = dataclasses.replace(cfg, **overrides)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if not args.robot and (args.robot_time_limit is not None or args.robot_time_scale is not None):
        raise UsageError("--robot-time-limit and --robot-time-scale go with --robot URL")
    for name in ("robot_time_limit", "robot_time_scale"):
        v = getattr(args, name)
        if v is not None and not v > 0:
            raise UsageError(f"--{name.replace('_', '-')} must be positive, got {v}")
    preset = common.resolve_sim(args)
    if args.robot and preset.name != "default":
        raise UsageError("--sim chooses the simulator's setting; it cannot go with --robot")
    settings = {"sim": preset.name, "env": args.env, "effects": format_spec(parse_spec(args.effects)), "robot": args.robot,
                "robot_time_limit_s": args.robot_time_limit, "robot_time_scale": args.robot_time_scale}
    seed = DEFAULT_SEED if args.seed is None else args.seed
    if cfg.validation_cases and args.robot:
        raise UsageError("--validate re-evaluates in the simulator; it cannot go with --robot")
    if args.robust is not None and args.robot:
        raise UsageError("--robust evaluates in the simulator; it cannot go with --robot")
    if args.robust is not None and preset.name != "default":
        raise UsageError("--robust runs its configurations around the default simulator; it cannot go with "
                         f"--sim {preset.name} yet")
    from .. import robust
    settings.update(robust.cli_settings(args.robust, args.robust_rule, seed, args.robust_poses))
    return settings, cfg, seed


def _fitness_for(settings: dict, cfg, seed: int, threads, out_dir: Path, memo: bool = True):
    from ..errors import UsageError
    from ..sim.simulator import Simulator
    if settings.get("robot"):
        try:
            from ..b21.robot_fitness import make_robot_fitness
        except ImportError:
            raise UsageError("evolution on a robot is not available in this installation") from None
        extra = {}
        if settings.get("robot_time_limit_s") is not None:
            extra["time_limit_s"] = settings["robot_time_limit_s"]
        if settings.get("robot_time_scale") is not None:
            extra["time_scale"] = settings["robot_time_scale"]
        return make_robot_fitness(settings["robot"], out_dir, cfg.fitness_cases, settings["env"],
                                  fitness=cfg.fitness, **extra)
    world = common.load_world_or_fail(settings["env"])
    preset = common.sim_preset_or_fail(settings.get("sim", "default"))   # runs from before --sim: default
    if settings.get("robust"):
        from .. import robust
        return robust.fitness_from_settings(settings, world, cfg, seed, threads, memo=memo)
    try:
        return Simulator(world, cases=cfg.fitness_cases, robot=preset.robot, sonar=preset.sonar,
                         effects=settings["effects"], fitness=cfg.fitness, seed=seed, threads=threads, memo=memo)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def _validation_for(settings: dict, cfg, seed: int, threads, memo: bool = True):
    """Champion validation's fitness (None when ``cfg.validation_cases`` is 0)."""
    if not cfg.validation_cases or settings.get("robot"):
        return None
    from .. import robust
    world = common.load_world_or_fail(settings["env"])
    preset = common.sim_preset_or_fail(settings.get("sim", "default"))
    return robust.validation_fitness(settings, world, cfg, seed, threads, memo, robot=preset.robot, sonar=preset.sonar)


def run(args: argparse.Namespace) -> int:
    from .. import checkpoint as ckpt
    from .. import evolve
    from ..errors import UsageError

    if args.resume:
        _check_resume_alone(args)
        out_dir = Path(args.resume)
        state = ckpt.load(out_dir / ckpt.FILENAME)
        cfg, seed, settings = state.config, state.seed, state.settings or {}
        if "env" not in settings:
            raise UsageError(f"{out_dir}: the checkpoint was not written by 'gprobot evolve' (no settings)")
    else:
        settings, cfg, seed = _settings_from(args)
        out_dir = Path(args.out) if args.out else Path("runs") / f"evolve-{time.strftime('%Y%m%d-%H%M%S')}-seed{seed}"
        if (out_dir / ckpt.FILENAME).exists():
            raise UsageError(f"{out_dir} already holds a run", hint=f"continue it with: gprobot evolve --resume {out_dir}")
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UsageError(f"cannot create run directory {out_dir}: {exc.strerror or exc}") from None
    fitness = _fitness_for(settings, cfg, seed, args.threads, out_dir, memo=not args.no_memo)
    validation = _validation_for(settings, cfg, seed, args.threads, memo=not args.no_memo)

    from tqdm import tqdm
    bar = tqdm(total=cfg.generations, initial=state.generation + 1 if args.resume else 0, desc="generations",
               unit="gen", file=sys.stderr, dynamic_ncols=True, leave=True, disable=args.no_progress)

    def progress(g, stats):
        bar.update(1)
        bar.set_postfix(best_adj=f"{stats['best_so_far_adjusted']:.4f}",
                        survival=f"{stats.get('mean_survival_s', float('nan')):.0f}s")

    t0 = time.perf_counter()
    try:
        result = evolve.run(cfg, fitness, seed, out_dir, resume=bool(args.resume), progress=progress,
                            settings=None if args.resume else settings, validation=validation)
    finally:
        bar.close()
        close = getattr(fitness, "close", None)     # the robot fitness holds a serial link
        if callable(close):
            close()
    wall = time.perf_counter() - t0
    _summary(result, cfg, settings, seed, out_dir, wall)
    return 0


def _summary(result, cfg, settings, seed, out_dir: Path, wall_s: float) -> None:
    from ..commands.eval import evaluate
    last = result.history[-1]
    if result.already_finished:
        print(f"run in {out_dir} had already finished all {result.generations} generations")
    where = f"robot {settings['robot']}" if settings.get("robot") else f"simulator, {settings['env']}"
    print(f"gprobot evolve: {where}, {cfg.fitness_cases} case(s), fitness {cfg.fitness}, "
          f"population {cfg.population}, {result.generations} generations, seed {seed}, effects {settings.get('effects', 'none')}"
          + ("" if settings.get("sim", "default") == "default" else f", simulator {settings['sim']}"))
    from .. import robust
    if robust.summary_line(settings):
        print(robust.summary_line(settings))
    prog = result.best_program
    print(f"best      {common.shorten(prog, SHOWN_PROGRAM_CHARS)}")
    print(f"          found in generation {result.best_generation}; raw {result.best_raw:.6f}, "
          f"adjusted {result.best_adjusted:.6f}")
    if not settings.get("robot"):
        doc, _, _ = evaluate(prog, settings["env"], cfg.fitness_cases, cfg.fitness,
                             settings.get("effects", "none"), seed, settings.get("sim", "default"))
        print(f"          size {doc['size']}, depth {doc['depth']}, successful: {'yes' if doc['successful'] else 'no'}")
        for c in doc["cases"]:
            print(f"          case {c['case']}: survived {c['survival_s']:.1f} s, R_s {c['R_s']:.3f}, {c['reason']}")
    print(f"last gen  best adjusted {last['best_adjusted']:.4f}, mean adjusted {last['mean_adjusted']:.4f}, "
          f"mean size {last['mean_size']:.1f}" +
          (f", mean survival {last['mean_survival_s']:.1f} s" if "mean_survival_s" in last else ""))
    champ = result.champion
    if champ is not None:
        where = "the best so far" if champ.index == 0 else f"candidate {champ.index} of the last generation's top {len(champ.candidates) - 1}"
        print(f"champion  {common.shorten(champ.program, SHOWN_PROGRAM_CHARS)}")
        print(f"          {where}; validation raw {champ.validation_raw:.6f} on {champ.validation_cases} fresh start "
              f"poses (best so far: {champ.validation_raw_all[0]:.6f}), training raw {champ.training_raw:.6f}")
    if wall_s > 0:
        print(f"time      {wall_s:.1f} s" + (f" (champion validation {champ.seconds:.2f} s of it)" if champ else ""))
    print(f"records   {out_dir}/stats.jsonl, {out_dir}/best.sexpr, {out_dir}/checkpoint.npz"
          + (f", {out_dir}/champion.sexpr, {out_dir}/validation.json" if champ else ""))
