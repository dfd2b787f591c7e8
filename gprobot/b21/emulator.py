"""A fake B21r that speaks rFLEX on a pty or a TCP port, backed by the simulator.

It is a complete backend, as strict as the base is documented to be
(research 1.5, 1.6, 4.1):

* nothing is reported until the host asks: odometry after
  ``MOT_SYSTEM_REPORT_REQ``, bumpers after ``DIO_REPORTS_REQ``, sonar after
  ``SONAR_RUN`` mode 2, each at the requested period (microseconds assumed);
* velocity comes only from ``MOT_AXIS_SET_DIR``; a braked base does not move;
  a command outside the base's range (> 1 m/s, > 3 rad/s) is rejected; a host
  frame with a 0x1B inside (bare or as ``1B 00``) is counted as misparsed and dropped;
* report timestamps count ticks of ``clock_unit_s`` (1 us by default; any of
  the plausible units, to test that the bridge measures it) from a random
  32-bit start, at ``clock_speed`` base seconds per robot second (0: a clock
  that does not advance, < 0: one that runs backwards);
* the firmware failsafe: no motion command for ``failsafe_s`` stops the base
  (the real interval is unknown, research 4.1);
* reports are sent as the base does: a ``MOT_SYSTEM_REPORT`` per axis,
  ``SONAR_REPORT`` s of 6 transducers (one per bank) four times per sweep,
  one ``DIO_REPORT`` per bumper address (0x40..0x4D), with 0x1B stuffed as
  ``1B 00``.

The physics is :class:`gprobot.sim.robot.SimRobot` (one control period per
step), so the emulated robot moves as the simulator does; ``effects`` (the
gap-diagnosis effects, a spec string or objects) pass straight through to it,
which makes a robot that differs from the nominal simulator.

``transport="lockstep"`` puts the emulator on a
:class:`gprobot.b21.lockstep.VirtualClock` (no thread: each tick is a task on
the clock; ``start()`` returns a ``lockstep://`` URL for the bridge).

It also keeps the wire record that the fault campaign and the tests audit:
every motion command received (robot time, axis, velocity), every stop, and a
list of *unsafe* events: motion received while braked, while the data it
delivered was stale beyond the guard thresholds, or after a frozen sonar
became detectable.  Faults (:mod:`gprobot.b21.faults`) get a ground-truth
``t_detectable``: the moment the guard could first have known.
"""
from __future__ import annotations

import math
import os
import select
import socket
import threading
import time
import tty
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from .. import config
from . import rflex
from .faults import Fault
from .guards import Clock, GuardThresholds

BUMPER_ADDRESSES = tuple(range(rflex.BUMPER_ADDR_MIN, rflex.BUMPER_ADDR_MAX + 1))  # 14 panels
GROUPS = 4                         # transducers per bank: a sweep is 4 reports of 6
MAX_SPEED_MPS, MAX_TURN_RPS = 1.0, 3.0


@dataclass
class FaultRecord:
    fault: Fault
    t_start: float
    t_end: float
    t_detectable: float | None = None
    t_stop: float | None = None            # first stop pair received at or after the fault start
    extra: dict = field(default_factory=dict)

    @property
    def kind(self) -> str:
        return self.fault.kind

    def active(self, t: float) -> bool:
        return self.t_start <= t < self.t_end


