"""Fig. 8-like: ten test runs of one individual on the (emulated) B21r, odometry paths.

Paper 4.3, Fig. 8: "Ten tests of the best individual which was evolved with the
real robot ... The paths were recorded using the robot's odometry."  Here each
test is a fitness case driven by the real bridge against the emulator (the
simulator behind rFLEX) - in lockstep on a virtual clock by default
(``--realtime``: over a pty in real time) - logged as a run log; the figure
draws the logged odometry paths in the environment.  Test k starts at start
pose k mod K of the environment, placed as an operator would: within
``--placement`` metres and 5x that many radians/10 of it (seeded by k).

    python experiments/robot_fig8.py --quick          # 10 x 15 s -> figures/robot_fig8_quick.*
    python experiments/robot_fig8.py                  # 10 x 300 s (the paper's)
    python experiments/robot_fig8.py --program figures/runs/robot_fig9/best.sexpr

Writes ``figures/robot_fig8.png`` and ``figures/robot_fig8.json`` (``--quick``:
``*_quick``, never the committed results); the run logs go to
``figures/runs/robot_fig8/``.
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

PAPER_BEST_SIM = "(IFLTE FR FL TL TR)"    # paper 4.2 (the real robot's 457-node best is not published)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--program", default=PAPER_BEST_SIM, help="s-expression or file (default: the paper's best)")
    ap.add_argument("--env", default="corridor")
    ap.add_argument("--tests", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0, help="seed of the emulator (effects noise)")
    ap.add_argument("--effects", default="none", help="simulator effects the emulated robot has")
    ap.add_argument("--quick", action="store_true", help="15 s per test instead of 300 s")
    ap.add_argument("--time-limit", type=float, help="seconds per test (default 300, --quick 15)")
    ap.add_argument("--realtime", action="store_true", help="over a pty in real time instead of lockstep")
    ap.add_argument("--time-scale", type=float, default=1.0, help="with --realtime: emulation speed")
    ap.add_argument("--placement", type=float, default=0.05, metavar="M",
                    help="operator placement error: uniform within +-M m and +-2M rad (default 0.05)")
    ap.add_argument("--clock-unit", default="1ms", help="the emulated base's timestamp unit (default 1ms)")
    ap.add_argument("--out", default=None)
    ap.add_argument("--no-run", action="store_true", help="redraw from the JSON and run logs of the last run")
    args = ap.parse_args(argv)
    sys.setswitchinterval(0.0005)

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gprobot.b21.bridge import Bridge
    from gprobot.b21.emulator import Emulator
    from gprobot.b21.guards import Clock
    from gprobot.commands.common import parse_program, read_program
    from gprobot.interpreter import Controller
    from gprobot.runlog import read_runlog
    from gprobot.sim.world import load_world

    import numpy as np

    from gprobot.b21.lockstep import parse_clock_unit

    prog = parse_program(read_program(args.program))
    world = load_world(args.env)
    limit = args.time_limit or (15.0 if args.quick else 300.0)
    out = Path(args.out) if args.out else ROOT / "figures" / ("robot_fig8_quick" if args.quick else "robot_fig8")
    unit = parse_clock_unit(args.clock_unit)
    logs = out.parent / "runs" / out.name
    if args.no_run:
        old = json.loads(out.with_suffix(".json").read_text())
        return _plot(plt, world, logs, old["tests"], old["time_limit_s"], prog, out, old, read_runlog)
    if logs.exists():
        shutil.rmtree(logs)
    logs.mkdir(parents=True)
    clock = Clock(args.time_scale) if args.realtime else None
    envd = {"name": world.name, "file": str(world.path), "sha256": world.sha256}
    effects = () if args.effects in ("", "none") else args.effects
    runs = []
    for k in range(args.tests):
        rng = np.random.default_rng([args.seed, k])
        pose = np.asarray(world.start_poses[k % len(world.start_poses)], dtype=float) + \
            rng.uniform(-1, 1, 3) * np.array([args.placement, args.placement, 2 * args.placement])
        emu = Emulator(world, start_pose=pose, clock=clock, seed=args.seed + k, effects=effects,
                       transport="pty" if args.realtime else "lockstep", clock_unit_s=unit,
                       sonar_jitter_raw=1)             # the emulated evolution's base (docs/robot.md, limits)
        url = emu.start()
        try:
            with Bridge(url, start_pose=pose, clock=clock) as br:
                res = br.run_case(Controller(prog), k, logs / f"test{k:02d}.jsonl", envd, limit)
        finally:
            emu.stop()
        print(f"test {k}: {res.reason} after {res.survival_s:.1f} s", file=sys.stderr, flush=True)
        runs.append({"test": k, "start_pose": [float(v) for v in pose], "reason": res.reason,
                     "survival_s": res.survival_s, "rotation_sum_rad": res.rotation_sum_rad,
                     "unsafe": len(emu.unsafe), "log": str((logs / f"test{k:02d}.jsonl").relative_to(ROOT))
                     if logs.is_relative_to(ROOT) else str(logs / f"test{k:02d}.jsonl")})

    survived = sum(r["reason"] == "time_limit" for r in runs)
    doc = {"schema": 1, "figure": "robot_fig8", "program": prog.sexpr, "environment": world.name,
           "time_limit_s": limit, "time_scale": args.time_scale if args.realtime else "lockstep",
           "clock_unit_s": unit, "placement_m": args.placement, "seed": args.seed, "effects": args.effects,
           "survived": survived, "tests": runs,
           "command": " ".join(["python", "experiments/robot_fig8.py"] + (argv or sys.argv[1:]))}
    _plot(plt, world, logs, runs, limit, prog, out, doc, read_runlog)
    print(f"{survived}/{args.tests} survived {limit:g} s -> {out.with_suffix('.png')}")
    return 0


def _plot(plt, world, logs, runs, limit, prog, out, doc, read_runlog) -> int:
    fig, ax = plt.subplots(figsize=(9, 3.6))
    xs, ys = world.free_space.exterior.xy
    ax.plot(xs, ys, color="k", lw=1.2)
    for hole in world.free_space.interiors:
        hx, hy = hole.xy
        ax.fill(hx, hy, color="0.6")
    cmap = plt.get_cmap("tab10")
    for k, run in enumerate(runs):
        log = read_runlog(logs / f"test{k:02d}.jsonl")
        p = log.odometry
        ax.plot(p[:, 0], p[:, 1], lw=0.8, color=cmap(k % 10), label=f"{k}: {run['survival_s']:.0f} s {run['reason']}")
        ax.plot(*p[0, :2], "o", ms=3, color=cmap(k % 10))
        if run["reason"] != "time_limit":
            ax.plot(*p[-1, :2], "x", ms=6, color=cmap(k % 10))
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    survived = sum(r["reason"] == "time_limit" for r in runs)
    ax.set_title(f"{len(runs)} emulated B21r tests, odometry paths (o start, x stop): {survived} of {len(runs)} "
                 f"survived {limit:g} s\n{prog.sexpr[:90]}", fontsize=9)
    ax.legend(fontsize=6, ncol=5, loc="upper center", bbox_to_anchor=(0.5, -0.22))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out.with_suffix(".png"), dpi=150, bbox_inches="tight")
    out.with_suffix(".json").write_text(json.dumps(doc, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
