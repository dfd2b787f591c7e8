"""``gprobot run PROGRAM --port URL --cases N --log DIR``: fitness cases on a B21r (or the emulator).

One run log per case (``DIR/case000.jsonl`` ...), format ``docs/runlog.md``.
Between cases the robot does the paper's reposition (turn away from the
obstacles, move 15 cm).  A case that ends on a sonar or bumper abort is a
normal outcome (exit 0); exit 3 means a guard stopped the session (link or
data lost, an operator stop, SIGINT/SIGTERM); exit 2 is bad input (a wrong
or busy port, a device that is not a B21r, a log directory that cannot be
written, a base whose report clock fits no unit, does not advance or runs
backwards), and then the robot has not moved.

``--lockstep`` (or ``--port emulate://ENV?...``) drives an emulated B21r in
this process on a virtual clock (``gprobot/b21/lockstep.py``): as fast as the
machine allows, the same result under any load.
"""
from __future__ import annotations

import argparse

from . import common


def register(p: argparse.ArgumentParser) -> None:
    p.add_argument("program", metavar="PROGRAM",
                   help="an s-expression such as '(IFLTE FR FL TL TR)', or a file holding one")
    p.add_argument("--port", metavar="URL",
                   help="the base's serial line: /dev/ttyUSB0, a pty, socket://127.0.0.1:PORT, spy://...; "
                        "or emulate://ENV?clock_unit=1ms&fault=SPEC&seed=N (an emulator here, in lockstep)")
    p.add_argument("--lockstep", action="store_true",
                   help="drive an emulated B21r of --env in this process, in lockstep on a virtual clock "
                        "(the same as --port emulate://ENV)")
    p.add_argument("--clock-unit", metavar="UNIT",
                   help="with --lockstep: the emulated base's timestamp unit, 1us (default), 10us, 100us or 1ms")
    p.add_argument("--cases", type=common.positive_int, default=2, metavar="N",
                   help="fitness cases to drive (default 2, as the paper on the robot)")
    p.add_argument("--log", required=True, metavar="DIR", help="directory for the run logs (one per case)")
    p.add_argument("--env", default="corridor",
                   help="environment id or file recorded in the logs (default corridor)")
    p.add_argument("--start-pose", metavar="X,Y,THETA",
                   help="where the robot stands at the start, in the environment frame "
                        "(default: the environment's first start pose)")
    p.add_argument("--time-limit", type=float, metavar="S", help="seconds per case (default 300, the paper's)")
    p.add_argument("--no-reposition", action="store_true", help="skip the reposition between cases")
    p.add_argument("--time-scale", type=float, default=1.0, metavar="X",
                   help="emulator only: run X times faster than real time (must match 'gprobot emulate')")
    p.add_argument("--json", action="store_true", help="print one JSON summary instead of text")


def parse_pose(text: str | None):
    from ..errors import UsageError
    if text is None:
        return None
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) != 3:
        raise UsageError(f"--start-pose must be X,Y,THETA (metres, radians), got {text!r}")
    return vals


