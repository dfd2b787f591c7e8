"""The base's report clock: its unit measured from the report stream, and report data times.

Every rFLEX report carries the base's timestamp (research 1.6), in a unit no
public driver states (b21.md: to be verified).  Guessing it wrong is not
safe-but-harmless: judged in the wrong unit, every stream looks stale at once
(a unit 1000 times coarser than assumed) or data look younger than they are
(finer).  So the unit is found out, not assumed: during bring-up,
:func:`measure_clock` fits the timestamps against the receive times and
picks the one of :data:`UNITS` under which the base's clock keeps pace with
the host's, or refuses with one message when none fits, when the clock does
not advance, or when it runs backwards.

A single timestamp that cannot be right - later than its receive time, or more
than ``LATE_S`` before it (a corrupted frame whose checksum still matched,
1 in 256 of corrupted frames) - refreshes nothing and leaves the estimate
alone; ``JUMP_REPORTS`` of them in a row mean the clock jumped (a stop).

With the unit known, :class:`BaseTime` maps each report onto the host clock:
``t_rx - ts*unit = offset + delay`` with delay >= 0, so the smallest
``t_rx - ts*unit`` over a window estimates the offset, and a report's data
time is ``min(t_rx, ts*unit + offset)`` - never later than its receive time,
so never less strict than judging by receive time, whatever the clock does.
Before the unit is known the data time is the receive time.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

#: seconds per timestamp tick that a B21r's firmware may plausibly use
UNITS = (1e-6, 1e-5, 1e-4, 1e-3)
UNIT_NAMES = {1e-6: "1 us", 1e-5: "10 us", 1e-4: "100 us", 1e-3: "1 ms"}
BACKWARDS_JUMP_S = 0.05      # a timestamp this far behind the last one is a clock running backwards
AHEAD_S = 0.05               # a report cannot be made later than received (beyond the offset's error) ...
LATE_S = 2.0                 # ... and one received later than this after it was made is implausible too
JUMP_REPORTS = 3             # this many implausible timestamps in a row: the base's clock has jumped


def _delta32(a: int, b: int) -> int:
    return ((a - b + 2 ** 31) % 2 ** 32) - 2 ** 31


class BaseClockError(ValueError):
    """The base's report clock fits no plausible unit, does not advance, or runs backwards."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind           # "none_fits" | "not_advancing" | "backwards" | "too_few"


@dataclass(frozen=True)
class ClockFit:
    """The measured base clock: the unit, the host-base offset, and the evidence."""

    unit_s: float              # seconds per timestamp tick
    offset_s: float            # host time - base time (smallest receive delay included)
    ticks_per_s: float         # the raw rate seen (timestamp ticks per host second)
    drift_s: float             # how far the delay envelope moved over the window, in the chosen unit
    span_s: float              # the measurement window (host seconds)
    periods_s: dict            # median interval between a stream's distinct timestamps (base seconds)

    @property
    def unit_name(self) -> str:
        return UNIT_NAMES.get(self.unit_s, f"{self.unit_s:g} s")

    def header(self) -> dict:
        """The run-log header's optional ``base_clock`` field (docs/runlog.md)."""
        return {"unit_s": self.unit_s, "offset_s": round(self.offset_s, 6),
                "ticks_per_s": round(self.ticks_per_s, 3), "drift_s": round(self.drift_s, 6),
                "span_s": round(self.span_s, 6),
                "report_periods_s": {k: round(v, 6) for k, v in sorted(self.periods_s.items())}}