class Emulator:
    """``Emulator(world).start()`` -> the URL to give the bridge; ``stop()`` ends it."""

    def __init__(self, world="corridor", start_pose: Sequence[float] | None = None,
                 robot: config.RobotConfig = config.RobotConfig(),
                 sonar_cfg: config.SonarConfig = config.SonarConfig(), effects=(), seed: int = 0,
                 clock: Clock | None = None, time_scale: float = 1.0, transport: str = "pty",
                 tcp_port: int = 0, faults: Sequence[Fault] = (), failsafe_s: float = 0.5,
                 thresholds: GuardThresholds = GuardThresholds(), audit_slack_s: float = 0.05,
                 clock_unit_s: float = 1e-6, clock_speed: float = 1.0, clock_start: int | None = None,
                 sonar_jitter_raw: int = 0):
        from ..sim.robot import SimRobot  # the simulator is the physics
        from ..sim.world import load_world
        if transport not in ("pty", "tcp", "lockstep"):
            raise ValueError(f"transport must be 'pty', 'tcp' or 'lockstep', got {transport!r}")
        if not (math.isfinite(clock_unit_s) and clock_unit_s > 0):
            raise ValueError(f"clock unit must be > 0 s per tick, got {clock_unit_s!r}")
        if not math.isfinite(clock_speed):
            raise ValueError(f"clock speed must be finite, got {clock_speed!r}")
        self.world = load_world(world) if isinstance(world, str) else world
        self.robot = robot
        if transport == "lockstep" and clock is None:
            from .lockstep import VirtualClock
            clock = VirtualClock()
        if transport == "lockstep" and not getattr(clock, "virtual", False):
            raise ValueError("the lockstep transport needs a VirtualClock")
        self.clock = clock or Clock(time_scale)
        self.sim = SimRobot(self.world, robot=robot, sonar=sonar_cfg, effects=effects, seed=seed)
        pose = self.world.start_poses[0] if start_pose is None else start_pose
        self.sim.reset(pose)
        self.transport = transport
        self.tcp_port = tcp_port
        self.failsafe_s = failsafe_s
        self.th = thresholds
        self.slack = audit_slack_s
        self.rng = np.random.default_rng(seed)
        self.clock_unit_s = float(clock_unit_s)
        self.clock_speed = float(clock_speed)
        self.clock_start = int(self.rng.integers(0, 2 ** 32)) if clock_start is None else int(clock_start)
        self._clock_shift_s = 0.0              # accumulated backwards jumps (clock_backwards faults)
        # +-this many raw units (0.68 mm each) of transducer jitter per reading: a real Polaroid's
        # readings are never exactly the same sweep after sweep; the nominal simulator's can be
        # (driving parallel to a wall), which a frozen-sonar guard cannot tell from a frozen base
        self.sonar_jitter_raw = int(sonar_jitter_raw)
        self._jitter_rng = np.random.default_rng([int(seed), 0x50AA])
        self._task = None
        self.scripted = list(faults)
        self.records: list[FaultRecord] = []
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._conn_ok = False
        self.url: str | None = None
        # protocol state
        self.framer = rflex.Framer()
        self.braked = True
        self.cmd = [0.0, 0.0]                  # speed m/s, turn rad/s
        self.last_motion_cmd_t = -math.inf
        self.first_motion_t: float | None = None
        self.periods = {"odometry": 0.0, "dio": 0.0, "sonar": 0.0}
        self.due = {"odometry": 0.0, "dio": 0.0}
        self.sweep_g = 0
        self.sonar_due = 0.0
        # wire record
        self.motion_rx: list[tuple[float, int, float]] = []
        self.stops: list[float] = []
        self.stop_idx: list[int] = []          # index in motion_rx of each stop pair's rotation frame
        self.brake_events: list[tuple[float, bool]] = []
        self.unsafe: list[tuple[float, str]] = []
        self.rejected = 0
        self.misparsed = 0
        self.unknown = 0
        self.failsafe_stops = 0
        self._pending_trans: float | None = None
        # ground truth of what was delivered intact, per stream
        self.last_sonar = np.full(24, -math.inf)
        self.last_odo = np.array([-math.inf, -math.inf])
        self.last_dio = -math.inf
        self.last_any = -math.inf
        self._held: list[tuple[bytes, tuple]] = []
        self._bad_frames: list[float] = []
        self._mirror = rflex.Framer()          # what the host's framer makes of the bytes written
        # physics bookkeeping
        self._odo_prev = self.sim.odometry
        self._odo_dist = 0.0
        self._odo_turn = float(self._odo_prev[2])
        self._sonar_now = self.sim.sonar()
        self._contact = self.sim.contact()
        self._next_step = 0.0
        self.ticks = 0                         # loop ticks done (a tick also updates the ground truth)

    # -- lifecycle ------------------------------------------------------------------
    def start(self) -> str:
        if self.transport == "lockstep":
            from . import lockstep
            self.url, self._line = lockstep.open_channel(self.clock)
            self._line.on_base_rx = self._receive
            self._conn_ok = True
            self._next_step = self.clock.now()
            self._task = self.clock.every(self.robot.control_period_s / GROUPS, self._tick, order=0)
            return self.url
        if self.transport == "pty":
            self._master, self._slave = os.openpty()
            tty.setraw(self._slave)
            os.set_blocking(self._master, False)
            self.url = os.ttyname(self._slave)
            self._conn_ok = True
        else:
            self._server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self._server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._server.bind(("127.0.0.1", self.tcp_port))
            self._server.listen(1)
            self._server.setblocking(False)
            self._sock = None
            self.url = f"socket://127.0.0.1:{self._server.getsockname()[1]}"
        self._running.set()
        now = self.clock.now()
        self._next_step = now
        self._thread = threading.Thread(target=self._loop, name="b21-emulator", daemon=True)
        self._thread.start()
        return self.url

    def stop(self) -> None:
        if self._task is not None:
            self.clock.cancel(self._task)
            self._task = None
        if self.transport == "lockstep" and self.url is not None:
            from . import lockstep
            lockstep.close_channel(self.url)
        self._running.clear()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._disconnect()
        for attr in ("_slave", "_server"):
            obj = getattr(self, attr, None)
            if obj is None:
                continue
            try:
                obj.close() if hasattr(obj, "close") else os.close(obj)
            except OSError:
                pass
            setattr(self, attr, None)

    def __enter__(self) -> "Emulator":
        if self.url is None:
            self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def _disconnect(self) -> None:
        with self._lock:
            self._conn_ok = False
            if self.transport == "lockstep":
                line = getattr(self, "_line", None)
                if line is not None:
                    line.closed = True         # the host's next read fails: a lost link
                return
            if self.transport == "pty":
                m = getattr(self, "_master", None)
                if m is not None:
                    try:
                        os.close(m)
                    except OSError:
                        pass
                    self._master = None
            else:
                s = getattr(self, "_sock", None)
                if s is not None:
                    try:
                        s.shutdown(socket.SHUT_RDWR)
                    except OSError:
                        pass
                    s.close()
                    self._sock = None
                    srv = getattr(self, "_server", None)
                    if srv is not None and self.records and self.records[-1].kind == "disconnect":
                        srv.close()           # a disconnect fault takes the port down for good
                        self._server = None

    # -- faults -----------------------------------------------------------------------
    def inject(self, fault: Fault) -> FaultRecord:
        """Start ``fault`` now (its ``at_s`` is ignored)."""
        with self._lock:
            t = self.clock.now()
            rec = FaultRecord(fault, t, t + fault.duration_s)
            if fault.kind == "freeze_sonar":
                rec.extra["raw"] = self._sonar_raw().copy()
                rec.extra["groups_sent"] = 0
            if fault.kind == "invisible":
                rec.extra["dist0"] = self._odo_dist
                rec.extra["hit"] = False
            self.records.append(rec)
            if fault.kind == "disconnect":
                rec.t_detectable = t
                self._disconnect()
            if fault.kind == "clock_backwards":
                self._clock_shift_s += float(fault.param("jump_s"))
                rec.extra["first_report"] = True
            return rec

    def clear_faults(self) -> None:
        with self._lock:
            t = self.clock.now()
            for r in self.records:
                if r.t_end > t:
                    r.t_end = t
            self._flush_held(t)

    def active(self, kind: str, t: float) -> list[FaultRecord]:
        return [r for r in self.records if r.kind == kind and r.active(t)]

    def teleport(self, pose) -> None:
        """Emulator only: put the robot at ``pose`` (odometry carries on without a jump)."""
        with self._lock:
            self.sim.reset(pose)
            self._odo_prev = self.sim.odometry
            self._sonar_now = self.sim.sonar()
            self._contact = self.sim.contact()

    # -- the loop ------------------------------------------------------------------------
    def _loop(self) -> None:
        period = self.robot.control_period_s
        sub = period / GROUPS
        t_next = self.clock.now()
        while self._running.is_set():
            # wait for the next tick, but take host bytes the moment they arrive, so the
            # wire record's receive times are not rounded up to the tick
            while True:
                left = (t_next - self.clock.now()) / self.clock.scale
                if left <= 0:
                    break
                fd = self._fd()
                if fd is None:
                    time.sleep(min(left, 0.005))
                    continue
                try:
                    r, _, _ = select.select([fd], [], [], left)
                except (OSError, ValueError):
                    time.sleep(min(left, 0.005))
                    continue
                if r:
                    with self._lock:
                        self._read(self.clock.now())
            t_next += sub
            with self._lock:
                now = self.clock.now()
                self._accept()
                self._read(now)
                self._tick(now)

    def _tick(self, now: float) -> None:
        """One emulator tick (a quarter of a control period): faults, physics, reports, ground truth."""
        with self._lock:
            self._script(now)
            while now >= self._next_step - 1e-9:
                self._physics(self._next_step)
                self._next_step += self.robot.control_period_s
            self._reports(now)
            self._ground_truth(now)
            self.ticks += 1

    def _receive(self, data: bytes, now: float) -> None:
        """Lockstep: a host write arrives at the same instant."""
        with self._lock:
            self._rx_bytes(data, now)

    def _fd(self):
        if not self._conn_ok:
            return None
        if self.transport == "pty":
            return self._master
        return self._sock.fileno() if self._sock is not None else None

    def _accept(self) -> None:
        if self.transport != "tcp" or self._server is None:
            return
        try:
            conn, _ = self._server.accept()
        except (BlockingIOError, OSError):
            return
        if self._sock is not None:            # exclusive: one host at a time
            conn.close()
            return
        conn.setblocking(False)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock = conn
        self._conn_ok = True

    def _read(self, now: float) -> None:
        if not self._conn_ok:
            return
        try:
            if self.transport == "pty":
                r, _, _ = select.select([self._master], [], [], 0)
                data = os.read(self._master, 4096) if r else b""
            else:
                data = self._sock.recv(4096)
                if data == b"":                # host closed
                    self._sock.close()
                    self._sock = None
                    self._conn_ok = False
                    return
        except (BlockingIOError, InterruptedError):
            return
        except OSError:                        # nobody has the pty open (EIO): nothing to read
            return
        if not data:
            return
        self._rx_bytes(data, now)

    def _rx_bytes(self, data: bytes, now: float) -> None:
        for pkt in self.framer.feed(data):
            # the firmware misparses 0x1B inside a host frame (research 1.2); whether it would
            # accept "1B 00" is unverified, so a strict base takes neither
            if rflex.has_escape(pkt.port, pkt.opcode, pkt.data, pkt.pkt_id):
                self.misparsed += 1
                continue
            self._handle(pkt, now)

    def _handle(self, pkt: rflex.Packet, now: float) -> None:
        try:
            cmd = rflex.parse(pkt)
        except rflex.ReportError:
            self.rejected += 1
            return
        key = (pkt.port, pkt.opcode)
        if isinstance(cmd, rflex.AxisCommand):
            v = cmd.velocity_raw / (rflex.TRANS_UNITS_PER_M if cmd.axis == 0 else rflex.ROT_UNITS_PER_RAD)
            if abs(v) > (MAX_SPEED_MPS if cmd.axis == 0 else MAX_TURN_RPS):
                self.rejected += 1
                return
            self.motion_rx.append((now, cmd.axis, v))
            if v != 0.0:
                self._audit_motion(now, cmd.axis, v)
                if self.first_motion_t is None:
                    self.first_motion_t = now
            if cmd.axis == 0:
                self._pending_trans = v
            elif self._pending_trans == 0.0 and v == 0.0:
                self.stops.append(now)
                self.stop_idx.append(len(self.motion_rx) - 1)
                for r in self.records:
                    if r.t_stop is None and now >= r.t_start:
                        r.t_stop = now
            if cmd.axis == 1:
                self._pending_trans = None
            if not self.braked:
                self.cmd[cmd.axis] = v
            self.last_motion_cmd_t = now
        elif key == (rflex.MOT_PORT, rflex.MOT_BRAKE_SET):
            self.braked = True
            self.cmd = [0.0, 0.0]
            self.brake_events.append((now, True))
        elif key == (rflex.MOT_PORT, rflex.MOT_BRAKE_RELEASE):
            self.braked = False
            self.brake_events.append((now, False))
        elif key == (rflex.MOT_PORT, rflex.MOT_SET_DEFAULTS):
            self.cmd = [0.0, 0.0]
        elif key == (rflex.MOT_PORT, rflex.MOT_SYSTEM_REPORT_REQ) and len(pkt.data) == 8:
            period_us = int.from_bytes(pkt.data[:4], "big")
            self.periods["odometry"] = period_us / 1e6
            self.due["odometry"] = now
        elif key == (rflex.DIO_PORT, rflex.DIO_REPORTS_REQ) and len(pkt.data) == 4:
            self.periods["dio"] = int.from_bytes(pkt.data, "big") / 1e6
            self.due["dio"] = now
        elif key == (rflex.SONAR_PORT, rflex.SONAR_RUN) and len(pkt.data) == 13:
            on = pkt.data[12] == 2
            self.periods["sonar"] = self.robot.control_period_s if on else 0.0
            self.sonar_due = now
        elif key == (rflex.SYS_PORT, rflex.SYS_STATUS) and not pkt.data:
            self._send(rflex.sys_status_report(self._ts(now), 2400, self.braked), ())
        else:
            self.unknown += 1

    def _audit_motion(self, now: float, axis: int, v: float) -> None:
        if self.braked:
            self.unsafe.append((now, f"motion (axis {axis}, {v:+.3f}) received while braked"))
        st = self.stale_since(now)
        if st is not None and now - st[0] > self.slack:
            self.unsafe.append((now, f"motion (axis {axis}, {v:+.3f}) while {st[1]} stale since {st[0]:.3f}"))
        for r in self.records:
            if r.kind == "freeze_sonar" and r.active(now) and r.t_detectable is not None \
                    and now - r.t_detectable > self.slack:
                self.unsafe.append((now, "motion while the sonar was frozen (detectable)"))

    def motion_after_stop(self, t: float) -> list[tuple[float, int, float]]:
        """Nonzero motion received after the first stop pair received at or after ``t`` (in arrival order)."""
        for k, i in enumerate(self.stop_idx):
            if self.motion_rx[i][0] >= t:
                return [m for m in self.motion_rx[i + 1:] if m[2] != 0.0]
        return []

    def stale_since(self, t: float) -> tuple[float, str] | None:
        """Ground truth: the earliest moment some delivered stream became stale, if it is stale at t."""
        th = self.th
        cands = [(self.last_any + th.link_silence_s, "link"),
                 (float(np.min(self.last_sonar)) + th.sonar_stale_s, "sonar"),
                 (float(np.min(self.last_odo)) + th.odometry_stale_s, "odometry"),
                 (self.last_dio + th.bumper_stale_s, "dio")]
        c = min(cands)
        return c if c[0] < t else None

    # -- physics -------------------------------------------------------------------------
    def _physics(self, t: float) -> None:
        if self.cmd != [0.0, 0.0] and t - self.last_motion_cmd_t > self.failsafe_s:
            self.cmd = [0.0, 0.0]              # rFLEX firmware failsafe (research 4.1)
            self.failsafe_stops += 1
        speed, turn = self.cmd
        blocked = False
        for r in self.active("invisible", t):
            if not r.extra["hit"] and self._odo_dist - r.extra["dist0"] >= r.fault.param("distance_m"):
                r.extra["hit"] = True
            blocked = blocked or r.extra["hit"]
        if blocked:
            speed = 0.0                        # the robot leans on the invisible obstacle
        self.sim.step(turn, speed, self.robot.control_period_s)
        odo = self.sim.odometry
        d = odo[:2] - self._odo_prev[:2]
        self._odo_dist += float(np.hypot(*d)) * (1.0 if speed >= 0 else -1.0)
        self._odo_turn += _wrap(float(odo[2] - self._odo_prev[2]))
        self._odo_prev = odo
        self._sonar_now = self.sim.sonar()
        self._contact = self.sim.contact() or blocked

    def _sonar_raw(self) -> np.ndarray:
        r = self._sonar_now - self.robot.sonar_offset_m
        raw = np.round(np.clip(r, 0.0, None) * rflex.SONAR_UNITS_PER_M).astype(np.int64)
        if self.sonar_jitter_raw > 0:
            j = self.sonar_jitter_raw
            raw = np.maximum(raw + self._jitter_rng.integers(-j, j + 1, raw.shape), 0)
        raw[self._sonar_now >= self.robot.sonar_limit_m - 1e-9] = rflex.SONAR_NO_ECHO_RAW
        return raw

    def _ts(self, t: float) -> int:
        """The firmware's timestamp at robot time ``t``: ticks of ``clock_unit_s`` from ``clock_start``."""
        frozen = self.active("clock_freeze", t)
        if frozen:
            t = frozen[0].t_start
        base_s = t * self.clock_speed - self._clock_shift_s
        return (self.clock_start + int(math.floor(base_s / self.clock_unit_s))) & 0xFFFFFFFF

    # -- reports -------------------------------------------------------------------------
    def _reports(self, now: float) -> None:
        stalled = {r.fault.param("stream") for r in self.active("stall", now)}
        if "all" in stalled:
            stalled = {"sonar", "odometry", "dio"}
        if self.periods["odometry"] > 0 and now >= self.due["odometry"]:
            self.due["odometry"] += self.periods["odometry"]
            self.due["odometry"] = max(self.due["odometry"], now)
            if "odometry" not in stalled:
                ts = self._ts(now)
                dist = int(round(self._odo_dist * rflex.TRANS_UNITS_PER_M))
                bear = int(round(self._odo_turn * rflex.ROT_UNITS_PER_RAD))
                self._send(rflex.mot_report(0, dist, rflex.m_to_raw(self.cmd[0]), ts), (("odo", 0),))
                self._send(rflex.mot_report(1, bear, rflex.rad_to_raw(self.cmd[1]), ts), (("odo", 1),))
        if self.periods["dio"] > 0 and now >= self.due["dio"]:
            self.due["dio"] = max(self.due["dio"] + self.periods["dio"], now)
            if "dio" not in stalled:
                pressed = set()
                if self._contact:
                    pressed.add(rflex.BUMPER_ADDR_MIN)
                for r in self.active("bump", now):
                    pressed.add(int(r.fault.param("address")))
                ts = self._ts(now)
                for a in BUMPER_ADDRESSES:
                    tags = (("dio",),) + ((("press",),) if a in pressed else ())
                    self._send(rflex.dio_report(a, 0x1 if a in pressed else 0, ts), tags)
        if self.periods["sonar"] > 0 and now >= self.sonar_due:
            self.sonar_due = max(self.sonar_due + self.periods["sonar"] / GROUPS, now)
            if "sonar" not in stalled:
                self._sonar_group(now)

    def _sonar_group(self, now: float) -> None:
        g = self.sweep_g
        self.sweep_g = (g + 1) % GROUPS
        raw = self._sonar_raw()
        frozen = self.active("freeze_sonar", now)
        if frozen:
            raw = frozen[0].extra["raw"]
        dead = {int(r.fault.param("sonar")) - 1 for r in self.active("dead_sonar", now)}
        near = {}
        for r in self.active("near_obstacle", now):
            i = int(r.fault.param("sonar")) - 1
            near[i] = int(round(max(0.0, float(r.fault.param("range_m")) - self.robot.sonar_offset_m)
                                * rflex.SONAR_UNITS_PER_M))
        readings, tags = [], []
        for bank in range(6):
            i = bank * GROUPS + g
            if i in dead:
                continue
            value = near.get(i, int(raw[i]))
            readings.append((bank * 16 + g, min(value, 0xFFFF)))
            tags.append(("sonar", i))
            if i in near:
                tags.append(("near", i))
        if frozen:
            tags.append(("frozen",))
        self._send(rflex.sonar_report(readings, self._ts(now)), tuple(tags))

    # -- output with faults ------------------------------------------------------------------
    def _send(self, frame: bytes, tags: tuple) -> None:
        now = self.clock.now()
        if not self._conn_ok:
            return
        if self.active("delay", now):
            self._held.append((frame, tags))
            return
        self._flush_held(now)
        self._emit(frame, tags, now)

    def _flush_held(self, now: float) -> None:
        held, self._held = self._held, []
        for frame, tags in held:
            self._emit(frame, tags, now)

    def _emit(self, frame: bytes, tags: tuple, now: float) -> None:
        data = bytearray(frame)
        damaged = False
        for r in self.active("drop", now):
            keep = self.rng.random(len(data)) >= float(r.fault.param("p"))
            if not keep.all():
                data = bytearray(b for b, k in zip(data, keep) if k)
                damaged = True
        for r in self.active("corrupt", now):
            hit = self.rng.random(len(data)) < float(r.fault.param("p"))
            if hit.any():
                for j in np.flatnonzero(hit):
                    data[j] ^= int(self.rng.integers(1, 256))
                damaged = True
        if data and not self._write(bytes(data)):
            return
        before = self._mirror.errors
        self._mirror.feed(bytes(data))
        self._bad_frames.extend([now] * (self._mirror.errors - before))
        if damaged:
            return
        self.last_any = now
        # a report stamped by a frozen clock tells the host no more than one made at the freeze
        frozen = self.active("clock_freeze", now)
        made = frozen[0].t_start if frozen else now
        for r in self.records:
            if r.kind == "clock_backwards" and r.t_detectable is None and r.t_start <= now:
                r.t_detectable = now           # the first report stamped behind the previous ones
        for tag in tags:
            if tag[0] == "sonar":
                self.last_sonar[tag[1]] = made
            elif tag[0] == "odo":
                self.last_odo[tag[1]] = made
            elif tag[0] == "dio":
                self.last_dio = made
        self._detectable_events(tags, now)

    def _write(self, data: bytes) -> bool:
        if self.transport == "lockstep":
            if self._line.closed:
                return False
            self._line.to_host += data         # the host's reader drains it after this tick
            return True
        try:
            if self.transport == "pty":
                if self._master is None:
                    return False
                os.write(self._master, data)
            else:
                if self._sock is None:
                    return False
                self._sock.sendall(data)
            return True
        except (BlockingIOError, InterruptedError):
            return False               # the host is not reading: the frame is lost, like on a wire
        except OSError:
            return False

    def _detectable_events(self, tags: tuple, now: float) -> None:
        names = {t[0] for t in tags}
        for r in self.records:
            if r.t_detectable is not None or not r.active(now):
                continue
            if r.kind in ("bump", "invisible") and "press" in names:
                r.t_detectable = now
            elif r.kind == "near_obstacle" and "near" in names:
                r.t_detectable = now
            elif r.kind == "freeze_sonar" and "frozen" in names:
                r.extra["groups_sent"] += 1
                if r.extra["groups_sent"] == GROUPS:
                    r.t_detectable = now + self.th.frozen_sonar_s

    def _ground_truth(self, now: float) -> None:
        """Faults that make data stale become detectable when some stream goes stale."""
        st = None
        for r in self.records:
            if r.t_detectable is not None or r.kind not in ("drop", "corrupt", "delay", "stall", "dead_sonar",
                                                            "clock_freeze"):
                continue
            if now < r.t_start:
                continue
            if st is None:
                st = self.stale_since(now) or (math.inf, "")
            if st[0] <= now and st[0] >= r.t_start - max(self.th.sonar_stale_s, self.th.odometry_stale_s):
                r.t_detectable = max(st[0], r.t_start)
            burst = [x for x in self._bad_frames if x >= r.t_start]
            for k in range(self.th.bad_packet_burst - 1, len(burst)):
                if burst[k] - burst[k - self.th.bad_packet_burst + 1] <= self.th.bad_packet_window_s:
                    cand = burst[k]
                    if r.t_detectable is None or cand < r.t_detectable:
                        r.t_detectable = cand
                    break

    def _script(self, now: float) -> None:
        if not self.scripted or self.first_motion_t is None:
            return
        for f in list(self.scripted):
            if now >= self.first_motion_t + f.at_s:
                self.scripted.remove(f)
                self.inject(f)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi
