"""Scriptable faults for the B21 emulator (from Python or from ``gprobot emulate --fault``).

A :class:`Fault` is a kind, a start time, a duration and a few parameters.
From the command line: ``KIND@AT[+DURATION][:key=value,...]``, e.g.
``bump@5+1`` (a bumper pressed 5 s after the robot first moves, for 1 s),
``stall@3:stream=sonar``, ``corrupt@2+1:p=0.05``, ``disconnect@10``.
``AT`` counts robot seconds from the first motion command the emulator
receives (so a script does not depend on how long the host takes to start);
``Emulator.inject`` starts a fault now instead.

==================  ==========================================================  ==================
kind                what the emulated base does                                 parameters
==================  ==========================================================  ==================
``drop``            drops each outgoing byte with probability p                 ``p`` (1.0)
``corrupt``         XORs each outgoing byte with a random value, prob. p        ``p`` (0.02)
``delay``           holds every outgoing byte, then sends the backlog at once   -
``stall``           stops sending reports of one stream (or all)                ``stream`` (all)
``freeze_sonar``    keeps sending sonar reports, with the values at the start   -
``dead_sonar``      one transducer stops reporting                              ``sonar`` (1..24; 12)
``disconnect``      closes the line (pty master / TCP connection)               -
``bump``            a bumper panel reads pressed, no contact                    ``address`` (0x40)
``near_obstacle``   something the sonar sees appears close to one transducer    ``sonar`` (12), ``range_m`` (0.30)
``invisible``       an obstacle the sonars cannot see, ``distance_m`` ahead:    ``distance_m`` (0.03)
                    the robot runs into it (contact -> bumper, motion blocked)
``clock_freeze``    the report timestamps stop advancing (reports go on)        -
``clock_backwards`` the report timestamps jump back by ``jump_s``, then go on   ``jump_s`` (1.0)
==================  ==========================================================  ==================

``stream`` is one of ``all``, ``sonar``, ``odometry``, ``dio``.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

from ..errors import UsageError

KINDS = ("drop", "corrupt", "delay", "stall", "freeze_sonar", "dead_sonar", "disconnect", "bump",
         "near_obstacle", "invisible", "clock_freeze", "clock_backwards")
STREAMS = ("all", "sonar", "odometry", "dio")
_DEFAULTS = {
    "drop": {"p": 1.0}, "corrupt": {"p": 0.02}, "delay": {}, "stall": {"stream": "all"},
    "freeze_sonar": {}, "dead_sonar": {"sonar": 12}, "disconnect": {}, "bump": {"address": 0x40},
    "near_obstacle": {"sonar": 12, "range_m": 0.30}, "invisible": {"distance_m": 0.03},
    "clock_freeze": {}, "clock_backwards": {"jump_s": 1.0},
}


@dataclass(frozen=True)
class Fault:
    kind: str
    at_s: float = 0.0                    # robot s after the first motion command (script) or 0 (inject)
    duration_s: float = math.inf
    params: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"unknown fault kind {self.kind!r}; choose one of {', '.join(KINDS)}")
        if not (math.isfinite(self.at_s) and self.at_s >= 0):
            raise ValueError(f"fault start must be >= 0 s, got {self.at_s!r}")
        if not self.duration_s > 0:
            raise ValueError(f"fault duration must be > 0 s, got {self.duration_s!r}")
        unknown = set(self.params) - set(_DEFAULTS[self.kind])
        if unknown:
            raise ValueError(f"fault {self.kind} has no parameter(s) {', '.join(sorted(unknown))}; "
                             f"it takes {', '.join(_DEFAULTS[self.kind]) or 'none'}")
        p = self.param("p") if "p" in _DEFAULTS[self.kind] else None
        if p is not None and not 0 < p <= 1:
            raise ValueError(f"fault {self.kind}: p must be in (0, 1], got {p!r}")
        if self.kind == "stall" and self.param("stream") not in STREAMS:
            raise ValueError(f"fault stall: stream must be one of {', '.join(STREAMS)}")
        if self.kind in ("dead_sonar", "near_obstacle") and not 1 <= int(self.param("sonar")) <= 24:
            raise ValueError(f"fault {self.kind}: sonar must be 1..24, got {self.param('sonar')!r}")

    def param(self, name: str):
        return self.params.get(name, _DEFAULTS[self.kind][name])


_SPEC = re.compile(r"^(?P<kind>[a-z_]+)@(?P<at>[0-9.]+)(\+(?P<dur>[0-9.]+))?(:(?P<params>.*))?$")


def parse_fault(spec: str) -> Fault:
    """``KIND@AT[+DURATION][:key=value,...]`` -> :class:`Fault`; UsageError naming the problem."""
    m = _SPEC.match(spec.strip())
    if not m:
        raise UsageError(f"bad fault {spec!r}: expected KIND@AT[+DURATION][:key=value,...], e.g. bump@5+1")
    params: dict = {}
    if m.group("params"):
        for item in m.group("params").split(","):
            if "=" not in item:
                raise UsageError(f"bad fault {spec!r}: parameter {item!r} is not key=value")
            k, v = (x.strip() for x in item.split("=", 1))
            try:
                params[k] = int(v, 0) if re.fullmatch(r"0x[0-9a-fA-F]+|\d+", v) else float(v)
            except ValueError:
                params[k] = v
    try:
        return Fault(m.group("kind"), float(m.group("at")),
                     float(m.group("dur")) if m.group("dur") else math.inf, params)
    except ValueError as exc:
        raise UsageError(f"bad fault {spec!r}: {exc}") from None


#: faults certain to stop a case for a reason that is not a fitness evaluation (data, link, clock):
#: the random faults of an emulated evolution, each one a pause that ``--resume`` must survive
STOPPING = (("stall", {"stream": "all"}), ("stall", {"stream": "sonar"}), ("stall", {"stream": "odometry"}),
            ("stall", {"stream": "dio"}), ("dead_sonar", {}), ("drop", {"p": 1.0}), ("corrupt", {"p": 0.3}),
            ("disconnect", {}), ("clock_freeze", {}), ("clock_backwards", {}))


def random_stopping_fault(rng, horizon_s: float) -> Fault:
    """One fault of :data:`STOPPING`, at a uniform moment in ``[0, horizon_s)`` after the first motion."""
    kind, params = STOPPING[int(rng.integers(len(STOPPING)))]
    params = dict(params)
    if kind == "dead_sonar":
        params["sonar"] = int(rng.integers(1, 25))
    return Fault(kind, at_s=float(rng.uniform(0.0, horizon_s)), params=params)


def random_faults(rate_per_hour: float, seed: int, horizon_s: float = 3600.0) -> list[Fault]:
    """Stopping faults at Poisson moments (``rate_per_hour``) over ``horizon_s`` after the first motion."""
    import numpy as np
    rng = np.random.default_rng([int(seed), 0xFA17])
    out, t = [], 0.0
    while rate_per_hour > 0:
        t += float(rng.exponential(3600.0 / rate_per_hour))
        if t >= horizon_s:
            break
        f = random_stopping_fault(rng, 1.0)
        out.append(Fault(f.kind, at_s=t, params=f.params))
    return out
