"""A second pseudo-reality generator, written apart from gprobot's simulator.

It validates the gap diagnosis on physics it did not write (docs/foreign.md).

It has its own environment reader, ray caster, sonar beam sampling, 1 ms
wheel-level motion integration, odometry with per-run errors, firing
schedules and effects; it shares with the rest of gprobot only the
interpreter (one interpreter for everything), the run-log writer and the
sealed truth files.  ``docs/foreign.md`` says how and why it differs.

    from gprobot.foreign import generate, draw_case, EFFECT_NAMES
"""
from __future__ import annotations

from .effects import EFFECT_NAMES, format_spec, parse_spec
from .generator import KINDS, draw_case, generate

__all__ = ["generate", "draw_case", "EFFECT_NAMES", "KINDS", "parse_spec", "format_spec"]
