"""Fig. 9-like: the paper's evolution on the (emulated) B21r, with faults, pauses and resumes.

Paper 4.3, Fig. 9: "Adjusted fitness of the best individual for each
generation for the experiment with the real mobile robot (left). Average
survival time of the individuals for every generation (right)."  Here the run
is ``gprobot evolve --robot emulate://ENV?seed=S&random_faults=R`` - every
individual driven by the real bridge against the emulator in lockstep
(``gprobot/b21/lockstep.py``: faster than real time, the same result under any
load), the paper's reposition before each case, random faults that stop
cases (stale data, lost link, bad clock: each one ends the process with exit
3, as on the robot), and operator pauses: the script sends SIGINT to the
process at random moments (a battery exchange) and resumes it with
``gprobot evolve --resume``, until the run is complete or ``--max-wall-s``
has passed (then the figure shows the generations done, labelled).

Defaults are the paper's scale: population 75, 50 generations, 2 fitness
cases of 300 s.  ``--quick``: population 8, 3 generations, 2 cases of 10 s,
written to ``*_quick`` files (never over the committed full results).

    python experiments/robot_fig9.py --quick
    python experiments/robot_fig9.py --max-wall-s 5400          # as far as 1.5 h of wall time goes

Writes ``figures/robot_fig9.png`` / ``.json``; the run (checkpoint, stats,
journal, run logs) goes to ``figures/runs/robot_fig9/``.  The JSON gives the
robot time the run took (the emulated base's clock), i.e. how long the same
run would keep a real B21r busy.
"""
from __future__ import annotations

import argparse
import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--env", default="corridor")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--population", type=int, default=75)
    ap.add_argument("--generations", type=int, default=50)
    ap.add_argument("--cases", type=int, default=2)
    ap.add_argument("--time-limit", type=float, default=300.0)
    ap.add_argument("--random-faults", type=float, default=0.5, metavar="PER_HOUR",
                    help="random stopping faults per robot hour (default 0.5)")
    ap.add_argument("--pauses", type=int, default=3, help="operator pauses (SIGINT + resume), at least")
    ap.add_argument("--max-wall-s", type=float, default=None, help="stop (labelled as partial) after this")
    ap.add_argument("--resume", action="store_true", help="continue the run in the output directory")
    ap.add_argument("--no-run", action="store_true", help="redraw from the run directory")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    if args.quick:
        args.population, args.generations, args.cases, args.time_limit = 8, 3, 2, 10.0
        args.random_faults = max(args.random_faults, 120.0)
    out = Path(args.out) if args.out else ROOT / "figures" / ("robot_fig9_quick" if args.quick else "robot_fig9")
    run_dir = out.parent / "runs" / out.name
    url = f"emulate://{args.env}?seed={args.seed}&random_faults={args.random_faults:g}"
    cmd0 = [sys.executable, "-m", "gprobot.cli", "evolve", "--robot", url, "--robot-time-limit",
            f"{args.time_limit:g}", "--fitness-cases", str(args.cases), "--population", str(args.population),
            "--generations", str(args.generations), "--seed", str(args.seed), "--out", str(run_dir)]
    sessions = []
    t0 = time.monotonic()
    if not args.no_run:
        if run_dir.exists() and not args.resume:
            shutil.rmtree(run_dir)
        rng = np.random.default_rng(args.seed + 1)
        # an operator pause after a random wall time; more often early so that >= --pauses happen
        done = False
        while not done:
            resume = (run_dir / "checkpoint.npz").exists()     # else (re)start: the journal keeps what is done
            cmd = [sys.executable, "-m", "gprobot.cli", "evolve", "--resume", str(run_dir)] if resume else cmd0
            pauses = sum(s["pause"] == "operator" for s in sessions)
            wait = float(rng.uniform(20, 90)) if pauses < args.pauses else None
            if args.quick and wait is not None:
                wait = float(rng.uniform(3, 8))
            left = None if args.max_wall_s is None else args.max_wall_s - (time.monotonic() - t0)
            if left is not None and left <= 0:
                break
            if left is not None:
                wait = left if wait is None else min(wait, left)
            # SIGINT back to its default in the child: a shell starts background jobs with it ignored,
            # and then the operator's Ctrl-C would never reach gprobot
            proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                    preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
            t_start = time.monotonic()
            try:
                proc.wait(timeout=wait)
                pause = None
            except subprocess.TimeoutExpired:
                proc.send_signal(signal.SIGINT)             # the operator stops it (a battery exchange)
                proc.wait()
                pause = "operator"
            err = proc.stderr.read().strip().splitlines()
            rc = proc.returncode
            if rc == 0:
                done = True
            elif rc == 3:
                pause = "fault"
            elif pause is None:
                raise SystemExit(f"gprobot evolve failed (exit {rc}): {err[-3:] if err else ''}")
            sessions.append({"rc": rc, "pause": pause, "wall_s": round(time.monotonic() - t_start, 1),
                             "last_line": err[-1] if err else ""})
            print(f"session {len(sessions)}: exit {rc} ({pause or 'finished'}) after "
                  f"{sessions[-1]['wall_s']} s; {sessions[-1]['last_line'][:100]}", file=sys.stderr, flush=True)
            if left is not None and pause == "operator" and wait == left:
                break                                       # the wall budget is spent
    return _report(args, out, run_dir, url, sessions, time.monotonic() - t0, argv)


