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
    parser.add_argument("--learned-out", default=None, metavar="FILE",
                        help="where to write the learned effect when the library leaves a part unexplained "
                             "(default: DIR/learned.npz with --report DIR, else not kept); use it as "
                             "--effects learned:FILE (docs/learned.md)")
    parser.add_argument("--no-learned", action="store_true",
                        help="do not fit the learned effect, even when a part stays unexplained")


def run(args) -> int:
    from ..gap import diagnosis, report, tolerance
    from .common import print_json
    tol = tolerance.parse_overrides(args.tolerance)
    from pathlib import Path
    learned_out = args.learned_out or (str(Path(args.report) / "learned.npz") if args.report else None)
    d = diagnosis.diagnose(args.logs, env=args.env, fitness=args.fitness, seed=args.seed, progress=not args.json,
                           tolerances=tol, learned=not args.no_learned, learned_out=learned_out)
    if args.report:
        path = report.write(d, args.report)
        if not args.json:
            print(f"report: {path}")
    if args.json:
        print_json(d.doc)
    else:
        print(report.summary(d.doc))
    return 0
