"""The default `gprobot evolve` with and without the behavioural memo, side by side.

    python benchmarks/bench_memo.py                      # both, seed 1, 50 generations
    python benchmarks/bench_memo.py --modes memo --generations 10

Each mode runs in its own process (so peak memory is its own): JIT warm-up on a tiny
batch first, then `evolve.run(GPConfig(), Simulator(memo=...), seed)` timed, with per
generation the programs simulated, the case periods they cover (cycle-skipped ones
included), and with the memo its table look-ups, hit rate, simulated periods and nodes.
The two modes must end in the same run (same best, same history): the script checks.
Not a test.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

from machine import cpu_name


def _status_mb(key: str) -> float:
    """A memory figure of this process from /proc/self/status (MB)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def one(mode: str, generations: int, seed: int, threads: int | None) -> dict:
    import numpy as np

    from gprobot import evolve, tree
    from gprobot.config import GPConfig
    from gprobot.sim.simulator import Simulator
    Simulator("corridor", 3, memo=(mode == "memo"), threads=threads).evaluate_cases(
        tree.Population.from_sexprs(["TL", "(IFLTE FR FL TL TR)"]))          # JIT warm-up
    rss_warm = _status_mb("VmRSS")
    sim = Simulator("corridor", 3, memo=(mode == "memo"), threads=threads)
    gens = []
    inner = sim.evaluate_cases

    def counted(pop):
        before = sim.memo_table().counts.copy() if sim.memo else None
        t = time.perf_counter()
        res = inner(pop)
        row = {"programs": len(pop), "case_periods": int(np.rint(res.survival_s / 0.1).sum()),
               "wall_s": time.perf_counter() - t}
        if sim.memo:
            d = sim.memo_table().counts - before
            row.update(lookups=int(d[:, 0].sum()), simulated=int(d[:, 1].sum()),
                       hit_rate=sim.memo_table().hit_rate(d), nodes=sim.memo_table().nodes,
                       evictions=sim.memo_table().evictions)
        gens.append(row)
        return res

    sim.evaluate_cases = counted
    t0, c0 = time.perf_counter(), time.process_time()
    res = evolve.run(GPConfig(generations=generations), sim, seed=seed)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    out = {"mode": mode, "wall_s": wall, "cpu_s": cpu, "load_end": os.getloadavg()[0], "best": res.best_program, "best_raw": float(res.best_raw),
           "history": [h.get("best_adjusted") for h in res.history], "generations": gens,
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
           "rss_after_warmup_mb": rss_warm, "rss_end_mb": _status_mb("VmRSS")}
    if sim.memo:
        out["table_mb"] = sim.memo_table().nbytes / 1e6
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--modes", default="memo,plain", help="comma list of memo, plain")
    ap.add_argument("--generations", type=int, default=50)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", help="write all results here")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(one(args.child, args.generations, args.seed, args.threads)))
        return
    print(f"machine: {cpu_name()}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f} at start")
    results = []
    for mode in args.modes.split(","):
        cmd = [sys.executable, __file__, "--child", mode, "--generations", str(args.generations),
               "--seed", str(args.seed)] + (["--threads", str(args.threads)] if args.threads else [])
        r = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.splitlines()[-1])
        results.append(r)
        g = r["generations"]
        print(f"{mode:5s}: {r['wall_s']:.1f} s wall, {r['cpu_s']:.1f} s CPU, peak RSS {r['peak_rss_mb']:.0f} MB (JIT included; "
              f"RSS {r['rss_after_warmup_mb']:.0f} MB after the warm-up, {r['rss_end_mb']:.0f} MB at the end), "
              f"{sum(x['programs'] for x in g)} programs simulated, "
              f"{sum(x['case_periods'] for x in g) / 1e6:.2f} M case periods"
              + (f", {sum(x['simulated'] for x in g) / 1e6:.3f} M periods simulated, "
                 f"{sum(x['lookups'] for x in g) / 1e6:.2f} M look-ups, table {r['table_mb']:.0f} MB, "
                 f"evictions {g[-1]['evictions']}" if mode == "memo" else ""))
        print(f"       best {r['best']}  raw {r['best_raw']!r}  (load now {os.getloadavg()[0]:.1f})")
    if len(results) == 2:
        same = results[0]["best"] == results[1]["best"] and results[0]["history"] == results[1]["history"]
        print(f"same run with and without the memo: {same};  speed-up {results[1]['wall_s'] / results[0]['wall_s']:.1f}x")
    memo_rows = [r for r in results if r["mode"] == "memo"]
    if memo_rows:
        print("gen  programs  case periods  simulated  hit rate  nodes")
        for i, x in enumerate(memo_rows[0]["generations"]):
            print(f"{i:3d}  {x['programs']:8d}  {x['case_periods']:12d}  {x['simulated']:9d}  "
                  f"{x['hit_rate']:8.3f}  {x['nodes']:8d}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