def _report(args, out, run_dir, url, sessions, wall_s, argv) -> int:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    stats = [json.loads(x) for x in (run_dir / "stats.jsonl").read_text().splitlines() if x.strip()] \
        if (run_dir / "stats.jsonl").exists() else []
    journal = [json.loads(x) for x in (run_dir / "robot_journal.jsonl").read_text().splitlines()
               if x.strip().startswith("{") and x.strip().endswith("}")]
    keys = [(e["generation"], e["individual"], e["case"]) for e in journal]
    unfinished = len(list(run_dir.rglob("*.unfinished-*")))
    robot_s = sum(float(e.get("robot_time_s", e["survival_s"])) for e in journal)
    survival_s = sum(float(e["survival_s"]) for e in journal)
    complete = len(stats) == args.generations
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.2))
    gens = [s["generation"] for s in stats]
    for ax in (a, b):
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    a.plot(gens, [s["best_adjusted"] for s in stats], "o-", ms=3)
    a.set_xlabel("generation")
    a.set_ylabel("adjusted fitness of the best")
    a.set_ylim(0.5, 1.0)
    b.plot(gens, [s.get("mean_survival_s", float("nan")) for s in stats], "o-", ms=3, color="C1")
    b.set_xlabel("generation")
    b.set_ylabel("mean survival (s)")
    b.set_ylim(0, args.time_limit * 1.05)
    pauses = sum(s["pause"] == "operator" for s in sessions)
    faults = sum(s["pause"] == "fault" for s in sessions)
    label = "" if complete else f" - PARTIAL: {len(stats)} of {args.generations} generations"
    fig.suptitle(f"evolution on the emulated B21r (lockstep): population {args.population}, {args.cases} "
                 f"case(s) of {args.time_limit:g} s; {pauses} pauses, {faults} fault stops{label}", fontsize=9)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out.with_suffix(".png"), dpi=150)
    best = (run_dir / "best.sexpr").read_text().strip() if (run_dir / "best.sexpr").exists() else None
    doc = {"schema": 1, "figure": out.name, "url": url, "population": args.population,
           "generations_asked": args.generations, "generations_done": len(stats), "complete": complete,
           "cases": args.cases, "time_limit_s": args.time_limit, "seed": args.seed,
           "random_faults_per_robot_hour": args.random_faults,
           "sessions": sessions, "operator_pauses": pauses, "fault_stops": faults,
           "evaluations_journaled": len(journal), "evaluations_unique": len(set(keys)),
           "unfinished_attempts_driven_again": unfinished,
           "robot_time_s": robot_s, "survival_time_s": survival_s, "wall_s": wall_s,
           "best_program": best,
           "per_generation": [{"generation": s["generation"], "best_adjusted": s["best_adjusted"],
                               "mean_survival_s": s.get("mean_survival_s")} for s in stats],
           "command": " ".join(["python", "experiments/robot_fig9.py"] + (argv or sys.argv[1:]))}
    out.with_suffix(".json").write_text(json.dumps(doc, indent=1) + "\n")
    print(f"{len(stats)}/{args.generations} generations, {len(journal)} evaluations ({len(set(keys))} unique), "
          f"{pauses} pauses, {faults} fault stops, robot time {robot_s / 3600:.1f} h in {wall_s / 60:.1f} min wall; "
          f"best {str(best)[:60]} -> {out.with_suffix('.png')}")
    return 0 if len(journal) == len(set(keys)) else 1


if __name__ == "__main__":
    sys.exit(main())
