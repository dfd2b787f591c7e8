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

Each effect documents its physical meaning, its parameter range (what a
B21 plausibly shows, from ``shared/research/sonar-raycast-b21-facts.md``) and
its expected signature in run logs.  ``in_library = False`` marks effects
that exist only to validate the diagnosis (the diagnosis must call them
*unexplained*).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import ClassVar, Iterable

import numpy as np

from ..errors import UsageError

# --- the parameter vector --------------------------------------------------
SPECULAR_ANGLE = 0    # critical incidence angle (rad); >= pi/2 = off
SPECULAR_MODE = 1     # 0: no echo beyond it, 1: one mirror bounce (multipath)
NOISE_ABS = 2         # range noise sigma (m)
NOISE_REL = 3         # range noise sigma as a fraction of the range
RING_PERIOD = 4       # time to fire the whole ring once (s); 0 = all at once
BLIND_MIN = 5         # no echo closer than this to the transducer (m)
CROSSTALK_P = 6       # probability a reading is a neighbour's echo
LATENCY = 7           # command latency (s)
TURN_GAIN = 8         # actual / commanded turn rate
SPEED_SCALE = 9       # actual / commanded forward speed at t = 0
SPEED_DECAY = 10      # fractional speed lost per minute (battery running down)
ROT_ACCEL = 11        # rotational acceleration limit (rad/s^2); 0 = unlimited
TRANS_ACCEL = 12      # translational acceleration limit (m/s^2); 0 = unlimited
ODO_DIST = 13         # odometry distance scale error (fraction)
ODO_HEAD = 14         # odometry heading scale error (fraction)
BEAM_HALF = 15        # beam half-angle (rad); 0 = the nominal SonarConfig
N_PARAMS = 16

NOMINAL = np.zeros(N_PARAMS)
NOMINAL[SPECULAR_ANGLE] = 10.0      # off (any value >= pi/2)
NOMINAL[TURN_GAIN] = 1.0
NOMINAL[SPEED_SCALE] = 1.0
NOMINAL.setflags(write=False)

DEG = math.pi / 180.0


@dataclass(frozen=True)
class Effect:
    """Base class: one unmodelled effect with its parameters."""

    name: ClassVar[str] = ""
    part: ClassVar[str] = ""            # "sensing" or "actuation" (or "odometry")
    in_library: ClassVar[bool] = True
    #: parameter -> (low, high, unit): the plausible range, also the fit bounds
    ranges: ClassVar[dict] = {}

    def apply(self, params: np.ndarray) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, (int, float)) and not math.isfinite(v):
                raise ValueError(f"{self.name}: {f.name} must be finite, got {v!r}")
            if f.name in self.ranges:
                lo, hi, _ = self.ranges[f.name]
                if not (lo <= v <= hi):
                    raise ValueError(f"{self.name}: {f.name}={v!r} outside its range [{lo}, {hi}]")

    def spec(self) -> str:
        args = ",".join(f"{f.name}={getattr(self, f.name):g}" if isinstance(getattr(self, f.name), float)
                        else f"{f.name}={getattr(self, f.name)}" for f in dataclasses.fields(self))
        return f"{self.name}:{args}" if args else self.name

    def magnitudes(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


@dataclass(frozen=True)
class SpecularReflection(Effect):
    """Smooth walls are acoustic mirrors: a ray meeting a wall beyond the critical
    incidence angle returns no echo (``multipath=0``) or, after one mirror bounce,
    the length of the bounced path (``multipath=1``).
    Range: 10-40 deg (USARSim 10, Webots 22.5, GEARS 40).
    Signature: readings far *longer* than the geometry at oblique walls, growing
    with incidence angle; never shorter; bumps with no sonar abort."""

    name: ClassVar[str] = "specular"
    part: ClassVar[str] = "sensing"
    ranges: ClassVar[dict] = {"critical_deg": (5.0, 80.0, "deg"), "multipath": (0, 1, "")}
    critical_deg: float = 22.5
    multipath: int = 0

    def apply(self, p):
        p[SPECULAR_ANGLE] = self.critical_deg * DEG
        p[SPECULAR_MODE] = float(self.multipath)


@dataclass(frozen=True)
class BeamWidth(Effect):
    """The real main lobe differs from the nominal +-15 deg cone (side lobes
    echo flat walls up to +-42 deg; a narrow lobe misses thin obstacles).
    Range: 3-42 deg half-angle.  Signature: short readings where a wall or an
    edge lies just inside (wide) or outside (narrow) the nominal cone; residual
    largest beside corners and thin obstacles."""

    name: ClassVar[str] = "beam"
    part: ClassVar[str] = "sensing"
    ranges: ClassVar[dict] = {"half_deg": (3.0, 42.0, "deg")}
    half_deg: float = 25.0

    def apply(self, p):
        p[BEAM_HALF] = self.half_deg * DEG


@dataclass(frozen=True)
class RangeNoise(Effect):
    """Random range error of an echo: Gaussian, sigma = abs + rel * range
    (Polaroid 6500: +-1 % of the reading).  Range: 0-0.1 m, 0-5 %.
    Signature: zero-mean residual whose spread grows with range, the same at
    every incidence angle and place."""

    name: ClassVar[str] = "noise"
    part: ClassVar[str] = "sensing"
    ranges: ClassVar[dict] = {"sigma_m": (0.0, 0.2, "m"), "rel": (0.0, 0.1, "")}
    sigma_m: float = 0.02
    rel: float = 0.01

    def apply(self, p):
        p[NOISE_ABS] = self.sigma_m
        p[NOISE_REL] = self.rel


@dataclass(frozen=True)
class RingFiring(Effect):
    """The 24 sonars fire one after another, so a reading was taken up to one ring
    period ago (RHINO, a B21: 1.3 Hz, i.e. ~0.77 s per ring).  Range: 0.1-1.5 s.
    Signature: residual only while turning (and growing with turn rate),
    the sonar's reading lags the geometry by a sonar-dependent delay."""

    name: ClassVar[str] = "ring"
    part: ClassVar[str] = "sensing"
    ranges: ClassVar[dict] = {"period_s": (0.1, 2.0, "s")}
    period_s: float = 0.77

    def apply(self, p):
        p[RING_PERIOD] = self.period_s


@dataclass(frozen=True)
class BlindZone(Effect):
    """Polaroid blanking: no echo closer than ``min_m`` to the transducer
    (about 0.15 m; 0.41 m with the default 2.38 ms blanking).  Range: 0.05-0.5 m.
    Signature: maximum readings where the geometry is very close; contact with
    no sonar abort."""

    name: ClassVar[str] = "blind"
    part: ClassVar[str] = "sensing"
    ranges: ClassVar[dict] = {"min_m": (0.02, 0.6, "m")}
    min_m: float = 0.15

    def apply(self, p):
        p[BLIND_MIN] = self.min_m


@dataclass(frozen=True)
class Crosstalk(Effect):
    """A sonar hears its neighbour's echo.  NOT in the diagnosis library: it exists
    to check that the diagnosis calls an effect outside its library *unexplained*.
    Signature: a reading equal to the neighbouring sonar's geometric range."""

    name: ClassVar[str] = "crosstalk"
    part: ClassVar[str] = "sensing"
    in_library: ClassVar[bool] = False
    ranges: ClassVar[dict] = {"p": (0.0, 1.0, "")}
    p: float = 0.3

    def apply(self, p):
        p[CROSSTALK_P] = self.p


@dataclass(frozen=True)
class CommandLatency(Effect):
    """Commands reach the motors late (the paper's two processes and the OS
    scheduler; rFLEX's 10 ms quiet-line rule).  Range: 0-1 s.
    Signature: the heading responds to a command change a fixed time late;
    decision and sensing residuals are zero, the motion residual peaks at
    command changes."""

    name: ClassVar[str] = "latency"
    part: ClassVar[str] = "actuation"
    ranges: ClassVar[dict] = {"latency_s": (0.0, 1.5, "s")}
    latency_s: float = 0.3

    def apply(self, p):
        p[LATENCY] = self.latency_s


@dataclass(frozen=True)
class TurnRateGain(Effect):
    """Rotational slip or a mis-set rotation scale: the robot turns at ``gain``
    times the commanded rate (B21r calibrations disagree by 1 % in heading).
    Range: 0.5-1.5.  Signature: heading change proportional to the command but
    scaled; straight segments are unaffected."""

    name: ClassVar[str] = "turn_gain"
    part: ClassVar[str] = "actuation"
    ranges: ClassVar[dict] = {"gain": (0.3, 1.7, "")}
    gain: float = 0.8

    def apply(self, p):
        p[TURN_GAIN] = self.gain


@dataclass(frozen=True)
class SpeedScale(Effect):
    """Forward speed differs from 0.1 m/s (battery voltage, a distance scale off
    by 1.7 % between drivers) and may decay as the battery runs down.
    Range: scale 0.5-1.5, decay 0-10 %/min.  Signature: path length per time
    scaled; turning arcs scaled in radius; residual grows along the path."""

    name: ClassVar[str] = "speed"
    part: ClassVar[str] = "actuation"
    ranges: ClassVar[dict] = {"scale": (0.3, 1.7, ""), "decay_per_min": (0.0, 0.2, "1/min")}
    scale: float = 0.8
    decay_per_min: float = 0.0

    def apply(self, p):
        p[SPEED_SCALE] = self.scale
        p[SPEED_DECAY] = self.decay_per_min


@dataclass(frozen=True)
class AccelerationLimit(Effect):
    """The base ramps to a new velocity instead of stepping (Player rFLEX default
    rot. acceleration ~2.9 rad/s^2, translation 0.5-0.7 m/s^2).
    Range: 0.2-10 rad/s^2, 0.05-2 m/s^2 (0 = unlimited).  Signature: the turn rate
    reaches the commanded value a few periods late, symmetric at start and stop."""

    name: ClassVar[str] = "accel"
    part: ClassVar[str] = "actuation"
    ranges: ClassVar[dict] = {"rot_rps2": (0.0, 20.0, "rad/s^2"), "trans_mps2": (0.0, 5.0, "m/s^2")}
    rot_rps2: float = 1.0
    trans_mps2: float = 0.0

    def apply(self, p):
        p[ROT_ACCEL] = self.rot_rps2
        p[TRANS_ACCEL] = self.trans_mps2


@dataclass(frozen=True)
class OdometryDrift(Effect):
    """Odometry integrates distance and heading with scale errors (1.7 % and
    1.0 % between published B21r calibrations).  Affects only the logged
    odometry, not the motion.  Range: +-10 %.  Signature: odometry parts from
    the tracker pose steadily; sonar residuals at the odometry pose grow with
    the distance travelled, not at tracker poses."""

    name: ClassVar[str] = "odometry"
    part: ClassVar[str] = "odometry"
    ranges: ClassVar[dict] = {"distance": (-0.2, 0.2, ""), "heading": (-0.2, 0.2, "")}
    distance: float = 0.02
    heading: float = 0.01

    def apply(self, p):
        p[ODO_DIST] = self.distance
        p[ODO_HEAD] = self.heading


EFFECTS: dict[str, type[Effect]] = {cls.name: cls for cls in (
    SpecularReflection, BeamWidth, RangeNoise, RingFiring, BlindZone, Crosstalk,
    CommandLatency, TurnRateGain, SpeedScale, AccelerationLimit, OdometryDrift)}

LIBRARY = tuple(name for name, cls in EFFECTS.items() if cls.in_library)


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
    return p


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