def measure_clock(samples, units=UNITS, min_span_s: float = 0.5) -> ClockFit:
    """Fit ``samples`` = [(stream, ts_raw, t_rx), ...] (arrival order) -> :class:`ClockFit`.

    For each candidate unit the receive delays ``t_rx - ts*unit`` must keep a
    flat lower envelope (the smallest delay of the first third of the window
    against that of the last third): the right unit moves it by the jitter of
    the smallest delay (ms), a unit 10 times off by 90 % of the window or more.
    The unit with the flattest envelope wins if it moved less than a quarter
    of the window.  Raises :class:`BaseClockError` with one clear message.
    """
    if len(samples) < 6:
        raise BaseClockError("too_few", f"only {len(samples)} timestamped reports to measure the base's clock")
    streams = [s[0] for s in samples]
    raw = [int(s[1]) & 0xFFFFFFFF for s in samples]
    t_rx = np.array([float(s[2]) for s in samples])
    span = float(t_rx[-1] - t_rx[0])
    if span < min_span_s:
        raise BaseClockError("too_few", f"the reports span only {span:.3f} s; need {min_span_s:g} s "
                                        "to measure the base's clock")
    ts = np.zeros(len(raw))
    for k in range(1, len(raw)):            # unwrap the 32-bit counter
        ts[k] = ts[k - 1] + _delta32(raw[k], raw[k - 1])
    # per stream, timestamps must never decrease (streams may interleave out of order)
    last: dict = {}
    for k, name in enumerate(streams):
        if name in last and ts[k] < last[name]:
            raise BaseClockError("backwards", f"the base's report clock runs backwards ({name} report stamped "
                                              f"{int(last[name] - ts[k])} ticks before the previous one)")
        last[name] = ts[k]
    if ts.max() == ts.min():
        raise BaseClockError("not_advancing", f"the base's report clock does not advance (every report over "
                                              f"{span:.2f} s is stamped {raw[0]})")
    rate = float((ts[-1] - ts[0]) / span)
    if rate <= 0:
        raise BaseClockError("backwards", "the base's report clock runs backwards")
    third = max(1, len(ts) // 3)
    best = None
    for u in units:
        d = t_rx - ts * u
        drift = float(d[-third:].min() - d[:third].min())
        if best is None or abs(drift) < abs(best[1]):
            best = (u, drift)
    u, drift = best
    if abs(drift) > 0.25 * span:
        names = ", ".join(UNIT_NAMES.get(x, f"{x:g} s") for x in units)
        raise BaseClockError("none_fits", f"the base's report clock advances {rate:.4g} ticks per second, "
                                          f"which fits none of {names} per tick")
    d = t_rx - ts * u
    periods = {}
    for name in set(streams):
        v = np.unique(ts[[k for k, s in enumerate(streams) if s == name]]) * u
        if len(v) >= 2:
            periods[name] = float(np.median(np.diff(v)))
    # host time = (raw timestamp of the first sample + ticks since) * unit + offset
    return ClockFit(u, float(d.min() - raw[0] * u), rate, drift, span, periods)


class BaseTime:
    """Maps the base's report timestamps onto the host clock, for judging freshness (module docstring).

    ``unit_s`` None: not measured yet; the data time is the receive time and
    the samples are kept for :meth:`calibrate`.
    """

    def __init__(self, window_s: float = 10.0, unit_s: float | None = None, keep: int = 4000):
        self.window_s = float(window_s)
        self.unit_s = unit_s
        self.fit: ClockFit | None = None
        self.samples: deque = deque(maxlen=keep)
        self._last_raw: int | None = None
        self._base_s = 0.0                     # unwrapped base seconds of the last timestamp
        self._mins: deque = deque()            # (t_rx, t_rx - ts), delays increasing: a sliding minimum
        self.offset_s = math.nan
        self.backwards: tuple[float, float] | None = None   # (t_rx, jump s) of the first backwards jump
        self.implausible = 0                   # implausible timestamps seen (refreshed nothing)
        self._run = 0                          # ... in a row

    def set_unit(self, unit_s: float) -> None:
        """Use a known unit (a test's fake base; a measurement from an earlier session)."""
        if not (math.isfinite(unit_s) and unit_s > 0):
            raise ValueError(f"clock unit must be > 0 s, got {unit_s!r}")
        self.unit_s = float(unit_s)
        self.samples.clear()

    def calibrate(self, units=UNITS, min_span_s: float = 0.5) -> ClockFit:
        """Measure the unit from the samples so far (:func:`measure_clock`) and use it from now on."""
        fit = measure_clock(list(self.samples), units, min_span_s)
        self.fit = fit
        self.unit_s = fit.unit_s
        self._last_raw = None
        self._mins.clear()
        for _, raw, t_rx in self.samples:      # the offset estimate from the whole window
            self.data_time(raw, t_rx)
        self.samples.clear()
        return fit

    def data_time(self, ts_raw: int, t_rx: float, stream: str = "") -> float:
        """Host time at which the base made the report stamped ``ts_raw``, received at ``t_rx``."""
        raw = int(ts_raw) & 0xFFFFFFFF
        if self.unit_s is None:
            self.samples.append((stream, raw, t_rx))
            return t_rx
        u = self.unit_s
        if self._last_raw is None:
            self._base_s = raw * u
        else:                                  # unwrap the 32-bit counter
            step = _delta32(raw, self._last_raw) * u
            cand = self._base_s + step
            if math.isfinite(self.offset_s) and not (
                    t_rx - self.offset_s - LATE_S <= cand <= t_rx - self.offset_s + AHEAD_S):
                self.implausible += 1          # a timestamp that cannot be right: it refreshes nothing
                self._run += 1
                if self._run >= JUMP_REPORTS and self.backwards is None:
                    self.backwards = (t_rx, cand - (t_rx - self.offset_s))
                return -math.inf
            if step < -BACKWARDS_JUMP_S and self.backwards is None:
                self.backwards = (t_rx, step)
            self._base_s = cand
        self._run = 0
        self._last_raw = raw
        d = t_rx - self._base_s
        q = self._mins
        while q and q[-1][1] >= d:
            q.pop()
        q.append((t_rx, d))
        while q[0][0] < t_rx - self.window_s:
            q.popleft()
        self.offset_s = q[0][1]
        return min(t_rx, self._base_s + self.offset_s)
