"""Helpers shared by the subcommands (light: nothing here imports numba)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..config import DEFAULT_ENV, DEFAULT_SIM, FITNESS_FUNCTIONS, SIM_PRESETS, GPConfig
from ..errors import UsageError

JSON_SCHEMA = 1


def read_program(text_or_path: str) -> str:
    """An s-expression given on the command line, or the path of a file holding one."""
    from ..tree import NAMES, TERMINALS
    s = text_or_path.strip()
    if s.startswith("(") or s.upper() in {NAMES[op] for op in TERMINALS}:
        return s
    p = Path(text_or_path)
    if p.is_file():
        try:
            return p.read_text(encoding="utf-8").strip()
        except (OSError, UnicodeDecodeError) as exc:
            raise UsageError(f"cannot read program file {p}: {exc}") from None
    raise UsageError(f"{text_or_path!r} is neither an s-expression nor a program file",
                     hint="quote the program, e.g. '(IFLTE FR FL TL TR)'")


def parse_program(text: str, origin: str = "program"):
    """Parse with the position of any error in the message (UsageError, exit 2)."""
    from ..interpreter import Program
    from ..tree import ProgramSyntaxError
    try:
        return Program.parse(text)
    except ProgramSyntaxError as exc:
        raise UsageError(f"{origin}: {exc}") from None


def _int_at_least(value: str, least: int, what: str) -> int:
    try:
        n = int(value)
    except ValueError:
        n = least - 1
    if n < least:
        raise argparse.ArgumentTypeError(f"expected {what}, got {value!r}")
    return n


def positive_int(value: str) -> int:
    return _int_at_least(value, 1, "a positive integer")


def seed_int(value: str) -> int:
    return _int_at_least(value, 0, "a non-negative integer seed")


def load_world_or_fail(name: str):
    """The environment by id or path; the loader's UsageError names what is wrong."""
    from ..sim.world import load_world
    return load_world(name)


def shorten(text: str, limit: int) -> str:
    """``text`` cut to ``limit`` characters, ending in '...' when cut (long programs in summaries)."""
    return text if len(text) <= limit else text[:limit - 3] + "..."


def print_json(doc: dict) -> None:
    json.dump({"schema": JSON_SCHEMA, **doc}, sys.stdout, indent=2, default=float)
    sys.stdout.write("\n")


def add_sim_preset_option(p: argparse.ArgumentParser) -> None:
    """``--sim NAME``: a named simulator setting (rays, beam, sonar origin, environment)."""
    p.add_argument("--sim", default=DEFAULT_SIM, metavar="NAME",
                   help=f"simulator preset: {', '.join(SIM_PRESETS)} (default: {DEFAULT_SIM}). 'default' is the "
                        "conventions (5 rays over +-15 deg, readings from the robot's centre, the corridor); "
                        "'paper' is the reading of the paper's unknowns calibrated on its counts (docs/calibration.md)")


def sim_preset_or_fail(name: str):
    """The :class:`gprobot.config.SimPreset` called ``name``; UsageError (exit 2) naming the known ones."""
    from ..config import sim_preset
    try:
        return sim_preset(name)
    except ValueError as exc:
        raise UsageError(f"--sim: {exc}") from None


def resolve_sim(args: argparse.Namespace):
    """The preset of ``args.sim``; fills ``args.env`` with the preset's environment when none was given."""
    preset = sim_preset_or_fail(getattr(args, "sim", DEFAULT_SIM))
    if getattr(args, "env", None) is None:
        args.env = preset.env
    return preset


def add_sim_options(p: argparse.ArgumentParser, cases_default: int = GPConfig.fitness_cases) -> None:
    add_sim_preset_option(p)
    p.add_argument("--env", default=None, metavar="ENV",
                   help="environment id (corridor, large, ...: envs/) or path of an environment file "
                        f"(default: the --sim preset's, {DEFAULT_ENV} for --sim {DEFAULT_SIM})")
    p.add_argument("--fitness-cases", type=positive_int, default=cases_default, metavar="N",
                   help=f"number of fitness cases: the first N start poses of the environment (default: {cases_default})")
    p.add_argument("--fitness", choices=FITNESS_FUNCTIONS, default=GPConfig.fitness,
                   help="raw fitness per case: sqrt = 1 - D(1 - sqrt(R_s)) (paper 4.2), "
                        f"cubed = 1 - D(1 - R_s)^3 (paper Fig. 6) (default: {GPConfig.fitness})")
    p.add_argument("--effects", default="none", metavar="SPEC",
                   help="unmodelled effects to add to the simulator, e.g. 'specular:critical_deg=20;"
                        "latency:latency_s=0.3' (default: none, the nominal simulator)")
