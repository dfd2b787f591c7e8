"""``gprobot diagnose``: where the sim-to-real gap lies, which effect causes it, how far it shrinks."""
from __future__ import annotations

import argparse

from .common import seed_int


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("logs", nargs="+", metavar="LOG", help="run logs (.jsonl) or directories of them")
    parser.add_argument("--env", default=None, metavar="ENV",
                        help="environment id or file the logs must come from (default: the one the logs name)")
    parser.add_argument("--json", action="store_true", help="write the diagnosis as one JSON document to stdout")
    parser.add_argument("--report", default=None, metavar="DIR",
                        help="write report.md, diagnosis.json and figures into DIR")
    parser.add_argument("--fitness", choices=("sqrt", "cubed"), default="sqrt", help="raw fitness per case")
    parser.add_argument("--seed", type=seed_int, default=0, help="seed of the bootstrap and the noise floor")
    parser.add_argument("--tolerance", action="append", default=[], metavar="KEY=VALUE",
                        help="override one materiality tolerance (repeatable), e.g. decision_flip_share=0.05 "
                             "or turn_gain=0.05; the keys and defaults are gprobot.gap.tolerance.Tolerances "
                             "(docs/gap.md)")


def run(args) -> int:
    from ..gap import diagnosis, report, tolerance
    from .common import print_json
    tol = tolerance.parse_overrides(args.tolerance)
    d = diagnosis.diagnose(args.logs, env=args.env, fitness=args.fitness, seed=args.seed, progress=not args.json,
                           tolerances=tol)
    if args.report:
        path = report.write(d, args.report)
        if not args.json:
            print(f"report: {path}")
    if args.json:
        print_json(d.doc)
    else:
        print(report.summary(d.doc))
    return 0
