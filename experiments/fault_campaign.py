"""Fault campaign (docs/robot.md §8): random faults injected into emulated B21r runs.

Each fault gets one short fitness case of the paper's best small individual,
driven by the real bridge against the emulator - by default in lockstep on a
virtual clock (``gprobot/b21/lockstep.py``: as fast as the machine allows,
the same result under any load), or in real time over a pty / TCP
(``--transport``).  Every session's base stamps its reports in a random one of
1, 10, 100 us and 1 ms; a share of sessions have a base clock that must be
refused at bring-up.  Reported per fault kind: faults injected, aborts,
faults the guard missed, the worst and median time from the moment the fault
became detectable to the stop command on the wire (robot seconds), whether
that is within the target (lockstep: one control period for every kind),
unsafe outcomes, and whether every run log is complete and readable.  See
``gprobot/b21/campaign.py`` for the definitions.

    python experiments/fault_campaign.py                  # 10,000 faults, lockstep (~15 min)
    python experiments/fault_campaign.py --quick          # 200 faults -> figures/fault_campaign_quick.json
    python experiments/fault_campaign.py --transport pty --faults 1000 --out figures/fault_campaign_realtime.json

Writes ``figures/fault_campaign.json`` (``--out``; ``--quick`` writes
``*_quick.json`` and never the committed full results) and prints a table.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--faults", type=int, default=10000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="200 faults, written to *_quick.json")
    ap.add_argument("--time-scale", type=float, default=1.0,
                    help="faster than real time (latencies get the wall jitter times this)")
    ap.add_argument("--transport", choices=("lockstep", "pty", "tcp"), default="lockstep")
    ap.add_argument("--logs", help="directory for the run logs (default: a temporary one)")
    ap.add_argument("--out", help="default figures/fault_campaign.json (--quick: fault_campaign_quick.json)")
    ap.add_argument("--kinds", help="comma-separated fault kinds to draw from (default: all)")
    args = ap.parse_args(argv)
    sys.setswitchinterval(0.0005)       # hand the GIL over quickly: the emulator and the bridge share it
    from gprobot.b21.campaign import KINDS, REALTIME_KINDS, run_campaign
    kinds = tuple(args.kinds.split(",")) if args.kinds else (KINDS if args.transport == "lockstep"
                                                             else REALTIME_KINDS)
    bad = [k for k in kinds if k not in KINDS]
    if bad:
        ap.error(f"unknown fault kind(s) {', '.join(bad)}; known: {', '.join(KINDS)}")

    n = 200 if args.quick else args.faults
    out = Path(args.out) if args.out else ROOT / "figures" / "fault_campaign.json"
    if args.quick and not out.stem.endswith("_quick"):
        out = out.with_name(out.stem + "_quick" + out.suffix)      # never overwrite the full results
    logs = Path(args.logs) if args.logs else Path(tempfile.mkdtemp(prefix="gprobot-campaign-"))
    from tqdm import tqdm
    bar = tqdm(total=n, unit="fault", file=sys.stderr, mininterval=2.0)

    def progress(done, total):
        bar.update(done - bar.n)

    doc = run_campaign(n, args.seed, logs, time_scale=args.time_scale, transport=args.transport,
                       kinds=kinds, progress=progress)
    bar.close()
    doc["command"] = " ".join(["python", "experiments/fault_campaign.py"] + (argv or sys.argv[1:]))
    doc["machine"] = f"{platform.node()} {platform.processor() or platform.machine()}, python {platform.python_version()}"
    doc["logs"] = str(logs)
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
          f"{doc['spurious_aborts_before_injection']}, clock units measured right: "
          f"{sum(u['measured_right'] for u in doc['clock_units'].values())}/"
          f"{sum(u['sessions'] for u in doc['clock_units'].values())} sessions, bad clocks refused: "
          f"{doc['bad_clocks_refused']}/{doc['bad_clock_sessions']}, {doc['wall_s']:.0f} s wall -> {out}")
    return 0 if doc["unsafe_outcomes"] == 0 and doc["logs_intact"] else 1


if __name__ == "__main__":
    sys.exit(main())
