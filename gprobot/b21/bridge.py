"""Drive fitness cases on a B21r (or the emulator) with THE interpreter, behind the guards.

:class:`Bridge` opens the link, brings the base up (Player's open sequence,
research 1.5), waits for every report stream, and then runs fitness cases:
each control period it takes the latest complete set of 24 sonar readings
and the bumpers from the guard, runs the controller
(:class:`gprobot.interpreter.Controller`, the simulator's interpreter), and
asks the guard to send the rotation command with the translation at
0.1 m/s.  Only the guard writes motion; the bridge never holds the link for
motion.  Every way out (return, exception, signal, interpreter exit via
``atexit``) ends with stop + brake on the wire (:meth:`Bridge.close`).

Between cases :meth:`Bridge.reposition` does the paper's reposition (3.3):
turn toward the direction of largest free range, move 15 cm, under the guards.

Bring-up also measures the base's report clock (:mod:`gprobot.b21.baseclock`):
its unit among 1 us, 10 us, 100 us and 1 ms, its offset, and the report
period of every stream, from ``clock_measure_s`` of reports; the fit goes
into every run log's header (``base_clock``).

Raises :class:`gprobot.errors.UsageError` for a port that cannot be opened,
a device that is not a B21r (no valid frames within ``hello_timeout_s``), or
a base whose report clock fits no unit, does not advance or runs backwards,
or whose reports come too seldom for the guards - and then nothing but stop
and brake has been sent.

URLs: any pyserial URL; ``lockstep://emu-N`` (an emulator in this process
on a virtual clock, :mod:`gprobot.b21.lockstep`); ``emulate://ENV?...`` (make
that emulator here, :func:`gprobot.b21.lockstep.parse_emulate_url`).
"""
from __future__ import annotations

import atexit
import math
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .. import config
from ..errors import SafetyStop, UsageError
from ..runlog import RunLogWriter, make_header
from . import rflex
from . import lockstep
from .baseclock import BaseClockError
from .guards import Abort, Clock, Guard, GuardThresholds
from .link import Link
from .reasons import Cause

SOURCE = "b21-rflex"
REPOSITION_M = 0.15            # paper 3.3: "a 15cm move"


@dataclass(frozen=True)
class CaseResult:
    case: int
    reason: str                # run-log end reason
    survival_s: float
    rotation_sum_rad: float    # sum of the commanded rotations sent (rad)
    steps: int
    detail: str = ""
    counts: bool = True        # a valid fitness evaluation (not a link/data/operator stop)
    log_path: Path | None = None
    abort: Abort | None = None
    clamped: int = 0
    cause: Cause | None = None  # the typed stop (None: the time limit)


@dataclass(frozen=True)
class RepositionResult:
    ok: bool
    turned_rad: float
    moved_m: float
    detail: str = ""


def counts_as_evaluation(reason: str, detail: str = "", cause: Cause | None = None) -> bool:
    """Aborts caused by the controller or the world count; link, data and operator stops do not.

    Decided on the typed ``cause`` (:class:`~gprobot.b21.reasons.Cause`), never on text;
    without a cause only the time limit counts."""
    if cause is not None:
        return cause.counts
    return reason == "time_limit"


