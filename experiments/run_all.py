"""Run every paper-4 reproduction script in full (or ``--quick``) mode, one after the other.

Each script keeps its own progress bar and per-run cache (a stopped call resumes); this one
writes the wall time of each into ``OUT/run_all_timing.json``.  The fig7 runs come before the
random sampling so that the Fig. 10 scatter can show the evolved individuals.

    python experiments/run_all.py [--quick] [--seed 1] [--workers 2]
"""
from __future__ import annotations

import importlib
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

SCRIPTS = ("handbuilt", "fig6_cubed_large", "fig7_fitness_cases", "random_sampling")


def main(argv=None) -> int:
    p = C.parser(__doc__.splitlines()[0])
    args = p.parse_args(argv)
    common = ["--seed", str(args.seed), "--workers", str(args.workers), "--out", str(args.out)]
    if args.quick:
        common.append("--quick")
    times = {}
    for name in SCRIPTS:
        t0 = time.perf_counter()
        rc = importlib.import_module(name).main(common)
        times[name] = time.perf_counter() - t0
        if rc:
            print(f"{name} failed with exit status {rc}", file=sys.stderr)
            return rc
    times["total"] = sum(times.values())
    C.write_json(args.out / ("run_all_timing_quick.json" if args.quick else "run_all_timing.json"),
                 {"command": C.command_line(), "wall_s": times, "workers": args.workers})
    for k, v in times.items():
        print(f"{k:20s} {v:8.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
