"""Fault campaign (issue 5, item 6): random faults injected into emulated B21r runs.

Each fault gets one short fitness case of the paper's best small individual,
driven by the real bridge over a pty (or TCP) against the emulator; the
fault starts at a random moment of the case.  Reported per fault kind: faults
injected, aborts, faults the guard missed, the worst and median time from the
moment the fault became detectable to the stop command on the wire (robot
seconds), whether that is within the target (one control period for sonar
and bumper events, 150 ms past the threshold for stale data and link
faults), unsafe outcomes, and whether every run log is complete and readable.
See ``gprobot/b21/campaign.py`` for the definitions.

    python experiments/fault_campaign.py                  # 1000 faults, real time (~30 min)
    python experiments/fault_campaign.py --quick          # 40 faults (~1 min)

Writes ``figures/fault_campaign.json`` (``--out``) and prints a table.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--faults", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="40 faults")
    ap.add_argument("--time-scale", type=float, default=1.0,
                    help="faster than real time (latencies get the wall jitter times this)")
    ap.add_argument("--transport", choices=("pty", "tcp"), default="pty")
    ap.add_argument("--logs", help="directory for the run logs (default: a temporary one)")
    ap.add_argument("--out", default=str(ROOT / "figures" / "fault_campaign.json"))
    ap.add_argument("--kinds", help="comma-separated fault kinds to draw from (default: all)")
    args = ap.parse_args(argv)
    sys.setswitchinterval(0.0005)       # hand the GIL over quickly: the emulator and the bridge share it
    from gprobot.b21.campaign import KINDS, run_campaign
    kinds = tuple(args.kinds.split(",")) if args.kinds else KINDS
    bad = [k for k in kinds if k not in KINDS]
    if bad:
        ap.error(f"unknown fault kind(s) {', '.join(bad)}; known: {', '.join(KINDS)}")

    n = 40 if args.quick else args.faults
    logs = Path(args.logs) if args.logs else Path(tempfile.mkdtemp(prefix="gprobot-campaign-"))
    t0 = time.time()

    def progress(done, total):
        if done % 50 == 0 or done == total:
            print(f"  {done}/{total} faults, {time.time() - t0:.0f} s", file=sys.stderr, flush=True)

    doc = run_campaign(n, args.seed, logs, time_scale=args.time_scale, transport=args.transport,
                       kinds=kinds, progress=progress)
    doc["command"] = " ".join(["python", "experiments/fault_campaign.py"] + (argv or sys.argv[1:]))
    doc["machine"] = f"{platform.node()} {platform.processor() or platform.machine()}, python {platform.python_version()}"
    doc["logs"] = str(logs)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"{'kind':20s} {'faults':>6s} {'aborts':>6s} {'missed':>6s} {'worst ms':>9s} {'median ms':>9s} "
          f"{'target ms':>9s} {'ok':>3s} {'unsafe':>6s} {'logs':>5s}")
    for k, v in doc["per_kind"].items():
        w = "-" if v["worst_latency_s"] is None else f"{1000 * v['worst_latency_s']:.1f}"
        m = "-" if v["median_latency_s"] is None else f"{1000 * v['median_latency_s']:.1f}"
        print(f"{k:20s} {v['injected']:6d} {v['aborts']:6d} {v['missed']:6d} {w:>9s} {m:>9s} "
              f"{1000 * v['target_s']:9.0f} {'yes' if v['within_target'] else 'NO':>3s} {v['unsafe']:6d} "
              f"{'ok' if v['logs_ok'] else 'BAD':>5s}")
    print(f"total: {doc['faults']} faults, {doc['aborts']} aborts, {doc['unsafe_outcomes']} unsafe outcomes, "
          f"logs intact: {doc['logs_intact']}, spurious aborts before injection: "
          f"{doc['spurious_aborts_before_injection']}, {doc['wall_s']:.0f} s wall -> {out}")
    return 0 if doc["unsafe_outcomes"] == 0 and doc["logs_intact"] else 1


if __name__ == "__main__":
    sys.exit(main())
