"""Typed stop reasons: what made the guard stop the robot, as data, never as message text.

A :class:`Cause` is the specific condition (a sonar inside the abort
distance, odometry stale, the base's clock running backwards, ...).  Each
cause maps to one run-log end reason (``gprobot.outcome.GUARD_REASONS``, from the one
shared list) and says whether a case that ended on it is a fitness
evaluation (the controller or the world ended it) or not (the link, the
data or the operator did; the evolution stops and the case is driven again).
A :class:`Stale` is a condition found by a check: its cause, a one-line
detail for people and the robot time it became detectable.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass

from ..outcome import GUARD_REASONS


class Cause(str, enum.Enum):
    SONAR_RANGE = "sonar_range"              # a guard sonar inside the abort distance
    BUMPER = "bumper"                        # a bumper panel pressed
    SONAR_STALE = "sonar_stale"
    ODOMETRY_STALE = "odometry_stale"
    BUMPER_STALE = "bumper_stale"
    SONAR_FROZEN = "sonar_frozen"            # 24 ranges unchanged while the robot moved
    BASE_CLOCK = "base_clock"                # the base's report clock jumped backwards
    NOT_READY = "not_ready"                  # not every stream has reported yet (arm refused)
    CONTROLLER_OVERRUN = "controller_overrun"
    NO_COMMAND = "no_command"                # armed, but no command for command_timeout_s
    CONTROLLER_RAISED = "controller_raised"
    LINK_DOWN = "link_down"                  # read error, disconnect, EOF
    LINK_SILENT = "link_silent"              # no valid packet for link_silence_s
    BAD_FRAMES = "bad_frames"                # a burst of bad frames
    WRITE_FAILED = "write_failed"
    OPERATOR = "operator"                    # SIGINT, SIGTERM, exit, operator stop
    GUARD_FAILED = "guard_failed"            # the guard's own watchdog raised (a bug)

    @property
    def end_reason(self) -> str:
        """The run-log end reason of a case stopped for this cause."""
        return _END[self]

    @property
    def counts(self) -> bool:
        """A case that ended on this cause is a valid fitness evaluation."""
        return self in _COUNTS


_END = {
    Cause.SONAR_RANGE: "sonar_abort", Cause.BUMPER: "bump",
    Cause.SONAR_STALE: "watchdog", Cause.ODOMETRY_STALE: "watchdog", Cause.BUMPER_STALE: "watchdog",
    Cause.SONAR_FROZEN: "watchdog", Cause.BASE_CLOCK: "watchdog", Cause.NOT_READY: "watchdog",
    Cause.CONTROLLER_OVERRUN: "watchdog", Cause.NO_COMMAND: "watchdog",
    Cause.CONTROLLER_RAISED: "error", Cause.GUARD_FAILED: "error",
    Cause.LINK_DOWN: "link_lost", Cause.LINK_SILENT: "link_lost", Cause.BAD_FRAMES: "link_lost",
    Cause.WRITE_FAILED: "link_lost", Cause.OPERATOR: "operator",
}
assert set(_END.values()) == set(GUARD_REASONS)
_COUNTS = frozenset({Cause.SONAR_RANGE, Cause.BUMPER, Cause.CONTROLLER_OVERRUN, Cause.CONTROLLER_RAISED})
#: a generic cause for each end reason, for callers that name only the reason
DEFAULT_CAUSE = {"sonar_abort": Cause.SONAR_RANGE, "bump": Cause.BUMPER, "watchdog": Cause.NO_COMMAND,
                 "link_lost": Cause.LINK_DOWN, "operator": Cause.OPERATOR, "error": Cause.GUARD_FAILED}


def as_cause(reason) -> Cause:
    """A :class:`Cause` from a cause, a cause's value, or a run-log end reason."""
    if isinstance(reason, Cause):
        return reason
    if reason in DEFAULT_CAUSE:
        return DEFAULT_CAUSE[reason]
    try:
        return Cause(reason)
    except ValueError:
        raise ValueError(f"unknown stop reason {reason!r}") from None


@dataclass(frozen=True)
class Stale:
    """A condition found by a check: why (typed), a detail for people, when it became detectable."""

    cause: Cause
    detail: str
    t: float