class Bridge:
    """One session with a base.  Use as a context manager, or call :meth:`close`."""

    def __init__(self, url: str, robot: config.RobotConfig = config.RobotConfig(),
                 thresholds: GuardThresholds = GuardThresholds(), start_pose=(0.0, 0.0, 0.0),
                 clock: Clock | None = None, time_scale: float = 1.0, exclusive: bool = True):
        self.url = url
        self.robot = robot
        self.th = thresholds
        self.emulator = None              # the emulator this bridge made for an emulate:// URL
        self.clock_fit = None             # the measured base clock (baseclock.ClockFit)
        if url.startswith(lockstep.EMULATE):
            self.emulator = make_emulator(lockstep.parse_emulate_url(url), start_pose, robot, thresholds)
            url = self.emulator.start()
            self.url = url
        if url.startswith(lockstep.SCHEME):
            vclock = lockstep.clock_of(url)
            if clock is not None and vclock is not None and clock is not vclock:
                raise ValueError("a lockstep:// port runs on its emulator's clock; pass that clock or none")
            clock = clock or vclock
        self.clock = clock or Clock(time_scale)
        self._wake = threading.Event()
        self.guard = Guard(self._write, self.clock, robot, thresholds, start_pose,
                           on_trip=lambda ab: self._wake.set())
        self._closed = False
        try:
            self.link = Link(url, self.clock, self.guard.on_packet, self.guard.on_bad_packets,
                             self.guard.on_link_lost, thresholds.read_timeout_s, thresholds.write_timeout_s,
                             exclusive=exclusive)
        except BaseException:
            if self.emulator is not None:
                self.emulator.stop()
            raise
        atexit.register(self.close)
        try:
            self._bring_up()
        except BaseException:
            self.close()
            raise

    def _write(self, data: bytes) -> None:
        self.link.write(data)

    def _bring_up(self) -> None:
        try:
            self.link.serial.reset_input_buffer()   # a pty may hold a backlog from an earlier session
        except Exception:  # noqa: BLE001 - not every URL handler has it
            pass
        self.link.start()
        self.guard.emergency_stop("bring-up")       # stop + brake before anything else
        for frame in (rflex.motion_set_defaults(), rflex.odometry_request(), rflex.dio_request(),
                      rflex.sonar_run(True)):
            try:
                self.link.write(frame)
            except Exception as exc:  # noqa: BLE001
                raise UsageError(f"cannot write to {self.url}: {exc}") from None
        deadline = self.clock.now() + self.th.hello_timeout_s
        while self.clock.now() < deadline:
            if self.link.lost:
                raise UsageError(f"{self.url}: the line closed during bring-up")
            if self.guard.sensors.complete():
                break
            self.clock.sleep(0.02)
        else:
            if self.link.framer.packets == 0:
                raise UsageError(f"{self.url}: no valid rFLEX frames within {self.th.hello_timeout_s:g} s; "
                                 "is this a B21r base (115200 8N1)?")
            s = self.guard.sensors
            missing = [name for name, ok in (("sonar", np.isfinite(s.sonar_t).all()),
                                             ("odometry", np.isfinite(s.odo_t).all()),
                                             ("bumpers", np.isfinite(s.bump_t))) if not ok]
            raise UsageError(f"{self.url}: the base did not report {', '.join(missing)} within "
                             f"{self.th.hello_timeout_s:g} s of the requests")
        self._measure_clock()
        self.guard.start()

    def _measure_clock(self) -> None:
        """Find the base clock's unit from ``clock_measure_s`` of reports, or refuse to start."""
        bt = self.guard.base_time
        t_end = self.clock.now() + self.th.clock_measure_s + 0.05
        while self.clock.now() < t_end:
            if self.link.lost:
                raise UsageError(f"{self.url}: the line closed during bring-up")
            self.clock.sleep(0.02)
        with self.guard._lock:
            try:
                fit = bt.calibrate(min_span_s=0.8 * self.th.clock_measure_s)
            except BaseClockError as exc:
                raise UsageError(f"{self.url}: {exc}; refusing to start (nothing has moved)") from None
            need = {"sonar": self.th.sonar_stale_s, "odometry0": self.th.odometry_stale_s,
                    "odometry1": self.th.odometry_stale_s, "bumpers": self.th.bumper_stale_s}
            for name, limit in need.items():
                p = fit.periods_s.get(name)
                if p is None or p > limit / 2:
                    got = "no two distinct timestamps" if p is None else f"a report every {p:.3f} s"
                    raise UsageError(f"{self.url}: the base sends {name} {got} (base clock {fit.unit_name}); "
                                     f"the guards need one at least every {limit / 2:g} s; refusing to start")
            # what was received before the unit was known keeps its receive time (never less strict)
        self.clock_fit = fit

    # -- lifecycle ---------------------------------------------------------------------
    def close(self) -> None:
        """Stop + brake, switch the reports off, close the port; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        try:
            atexit.unregister(self.close)
        except Exception:  # noqa: BLE001
            pass
        g = getattr(self, "guard", None)
        link = getattr(self, "link", None)
        emu = getattr(self, "emulator", None)
        if g is not None and link is not None:
            g.emergency_stop("close")
            for frame in (rflex.sonar_run(False), rflex.odometry_request(0), rflex.dio_request(0),
                          rflex.stop(), rflex.brake_set()):
                try:
                    link.write(frame)
                except Exception:  # noqa: BLE001 - the link may be gone; the firmware failsafe remains
                    break
        if g is not None:
            g.shutdown()
        if link is not None:
            link.close()
        if emu is not None:
            emu.stop()

    def __enter__(self) -> "Bridge":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def operator_stop(self, why: str = "operator stop") -> None:
        """Safe from any thread or a signal handler."""
        self.guard.request_operator_stop(why)
        self._wake.set()

    # -- one fitness case ----------------------------------------------------------------
    def run_case(self, controller: Any, case: int, log_path: str | Path | None = None,
                 env: dict | None = None, time_limit_s: float | None = None,
                 on_period: Callable[[int, float], None] | None = None) -> CaseResult:
        """Run one fitness case and write its run log (``log_path``); see the module docstring.

        ``controller`` has ``reset()`` and ``step(sonar24) -> turn_rps`` (a
        :class:`gprobot.interpreter.Controller`).  ``env``: ``{"name", "file",
        "sha256"}`` for the header.  ``on_period(k, t)`` is a test hook called
        before each period's controller step.
        """
        g = self.guard
        period = self.robot.control_period_s
        limit = self.robot.time_limit_s if time_limit_s is None else float(time_limit_s)
        env = env or {"name": "unknown", "file": None, "sha256": None}
        snap = g.snapshot()
        sexpr = getattr(getattr(controller, "program", None), "sexpr", None) or str(controller)
        header = make_header(sexpr, env["name"], env.get("file"), env.get("sha256"), case,
                             [float(v) if math.isfinite(v) else 0.0 for v in snap.odometry],
                             self.robot, SOURCE, ["odometry"])
        header["time_limit_s"] = limit
        if self.clock_fit is not None:
            header["base_clock"] = self.clock_fit.header()
        log = RunLogWriter(log_path, header) if log_path is not None else None
        try:
            return self._case(controller, case, log, limit, period, on_period,
                              Path(log_path) if log_path else None)
        finally:
            if log is not None:
                log.close()

    def _case(self, controller, case, log, limit, period, on_period, log_path) -> CaseResult:
        g = self.guard
        n_aborts = len(g.aborts)
        clamped0 = g.clamped
        # warm-up: the first call loads the compiled interpreter (can take longer than a period);
        # its command is discarded, nothing is sent
        controller.step(np.full(24, self.robot.sonar_limit_m))
        controller.reset()
        try:
            g.arm("case")
        except SafetyStop as exc:
            msg = str(exc)
            snap = g.snapshot()
            cause = exc.reason if isinstance(exc.reason, Cause) else Cause.NOT_READY
            reason = cause.end_reason
            if log is not None:
                log.end(0.0, reason, 0.0, sonar=snap.sonar if snap.complete else None, detail=msg)
            return CaseResult(case, reason, 0.0, 0.0, 0, msg, counts_as_evaluation(reason, msg, cause), log_path,
                              cause=cause)
        t0 = self.clock.now()
        rot = 0.0
        k = 0
        self._wake.clear()
        reason, detail, t_end = "time_limit", "", limit
        reached_limit = False
        while True:
            target = t0 + k * period
            wait = target - self.clock.now()
            if wait > 0:
                self.clock.wait(self._wake, wait)
            self._wake.clear()              # the guard's state, not the event, says what happened
            if g.tripped or not g.armed:
                break
            t = self.clock.now() - t0
            if t >= limit:
                reached_limit = True
                break
            if on_period is not None:
                on_period(k, t)
            token = g.begin_period()
            snap = g.snapshot()
            try:
                turn = float(controller.step(snap.sonar))
            except Exception as exc:  # noqa: BLE001 - the controller died: stop, then report
                g.trip(Cause.CONTROLLER_RAISED, f"controller raised {type(exc).__name__}: {exc}")
                break
            sent, turn_c, speed_c, clamped = g.command(turn, self.robot.speed_mps, token)
            if not sent:
                break
            rot += turn_c * period
            if log is not None:
                extra = {"clamped": True} if clamped else {}
                log.step(snap.t - t0, [None if ne else v for v, ne in zip(snap.sonar, snap.no_echo)],
                         snap.bump, turn_c, speed_c, odometry=snap.odometry, **extra)
            # the next period boundary still ahead: a late period is skipped, never caught up in a burst
            k = max(k + 1, int((self.clock.now() - t0) / period) + 1)
        # under the guard's lock: the state flips to tripped before the abort is recorded
        new = g.aborts_since(n_aborts)
        ab = new[-1] if new else None
        cause = None
        if ab is not None:
            reason, detail, cause = ab.reason, ab.detail, ab.cause
            t_end = max(0.0, min(limit, ab.t_detect - t0))
        elif reached_limit:
            g.disarm("end of case")
            t_end = limit
        else:                               # stopped without an abort record: never call it a survival
            g.emergency_stop("case loop ended early")
            reason, cause = "watchdog", Cause.NOT_READY
            detail = "the case loop ended early: " + (g.events[-1][2] if g.events else "unknown")
            t_end = max(0.0, min(limit, self.clock.now() - t0))
            g._event("case_ended_early", detail)
        if log is not None:
            extra = {"rotation_sum_rad": rot}
            if ab is not None and math.isfinite(ab.t_stop_sent):
                extra["stop_latency_s"] = max(0.0, ab.t_stop_sent - ab.t_detect)
            log.end(t_end, reason, t_end, sonar=ab.sonar if ab is not None else None,
                    detail=detail or None, **extra)
        return CaseResult(case, reason, t_end, rot, k, detail, counts_as_evaluation(reason, detail, cause),
                          log_path, ab, g.clamped - clamped0, cause)

    # -- the paper's reposition ----------------------------------------------------------------
    def reposition(self, distance_m: float = REPOSITION_M) -> RepositionResult:
        """Turn to face the largest free range, move ``distance_m``, under the guards (paper 3.3)."""
        g = self.guard
        period = self.robot.control_period_s
        snap = g.snapshot()
        if not snap.complete:
            return RepositionResult(False, 0.0, 0.0, "no complete sensor data")
        free = np.asarray(snap.sonar)
        # the widest opening: the minimum over each sonar and its two neighbours (45 deg)
        opening = np.minimum(np.minimum(free, np.roll(free, 1)), np.roll(free, -1))
        best = int(np.argmax(opening))
        bearing = float(g.bearings[best])
        try:
            g.arm("reposition")
        except SafetyStop as exc:
            return RepositionResult(False, 0.0, 0.0, str(exc))
        s = g.sensors
        turn0, dist0 = s.odo_turn_rad, s.odo_dist_m
        rate = self.robot.turn_rate_rps
        ok, detail = True, ""
        phases = [("turn", math.copysign(rate, bearing), 0.0, abs(bearing), abs(bearing) / rate + 2.0),
                  ("move", 0.0, self.robot.speed_mps, distance_m, distance_m / self.robot.speed_mps + 2.0)]
        for name, turn, speed, goal, timeout in phases:
            t_start = self.clock.now()
            k = 0
            while True:
                done = (abs(s.odo_turn_rad - turn0) >= goal - rate * period / 2 if name == "turn"
                        else abs(s.odo_dist_m - dist0) >= goal)
                if done:
                    break
                if self.clock.now() - t_start > timeout:
                    ok, detail = False, f"reposition {name} timed out"
                    break
                token = g.begin_period()
                sent, *_ = g.command(turn, speed, token)
                if not sent:
                    ok = False
                    detail = g.last_abort.detail if g.tripped and g.last_abort else f"{name} refused"
                    break
                k += 1
                self.clock.sleep_until(t_start + k * period)
            if not ok:
                break
        g.disarm("end of reposition")
        return RepositionResult(ok, s.odo_turn_rad - turn0, s.odo_dist_m - dist0, detail)


def make_emulator(spec: "lockstep.EmulateSpec", start_pose=None, robot: config.RobotConfig = config.RobotConfig(),
                  thresholds: GuardThresholds = GuardThresholds()):
    """The in-process emulator an ``emulate://`` URL asks for, on its own virtual clock (not started)."""
    from .emulator import Emulator
    from .faults import random_faults
    try:
        faults = list(spec.faults)
        if spec.random_faults_per_hour > 0:
            faults += random_faults(spec.random_faults_per_hour, spec.seed)
        return Emulator(spec.env, start_pose=start_pose, robot=robot, effects=spec.effects or (), seed=spec.seed,
                        transport="lockstep", faults=faults, thresholds=thresholds,
                        clock_unit_s=spec.clock_unit_s, clock_speed=spec.clock_speed)
    except (ValueError, OSError) as exc:
        raise UsageError(f"emulate://{spec.env}: {exc}") from None
