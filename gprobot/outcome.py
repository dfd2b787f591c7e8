"""Why a fitness case ended: one list for the simulator, the robot bridge and the run logs.

Every producer gives one of :data:`END_REASONS`; each may give only its subset:

* the simulator: :data:`SIM_REASONS` (its int8 codes are the indices, ``REASON_*``);
* a safety guard on the robot: :data:`GUARD_REASONS` (it never ends a case by the clock);
* a run log: any of :data:`END_REASONS`, and a reader marks a log without an end record
  :data:`INCOMPLETE` (no writer may).
"""
from __future__ import annotations

END_REASONS = ("time_limit", "sonar_abort", "bump", "watchdog", "link_lost", "operator", "error")
TIME_LIMIT, SONAR_ABORT, BUMP, WATCHDOG, LINK_LOST, OPERATOR, ERROR = END_REASONS

#: what the simulator produces, in the order of its codes
SIM_REASONS = (TIME_LIMIT, SONAR_ABORT, BUMP)
REASON_TIME, REASON_SONAR, REASON_BUMP = range(len(SIM_REASONS))

#: what a safety guard trips with
GUARD_REASONS = (SONAR_ABORT, BUMP, WATCHDOG, LINK_LOST, OPERATOR, ERROR)

#: set by a run-log reader only
INCOMPLETE = "incomplete"

#: ends that say nothing about the controller's behaviour: the run was cut short from outside
#: (a guard's watchdog, the link, the operator, an error, a log that stops).  A comparison with
#: the simulator treats such a run as censored at its stop and compares both up to then.
CENSORING = (WATCHDOG, LINK_LOST, OPERATOR, ERROR, INCOMPLETE)