def drive(program_text: str, port: str, cases: int, log_dir, env: str = "corridor", start_pose=None,
          time_limit_s: float | None = None, reposition: bool = True, time_scale: float = 1.0,
          install_signals: bool = False, out=None) -> dict:
    """Drive ``cases`` fitness cases; returns the summary document.  Raises SafetyStop (exit 3)
    after writing the logs when a guard stopped the session, UsageError for bad input."""
    import signal
    from pathlib import Path

    from ..errors import SafetyStop, UsageError
    from ..interpreter import Controller
    from ..b21.bridge import Bridge
    from ..b21.guards import Clock

    prog = common.parse_program(program_text)
    world = common.load_world_or_fail(env)
    if not port:
        raise UsageError("give --port URL (a real base or 'gprobot emulate'), or --lockstep")
    if time_limit_s is not None and not time_limit_s > 0:
        raise UsageError(f"--time-limit must be > 0, got {time_limit_s!r}")
    if not (time_scale > 0):
        raise UsageError(f"--time-scale must be > 0, got {time_scale!r}")
    log_dir = Path(log_dir)
    try:
        log_dir.mkdir(parents=True, exist_ok=True)
        probe = log_dir / ".gprobot-write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise UsageError(f"cannot write run logs in {log_dir}: {exc.strerror or exc}") from None
    paths = [log_dir / f"case{c:03d}.jsonl" for c in range(cases)]
    existing = [p for p in paths if p.exists()]
    if existing:
        raise UsageError(f"{existing[0]} already exists; choose an empty --log directory")
    pose = start_pose if start_pose is not None else [float(v) for v in world.start_poses[0]]
    envd = {"name": world.name, "file": str(world.path), "sha256": world.sha256}

    bridge = Bridge(port, start_pose=pose, clock=None if port.startswith(("emulate://", "lockstep://"))
                    else Clock(time_scale))
    if out is not None and bridge.clock_fit is not None:
        f = bridge.clock_fit
        print(f"base clock: {f.unit_name} per tick (measured over {f.span_s:.2f} s of reports; "
              f"odometry every {f.periods_s.get('odometry0', float('nan')):.3f} s)", file=out, flush=True)
    previous = {}
    if install_signals:
        def handler(signum, frame):
            bridge.operator_stop(f"{signal.Signals(signum).name} received")
            stop_requested.append(signum)
        stop_requested: list = []
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, handler)
    results = []
    stopped = None
    try:
        for c in range(cases):
            ctrl = Controller(prog)
            r = bridge.run_case(ctrl, c, paths[c], envd, time_limit_s)
            results.append(r)
            if out is not None:
                print(f"case {c}: {r.reason} after {r.survival_s:.1f} s ({r.steps} steps)"
                      + (f" - {r.detail}" if r.detail else ""), file=out, flush=True)
            if not r.counts:
                stopped = r
                break
            if reposition and c < cases - 1:
                rp = bridge.reposition()
                if out is not None:
                    print(f"  reposition: {'ok' if rp.ok else 'stopped: ' + rp.detail} "
                          f"(turned {rp.turned_rad:+.2f} rad, moved {rp.moved_m:.3f} m)", file=out, flush=True)
                ab = bridge.guard.last_abort
                if not rp.ok and bridge.guard.tripped and ab is not None and ab.cause is not None \
                        and not ab.cause.counts:
                    stopped = results[-1]
                    break
    finally:
        bridge.close()
        for sig, h in previous.items():
            signal.signal(sig, h)
    doc = {"schema": common.JSON_SCHEMA, "program": prog.sexpr, "port": port, "environment": world.name,
           "cases": [{"case": r.case, "reason": r.reason, "survival_s": r.survival_s,
                      "rotation_sum_rad": r.rotation_sum_rad, "steps": r.steps, "detail": r.detail,
                      "log": str(r.log_path)} for r in results]}
    if stopped is not None:
        err = SafetyStop(f"a guard stopped the robot in case {stopped.case}: {stopped.reason}"
                         + (f" ({stopped.detail})" if stopped.detail else ""),
                         hint=f"the run logs so far are in {log_dir}")
        err.summary = doc
        raise err
    return doc


def run(args: argparse.Namespace) -> int:
    import sys
    from urllib.parse import quote

    from ..errors import UsageError
    port = args.port
    if args.lockstep or args.clock_unit:
        if port and not port.startswith("emulate://"):
            raise UsageError("--lockstep and --clock-unit drive an emulator in this process; do not give a --port "
                             "of a real base with them")
        if not port:
            port = f"emulate://{quote(args.env, safe='/')}"
        if args.clock_unit:
            port += ("&" if "?" in port else "?") + f"clock_unit={quote(args.clock_unit)}"
    doc = drive(common.read_program(args.program), port, args.cases, args.log, args.env,
                parse_pose(args.start_pose), args.time_limit, not args.no_reposition, args.time_scale,
                install_signals=True, out=None if args.json else sys.stdout)
    if args.json:
        common.print_json(doc)
    return 0
