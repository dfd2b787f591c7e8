"""Time ``gprobot diagnose`` on 20 logs of 300 s (the issue's target: <= 60 s on 2 cores).

    python benchmarks/bench_gap.py [--repeats 3] [--effects SPEC] [--generator gprobot|foreign]

Records 2 controllers x 10 start poses of 300 s in a pseudo-reality (default:
specular reflection, the most expensive part to fit: sensing replays), with
gprobot's recorder or the foreign generator (physics written apart), then
times the whole diagnosis (compiled kernels warm, as after the first run).
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from gprobot.gap import diagnosis, recorder

PROGS = ["(IFLTE FR FL TL TR)", "(IFLTE BL FL FL TL)"]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--effects", default="specular:critical_deg=25,multipath=0")
    ap.add_argument("--generator", choices=("gprobot", "foreign"), default="gprobot")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp) / "logs"
        if a.generator == "foreign":
            from gprobot.foreign import generate
            generate(PROGS, a.effects, 10, d, seed=1, time_limit_s=300.0)
        else:
            recorder.record(PROGS, a.effects, 10, d, seed=1, time_limit_s=300.0)
        steps = sum(sum(1 for _ in open(p)) - 2 for p in d.glob("*.jsonl"))
        diagnosis.diagnose([d])                      # warm the compiled kernels
        times = []
        for _ in range(a.repeats):
            t = time.perf_counter()
            doc = diagnosis.diagnose([d]).doc
            times.append(time.perf_counter() - t)
    print(f"20 logs ({a.generator}), {steps} steps, effects {a.effects}: verdict {doc['verdict']} {doc['spec']}")
    print(f"diagnosis wall time: median {statistics.median(times):.1f} s over {a.repeats} runs "
          f"({', '.join(f'{x:.1f}' for x in times)}); cores {os.cpu_count()}; python {sys.version.split()[0]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
