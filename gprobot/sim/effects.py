"""Unmodelled effects: parameterised pieces of the simulator's pipeline.

The simulator is one compiled pipeline::

    geometry -> ray ranges -> [ray effects] -> sonar readings -> [sensor effects]
             -> what the controller sees -> interpreter -> command
             -> [actuator effects] -> motion            (and odometry, for logs)

Every stage reads its parameters from one ``float64`` vector (layout below)
whose defaults are the nominal simulator, so *the nominal simulator is the
library with every effect off*.  An :class:`Effect` is a frozen dataclass
that writes its own slots of that vector; effects compose by writing
different slots.  The gap diagnosis adds and removes effects in this same
simulator, the recorder hides them in a pseudo-reality, the emulator can
carry them.

An effect's class is the one place that defines it (:func:`register` checks
that nothing is missing and fails at import otherwise): its parameters, their
slots in the vector and their plausible ranges (what a B21 plausibly shows,
from the sonar and B21 facts in ``docs/simulator.md``), its part of the loop
(:data:`PARTS`), its flags (stochastic, memory, odometry only, determined by
the commands), the diagnosis' fit grid, the blind validation's magnitudes, and
the name of its compiled kernel piece in :mod:`gprobot.sim.pieces`.  What
``memoryless`` and "without the stochastic effects" mean is derived from the
flags (:data:`MEMORY_SLOTS`, :func:`strip_stochastic`).  ``in_library =
False`` marks effects that exist only to validate the diagnosis (the diagnosis
must call them *unexplained*).

A new effect is one class here plus one piece in ``pieces.py`` (and the call
of that piece in its stage of ``kernel.py``).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Iterable

import numpy as np

from ..errors import UsageError
from . import learned, pieces
from .slots import (  # the layout each effect declares its slots in
    SPECULAR_ANGLE, SPECULAR_MODE, NOISE_ABS, NOISE_REL, RING_PERIOD, BLIND_MIN, CROSSTALK_P, LATENCY,
    TURN_GAIN, SPEED_SCALE, SPEED_DECAY, ROT_ACCEL, TRANS_ACCEL, ODO_DIST, ODO_HEAD, BEAM_HALF, SONAR_LAG,
    DEAD_SONAR, SIDE_LOBE_DEG, SIDE_LOBE_P, ABSORB_P, ABSORB_PARITY, RING_GROUPS, RING_INTERLEAVE, RING_ORDER,
    SPECULAR_SOFT, SPECULAR_TRIALS)

DEG = math.pi / 180.0

#: the parts of the loop an effect belongs to (one vocabulary: effects, fit, diagnosis)
PARTS = ("sensing", "motion", "odometry")

#: what every effect class must declare in its own body (:func:`register` checks)
REQUIRED = ("name", "part", "in_library", "ranges", "slots", "stochastic", "memory", "odometry_only",
            "commands_determine", "grid", "blind", "piece")


def _lin(a, b, n) -> tuple:
    """A fit grid of n values from a to b (rounded to 1e-6)."""
    return tuple(np.round(np.linspace(a, b, n), 6))


@dataclass(frozen=True)
class Effect:
    """Base class: one unmodelled effect with its parameters.

    Class attributes (declared by every effect, checked by :func:`register`):

    * ``name``, ``part`` (one of :data:`PARTS`), ``in_library``;
    * ``ranges``: parameter -> (low, high, unit), the plausible range, also the fit
      bounds; a unit ``"deg"`` is stored in its slot in radians;
    * ``slots``: parameter -> index in the parameter vector; ``off``: parameter ->
      the slot value of the nominal simulator (default 0.0);
    * flags: ``stochastic`` (draws keyed random numbers: the replays strip it),
      ``draws`` (the parameters that, away from their off value, make the effect draw
      keyed random numbers per ping while the replays keep it: the soft specular loss),
      ``memory`` (the parameters that, when on, make a period depend on more than
      the pose and the command in force: latency, ring timing, a decaying battery),
      ``odometry_only`` (changes the logged odometry, never the motion),
      ``commands_determine`` (the state after k periods is a function of the start
      pose and the commands: what the behavioural memo needs; must be True for an
      effect the simulator carries);
    * ``grid``: parameter -> coarse fit values (``None``: the effect's form is read
      from the logs, not fitted on a grid); ``discrete``: parameters not refined;
      ``quantum``: parameter -> smallest meaningful step;
    * ``blind``: parameter -> list of (low, high) alternatives the blind validation
      draws from (``{}``: never drawn);
    * ``form_params``: parameters of the effect's *form* (e.g. the ring's firing
      schedule), read from the logs by the diagnosis rather than fitted on the grid,
      never drawn blind (no grid or blind entry needed); at their default (the
      library's form) they are left out of :meth:`spec` and :meth:`magnitudes`, so
      every spec and result from before the form existed reads the same;
    * ``piece``: the name of its compiled kernel piece in :mod:`gprobot.sim.pieces`.
    """

    name: ClassVar[str] = ""
    part: ClassVar[str] = ""
    in_library: ClassVar[bool] = True
    ranges: ClassVar[dict] = {}
    slots: ClassVar[dict] = {}
    off: ClassVar[dict] = {}
    stochastic: ClassVar[bool] = False
    draws: ClassVar[tuple] = ()
    memory: ClassVar[tuple] = ()
    odometry_only: ClassVar[bool] = False
    commands_determine: ClassVar[bool] = True
    grid: ClassVar[dict | None] = None
    discrete: ClassVar[tuple] = ()
    quantum: ClassVar[dict] = {}
    blind: ClassVar[dict] = {}
    form_params: ClassVar[tuple] = ()
    piece: ClassVar[str] = ""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.type in (int, "int") and isinstance(v, float) and v.is_integer():
                object.__setattr__(self, f.name, int(v))       # an integer parameter given as 1.0
                v = int(v)
            if isinstance(v, (int, float)) and not math.isfinite(v):
                raise ValueError(f"{self.name}: {f.name} must be finite, got {v!r}")
            if f.name in self.ranges:
                lo, hi, _ = self.ranges[f.name]
                if not (lo <= v <= hi):
                    raise ValueError(f"{self.name}: {f.name}={v!r} outside its range [{lo}, {hi}]")

    @classmethod
    def params(cls) -> tuple:
        """Its parameter names, in field order."""
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def slot_value(cls, param: str, value) -> float:
        """A parameter's value as its slot holds it (degrees become radians)."""
        return value * DEG if cls.ranges[param][2] == "deg" else float(value)

    def apply(self, params: np.ndarray) -> None:
        """Write this effect's slots of a parameter vector."""
        for p, i in self.slots.items():
            params[i] = self.slot_value(p, getattr(self, p))

    def _shown(self) -> list:
        """The fields a spec and the magnitudes show: the form's parameters only when one
        of them is off its default (the library's form)."""
        fields = dataclasses.fields(self)
        if any(getattr(self, f.name) != f.default for f in fields if f.name in self.form_params):
            return list(fields)
        return [f for f in fields if f.name not in self.form_params]

    def spec(self) -> str:
        args = ",".join(f"{f.name}={getattr(self, f.name):g}" if isinstance(getattr(self, f.name), float)
                        else f"{f.name}={getattr(self, f.name)}" for f in self._shown())
        return f"{self.name}:{args}" if args else self.name

    def magnitudes(self) -> dict:
        return {f.name: getattr(self, f.name) for f in self._shown()}


EFFECTS: dict[str, type[Effect]] = {}


def register(cls: type[Effect]) -> type[Effect]:
    """Add an effect class to the library, refusing one that misses a piece.

    Every attribute of :data:`REQUIRED` must be declared in the class's own body;
    the part must be one of :data:`PARTS`; every parameter needs a range, a slot
    no other effect uses and (unless ``grid`` is None) fit values inside its range;
    ``memory`` names parameters; blind magnitudes lie inside the ranges; the kernel
    piece exists in :mod:`gprobot.sim.pieces`.  Raises ``TypeError`` naming what is
    missing.
    """
    what = f"effect class {cls.__name__}"
    missing = [a for a in REQUIRED if a not in cls.__dict__]
    if missing:
        raise TypeError(f"{what} does not declare {', '.join(missing)}")
    if not cls.name or cls.name in EFFECTS:
        raise TypeError(f"{what}: name {cls.name!r} is empty or taken")
    if cls.part not in PARTS:
        raise TypeError(f"{what}: part {cls.part!r} is not one of {', '.join(PARTS)}")
    params = cls.params()
    if not params or set(cls.ranges) != set(params) or set(cls.slots) != set(params):
        raise TypeError(f"{what}: parameters {params} need exactly one range and one slot each")
    used = {i: (n, p) for n, c in EFFECTS.items() for p, i in c.slots.items()}
    for p, i in cls.slots.items():
        if not isinstance(i, int) or i < 0 or i in used:
            raise TypeError(f"{what}: slot {i!r} of {p} clashes with {used.get(i, 'nothing valid')}")
    form = set(cls.__dict__.get("form_params", ()))
    if set(cls.off) - set(params) or set(cls.memory) - set(params) or set(cls.discrete) - set(params) \
            or set(cls.quantum) - set(params) or form - set(params):
        raise TypeError(f"{what}: off/memory/discrete/quantum name a parameter it does not have")
    if cls.grid is not None:
        if set(cls.grid) != set(params) - form:
            raise TypeError(f"{what}: the fit grid needs values for every parameter {params} but its form's")
        for p, vals in cls.grid.items():
            lo, hi, _ = cls.ranges[p]
            if not vals or not all(lo <= v <= hi for v in vals):
                raise TypeError(f"{what}: fit grid of {p} empty or outside its range")
    for p, alts in cls.blind.items():
        lo, hi, _ = cls.ranges[p]
        if p not in params or not all(lo <= a <= b <= hi for a, b in alts):
            raise TypeError(f"{what}: blind magnitudes of {p} outside its range")
    if cls.blind and set(cls.blind) != set(params) - form:
        raise TypeError(f"{what}: blind magnitudes need every parameter {params} but its form's")
    if cls.grid is None and cls.in_library:
        host = EFFECTS.get(cls.__dict__.get("form_of", ""))
        if host is None or host.grid is None or host.part != cls.part:
            raise TypeError(f"{what}: without a fit grid it must name form_of, the library effect of its "
                            "part whose fit reads its form from the logs")
    if not cls.commands_determine:
        raise TypeError(f"{what}: the simulator's state must be a function of the commands (the memo's "
                        "exactness); key randomness on (seed, case, step, sonar)")
    fn = getattr(pieces, cls.piece, None) if cls.piece else None
    if fn is None or not hasattr(fn, "py_func"):
        raise TypeError(f"{what}: no compiled kernel piece {cls.piece!r} in gprobot.sim.pieces")
    EFFECTS[cls.name] = cls
    return cls


@register
@dataclass(frozen=True)
class SpecularReflection(Effect):
    """Smooth walls are acoustic mirrors: a ray meeting a wall beyond the critical
    incidence angle returns no echo (``multipath=0``) or, after one mirror bounce,
    the length of the bounced path (``multipath=1``).
    Range: 10-40 deg (USARSim 10, Webots 22.5, GEARS 40).
    Signature: readings far *longer* than the geometry at oblique walls, growing
    with incidence angle; never shorter; bumps with no sonar abort.

    Its form, the loss's shape, is read from the logs: ``soft_deg`` = 0 is a hard cut at
    the critical angle; > 0 a logistic ramp of that scale (deg) around it: each ray has
    its own critical angle, critical_deg + soft_deg x logit(u^(1/trials)), u keyed by the ray and ping
    (``pieces.specular_threshold``), so the share of echoes lost at incidence a is
    p = 1 / (1 + exp(-(a - critical_deg) / soft_deg)) per echo trial, p^trials per ray of
    the fan (``trials``: the independent trials one ray stands for, a beam sampled finer
    than the fan), drawn anew per ray and ping (u keyed by seed, case, step, ray).  ``gap.fit`` fits the soft form by the
    likelihood of a loss drawn per echo trial and ping over a finer fan (``fit.SOFT_FAN_RAYS``
    rays, one trial each; the spec then says ``trials`` = its rays / the fan's)."""

    name: ClassVar[str] = "specular"
    part: ClassVar[str] = "sensing"
    in_library: ClassVar[bool] = True
    ranges: ClassVar[dict] = {"critical_deg": (5.0, 80.0, "deg"), "multipath": (0, 1, ""),
                              "soft_deg": (0.0, 15.0, "deg"), "trials": (1.0, 20.0, "")}
    slots: ClassVar[dict] = {"critical_deg": SPECULAR_ANGLE, "multipath": SPECULAR_MODE, "soft_deg": SPECULAR_SOFT,
                             "trials": SPECULAR_TRIALS}
    off: ClassVar[dict] = {"critical_deg": 10.0, "trials": 1.0}   # any angle >= pi/2 (rad) is off
    stochastic: ClassVar[bool] = False
    memory: ClassVar[tuple] = ()
    odometry_only: ClassVar[bool] = False
    commands_determine: ClassVar[bool] = True
    grid: ClassVar[dict] = {"critical_deg": _lin(5, 80, 16), "multipath": (0, 1)}
    discrete: ClassVar[tuple] = ("multipath",)
    blind: ClassVar[dict] = {"critical_deg": [(10.0, 50.0)], "multipath": [(0, 1)]}
    form_params: ClassVar[tuple] = ("soft_deg", "trials")
    draws: ClassVar[tuple] = ("soft_deg",)       # a soft loss is drawn per ray and ping
    piece: ClassVar[str] = "specular_ray"
    critical_deg: float = 22.5
    multipath: int = 0
    soft_deg: float = 0.0
    trials: float = 1.0


@register
@dataclass(frozen=True)
class BeamWidth(Effect):
    """The real main lobe differs from the nominal +-15 deg cone (side lobes
    echo flat walls up to +-42 deg; a narrow lobe misses thin obstacles).
    Range: 3-42 deg half-angle.  Signature: short readings where a wall or an
    edge lies just inside (wide) or outside (narrow) the nominal cone; residual
    largest beside corners and thin obstacles."""

    name: ClassVar[str] = "beam"
    part: ClassVar[str] = "sensing"
    in_library: ClassVar[bool] = True
    ranges: ClassVar[dict] = {"half_deg": (3.0, 42.0, "deg")}
    slots: ClassVar[dict] = {"half_deg": BEAM_HALF}
    stochastic: ClassVar[bool] = False
    memory: ClassVar[tuple] = ()
    odometry_only: ClassVar[bool] = False
    commands_determine: ClassVar[bool] = True
    grid: ClassVar[dict] = {"half_deg": _lin(3, 42, 14)}
    blind: ClassVar[dict] = {"half_deg": [(5.0, 10.0), (20.0, 40.0)]}
    piece: ClassVar[str] = "beam_half_angle"
    half_deg: float = 25.0


@register
@dataclass(frozen=True)
class RangeNoise(Effect):
    """Random range error of an echo: Gaussian, sigma = abs + rel * range
    (Polaroid 6500: +-1 % of the reading).  Range: 0-0.1 m, 0-5 %.
    Signature: zero-mean residual whose spread grows with range, the same at
    every incidence angle and place."""

    name: ClassVar[str] = "noise"
    part: ClassVar[str] = "sensing"
    in_library: ClassVar[bool] = True
    ranges: ClassVar[dict] = {"sigma_m": (0.0, 0.2, "m"), "rel": (0.0, 0.1, "")}
    slots: ClassVar[dict] = {"sigma_m": NOISE_ABS, "rel": NOISE_REL}
    stochastic: ClassVar[bool] = True
    memory: ClassVar[tuple] = ()
    odometry_only: ClassVar[bool] = False
    commands_determine: ClassVar[bool] = True
    grid: ClassVar[dict] = {"sigma_m": (0.0, 0.002, 0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.2),
                            "rel": (0.0, 0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1)}
    blind: ClassVar[dict] = {"sigma_m": [(0.003, 0.05)], "rel": [(0.0, 0.03)]}
    piece: ClassVar[str] = "noise_reading"
    sigma_m: float = 0.02
    rel: float = 0.01


@register
@dataclass(frozen=True)
class RingFiring(Effect):
    """The 24 sonars fire in turn, so a reading was taken up to one ring period ago
    (RHINO, a B21: 1.3 Hz, i.e. ~0.77 s per ring).  Range: 0.1-1.5 s.
    Signature: residual only while turning (and growing with turn rate),
    the sonar's reading lags the geometry by a sonar-dependent delay.

    Its form, the firing schedule, is read from the logs (readings that repeat bit
    for bit): ``groups`` of sonars fire together, one group every period / groups;
    ``interleave=1`` puts sonar i (0-based) in group i mod groups, ``0`` in contiguous
    blocks of 24 / groups; the n-th firing of a ring is group n * ``order_step`` mod
    groups (coprime with groups, so every group fires).  The default (24 groups, 1, 1)
    is the library's fixed sequence: sonar i fires at phase i * period / 24."""

    name: ClassVar[str] = "ring"
    part: ClassVar[str] = "sensing"
    in_library: ClassVar[bool] = True
    ranges: ClassVar[dict] = {"period_s": (0.1, 2.0, "s"), "groups": (1, 24, ""), "interleave": (0, 1, ""),
                              "order_step": (1, 23, "")}
    slots: ClassVar[dict] = {"period_s": RING_PERIOD, "groups": RING_GROUPS, "interleave": RING_INTERLEAVE,
                             "order_step": RING_ORDER}
    off: ClassVar[dict] = {"groups": 24.0, "interleave": 1.0, "order_step": 1.0}
    stochastic: ClassVar[bool] = False
    memory: ClassVar[tuple] = ("period_s",)   # the schedule alone keeps no state: only with a period
    odometry_only: ClassVar[bool] = False
    commands_determine: ClassVar[bool] = True
    grid: ClassVar[dict] = {"period_s": _lin(0.1, 2.0, 20)}
    blind: ClassVar[dict] = {"period_s": [(0.2, 1.5)]}
    form_params: ClassVar[tuple] = ("groups", "interleave", "order_step")
    piece: ClassVar[str] = "ring_fires"
    period_s: float = 0.77
    groups: int = 24
    interleave: int = 1
    order_step: int = 1

    def __post_init__(self) -> None:
        super().__post_init__()
        if 24 % self.groups:
            raise ValueError(f"ring: groups must divide 24 (1, 2, 3, 4, 6, 8, 12, 24), got {self.groups}")
        if math.gcd(self.order_step, self.groups) != 1:
            raise ValueError(f"ring: order_step={self.order_step} must be coprime with groups={self.groups} "
                             "so that every group fires")

    def firing_slots(self) -> np.ndarray:
        """The firing slot (0 .. groups - 1) of each sonar: it fires at phase slot x period / groups."""
        return np.array([pieces.ring_slot(i, 24, float(self.groups), float(self.interleave),
                                          float(self.order_step)) for i in range(24)], dtype=np.int64)


@register
@dataclass(frozen=True)
class BlindZone(Effect):
    """Polaroid blanking: no echo closer than ``min_m`` to the transducer
    (about 0.15 m; 0.41 m with the default 2.38 ms blanking).  Range: 0.05-0.5 m.
    Signature: maximum readings where the geometry is very close; contact with
    no sonar abort."""

    name: ClassVar[str] = "blind"
    part: ClassVar[str] = "sensing"
    in_library: ClassVar[bool] = True
    ranges: ClassVar[dict] = {"min_m": (0.02, 0.6, "m")}
    slots: ClassVar[dict] = {"min_m": BLIND_MIN}
    stochastic: ClassVar[bool] = False
    memory: ClassVar[tuple] = ()
    odometry_only: ClassVar[bool] = False
    commands_determine: ClassVar[bool] = True
    grid: ClassVar[dict] = {"min_m": _lin(0.02, 0.6, 15)}
    blind: ClassVar[dict] = {"min_m": [(0.15, 0.5)]}
    piece: ClassVar[str] = "blind_ray"
    min_m: float = 0.15


@register
@dataclass(frozen=True)
class Crosstalk(Effect):
    """A sonar hears its neighbour's echo.  NOT in the diagnosis library: it exists
    to check that the diagnosis calls an effect outside its library *unexplained*.
    Signature: a reading equal to the neighbouring sonar's geometric range."""

    name: ClassVar[str] = "crosstalk"
    part: ClassVar[str] = "sensing"
    in_library: ClassVar[bool] = False
    ranges: ClassVar[dict] = {"p": (0.0, 1.0, "")}
    slots: ClassVar[dict] = {"p": CROSSTALK_P}
    stochastic: ClassVar[bool] = True
    memory: ClassVar[tuple] = ()
    odometry_only: ClassVar[bool] = False
    commands_determine: ClassVar[bool] = True
    grid: ClassVar[dict] = {"p": _lin(0.0, 1.0, 11)}       # not fitted (out of the library)
    blind: ClassVar[dict] = {"p": [(0.05, 0.4)]}
    piece: ClassVar[str] = "crosstalk_reading"
    p: float = 0.3


@register
@dataclass(frozen=True)
class CommandLatency(Effect):
    """Commands reach the motors late (the paper's two processes and the OS
    scheduler; rFLEX's 10 ms quiet-line rule).  Range: 0-1 s.
    Signature: the heading responds to a command change a fixed time late;
    decision and sensing residuals are zero, the motion residual peaks at
    command changes."""

    name: ClassVar[str] = "latency"
    part: ClassVar[str] = "motion"
    in_library: ClassVar[bool] = True
    ranges: ClassVar[dict] = {"latency_s": (0.0, 1.5, "s")}
    slots: ClassVar[dict] = {"latency_s": LATENCY}
    stochastic: ClassVar[bool] = False
    memory: ClassVar[tuple] = ("latency_s",)
    odometry_only: ClassVar[bool] = False
    commands_determine: ClassVar[bool] = True
    grid: ClassVar[dict] = {"latency_s": _lin(0.0, 1.5, 16)}
    discrete: ClassVar[tuple] = ("latency_s",)
    quantum: ClassVar[dict] = {"latency_s": 0.05}
    blind: ClassVar[dict] = {"latency_s": [(0.1, 1.0)]}
    piece: ClassVar[str] = "latency_steps"
    latency_s: float = 0.3


@register
@dataclass(frozen=True)
class TurnRateGain(Effect):
    """Rotational slip or a mis-set rotation scale: the robot turns at ``gain``
    times the commanded rate (B21r calibrations disagree by 1 % in heading).
    Range: 0.5-1.5.  Signature: heading change proportional to the command but
    scaled; straight segments are unaffected."""

    name: ClassVar[str] = "turn_gain"
    part: ClassVar[str] = "motion"
    in_library: ClassVar[bool] = True
    ranges: ClassVar[dict] = {"gain": (0.3, 1.7, "")}
    slots: ClassVar[dict] = {"gain": TURN_GAIN}
    off: ClassVar[dict] = {"gain": 1.0}
    stochastic: ClassVar[bool] = False
    memory: ClassVar[tuple] = ()
    odometry_only: ClassVar[bool] = False
    commands_determine: ClassVar[bool] = True
    grid: ClassVar[dict] = {"gain": _lin(0.3, 1.7, 29)}
    blind: ClassVar[dict] = {"gain": [(0.6, 0.95), (1.05, 1.4)]}
    piece: ClassVar[str] = "turn_gain_rate"
    gain: float = 0.8


@register
@dataclass(frozen=True)
class SpeedScale(Effect):
    """Forward speed differs from 0.1 m/s (battery voltage, a distance scale off
    by 1.7 % between drivers) and may decay as the battery runs down.
    Range: scale 0.5-1.5, decay 0-10 %/min.  Signature: path length per time
    scaled; turning arcs scaled in radius; residual grows along the path."""

    name: ClassVar[str] = "speed"
    part: ClassVar[str] = "motion"
    in_library: ClassVar[bool] = True
    ranges: ClassVar[dict] = {"scale": (0.3, 1.7, ""), "decay_per_min": (0.0, 0.2, "1/min")}
    slots: ClassVar[dict] = {"scale": SPEED_SCALE, "decay_per_min": SPEED_DECAY}
    off: ClassVar[dict] = {"scale": 1.0}
    stochastic: ClassVar[bool] = False
    memory: ClassVar[tuple] = ("decay_per_min",)          # the speed depends on the time
    odometry_only: ClassVar[bool] = False
    commands_determine: ClassVar[bool] = True
    grid: ClassVar[dict] = {"scale": _lin(0.3, 1.7, 29), "decay_per_min": (0.0, 0.02, 0.05, 0.1, 0.2)}
    blind: ClassVar[dict] = {"scale": [(0.6, 0.95), (1.05, 1.3)], "decay_per_min": [(0.0, 0.0), (0.0, 0.05)]}
    piece: ClassVar[str] = "speed_factor"
    scale: float = 0.8
    decay_per_min: float = 0.0


@register
@dataclass(frozen=True)
class AccelerationLimit(Effect):
    """The base ramps to a new velocity instead of stepping (Player rFLEX default
    rot. acceleration ~2.9 rad/s^2, translation 0.5-0.7 m/s^2).
    Range: 0.2-10 rad/s^2, 0.05-2 m/s^2 (0 = unlimited).  Signature: the turn rate
    reaches the commanded value a few periods late, symmetric at start and stop."""

    name: ClassVar[str] = "accel"
    part: ClassVar[str] = "motion"
    in_library: ClassVar[bool] = True
    ranges: ClassVar[dict] = {"rot_rps2": (0.0, 20.0, "rad/s^2"), "trans_mps2": (0.0, 5.0, "m/s^2")}
    slots: ClassVar[dict] = {"rot_rps2": ROT_ACCEL, "trans_mps2": TRANS_ACCEL}
    stochastic: ClassVar[bool] = False
    memory: ClassVar[tuple] = ("rot_rps2", "trans_mps2")
    odometry_only: ClassVar[bool] = False
    commands_determine: ClassVar[bool] = True
    grid: ClassVar[dict] = {"rot_rps2": (0.0, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 5.0, 8.0, 12.0, 20.0),
                            "trans_mps2": (0.0, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)}
    blind: ClassVar[dict] = {"rot_rps2": [(0.3, 3.0)], "trans_mps2": [(0.0, 0.0)]}
    piece: ClassVar[str] = "accel_slew"
    rot_rps2: float = 1.0
    trans_mps2: float = 0.0


@register
@dataclass(frozen=True)
class OdometryDrift(Effect):
    """Odometry integrates distance and heading with scale errors (1.7 % and
    1.0 % between published B21r calibrations).  Affects only the logged
    odometry, not the motion.  Range: +-10 %.  Signature: odometry parts from
    the tracker pose steadily; sonar residuals at the odometry pose grow with
    the distance travelled, not at tracker poses."""

    name: ClassVar[str] = "odometry"
    part: ClassVar[str] = "odometry"
    in_library: ClassVar[bool] = True
    ranges: ClassVar[dict] = {"distance": (-0.2, 0.2, ""), "heading": (-0.2, 0.2, "")}
    slots: ClassVar[dict] = {"distance": ODO_DIST, "heading": ODO_HEAD}
    stochastic: ClassVar[bool] = False
    memory: ClassVar[tuple] = ()
    odometry_only: ClassVar[bool] = True
    commands_determine: ClassVar[bool] = True
    grid: ClassVar[dict] = {"distance": _lin(-0.2, 0.2, 21), "heading": _lin(-0.2, 0.2, 21)}
    blind: ClassVar[dict] = {"distance": [(-0.08, -0.01), (0.01, 0.08)], "heading": [(-0.08, -0.01), (0.01, 0.08)]}
    piece: ClassVar[str] = "odometry_scales"
    distance: float = 0.02
    heading: float = 0.01


#: the sonars (1-24) whose readings the emulated B21r reports one control period late
#: relative to the bridge's loop: its sonar groups 1 and 2 of 4 (``b21/emulator.py``
#: fires one group every 25 ms, its physics advances once per 0.1 s period)
BRIDGE_LATE_SONARS = (2, 3, 6, 7, 10, 11, 14, 15, 18, 19, 22, 23)


def sonar_mask(sonars: Iterable[int]) -> int:
    """The ``sonar_lag`` mask of these sonars (numbered 1-24)."""
    sonars = set(int(s) for s in sonars)
    if not sonars <= set(range(1, 25)):
        raise ValueError(f"sonars are numbered 1-24, got {sorted(sonars)}")
    return sum(1 << (s - 1) for s in sonars)


def mask_sonars(mask: int) -> tuple:
    """The sonars (1-24) of a ``sonar_lag`` mask."""
    return tuple(i + 1 for i in range(24) if (int(mask) >> i) & 1)


@register
@dataclass(frozen=True)
class SonarLag(Effect):
    """The base fires its sonar groups out of step with the control loop, so some
    sonars report the range of the previous control period, taken at the previous
    pose.  The emulated B21r fires 4 groups, one every 25 ms, while its physics
    advances once per 0.1 s period, so relative to the bridge's loop groups 1 and 2
    (sonars 2, 3, 6, 7, 10, 11, 14, 15, 18, 19, 22, 23) are one period late; a real
    B21 fires its groups through the period too.  ``mask``: bit i set = sonar i + 1 is
    late (:func:`sonar_mask`).  Signature: those sonars' readings equal the geometry
    one period earlier (the residual grows with the turn rate), the others match.
    Its form (which sonars) is read from the logs by the ring timing's fit."""

    name: ClassVar[str] = "sonar_lag"
    part: ClassVar[str] = "sensing"
    in_library: ClassVar[bool] = True
    ranges: ClassVar[dict] = {"mask": (0, 2 ** 24 - 1, "")}
    slots: ClassVar[dict] = {"mask": SONAR_LAG}
    stochastic: ClassVar[bool] = False
    memory: ClassVar[tuple] = ("mask",)
    odometry_only: ClassVar[bool] = False
    commands_determine: ClassVar[bool] = True
    grid: ClassVar[dict | None] = None        # 2^24 masks: read from the logs, not searched
    form_of: ClassVar[str] = "ring"
    blind: ClassVar[dict] = {}                # not drawn: the bridge's own null cases carry it
    piece: ClassVar[str] = "sonar_lag_hold"
    mask: int = sonar_mask(BRIDGE_LATE_SONARS)

    def sonars(self) -> tuple:
        return mask_sonars(self.mask)


@register
@dataclass(frozen=True)
class DeadSonar(Effect):
    """A failed transducer: sonar ``sonar`` (1-24) always reads the maximum range, as if it
    never heard an echo.  NOT in the diagnosis library: an out-of-library pseudo-reality
    (the diagnosis must call it *unexplained*).  Signature: one sonar's readings at the
    maximum wherever the geometry gives an echo; contact with no sonar abort on its side."""

    name: ClassVar[str] = "dead_sonar"
    part: ClassVar[str] = "sensing"
    in_library: ClassVar[bool] = False
    ranges: ClassVar[dict] = {"sonar": (1, 24, "")}
    slots: ClassVar[dict] = {"sonar": DEAD_SONAR}
    stochastic: ClassVar[bool] = False
    memory: ClassVar[tuple] = ()
    odometry_only: ClassVar[bool] = False
    commands_determine: ClassVar[bool] = True
    grid: ClassVar[dict | None] = None        # out of the library: never fitted
    blind: ClassVar[dict] = {"sonar": [(1, 24)]}
    piece: ClassVar[str] = "dead_sonar_reading"
    sonar: int = 12


@register
@dataclass(frozen=True)
class SideLobe(Effect):
    """Secondary lobes of the transducer at +-``angle_deg`` off its axis: with probability
    ``p`` per ping, a wall that a side lobe meets closer than the main lobe's echo returns a
    weaker, earlier echo, and the reading is shortened to it.  NOT in the diagnosis library
    (an out-of-library pseudo-reality).  Signature: readings *shorter* than the geometry of
    the cone, at random, where a wall lies 20-40 deg off a sonar's axis."""

    name: ClassVar[str] = "side_lobe"
    part: ClassVar[str] = "sensing"
    in_library: ClassVar[bool] = False
    ranges: ClassVar[dict] = {"angle_deg": (15.0, 60.0, "deg"), "p": (0.0, 1.0, "")}
    slots: ClassVar[dict] = {"angle_deg": SIDE_LOBE_DEG, "p": SIDE_LOBE_P}
    stochastic: ClassVar[bool] = True
    memory: ClassVar[tuple] = ()
    odometry_only: ClassVar[bool] = False
    commands_determine: ClassVar[bool] = True
    grid: ClassVar[dict | None] = None        # out of the library: never fitted
    blind: ClassVar[dict] = {"angle_deg": [(20.0, 40.0)], "p": [(0.1, 0.5)]}
    piece: ClassVar[str] = "side_lobe_reading"
    angle_deg: float = 30.0
    p: float = 0.3


@register
@dataclass(frozen=True)
class Absorption(Effect):
    """Sound-absorbing material on some walls (the segments whose index has parity
    ``parity``): an echo off them is lost with a probability that grows with the incidence
    angle, ``p`` x incidence / 90 deg, per ray and ping.  NOT in the diagnosis library (an
    out-of-library pseudo-reality).  Signature: readings longer than the geometry (lost
    echoes) on some walls only, growing with incidence, random from ping to ping."""

    name: ClassVar[str] = "absorption"
    part: ClassVar[str] = "sensing"
    in_library: ClassVar[bool] = False
    ranges: ClassVar[dict] = {"p": (0.0, 1.0, ""), "parity": (0, 1, "")}
    slots: ClassVar[dict] = {"p": ABSORB_P, "parity": ABSORB_PARITY}
    stochastic: ClassVar[bool] = True
    memory: ClassVar[tuple] = ()
    odometry_only: ClassVar[bool] = False
    commands_determine: ClassVar[bool] = True
    grid: ClassVar[dict | None] = None        # out of the library: never fitted
    blind: ClassVar[dict] = {"p": [(0.3, 0.9)], "parity": [(0, 1)]}
    piece: ClassVar[str] = "absorption_ray"
    p: float = 0.6
    parity: int = 0


# --- derived from the classes ------------------------------------------------
N_PARAMS = 1 + max(i for c in EFFECTS.values() for i in c.slots.values())
if sorted(i for c in EFFECTS.values() for i in c.slots.values()) != list(range(N_PARAMS)):
    raise TypeError("the effects' slots must fill 0 .. N_PARAMS - 1 without a gap")

NOMINAL = np.zeros(N_PARAMS)
for _c in EFFECTS.values():
    for _p, _v in _c.off.items():
        NOMINAL[_c.slots[_p]] = _v
NOMINAL.setflags(write=False)

LIBRARY = tuple(name for name, cls in EFFECTS.items() if cls.in_library)


def _slots_where(flag) -> np.ndarray:
    return np.array(sorted(c.slots[p] for c in EFFECTS.values() for p in c.params() if flag(c, p)),
                    dtype=np.int64)


#: the slots that, away from their nominal value, make the pipeline keep state or draw
#: random numbers, so that the next state is not a function of (pose, command) alone
MEMORY_SLOTS = _slots_where(lambda c, p: c.stochastic or p in c.memory or p in c.draws)
#: (a soft specular loss is drawn per ray and ping: not memoryless, yet not stripped from the replays)
#: the slots of the stochastic effects (the replays predict their mean: stripped)
STOCHASTIC_SLOTS = _slots_where(lambda c, p: c.stochastic)
#: the slots that, away from their nominal value, make the closed loop draw random numbers:
#: the stochastic effects and the ``draws`` parameters (a soft specular loss)
DRAWING_SLOTS = _slots_where(lambda c, p: c.stochastic or p in c.draws)
for _a in (MEMORY_SLOTS, STOCHASTIC_SLOTS, DRAWING_SLOTS):
    _a.setflags(write=False)


def strip_stochastic(fx: np.ndarray) -> np.ndarray:
    """A copy of ``fx`` with every stochastic effect off (noise, cross-talk)."""
    f = np.array(fx, dtype=np.float64, copy=True)
    f[STOCHASTIC_SLOTS] = NOMINAL[STOCHASTIC_SLOTS]
    return f


@dataclass(frozen=True)
class Learned(Effect):
    """A learned residual of sensing and actuation, read from ``file`` (written by
    ``gprobot diagnose`` when the library leaves a part unexplained; ``docs/learned.md``,
    the tables and their kernel pieces in :mod:`gprobot.sim.learned`).  NOT in the
    library and not in :data:`EFFECTS`: it is the fallback when no library effect explains
    a part, and its one parameter is a file, not a slot.  Spec: ``learned:FILE`` or
    ``learned:file=FILE``; :func:`pack` appends its tables after the library's slots."""

    name: ClassVar[str] = "learned"
    part: ClassVar[str] = "sensing"
    in_library: ClassVar[bool] = False
    file: str = ""

    def __post_init__(self) -> None:
        if not self.file:
            raise UsageError("effect 'learned' needs a file: learned:FILE")
        object.__setattr__(self, "file", str(Path(self.file).expanduser().resolve()))
        learned.tail_of_file(self.file)          # a missing or bad file fails here, with one message

    def apply(self, p):
        pass                                     # no library slot: everything is in the tail

    def tail(self) -> np.ndarray:
        """The packed tables that ride at the end of the parameter vector."""
        return learned.tail_of_file(self.file)

    def spec(self) -> str:
        return f"learned:file={self.file}"

    def magnitudes(self) -> dict:
        return {"file": self.file}


if learned.TAIL_START != N_PARAMS:
    raise TypeError(f"the learned effect's tables start at {learned.TAIL_START}, not at N_PARAMS={N_PARAMS}")


def pack(effects: Iterable[Effect] = ()) -> np.ndarray:
    """The parameter vector of the pipeline with these effects on (nominal if none)."""
    p = NOMINAL.copy()
    seen = set()
    for e in effects:
        if not isinstance(e, Effect):
            raise TypeError(f"not an Effect: {e!r}")
        if e.name in seen:
            raise ValueError(f"effect {e.name!r} given twice")
        seen.add(e.name)
        e.apply(p)
    tails = [e.tail() for e in effects if hasattr(e, "tail")]     # the learned effect's tables ride at the end
    return np.concatenate([p, *tails]) if tails else p


def parse_spec(spec: str) -> tuple[Effect, ...]:
    """Parse ``"specular:critical_deg=20;latency:latency_s=0.3"`` (``;`` or ``+``
    between effects, ``,`` between parameters; ``none`` or empty = nominal)."""
    spec = (spec or "").strip()
    if spec in ("", "none", "nominal"):
        return ()
    out = []
    for part in spec.replace("+", ";").split(";"):
        part = part.strip()
        if not part:
            continue
        name, _, args = part.partition(":")
        name = name.strip()
        if name == "learned":                # learned:FILE or learned:file=FILE (docs/learned.md)
            path = args.strip()
            out.append(Learned(file=path[len("file="):] if path.startswith("file=") else path))
            continue
        if name not in EFFECTS:
            raise UsageError(f"unknown effect {name!r} in {spec!r}; known: {', '.join(EFFECTS)}")
        cls = EFFECTS[name]
        fields = {f.name: f for f in dataclasses.fields(cls)}
        kwargs = {}
        for kv in filter(None, (a.strip() for a in args.split(","))):
            key, eq, value = kv.partition("=")
            key = key.strip()
            if not eq or key not in fields:
                raise UsageError(f"effect {name!r}: bad parameter {kv!r}; parameters: {', '.join(fields)}")
            try:
                kwargs[key] = int(value) if fields[key].type in (int, "int") else float(value)
            except ValueError:
                raise UsageError(f"effect {name!r}: {key} must be a number, got {value!r}") from None
        try:
            out.append(cls(**kwargs))
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    return tuple(out)


def format_spec(effects: Iterable[Effect]) -> str:
    return ";".join(e.spec() for e in effects) or "none"
