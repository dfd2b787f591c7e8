"""The foreign generator's effects: frozen dataclasses, a spec parser, a parameter vector.

Names and parameter names follow gprobot's library (``gprobot/sim/effects.py``)
wherever an effect exists in both, so a validation can compare the fitted
magnitudes with the truth; the *implementations* and some *shapes* are this
generator's own (``docs/foreign.md``):

=============  ===============================================================
specular       loss of an echo is a smooth probability over the incidence angle,
               ``1 / (1 + exp(-(a - critical) / soft))`` per ray and ping
               (gprobot: a hard cut); ``multipath=1`` follows a lost ray over one
               mirror bounce, which is again subject to the same loss
beam           the cone's half-angle; rays at most 2 deg apart over the cone
noise          Gaussian range error, sigma = sigma_m + rel * range, per ping
ring           GROUPS of sonars fire in turn, one group every period_s / groups;
               ``groups`` (a divisor of 24), ``interleave`` (1: sonar i in group
               i mod groups; 0: contiguous blocks), ``order_step`` (the n-th
               firing is group n * order_step mod groups); an unfired sonar keeps
               its reading bit for bit; each group is sensed at the pose of its
               firing millisecond (gprobot: 24 staggered sonars, sensed at the
               period's pose)
blind          no echo from a surface closer than min_m to the transducer
latency        commands take effect latency_s later, to the millisecond
turn_gain      the wheels' turning is gain times the command (track mismatch)
speed          wheel speeds scaled by max(scale - decay_per_min * t / 60, 0),
               continuously
accel          (v, w) slew-limited every millisecond (gprobot: once a period)
odometry       an extra systematic odometry scale error on top of the per-run
               nuisances (distance, heading: fractions)
crosstalk      out of library: with probability p per ping a sonar hears a
               neighbour's (left or right at random) echo when that is nearer
dead_sonar     out of library: sonar ``index`` (1-based) always reads stuck_m
               (0 = no echo, i.e. the maximum)
lobe           out of library: the beam's sensitivity falls off the axis; a ray at
               angle phi from it echoes only within 5 m * 2^-(phi / width_deg)^2
side_lobe      out of library: two side lobes at +-angle_deg off the axis; each echoes
               (with probability p per ping) from a surface nearer than range_m, and
               the reading is the nearer of that echo and the main lobe's
absorption     out of library: the walls absorb sound, more at oblique incidence; a ray
               at incidence a echoes only from within range_m * cos(a)^exponent
=============  ===============================================================

Spec strings use gprobot's syntax: ``name:param=value,param=value;name2:...``
(``+`` also separates effects; ``none`` or empty = nominal).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import ClassVar, Iterable

import numpy as np

from ..errors import UsageError
from .constants import DEG, N_SONAR, SONAR_MAX_M

# --- the parameter vector the kernel reads -------------------------------------
SPEC_CRIT = 0       # critical incidence (rad); >= pi/2: off
SPEC_SOFT = 1       # width of the loss probability's ramp (rad)
SPEC_MULTI = 2      # 1: one mirror bounce for a lost ray
BEAM_HALF = 3       # cone half-angle (rad)
NOISE_ABS = 4       # m
NOISE_REL = 5       # fraction of the range
RING_INTERVAL = 6   # s between two group firings; 0 = the whole ring every control period
BLIND_MIN = 7       # m from the transducer
XTALK_P = 8         # probability per ping
DEAD_INDEX = 9      # 0-based sonar index, -1 = none
DEAD_VALUE = 10     # reading (m, from the centre) of the dead sonar
LATENCY = 11        # s
TURN_GAIN = 12
SPEED_SCALE = 13
SPEED_DECAY = 14    # fraction per minute
ROT_ACC = 15        # rad/s^2, 0 = unlimited
TRANS_ACC = 16      # m/s^2, 0 = unlimited
LOBE_WIDTH = 17     # off-axis angle (rad) at which the detection range halves; 0 = off
SIDE_ANGLE = 18     # side lobes' angle off the axis (rad)
SIDE_RANGE = 19     # a side lobe echoes only from surfaces nearer than this (m); 0 = off
SIDE_P = 20         # probability per ping and lobe that a side-lobe echo is heard
ABSORB_RANGE = 21   # head-on detection range of an absorbing wall (m); 0 = off
ABSORB_EXP = 22     # the detection range falls as cos(incidence) ** this
N_FX = 23

ODOMETRY_PARAMS = ("distance", "heading")


def nominal_vector() -> np.ndarray:
    v = np.zeros(N_FX)
    v[SPEC_CRIT] = 10.0
    v[SPEC_SOFT] = 3.0 * DEG
    v[BEAM_HALF] = 15.0 * DEG
    v[DEAD_INDEX] = -1.0
    v[TURN_GAIN] = 1.0
    v[SPEED_SCALE] = 1.0
    return v


@dataclass(frozen=True)
class Effect:
    """One effect with its parameters; ``ranges`` bound every parameter."""

    name: ClassVar[str] = ""
    in_library: ClassVar[bool] = True       # does gprobot's diagnosis library have it?
    ranges: ClassVar[dict] = {}

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not math.isfinite(v):
                raise UsageError(f"effect {self.name!r}: {f.name} must be finite, got {v!r}")
            lo, hi = self.ranges[f.name]
            if not lo <= v <= hi:
                raise UsageError(f"effect {self.name!r}: {f.name}={v:g} outside [{lo:g}, {hi:g}]")
        self.check()

    def check(self) -> None:
        """Constraints between parameters (UsageError)."""

    def apply(self, fx: np.ndarray) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def params(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def spec(self) -> str:
        return self.name + ":" + ",".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"
                                          for k, v in self.params().items())


@dataclass(frozen=True)
class Specular(Effect):
    name: ClassVar[str] = "specular"
    ranges: ClassVar[dict] = {"critical_deg": (5.0, 80.0), "multipath": (0, 1), "soft_deg": (0.1, 15.0)}
    critical_deg: float = 22.5
    multipath: int = 0
    soft_deg: float = 3.0

    def apply(self, fx):
        fx[SPEC_CRIT] = self.critical_deg * DEG
        fx[SPEC_MULTI] = float(self.multipath)
        fx[SPEC_SOFT] = self.soft_deg * DEG


@dataclass(frozen=True)
class Beam(Effect):
    name: ClassVar[str] = "beam"
    ranges: ClassVar[dict] = {"half_deg": (3.0, 42.0)}
    half_deg: float = 25.0

    def apply(self, fx):
        fx[BEAM_HALF] = self.half_deg * DEG


@dataclass(frozen=True)
class Noise(Effect):
    name: ClassVar[str] = "noise"
    ranges: ClassVar[dict] = {"sigma_m": (0.0, 0.2), "rel": (0.0, 0.1)}
    sigma_m: float = 0.02
    rel: float = 0.01

    def apply(self, fx):
        fx[NOISE_ABS] = self.sigma_m
        fx[NOISE_REL] = self.rel


_DIVISORS = tuple(d for d in range(1, N_SONAR + 1) if N_SONAR % d == 0)


@dataclass(frozen=True)
class Ring(Effect):
    name: ClassVar[str] = "ring"
    ranges: ClassVar[dict] = {"period_s": (0.1, 2.0), "groups": (2, 24), "interleave": (0, 1),
                              "order_step": (1, 23)}
    period_s: float = 0.42
    groups: int = 4
    interleave: int = 1
    order_step: int = 1

    def check(self):
        if self.groups not in _DIVISORS:
            raise UsageError(f"effect 'ring': groups must divide 24 ({', '.join(map(str, _DIVISORS[1:]))}), "
                             f"got {self.groups}")
        if math.gcd(self.order_step, self.groups) != 1:
            raise UsageError(f"effect 'ring': order_step={self.order_step} must be coprime with "
                             f"groups={self.groups} so that every group fires")

    def apply(self, fx):
        fx[RING_INTERVAL] = self.period_s / self.groups

    def sonar_groups(self) -> np.ndarray:
        """Group of each sonar (0-based index)."""
        i = np.arange(N_SONAR)
        return (i % self.groups if self.interleave else i // (N_SONAR // self.groups)).astype(np.int64)

    def firing_order(self) -> np.ndarray:
        """Group fired at the n-th firing is ``order[n % groups]``."""
        return (np.arange(self.groups) * self.order_step % self.groups).astype(np.int64)


@dataclass(frozen=True)
class Blind(Effect):
    name: ClassVar[str] = "blind"
    ranges: ClassVar[dict] = {"min_m": (0.02, 0.6)}
    min_m: float = 0.15

    def apply(self, fx):
        fx[BLIND_MIN] = self.min_m


@dataclass(frozen=True)
class Latency(Effect):
    name: ClassVar[str] = "latency"
    ranges: ClassVar[dict] = {"latency_s": (0.0, 1.5)}
    latency_s: float = 0.3

    def apply(self, fx):
        fx[LATENCY] = self.latency_s


@dataclass(frozen=True)
class TurnGain(Effect):
    name: ClassVar[str] = "turn_gain"
    ranges: ClassVar[dict] = {"gain": (0.3, 1.7)}
    gain: float = 0.8

    def apply(self, fx):
        fx[TURN_GAIN] = self.gain


@dataclass(frozen=True)
class Speed(Effect):
    name: ClassVar[str] = "speed"
    ranges: ClassVar[dict] = {"scale": (0.3, 1.7), "decay_per_min": (0.0, 0.2)}
    scale: float = 0.8
    decay_per_min: float = 0.0

    def apply(self, fx):
        fx[SPEED_SCALE] = self.scale
        fx[SPEED_DECAY] = self.decay_per_min


@dataclass(frozen=True)
class Accel(Effect):
    name: ClassVar[str] = "accel"
    ranges: ClassVar[dict] = {"rot_rps2": (0.0, 20.0), "trans_mps2": (0.0, 5.0)}
    rot_rps2: float = 1.0
    trans_mps2: float = 0.0

    def apply(self, fx):
        fx[ROT_ACC] = self.rot_rps2
        fx[TRANS_ACC] = self.trans_mps2


@dataclass(frozen=True)
class Odometry(Effect):
    """Applied by the generator to the odometry's wheel scales, not in ``fx``."""

    name: ClassVar[str] = "odometry"
    ranges: ClassVar[dict] = {"distance": (-0.2, 0.2), "heading": (-0.2, 0.2)}
    distance: float = 0.02
    heading: float = 0.01

    def apply(self, fx):
        pass


