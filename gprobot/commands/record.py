"""``gprobot record``: run logs from a pseudo-reality (a simulator with hidden effects)."""
from __future__ import annotations

import argparse

from .common import add_sim_preset_option, positive_int, seed_int


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("programs", nargs="+", metavar="PROGRAM",
                        help="controller s-expression(s) or file(s) holding one")
    parser.add_argument("--effects", default="none",
                        help="hidden effects, e.g. 'specular:critical_deg=20;latency:latency_s=0.3' "
                             "(default none: the nominal simulator)")
    parser.add_argument("--blind", type=seed_int, default=None, metavar="SEED",
                        help="draw the effects and magnitudes from SEED; the truth goes only to the sealed file")
    parser.add_argument("--runs", type=positive_int, default=5, help="runs (start poses) per program")
    parser.add_argument("--log", required=True, metavar="DIR", help="directory for the run logs (must be empty)")
    parser.add_argument("--truth", default=None, metavar="FILE",
                        help="sealed truth file (default: DIR.truth.json beside the directory)")
    add_sim_preset_option(parser)
    parser.add_argument("--env", default=None, help="environment id or file (default: the --sim preset's, corridor)")
    parser.add_argument("--seed", type=seed_int, default=0, help="seed of noise, start jitter and tracker noise")
    parser.add_argument("--tracker", type=float, nargs="?", const=0.005, default=None, metavar="SIGMA",
                        help="also log a tracker pose with Gaussian noise SIGMA (m and rad; default 0.005)")
    parser.add_argument("--time-limit", type=float, default=None, metavar="S",
                        help="case length in seconds (default 300, the paper's)")


def run(args) -> int:
    from ..errors import UsageError
    from ..gap import recorder
    from ..sim import effects as fx
    from .common import parse_program, read_program
    programs = []
    for i, text in enumerate(args.programs):
        src = read_program(text)
        programs.append(parse_program(src, f"program {i + 1}").sexpr)
    if args.blind is not None:
        if args.effects not in ("none", ""):
            raise UsageError("--blind draws the effects itself; do not also give --effects")
        kind, effects = recorder.draw_blind(args.blind)
        extra = {"blind_seed": args.blind, "kind": kind}
    else:
        effects, extra = fx.parse_spec(args.effects), {"kind": "given"}
    if args.tracker is not None and not (args.tracker >= 0):
        raise UsageError(f"--tracker sigma must be >= 0, got {args.tracker}")
    if args.time_limit is not None and not (args.time_limit > 0):
        raise UsageError(f"--time-limit must be positive, got {args.time_limit}")
    from dataclasses import replace
    from ..config import RobotConfig
    from .common import load_world_or_fail, resolve_sim
    preset = resolve_sim(args)
    if replace(preset.robot, time_limit_s=RobotConfig.time_limit_s) != RobotConfig():
        raise UsageError(f"--sim {preset.name}: the recorder takes the preset's beam and environment but not its "
                         "robot settings (sonar origin) yet")
    world = load_world_or_fail(args.env)
    tracker = None if args.tracker is None else (args.tracker, args.tracker)
    paths = recorder.record(programs, effects, args.runs, args.log, world, seed=args.seed,
                            tracker_sigma=tracker, time_limit_s=args.time_limit, truth_path=args.truth,
                            truth_extra=extra, progress=True, sonar=preset.sonar)
    shown = "hidden (blind)" if args.blind is not None else fx.format_spec(effects)
    print(f"wrote {len(paths)} run logs to {args.log} (effects: {shown})")
    return 0
