"""``python -m gprobot.foreign``: run logs from the foreign pseudo-reality without code."""
from __future__ import annotations

import argparse
import sys

from ..errors import UsageError


def _nonneg(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = -1
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}")
    return v


def _pos(text: str) -> int:
    v = _nonneg(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return v


def _seconds(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = -1.0
    if not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {text!r}")
    return v


def build_parser() -> argparse.ArgumentParser:
    from .effects import EFFECT_NAMES
    ap = argparse.ArgumentParser(
        prog="python -m gprobot.foreign",
        description="Write run logs (docs/runlog.md) from the foreign pseudo-reality: "
                    "physics written apart from gprobot's simulator, with optional hidden effects. "
                    "One log per program and run; the effects and the per-run nuisances go into a "
                    "sealed truth file beside the log directory (docs/foreign.md).",
        epilog="effects: " + ", ".join(EFFECT_NAMES) + ". Example: python -m gprobot.foreign "
               "'(IFLTE FR FL TL TR)' --effects 'ring:period_s=0.42,groups=4' --runs 3 --out logs/ring")
    ap.add_argument("programs", nargs="+", help="controllers as s-expressions (quote each)")
    grp = ap.add_mutually_exclusive_group()
    grp.add_argument("--effects", default="none",
                     help="effect spec 'name:param=value,...;name2:...' (default: none, the foreign null)")
    grp.add_argument("--blind", type=_nonneg, metavar="SEED",
                     help="draw hidden effects from SEED (draw_case) instead of --effects; "
                          "only the sealed truth file says which")
    ap.add_argument("--kind", choices=("null", "single", "pair", "outside"),
                    help="with --blind: the kind of case to draw (default: drawn too)")
    ap.add_argument("--runs", type=_pos, default=3, help="runs (start poses) per program (default 3)")
    ap.add_argument("--first-run", type=_nonneg, default=0, help="index of the first run (default 0)")
    ap.add_argument("--out", required=True, help="new or empty directory for the logs")
    ap.add_argument("--truth", default=None, help="sealed truth file (default: <out>.truth.json)")
    ap.add_argument("--env", default="corridor", help="environment id or gprobot-env file (default corridor)")
    ap.add_argument("--seed", type=_nonneg, default=0, help="seed of poses, nuisances and noise (default 0)")
    ap.add_argument("--no-tracker", action="store_true", help="log odometry only (no external tracker)")
    ap.add_argument("--time-limit", type=_seconds, default=300.0, help="seconds per run (default 300)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        from .generator import draw_case, generate
        if args.kind is not None and args.blind is None:
            raise UsageError("--kind needs --blind SEED")
        extra = None
        effects = args.effects
        if args.blind is not None:
            kind, effects = draw_case(args.blind, args.kind)
            extra = {"blind_seed": args.blind, "kind": kind}
        paths = generate(args.programs, effects, args.runs, args.out, env=args.env, seed=args.seed,
                         tracker=not args.no_tracker, time_limit_s=args.time_limit, truth_path=args.truth,
                         truth_extra=extra, first_run=args.first_run, progress=not args.quiet)
    except UsageError as exc:
        print(f"python -m gprobot.foreign: error: {exc}", file=sys.stderr)
        return exc.exit_code
    print(f"wrote {len(paths)} run log(s) to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