@dataclass(frozen=True)
class Crosstalk(Effect):
    name: ClassVar[str] = "crosstalk"
    in_library: ClassVar[bool] = False
    ranges: ClassVar[dict] = {"p": (0.0, 1.0)}
    p: float = 0.3

    def apply(self, fx):
        fx[XTALK_P] = self.p


@dataclass(frozen=True)
class DeadSonar(Effect):
    name: ClassVar[str] = "dead_sonar"
    in_library: ClassVar[bool] = False
    ranges: ClassVar[dict] = {"index": (1, N_SONAR), "stuck_m": (0.0, SONAR_MAX_M)}
    index: int = 12
    stuck_m: float = 0.0

    def check(self):
        if 0.0 < self.stuck_m < 0.45:
            raise UsageError(f"effect 'dead_sonar': stuck_m must be 0 (no echo) or >= 0.45 m "
                             f"(a stuck reading under the 0.40 m abort would end every run at once), "
                             f"got {self.stuck_m:g}")

    def apply(self, fx):
        fx[DEAD_INDEX] = float(self.index - 1)
        fx[DEAD_VALUE] = self.stuck_m if self.stuck_m > 0.0 else SONAR_MAX_M


@dataclass(frozen=True)
class Lobe(Effect):
    name: ClassVar[str] = "lobe"
    in_library: ClassVar[bool] = False
    ranges: ClassVar[dict] = {"width_deg": (1.0, 90.0)}
    width_deg: float = 8.0

    def apply(self, fx):
        fx[LOBE_WIDTH] = self.width_deg * DEG


