"""``gprobot`` command line: one thin argparse shim per subcommand.

Commands are registered by module path and imported only when chosen, so
``gprobot --help`` starts fast and never compiles numba code.  Each command
module defines ``register(parser)`` (adds its options; must import nothing
heavy) and ``run(args) -> int``.  Errors are mapped to exit codes here and
nowhere else (see :mod:`gprobot.errors`).
"""
from __future__ import annotations

import argparse
import difflib
import importlib
import importlib.util
import sys
import traceback

from . import errors

#: name -> (module, one-line summary)
COMMANDS: dict[str, tuple[str, str]] = {
    "evolve": ("gprobot.commands.evolve", "evolve a controller with GP (simulator or robot)"),
    "eval": ("gprobot.commands.eval", "evaluate one program on the fitness cases of an environment"),
    "sample": ("gprobot.commands.sample", "random-sampling baseline (ramped half-and-half individuals)"),
    "emulate": ("gprobot.commands.emulate", "run a fake B21r that speaks rFLEX on a pty or TCP port"),
    "run": ("gprobot.commands.run", "drive fitness cases on a B21r (or the emulator) and log them"),
    "record": ("gprobot.commands.record", "record run logs in a pseudo-reality with hidden effects"),
    "diagnose": ("gprobot.commands.diagnose", "diagnose the sim-to-real gap from run logs"),
    "sweep": ("gprobot.commands.sweep", "GP runs over a grid of seeds x settings, on Dask (docs/cluster.md)"),
}


def _available() -> dict[str, tuple[str, str]]:
    out = {}
    for name, (module, summary) in COMMANDS.items():
        if importlib.util.find_spec(module) is not None:
            out[name] = (module, summary)
    return out


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    commands = _available()
    parser = argparse.ArgumentParser(
        prog="gprobot",
        description="Evolve reactive B21 corridor-following controllers with tree GP.",
        epilog="Run 'gprobot COMMAND --help' for the options of one command.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks instead of one-line errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, summary) in commands.items():
        p = sub.add_parser(name, help=summary, description=summary[:1].upper() + summary[1:] + ".")
        if name == command:
            importlib.import_module(module).register(p)
    return parser


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or exc.__class__.__name__


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = _available()
    chosen = next((a for a in argv if not a.startswith("-")), None)
    if chosen is not None and chosen not in commands:
        close = difflib.get_close_matches(chosen, list(commands), n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        print(f"gprobot: error: unknown command '{chosen}'{hint}", file=sys.stderr)
        return errors.BAD_INPUT
    parser = build_parser(chosen)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return errors.BAD_INPUT
    if args.debug:
        return importlib.import_module(commands[args.command][0]).run(args)
    try:
        return importlib.import_module(commands[args.command][0]).run(args)
    except errors.GprobotError as exc:
        print(f"gprobot: error: {_one_line(exc)}", file=sys.stderr)
        if exc.hint:
            print(f"gprobot: hint: {exc.hint}", file=sys.stderr)
        return exc.exit_code
    except (ValueError, OSError) as exc:
        # bad input that was not wrapped: a program that does not parse, a bad setting, a file
        print(f"gprobot: error: {_one_line(exc)}", file=sys.stderr)
        return errors.BAD_INPUT
    except KeyboardInterrupt:
        print("gprobot: interrupted", file=sys.stderr)
        return errors.INTERRUPTED
    except Exception:  # noqa: BLE001 - a bug: say so with the traceback
        traceback.print_exc()
        print("gprobot: internal error (a bug): please report the traceback above", file=sys.stderr)
        return errors.ERROR


if __name__ == "__main__":
    sys.exit(main())
