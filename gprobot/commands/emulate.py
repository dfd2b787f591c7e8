"""``gprobot emulate``: a fake B21r speaking rFLEX on a pty (default) or a TCP port.

Prints the URL to give ``gprobot run --port`` (a ``/dev/pts/N`` path or
``socket://127.0.0.1:PORT``) on the first line of stdout, then serves until
SIGINT/SIGTERM or ``--duration``.  ``--fault`` (repeatable) scripts faults,
``KIND@AT[+DURATION][:key=value,...]`` with AT in seconds after the first
motion command (see ``gprobot/b21/faults.py``); ``--effects`` passes
simulator effects through so that the emulated robot differs from the
nominal simulator.  ``--report FILE`` writes the wire record and the audit
(unsafe events, fault detection times) as JSON at exit.
"""
from __future__ import annotations

import argparse

from . import common


def register(p: argparse.ArgumentParser) -> None:
    common.add_sim_preset_option(p)
    p.add_argument("--env", default=None, help="environment id or file (default: the --sim preset's, corridor)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--pty", action="store_true", help="serve on a pseudo-terminal (the default)")
    g.add_argument("--tcp", type=int, metavar="PORT", help="serve on TCP 127.0.0.1:PORT (0 = any free port)")
    p.add_argument("--start-pose", metavar="X,Y,THETA", help="default: the environment's first start pose")
    p.add_argument("--time-scale", type=float, default=1.0, metavar="X",
                   help="run X times faster than real time (give 'gprobot run' the same)")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="a scripted fault, e.g. bump@5+1, stall@3:stream=sonar, corrupt@2+1:p=0.05")
    p.add_argument("--effects", default="none",
                   help="simulator effects (the gap-diagnosis spec) the emulated robot has (default none)")
    p.add_argument("--sonar-jitter", type=int, default=0, metavar="RAW",
                   help="+-RAW raw units (0.68 mm each) of random jitter on every sonar reading, as a real "
                        "transducer has (default 0: the nominal simulator's exact readings, which can repeat "
                        "bit for bit along a wall and trip the bridge's frozen-sonar guard; docs/robot.md)")
    p.add_argument("--seed", type=common.seed_int, default=0, help="seed of faults, effects and jitter")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds of robot time")
    p.add_argument("--report", metavar="FILE", help="write the wire record and audit as JSON at exit")
    p.add_argument("--clock-unit", default="1us", metavar="UNIT",
                   help="the unit of the report timestamps: 1us (default), 10us, 100us, 1ms, or seconds per tick")
    p.add_argument("--clock-speed", type=float, default=1.0, metavar="X",
                   help="base seconds per robot second of the report clock (0: it does not advance, "
                        "-1: it runs backwards; default 1)")
    p.add_argument("--lockstep", action="store_true",
                   help="lockstep needs the emulator in the bridge's process: this option only says how "
                        "('gprobot run --lockstep', or --port/--robot emulate://ENV)")


def report_doc(emu) -> dict:
    return {"schema": common.JSON_SCHEMA, "url": emu.url, "environment": emu.world.name,
            "pose": [float(v) for v in emu.sim.pose], "odometry": [float(v) for v in emu.sim.odometry],
            "motion_commands": len(emu.motion_rx), "stops": len(emu.stops),
            "unsafe": [{"t": t, "what": w} for t, w in emu.unsafe],
            "rejected": emu.rejected, "misparsed": emu.misparsed, "unknown": emu.unknown,
            "failsafe_stops": emu.failsafe_stops,
            "faults": [{"kind": r.kind, "t_start": r.t_start, "t_detectable": r.t_detectable,
                        "t_stop": r.t_stop} for r in emu.records]}


def run(args: argparse.Namespace) -> int:
    import json
    import signal
    import sys
    import threading

    from ..errors import UsageError
    from ..b21.emulator import Emulator
    from ..b21.faults import parse_fault
    from .run import parse_pose

    from ..b21.lockstep import parse_clock_unit
    if args.lockstep:
        raise UsageError("a lockstep emulator runs in the bridge's own process: use 'gprobot run PROGRAM --lockstep' "
                         "or --port emulate://ENV (and 'gprobot evolve --robot emulate://ENV')")
    unit = parse_clock_unit(args.clock_unit)
    faults = [parse_fault(s) for s in args.fault]
    preset = common.resolve_sim(args)
    world = common.load_world_or_fail(args.env)
    if args.sonar_jitter < 0:
        raise UsageError(f"--sonar-jitter must be >= 0 raw units, got {args.sonar_jitter}")
    if not args.time_scale > 0:
        raise UsageError(f"--time-scale must be > 0, got {args.time_scale!r}")
    effects = None if args.effects in (None, "", "none") else args.effects
    try:
        emu = Emulator(world, robot=preset.robot, sonar_cfg=preset.sonar, start_pose=parse_pose(args.start_pose),
                       effects=effects or (), seed=args.seed,
                       time_scale=args.time_scale, transport="tcp" if args.tcp is not None else "pty",
                       tcp_port=args.tcp or 0, faults=faults, clock_unit_s=unit, clock_speed=args.clock_speed,
                       sonar_jitter_raw=args.sonar_jitter)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    try:
        url = emu.start()
    except OSError as exc:
        raise UsageError(f"cannot serve: {exc.strerror or exc}") from None
    print(url, flush=True)
    try:
        timeout = None if args.duration is None else args.duration / args.time_scale
        done.wait(timeout)
    finally:
        emu.stop()
        doc = report_doc(emu)
        if args.report:
            with open(args.report, "w", encoding="utf-8") as f:
                json.dump(doc, f, indent=1)
        print(f"emulator: {doc['motion_commands']} motion commands, {len(doc['unsafe'])} unsafe, "
              f"{doc['rejected']} rejected, {doc['misparsed']} misparsed", file=sys.stderr)
    return 0