@dataclass(frozen=True)
class SideLobe(Effect):
    """Secondary lobes of the transducer (the Polaroid 6500's first side lobes sit near
    +-30 deg at some -15 dB): a near wall off the axis answers through them."""

    name: ClassVar[str] = "side_lobe"
    in_library: ClassVar[bool] = False
    ranges: ClassVar[dict] = {"angle_deg": (18.0, 45.0), "range_m": (0.2, 3.0), "p": (0.0, 1.0)}
    angle_deg: float = 30.0
    range_m: float = 1.2
    p: float = 1.0

    def apply(self, fx):
        fx[SIDE_ANGLE] = self.angle_deg * DEG
        fx[SIDE_RANGE] = self.range_m
        fx[SIDE_P] = self.p


@dataclass(frozen=True)
class Absorption(Effect):
    """Sound-absorbing walls (curtains, foam, painted plaster): the echo's strength falls
    with the distance and with the incidence angle, so far oblique walls go unheard."""

    name: ClassVar[str] = "absorption"
    in_library: ClassVar[bool] = False
    ranges: ClassVar[dict] = {"range_m": (0.5, SONAR_MAX_M), "exponent": (0.5, 8.0)}
    range_m: float = 3.0
    exponent: float = 2.0

    def apply(self, fx):
        fx[ABSORB_RANGE] = self.range_m
        fx[ABSORB_EXP] = self.exponent


