"""The exception tree and the exit codes, in one place (after pip's status_codes).

    GprobotError            anything gprobot reports to a user as one line
    +-- UsageError          bad input: a file, a program, an option    -> exit 2
    +-- SafetyStop          a guard stopped the robot                  -> exit 3

Parse errors of programs (``tree.ProgramSyntaxError``) and invalid
configuration values (``ValueError`` raised by the frozen configs) are bad
input too; the CLI maps them to exit 2.
"""
from __future__ import annotations

SUCCESS = 0
ERROR = 1            # an unexpected failure (a bug): traceback printed
BAD_INPUT = 2        # the user's input is wrong: one line, no traceback
SAFETY_STOP = 3      # a safety guard stopped the robot
INTERRUPTED = 130    # Ctrl-C


class GprobotError(Exception):
    """An error with a one-line message and an optional hint."""

    exit_code = ERROR

    def __init__(self, message: str, hint: str | None = None):
        super().__init__(message)
        self.hint = hint


class UsageError(GprobotError):
    """Bad input: a wrong option, file, program, checkpoint or log."""

    exit_code = BAD_INPUT


class SafetyStop(GprobotError):
    """A safety guard stopped the robot; the message says which and why for people, ``reason``
    (a ``gprobot.b21.reasons.Cause`` or None) says it for code."""

    exit_code = SAFETY_STOP

    def __init__(self, message: str, hint: str | None = None, reason=None):
        super().__init__(message, hint)
        self.reason = reason
