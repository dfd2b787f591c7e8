"""Safety-abort guards: the only code that may put motion on the wire.

The :class:`Guard` sits between the controller and the serial link.  The
controller never holds the link: the bridge asks the guard to send a command
for the control period it is in, and the guard refuses unless it is armed,
every sensor stream is fresh and the command belongs to the current period.
Any trip is latched: stop on both axes and ``MOT_BRAKE_SET`` go out at once,
the stop is repeated every ``stop_repeat_s`` while latched, and nothing moves
again until :meth:`Guard.arm` succeeds (which checks the data first).

Trips (``Abort.cause`` is the typed condition, :class:`~gprobot.b21.reasons.Cause`, on which the
bridge decides; ``Abort.reason`` the run-log reason of ``spec/runlog.md`` that it maps to):

============================================  ==============
condition                                     reason
============================================  ==============
a guard sonar reads < ``abort_range_m``       ``sonar_abort``
a bumper panel is pressed                     ``bump``
sonar / odometry / bumper data stale, the     ``watchdog``
sonar frozen, the controller overran its
period, no command for ``command_timeout_s``
link error, write timeout, disconnect,        ``link_lost``
silence, a burst of bad packets
the controller raised                         ``error``
SIGINT / SIGTERM / exit / operator stop       ``operator``
============================================  ==============

Detection runs in two places: sonar and bumper reports are checked as each
packet is decoded (in the link's reader thread), the time-based conditions
by a watchdog thread every ``watchdog_tick_s`` (on a
:class:`~gprobot.b21.lockstep.VirtualClock`: a task on that clock, no thread).
All deadlines are on a monotonic :class:`Clock` (optionally scaled).  Freshness
goes by the base's report timestamps in the unit measured at bring-up
(:mod:`gprobot.b21.baseclock`).

Reposition mode (paper 3.3: turn away from obstacles, move 15 cm) relaxes two
checks, and only these: turning in place is allowed while a sonar reads
< 0.40 m (a disc turning about its centre approaches nothing), and while
translating only the sonars within +-45 deg of the travel direction abort
(``reposition_sector_rad``: moving away from a wall at an angle must not be
stopped by the side sonars that still see it);
bumpers already pressed when the reposition was armed are tolerated, a newly
pressed one trips (as Player's ``bumpersafe`` accepts the current state on a
motor-power request).  Everything else applies unchanged.
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .. import config
from ..errors import SafetyStop
from ..outcome import GUARD_REASONS
from . import rflex
from .baseclock import BaseTime
from .reasons import Cause, Stale, as_cause

DEG = math.pi / 180.0


class Clock:
    """Monotonic robot time in seconds, optionally ``scale`` times faster than the wall.

    The seam between real and virtual time: everything that waits goes through
    :meth:`sleep`, :meth:`sleep_until` or :meth:`wait`;
    :class:`gprobot.b21.lockstep.VirtualClock` has the same methods.
    """

    virtual = False

    def __init__(self, scale: float = 1.0):
        if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0):
            raise ValueError(f"time scale must be a positive number, got {scale!r}")
        self.scale = float(scale)
        self._t0 = time.monotonic()

    def now(self) -> float:
        return (time.monotonic() - self._t0) * self.scale

    def sleep(self, robot_s: float) -> None:
        if robot_s > 0:
            time.sleep(robot_s / self.scale)

    def sleep_until(self, t: float) -> None:
        self.sleep(t - self.now())

    def wait(self, event: threading.Event, robot_s: float) -> bool:
        """Wait up to ``robot_s`` for ``event``; True if it was set."""
        return event.wait(max(0.0, robot_s) / self.scale)


@dataclass(frozen=True)
class GuardThresholds:
    """Every guard threshold, named, in robot seconds and SI units, with its source."""

    abort_range_m: float = 0.40          # paper 3.3: any sonar < 40 cm (from the centre, spec b21.md)
    sonar_stale_s: float = 0.50          # research 4.6(2): "2-3 full sweeps"; a sweep <= 0.2 s assumed
    odometry_stale_s: float = 0.35       # 3 report periods of 100 ms (research 1.5, period unit unverified)
    bumper_stale_s: float = 0.35         # DIO reports requested at the same 100 ms period (unverified)
    link_silence_s: float = 0.25         # no valid packet of any kind (reports arrive every ~25 ms)
    frozen_sonar_s: float = 0.60         # all 24 raw ranges unchanged this long while the robot moved ...
    frozen_motion_m: float = 0.02        # ... at least this far (or turned frozen_turn_rad)
    frozen_turn_rad: float = 5 * DEG
    bad_packet_burst: int = 5            # this many bad frames (checksum, length, escape) ...
    bad_packet_window_s: float = 1.0     # ... within this window = a corrupted link (choice)
    command_timeout_s: float = 0.25      # armed but no fresh command: 2.5 control periods; tighter than
                                         # the 0.5 s of ROS diff_drive_controller / Player deadstop (docs/rflex.md 4.5)
    overrun_factor: float = 1.0          # the controller must finish within 1 control period (docs/robot.md §4)
    hello_timeout_s: float = 2.0         # all streams must start within this after opening, else not a B21r
    watchdog_tick_s: float = 0.01        # the watchdog's period; bounds the time-based detection delay
    stop_repeat_s: float = 0.10          # while latched, repeat stop (a lost stop frame is resent)
    read_timeout_s: float = 0.02         # serial read timeout, wall s (the reader wakes at least this often)
    write_timeout_s: float = 0.10        # wall s; a stuck write must not defeat the watchdog (docs/rflex.md 4.6)
    max_turn_rps: float = 40 * DEG       # hard limit: the paper's rotation rate (3.1)
    max_speed_mps: float = 0.10          # hard limit: the paper's constant speed (3.1)
    reposition_clear_m: float = 0.40     # while repositioning, sonars facing the travel must stay above this
    reposition_sector_rad: float = 45 * DEG   # ... those within this angle of the travel direction (choice)
    clock_measure_s: float = 1.0         # bring-up: reports over this long fix the base clock's unit
    offset_window_s: float = 10.0        # the host-base clock offset is the smallest receive delay seen
                                         # within this window (long against any starvation, short
                                         # against crystal drift: 50 ppm x 10 s = 0.5 ms)

    def __post_init__(self) -> None:
        for f in self.__dataclass_fields__:
            v = getattr(self, f)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"GuardThresholds.{f} must be a positive number, got {v!r}")


REASONS = GUARD_REASONS           # the trips' run-log reasons (gprobot/outcome.py: one list)


@dataclass(frozen=True)
class Abort:
    """One latched trip: why, when it became detectable, when the stop was written."""

    reason: str            # the run-log end reason (``cause.end_reason``)
    detail: str            # for people; code decides on ``cause``
    t_detect: float        # robot time the condition became detectable (e.g. last report + threshold)
    t_trip: float          # robot time the guard tripped
    t_stop_sent: float     # robot time the stop frames were handed to the link (nan if the write failed)
    sonar: tuple | None    # the 24 readings at the trip (m), if any
    cause: Cause | None = None   # the typed condition (reasons.Cause)


@dataclass(frozen=True)
class Snapshot:
    """What the controller may see in one period: the latest complete sensor set."""

    t: float
    sonar: np.ndarray          # float64[24], metres from the centre (spec), no echo = sonar_limit_m
    no_echo: np.ndarray        # bool[24]
    bump: bool
    odometry: np.ndarray       # float64[3] in the environment frame, or NaN
    complete: bool             # all 24 sonars, both odometry axes and a bumper report seen


class SensorState:
    """Latest values with their data times, fed by decoded packets (not thread-safe; the guard locks).

    ``sonar_t``, ``odo_t``, ``bump_t`` are the times the base made the reports
    (:class:`BaseTime`); ``last_rx_t`` is the receive time of the last valid packet.
    """

    def __init__(self, robot: config.RobotConfig, start_pose=(0.0, 0.0, 0.0)):
        self.robot = robot
        self.sonar_m = np.full(24, np.nan)
        self.sonar_raw = np.full(24, -1, dtype=np.int64)
        self.sonar_t = np.full(24, -np.inf)
        self.no_echo = np.zeros(24, dtype=bool)
        self.bumpers: dict[int, bool] = {}
        self.bump_t = -np.inf
        self.odo_t = np.array([-np.inf, -np.inf])
        self.last_rx_t = -np.inf
        self.start_pose = np.asarray(start_pose, dtype=np.float64)
        self._dist0 = None
        self._bear0 = None
        self._dist_prev = None
        self._bear_raw = None
        self.pose = np.array(self.start_pose, dtype=np.float64)
        self.odo_dist_m = 0.0          # total signed distance since the start
        self.odo_turn_rad = 0.0        # total signed rotation since the start

    # sonar ids on the B21r upper ring: bank*16 + index, 6 banks of 4 (research 1.8);
    # contiguous index = bank*4 + index, sonar 1 at 172.5 deg then clockwise (spec; unverified)
    @staticmethod
    def sonar_index(raw_id: int) -> int | None:
        bank, idx = divmod(int(raw_id), 16)
        if bank < 6 and idx < 4:
            return bank * 4 + idx
        return None

    def on_sonar(self, rep: rflex.SonarReport, t: float) -> list[int]:
        out = []
        off = self.robot.sonar_offset_m
        for raw_id, raw in rep.readings:
            i = self.sonar_index(raw_id)
            if i is None:
                continue
            m = raw / rflex.SONAR_UNITS_PER_M
            no_echo = raw == rflex.SONAR_NO_ECHO_RAW or m >= self.robot.sonar_max_m
            self.sonar_raw[i] = raw
            self.no_echo[i] = no_echo
            self.sonar_m[i] = self.robot.sonar_limit_m if no_echo else m + off
            self.sonar_t[i] = t
            out.append(i)
        return out

    def on_mot(self, rep: rflex.MotReport, t: float) -> None:
        self.odo_t[rep.axis] = t
        if rep.axis == rflex.ROT_AXIS:
            if self._bear0 is None:
                self._bear0 = rep.position_raw
            prev = self._bear_raw
            self._bear_raw = rep.position_raw
            if prev is not None:
                self.odo_turn_rad += _delta32(rep.position_raw, prev) / rflex.ROT_UNITS_PER_RAD
            self.pose[2] = self.start_pose[2] + self.odo_turn_rad
        else:
            if self._dist_prev is not None:
                d = _delta32(rep.position_raw, self._dist_prev) / rflex.TRANS_UNITS_PER_M
                th = self.pose[2]
                self.pose[0] += d * math.cos(th)
                self.pose[1] += d * math.sin(th)
                self.odo_dist_m += d
            self._dist_prev = rep.position_raw

    def on_dio(self, rep: rflex.DioReport, t: float) -> bool:
        if not rep.bumper:
            return False
        self.bumpers[rep.address] = rep.pressed
        self.bump_t = t
        return rep.pressed

    @property
    def bump(self) -> bool:
        return any(self.bumpers.values())

    def pressed(self) -> frozenset:
        return frozenset(a for a, p in self.bumpers.items() if p)

    def complete(self) -> bool:
        return bool(np.isfinite(self.sonar_t).all() and np.isfinite(self.odo_t).all()
                    and np.isfinite(self.bump_t))


def _delta32(a: int, b: int) -> int:
    return ((a - b + 2 ** 31) % 2 ** 32) - 2 ** 31


def _stream(rep) -> str:
    """The stream a report belongs to, for the clock measurement (per-stream order and period)."""
    if isinstance(rep, rflex.MotReport):
        return f"odometry{rep.axis}"
    if isinstance(rep, rflex.DioReport):
        return "bumpers"
    return "sonar"


_DISARMED, _ARMED, _TRIPPED = "disarmed", "armed", "tripped"


class Guard:
    """Owns the motion side of the link; see the module docstring.

    ``write(bytes)`` is the link's write; it may raise (the guard then trips
    ``link_lost``).  ``on_trip(abort)`` is called (outside the lock) after each trip.
    """

    def __init__(self, write: Callable[[bytes], None], clock: Clock,
                 robot: config.RobotConfig = config.RobotConfig(),
                 thresholds: GuardThresholds = GuardThresholds(), start_pose=(0.0, 0.0, 0.0),
                 on_trip: Callable[[Abort], None] | None = None):
        self._write = write
        self.clock = clock
        self.robot = robot
        self.th = thresholds
        self.sensors = SensorState(robot, start_pose)
        self.base_time = BaseTime(thresholds.offset_window_s)   # unit measured at bring-up (calibrate)
        self.bearings = config.sonar_bearings_rad()
        self._lock = threading.RLock()
        self._state = _DISARMED
        self._mode = "case"
        self._translating = False
        self._tolerated_bumpers: frozenset = frozenset()
        self.aborts: list[Abort] = []
        self.events: list[tuple[float, str, str]] = []
        self.clamped = 0
        self.rejected = 0
        self._bad_times: list[float] = []
        self._link_dead = False
        self._token = 0
        self._control_start: float | None = None
        self._last_command_t = -np.inf
        self._last_stop_t = -np.inf
        self._frozen_ref: tuple | None = None    # (raw tuple, t, dist, turn)
        self._pending_operator: str | None = None
        self._wake = threading.Event()
        self._stop_thread = threading.Event()
        self._thread: threading.Thread | None = None
        self._task = None
        self.on_trip = on_trip

    # -- state -------------------------------------------------------------------
    @property
    def armed(self) -> bool:
        return self._state == _ARMED

    @property
    def tripped(self) -> bool:
        return self._state == _TRIPPED

    @property
    def last_abort(self) -> Abort | None:
        with self._lock:
            return self.aborts[-1] if self.aborts else None

    def aborts_since(self, n: int) -> list[Abort]:
        """The aborts after the first ``n``; takes the lock, so a trip in progress completes first."""
        with self._lock:
            return list(self.aborts[n:])

    def _event(self, kind: str, detail: str = "") -> None:
        self.events.append((self.clock.now(), kind, detail))

    # -- the watchdog thread -----------------------------------------------------------
    def shutdown(self) -> None:
        if self._task is not None:
            self.clock.cancel(self._task)
            self._task = None
        self._stop_thread.set()
        self._wake.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)

    def start(self) -> None:
        if self._thread is not None or self._task is not None:
            return
        if getattr(self.clock, "virtual", False):      # lockstep: a task on the virtual clock
            self._task = self.clock.every(self.th.watchdog_tick_s, self._tick, order=2, host=True)
            return
        self._thread = threading.Thread(target=self._watchdog, name="b21-guard-watchdog", daemon=True)
        self._thread.start()

    def _tick(self, t: float) -> None:
        try:
            self.check(t)
        except Exception as exc:  # noqa: BLE001 - the watchdog must never die silently
            self.trip(Cause.GUARD_FAILED, f"guard watchdog failed: {exc!r}")

    def _watchdog(self) -> None:
        tick = self.th.watchdog_tick_s / self.clock.scale
        while not self._stop_thread.is_set():
            self._wake.wait(tick)
            self._wake.clear()
            self._tick(self.clock.now())

    def request_operator_stop(self, why: str = "operator stop") -> None:
        """Safe from a signal handler: the watchdog thread does the stop at its next wake-up (now)."""
        self._pending_operator = why
        self._wake.set()

    # -- inputs from the link -------------------------------------------------------------
    def on_packet(self, pkt: rflex.Packet, t: float) -> None:
        try:
            rep = rflex.parse(pkt)
        except rflex.ReportError as exc:
            self.on_bad_packets(1, t, str(exc))
            return
        with self._lock:
            s = self.sensors
            s.last_rx_t = t
            if isinstance(rep, (rflex.SonarReport, rflex.MotReport, rflex.DioReport)):
                # freshness and the frozen window go by when the base made the report, not by
                # when a possibly starved reader got to it (BaseTime); detection stays at t
                td = self.base_time.data_time(rep.timestamp, t, _stream(rep))
                if self.base_time.backwards is not None and self._state == _ARMED:
                    self.trip(Cause.BASE_CLOCK, f"the base's report clock jumped "
                              f"{self.base_time.backwards[1]:+.3f} s", t_detect=t)
                if not math.isfinite(td):
                    return                     # a timestamp that cannot be right: the report refreshes nothing
            if isinstance(rep, rflex.SonarReport):
                idx = s.on_sonar(rep, td)
                if idx:
                    self._check_sonar(idx, t)
                    self._check_frozen(td)
            elif isinstance(rep, rflex.MotReport):
                s.on_mot(rep, td)
            elif isinstance(rep, rflex.DioReport):
                if s.on_dio(rep, td):
                    self._check_bump(t)

    def on_bad_packets(self, n: int, t: float, detail: str = "") -> None:
        with self._lock:
            self._bad_times.extend([t] * n)
            w0 = t - self.th.bad_packet_window_s
            self._bad_times = [x for x in self._bad_times if x >= w0]
            if len(self._bad_times) >= self.th.bad_packet_burst and self._state == _ARMED:
                self.trip(Cause.BAD_FRAMES, f"{len(self._bad_times)} bad rFLEX frames within "
                          f"{self.th.bad_packet_window_s:g} s", t_detect=t)

    def on_link_lost(self, exc: BaseException | str, t: float) -> None:
        with self._lock:
            self.trip(Cause.LINK_DOWN, f"link lost: {exc}", t_detect=t)   # still try to write the stop
            self._link_dead = True

    # -- checks -------------------------------------------------------------------------
    def _check_sonar(self, idx: list[int], t: float) -> None:
        if self._state != _ARMED:
            return
        s = self.sensors
        lim = self.th.abort_range_m
        for i in idx:
            if s.sonar_m[i] < lim and self._sonar_counts(i):
                self.trip(Cause.SONAR_RANGE, f"sonar {i + 1} reads {s.sonar_m[i]:.3f} m < {lim:g} m", t_detect=t)
                return

    def _sonar_counts(self, i: int) -> bool:
        """In reposition mode only sonars facing the travel abort, and only while translating."""
        if self._mode == "case":
            return True
        if not self._translating:
            return False
        return abs(self.bearings[i]) <= self.th.reposition_sector_rad

    def _check_bump(self, t: float) -> None:
        if self._state != _ARMED:
            return
        pressed = self.sensors.pressed()
        if self._mode != "case":
            pressed = pressed - self._tolerated_bumpers
        if pressed:
            self.trip(Cause.BUMPER, "bumper " + ",".join(f"0x{a:02X}" for a in sorted(pressed)) + " pressed",
                      t_detect=t)

    def _check_frozen(self, t: float) -> None:
        s = self.sensors
        key = tuple(s.sonar_raw.tolist())
        ref = self._frozen_ref
        still = ref is not None and abs(s.odo_dist_m - ref[2]) < 1e-4 and abs(s.odo_turn_rad - ref[3]) < 1e-4
        if ref is None or ref[0] != key or still:
            # the ranges changed, or the robot has not moved since: the window starts now
            # (a robot standing still legitimately reads the same ranges for any length of time)
            self._frozen_ref = (key, t, s.odo_dist_m, s.odo_turn_rad)
            return
        if self._state != _ARMED:
            return
        if t - ref[1] >= self.th.frozen_sonar_s:
            moved = abs(s.odo_dist_m - ref[2]) >= self.th.frozen_motion_m
            turned = abs(s.odo_turn_rad - ref[3]) >= self.th.frozen_turn_rad
            if moved or turned:
                self.trip(Cause.SONAR_FROZEN, f"sonar frozen: all 24 ranges unchanged for {t - ref[1]:.2f} s "
                          "while the robot moved", t_detect=t)

    def _frozen_by_time(self, t: float) -> Stale | None:
        """No sonar change seen for ``frozen_sonar_s`` (data time) while the robot moved.

        The packet-driven check above confirms a freeze only when the next sonar
        packet is decoded; a starved reader decodes it late.  Judged at ``t``
        (watchdog, every command), "no evidence that the ranges changed" is
        enough to refuse motion.
        """
        ref = self._frozen_ref
        s = self.sensors
        if ref is None or t - ref[1] < self.th.frozen_sonar_s:
            return None
        if abs(s.odo_dist_m - ref[2]) >= self.th.frozen_motion_m or \
                abs(s.odo_turn_rad - ref[3]) >= self.th.frozen_turn_rad:
            return Stale(Cause.SONAR_FROZEN,
                         f"sonar frozen: no change in the 24 ranges for {t - ref[1]:.2f} s while the robot moved",
                         ref[1] + self.th.frozen_sonar_s)
        return None

    def stale(self, t: float) -> Stale | None:
        """The first stale stream (typed, with the time it became stale), or None."""
        s = self.sensors
        th = self.th
        if self._link_dead:
            return Stale(Cause.LINK_DOWN, "link is down", t)
        if t - s.last_rx_t > th.link_silence_s:
            return Stale(Cause.LINK_SILENT, f"no valid rFLEX packet for {t - s.last_rx_t:.3f} s",
                         s.last_rx_t + th.link_silence_s)
        age = t - s.sonar_t
        if (age > th.sonar_stale_s).any():
            i = int(np.argmax(age))
            return Stale(Cause.SONAR_STALE, f"sonar {i + 1} stale ({age[i]:.3f} s > {th.sonar_stale_s:g} s)",
                         float(s.sonar_t[i] + th.sonar_stale_s))
        oage = t - s.odo_t
        if (oage > th.odometry_stale_s).any():
            a = int(np.argmax(oage))
            return Stale(Cause.ODOMETRY_STALE,
                         f"odometry axis {a} stale ({oage[a]:.3f} s > {th.odometry_stale_s:g} s)",
                         float(s.odo_t[a] + th.odometry_stale_s))
        if t - s.bump_t > th.bumper_stale_s:
            return Stale(Cause.BUMPER_STALE,
                         f"bumper reports stale ({t - s.bump_t:.3f} s > {th.bumper_stale_s:g} s)",
                         s.bump_t + th.bumper_stale_s)
        return None

    def check(self, t: float) -> None:
        """The time-based conditions (called by the watchdog thread every tick)."""
        with self._lock:
            if self._pending_operator is not None:
                why, self._pending_operator = self._pending_operator, None
                self.trip(Cause.OPERATOR, why, t_detect=t)
            if self._state == _ARMED:
                st = self.stale(t) or self._frozen_by_time(t)
                if st is not None:
                    self.trip(st.cause, st.detail, t_detect=st.t)
                elif self._control_start is not None and \
                        t - self._control_start > self.th.overrun_factor * self.robot.control_period_s:
                    self.trip(Cause.CONTROLLER_OVERRUN, f"controller overran its period "
                              f"({t - self._control_start:.3f} s > {self.robot.control_period_s:g} s)",
                              t_detect=self._control_start + self.th.overrun_factor * self.robot.control_period_s)
                elif t - self._last_command_t > self.th.command_timeout_s:
                    self.trip(Cause.NO_COMMAND, f"no controller command for {t - self._last_command_t:.3f} s",
                              t_detect=self._last_command_t + self.th.command_timeout_s)
            elif self._state == _TRIPPED and t - self._last_stop_t >= self.th.stop_repeat_s:
                self._send_stop(brake=True)

    # -- commands ------------------------------------------------------------------------
    def _send(self, data: bytes) -> bool:
        if self._link_dead:
            return False
        try:
            self._write(data)
            return True
        except Exception as exc:  # noqa: BLE001 - any write failure is a lost link
            self._link_dead = True
            self._event("write_failed", repr(exc))
            if self._state != _TRIPPED:
                self.trip(Cause.WRITE_FAILED, f"write failed: {exc}")
            return False

    def _send_stop(self, brake: bool) -> bool:
        self._last_stop_t = self.clock.now()
        ok = self._send(rflex.stop())
        if brake:
            ok = self._send(rflex.brake_set()) and ok
        return ok

    def trip(self, cause, detail: str, t_detect: float | None = None) -> Abort | None:
        """Latch a stop: stop both axes and brake now.  Later trips while latched are recorded as events.

        ``cause``: a :class:`~gprobot.b21.reasons.Cause` (or a run-log end reason, which
        takes that reason's generic cause)."""
        cause = as_cause(cause)
        reason = cause.end_reason
        with self._lock:
            t = self.clock.now()
            if self._state == _TRIPPED:
                self._event("trip_while_latched", f"{reason}: {detail}")
                return None
            was = self._state
            self._state = _TRIPPED
            self._control_start = None
            ok = self._send_stop(brake=True)
            t_sent = self.clock.now() if ok else math.nan
            s = self.sensors
            sonar = tuple(float(v) for v in s.sonar_m) if np.isfinite(s.sonar_m).all() else None
            ab = Abort(reason, detail, t if t_detect is None else min(t_detect, t), t, t_sent, sonar, cause)
            if was == _ARMED:
                self.aborts.append(ab)
            self._event("trip" if was == _ARMED else "trip_unarmed", f"{reason}: {detail}")
        if self.on_trip is not None and was == _ARMED:
            self.on_trip(ab)
        return ab

    def disarm(self, why: str = "end of motion") -> None:
        """A normal stop (end of case, end of reposition): stop + brake, not an abort."""
        with self._lock:
            if self._state == _ARMED:
                self._state = _DISARMED
                self._control_start = None
                self._send_stop(brake=True)
                self._event("disarm", why)

    def arm(self, mode: str = "case") -> None:
        """Allow motion again; raises :class:`SafetyStop` (and stays stopped) if it is not safe.

        Case mode refuses when any sonar is already inside the abort distance or
        a bumper is pressed ("motion does not start inside the abort distance").
        """
        if mode not in ("case", "reposition"):
            raise ValueError(f"mode must be 'case' or 'reposition', got {mode!r}")
        with self._lock:
            t = self.clock.now()
            s = self.sensors
            if self._link_dead:
                raise SafetyStop("cannot start motion: the link is down", reason=Cause.LINK_DOWN)
            if not s.complete():
                raise SafetyStop("cannot start motion: not every sensor stream has reported yet",
                                 reason=Cause.NOT_READY)
            st = self.stale(t)
            if st is not None:
                raise SafetyStop(f"cannot start motion: {st.detail}", reason=st.cause)
            if self.base_time.backwards is not None:
                raise SafetyStop("cannot start motion: the base's report clock jumped",
                                 reason=Cause.BASE_CLOCK)
            if mode == "case":
                m = float(np.min(s.sonar_m))
                if m < self.th.abort_range_m:
                    i = int(np.argmin(s.sonar_m))
                    raise SafetyStop(f"cannot start motion: sonar {i + 1} reads {m:.3f} m, "
                                     f"inside the {self.th.abort_range_m:g} m abort distance",
                                     reason=Cause.SONAR_RANGE)
                if s.bump:
                    raise SafetyStop("cannot start motion: a bumper is pressed", reason=Cause.BUMPER)
            self._mode = mode
            self._translating = False
            self._tolerated_bumpers = s.pressed() if mode == "reposition" else frozenset()
            if not self._send(rflex.brake_release()):
                raise SafetyStop("cannot start motion: the link is down", reason=Cause.WRITE_FAILED)
            self._state = _ARMED
            self._last_command_t = t
            self._control_start = None
            self._event("arm", mode)

    def begin_period(self) -> int:
        """The controller starts computing a period; returns the token its command must carry."""
        with self._lock:
            self._token += 1
            self._control_start = self.clock.now()
            return self._token

    def command(self, turn_rps: float, speed_mps: float, token: int) -> tuple[bool, float, float, bool]:
        """Send one period's motion command if and only if it is safe.

        Returns ``(sent, turn, speed, clamped)``.  Refused (``sent`` False)
        when not armed, when ``token`` is not the current period's, or when
        any stream is stale right now.  Out-of-limit values are clamped, counted and logged.
        """
        with self._lock:
            t = self.clock.now()
            if self._state != _ARMED or token != self._token or self._control_start is None:
                self.rejected += 1
                return False, turn_rps, speed_mps, False
            self._control_start = None
            if self._pending_operator is not None:     # a signal arrived in this period
                why, self._pending_operator = self._pending_operator, None
                self.trip(Cause.OPERATOR, why, t_detect=t)
                return False, turn_rps, speed_mps, False
            st = self.stale(t) or self._frozen_by_time(t)
            if st is not None:
                self.trip(st.cause, st.detail, t_detect=st.t)
                return False, turn_rps, speed_mps, False
            turn, speed, clamped = self.clamp(turn_rps, speed_mps)
            if clamped:
                self.clamped += 1
                self._event("clamp", f"turn {turn_rps!r} -> {turn:.4f}, speed {speed_mps!r} -> {speed:.4f}")
            if self._mode == "reposition":
                self._translating = speed > 0
                if speed > 0:
                    front = np.abs(self.bearings) <= self.th.reposition_sector_rad
                    m = float(np.min(self.sensors.sonar_m[front]))
                    if m < self.th.reposition_clear_m:
                        self.trip(Cause.SONAR_RANGE, f"reposition: front sonar reads {m:.3f} m", t_detect=t)
                        return False, turn, speed, clamped
            if not self._send(rflex.velocity(speed, turn)):
                return False, turn, speed, clamped
            self._last_command_t = t
            return True, turn, speed, clamped

    def clamp(self, turn_rps: float, speed_mps: float) -> tuple[float, float, bool]:
        t, v = float(turn_rps), float(speed_mps)
        if not math.isfinite(t):
            t = 0.0
        if not math.isfinite(v):
            v = 0.0
        ct = min(max(t, -self.th.max_turn_rps), self.th.max_turn_rps)
        cv = min(max(v, 0.0), self.th.max_speed_mps)
        return ct, cv, (ct != turn_rps or cv != speed_mps)

    def snapshot(self) -> Snapshot:
        with self._lock:
            s = self.sensors
            odo = s.pose.copy() if np.isfinite(s.odo_t).all() else np.full(3, np.nan)
            return Snapshot(self.clock.now(), s.sonar_m.copy(), s.no_echo.copy(), s.bump, odo, s.complete())

    def emergency_stop(self, why: str = "exit") -> None:
        """Stop + brake whatever the state (used by close, atexit and finally blocks)."""
        with self._lock:
            if self._state == _ARMED:
                self.trip(Cause.OPERATOR, why)
            else:
                self._send_stop(brake=True)
