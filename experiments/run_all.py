"""Run every paper-4 reproduction script in full (or ``--quick``) mode, one after the other.

Each script keeps its own progress bar and per-run cache (a stopped call resumes); this one
writes the wall time of each into ``OUT/run_all_timing.json``.  The fig7 runs come before the
random sampling so that the Fig. 10 scatter can show the evolved individuals.  One Dask
cluster serves all the scripts (``gprobot.runner``; its workers stay warm between them):
a local one of ``--workers`` processes, or the existing one of ``--scheduler``.

    python experiments/run_all.py [--quick] [--seed 1] [--workers 2] [--scheduler tcp://HOST:PORT]
"""
from __future__ import annotations

import importlib
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

SCRIPTS = ("handbuilt", "fig6_cubed_large", "fig7_fitness_cases", "random_sampling")


def main(argv=None) -> int:
    p = C.parser(__doc__.splitlines()[0], cluster=True)
    args = p.parse_args(argv)
    common = ["--seed", str(args.seed), "--out", str(args.out)]
    if args.quick:
        common.append("--quick")
    from gprobot import runner
    times = {}
    with runner.connect(args.scheduler, args.workers, threads=1) as client:
        old = os.environ.get(runner.SCHEDULER_ENV)
        # the scripts find the one cluster through the environment variable
        os.environ[runner.SCHEDULER_ENV] = runner.INLINE if client is None else client.scheduler.address
        try:
            for name in SCRIPTS:
                t0 = time.perf_counter()
                rc = importlib.import_module(name).main(common)
                times[name] = time.perf_counter() - t0
                if rc:
                    print(f"{name} failed with exit status {rc}", file=sys.stderr)
                    return rc
        finally:
            if old is None:
                os.environ.pop(runner.SCHEDULER_ENV, None)
            else:
                os.environ[runner.SCHEDULER_ENV] = old
    times["total"] = sum(times.values())
    C.write_json(args.out / ("run_all_timing_quick.json" if args.quick else "run_all_timing.json"),
                 {"command": C.command_line(), "wall_s": times, "workers": args.workers,
                  "scheduler": args.scheduler})
    for k, v in times.items():
        print(f"{k:20s} {v:8.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