EFFECTS: dict[str, type[Effect]] = {c.name: c for c in (
    Specular, Beam, Noise, Ring, Blind, Latency, TurnGain, Speed, Accel, Odometry, Crosstalk, DeadSonar,
    Lobe, SideLobe, Absorption)}
EFFECT_NAMES: tuple[str, ...] = tuple(EFFECTS)


def parse_spec(spec: str) -> tuple[Effect, ...]:
    """``"ring:period_s=0.42,groups=4;blind:min_m=0.2"`` -> effects (``none``/empty: nominal)."""
    if not isinstance(spec, str):
        raise UsageError(f"effects must be a spec string, got {type(spec).__name__}")
    text = spec.strip()
    if text in ("", "none", "nominal"):
        return ()
    out: list[Effect] = []
    for part in text.replace("+", ";").split(";"):
        part = part.strip()
        if not part:
            continue
        name, _, args = part.partition(":")
        name = name.strip()
        cls = EFFECTS.get(name)
        if cls is None:
            raise UsageError(f"unknown effect {name!r} in {spec!r}; known: {', '.join(EFFECT_NAMES)}")
        if any(e.name == name for e in out):
            raise UsageError(f"effect {name!r} given twice in {spec!r}")
        fields = {f.name: f for f in dataclasses.fields(cls)}
        kwargs: dict = {}
        for kv in filter(None, (a.strip() for a in args.split(","))):
            key, eq, value = kv.partition("=")
            key = key.strip()
            if not eq or key not in fields:
                raise UsageError(f"effect {name!r}: bad parameter {kv!r}; parameters: {', '.join(fields)}")
            is_int = fields[key].type in (int, "int")
            try:
                num = float(value)
            except ValueError:
                raise UsageError(f"effect {name!r}: {key} must be a number, got {value.strip()!r}") from None
            if is_int:
                if not math.isfinite(num) or num != int(num):
                    raise UsageError(f"effect {name!r}: {key} must be an integer, got {value.strip()!r}")
                num = int(num)
            kwargs[key] = num
        out.append(cls(**kwargs))
    return tuple(out)


def format_spec(effects: Iterable[Effect]) -> str:
    return ";".join(e.spec() for e in effects) or "none"


def pack(effects: Iterable[Effect]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(fx, sonar_group, firing_order)`` for the kernel; without ring: one group, all sonars."""
    fx = nominal_vector()
    group = np.zeros(N_SONAR, dtype=np.int64)
    order = np.zeros(1, dtype=np.int64)
    for e in effects:
        e.apply(fx)
        if isinstance(e, Ring):
            group, order = e.sonar_groups(), e.firing_order()
    return fx, group, order
