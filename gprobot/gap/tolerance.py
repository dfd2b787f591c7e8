"""What counts as a *material* gap: the diagnosis' tolerances, in one place.

A misfit that is statistically clear is not yet a gap a user must care about:
a real robot differs from any simulator in many small ways (its sonar samples
the cone differently, readings are quantised, odometry drifts a little from
run to run).  A part of the loop shows a gap only when its misfit is clear
(``fit.GAP_PER_ITEM``, ``fit.GAP_Z``) **and** material in the controller's
terms (these tolerances), and a fitted effect is an effect only when its
magnitude lies outside its nominal band (:meth:`Tolerances.is_nominal`).

Every value is a documented choice; ``gprobot diagnose --tolerance KEY=VALUE``
overrides any of them (:func:`parse_overrides`).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from ..errors import UsageError
from ..sim import effects as fx_mod


@dataclass(frozen=True)
class Tolerances:
    """Materiality thresholds (SI units) and the nominal band of every library effect."""

    #: sensing is material when THE interpreter, run on the simulated readings at the
    #: logged poses, decides differently from the logged readings on more than this share
    #: of the steps, beyond what the pose noise alone flips (choice: 2 %, one decision in
    #: 5 s at 10 Hz; a comparator controller flips on near-equal readings all the time)
    decision_flip_share: float = 0.02
    #: ... counting only steps whose logged decision is clear: it stays the same when every
    #: reading moves by this much (choice: 2 cm, 1 % of a 2 m echo; closer to a comparator's
    #: tie a decision is a coin toss that no simulator can be asked to match)
    decision_margin_m: float = 0.02
    #: ... or when more than ``reading_error_share`` of the readings are off by more than
    #: ``reading_error_m``, beyond what the pose noise does: a misfit that these controllers
    #: happen not to feel but any controller reading those sonars would (choice: 3 % off
    #: by 5 cm; the foreign null's 17-ray cones leave under 1 % beyond the pose noise)
    reading_error_m: float = 0.05
    reading_error_share: float = 0.03
    #: motion is material when the 1 s open-loop prediction misses the logged pose by more
    #: than this RMS beyond the pose noise (choice: 5 mm, 5 % of the distance driven)
    motion_xy_m: float = 0.005
    #: ... or the heading by more than this (choice: 0.01 rad, 1.4 % of a 1 s turn)
    motion_heading_rad: float = 0.01
    #: behaviour is material when the survival times of the logged cases, re-run in the
    #: simulator, differ from the logs' by more than this on average (choice: 10 s of 300 s);
    #: a part whose misfit is clear but flips no decisions is then material if its best
    #: explanation removes at least half of that survival gap
    survival_s: float = 10.0
    # --- nominal bands: a fitted effect inside its band is not an effect -------------
    specular_critical_deg: float = 75.0   # critical angle at or above this: no mirror in this corridor
    beam_half_deg: float = 1.0            # |half-angle - 15 deg| at or below this
    noise_sigma_m: float = 0.005          # range noise at or below 5 mm ...
    noise_rel: float = 0.005              # ... and 0.5 % of the range (Polaroid: +-1 %)
    ring_period_s: float = 0.15           # a ring period at or below this (one period = off)
    blind_min_m: float = 0.10             # a blind zone at or below this (the abort keeps 0.13 m clear)
    latency_s: float = 0.05               # below half a control period: rounds to none
    turn_gain: float = 0.02               # |gain - 1| at or below this (B21r calibrations: 1 %)
    speed_scale: float = 0.02             # |scale - 1| at or below this ...
    speed_decay_per_min: float = 0.005    # ... and a decay at or below this
    accel_rot_rps2: float = 20.0          # a rotation limit at or above this (or 0 = none)
    accel_trans_mps2: float = 5.0         # a translation limit at or above this (or 0 = none)
    odometry_scale: float = 0.02          # |distance|, |heading| scale errors at or below this

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and v >= 0):
                raise ValueError(f"tolerance {f.name} must be a number >= 0, got {v!r}")

    def is_nominal(self, e: fx_mod.Effect) -> bool:
        """True when effect ``e``'s magnitude lies within its nominal band (not an effect)."""
        m = e.magnitudes()
        n = e.name
        if n == "specular":
            return m["critical_deg"] >= self.specular_critical_deg
        if n == "beam":
            return abs(m["half_deg"] - 15.0) <= self.beam_half_deg
        if n == "noise":
            return m["sigma_m"] <= self.noise_sigma_m and m["rel"] <= self.noise_rel
        if n == "ring":
            return m["period_s"] <= self.ring_period_s
        if n == "sonar_lag":
            return m["mask"] == 0
        if n == "blind":
            return m["min_m"] <= self.blind_min_m
        if n == "latency":
            return m["latency_s"] < self.latency_s
        if n == "turn_gain":
            return abs(m["gain"] - 1.0) <= self.turn_gain
        if n == "speed":
            return abs(m["scale"] - 1.0) <= self.speed_scale and m["decay_per_min"] <= self.speed_decay_per_min
        if n == "accel":
            return ((m["rot_rps2"] == 0 or m["rot_rps2"] >= self.accel_rot_rps2)
                    and (m["trans_mps2"] == 0 or m["trans_mps2"] >= self.accel_trans_mps2))
        if n == "odometry":
            return abs(m["distance"]) <= self.odometry_scale and abs(m["heading"]) <= self.odometry_scale
        return False

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


DEFAULT = Tolerances()


def parse_overrides(items) -> Tolerances:
    """``["decision_flip_share=0.05", ...]`` -> :class:`Tolerances` (bad key or value: UsageError)."""
    kw = {}
    names = {f.name for f in dataclasses.fields(Tolerances)}
    for item in items or ():
        key, sep, val = str(item).partition("=")
        key = key.strip().replace("-", "_")
        if not sep or key not in names:
            raise UsageError(f"--tolerance {item!r}: expected KEY=VALUE with KEY one of {', '.join(sorted(names))}")
        try:
            kw[key] = float(val)
        except ValueError:
            raise UsageError(f"--tolerance {item!r}: {val!r} is not a number") from None
    try:
        return Tolerances(**kw)
    except ValueError as exc:
        raise UsageError(f"--tolerance: {exc}") from None
