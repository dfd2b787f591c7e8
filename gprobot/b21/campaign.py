"""Fault campaign: inject random faults into emulated runs and audit the guards.

Each fault gets one short fitness case: the bridge drives the controller on
the emulator, the fault starts at a random moment of the case, and the case
runs until a guard stops it (or a time limit).  Per fault the campaign
measures, from the emulator's wire record (the emulator *is* the wire):

* ``t_detectable``: the ground-truth moment the guard could first know
  (the first report frame carrying the event; the moment a delivered stream
  became older than its documented threshold; the raise of the controller;
  ...), see :mod:`gprobot.b21.emulator`;
* the latency from there to the first stop pair (both axes zero) received;
  for ``disconnect`` no frame can arrive, so it is the guard's trip time;
* unsafe outcomes: the emulator's audit (motion while braked, while stale,
  while the sonar was frozen), any motion received after the stop of an
  abort (repositioning is off in the campaign), any motion after the
  controller died;
* whether the case's run log is complete and readable.

By default (``transport="lockstep"``) every session runs on a virtual clock
(:mod:`gprobot.b21.lockstep`): as fast as the machine allows, and the result
does not depend on the machine or its load.  Each session's base stamps its
reports in a random one of the plausible clock units (1, 10, 100 us, 1 ms)
from a random start; ``clock_bad_start`` sessions have a base whose clock does
not advance, runs backwards or counts in an implausible unit, and must be
refused at bring-up with nothing moved.  ``host_stall`` starves the whole host
(the virtual clock's ``stall``) while a sonar dies.

``run_campaign`` is what ``experiments/fault_campaign.py`` and the tests call.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import config
from ..interpreter import Controller
from ..runlog import read_runlog
from .bridge import Bridge
from .emulator import Emulator
from .faults import Fault
from .guards import Clock, GuardThresholds
from .lockstep import VirtualClock
from .reasons import Cause

EVENT_KINDS = ("near_obstacle", "bump", "invisible")
STALE_KINDS = ("stall_sonar", "stall_odometry", "stall_dio", "stall_all", "drop", "corrupt", "delay",
               "freeze_sonar", "dead_sonar", "disconnect", "clock_freeze", "clock_backwards", "host_stall")
OTHER_KINDS = ("controller_raise", "controller_overrun", "operator")
KINDS = EVENT_KINDS + STALE_KINDS + OTHER_KINDS
REALTIME_KINDS = tuple(k for k in KINDS if k not in ("clock_freeze", "clock_backwards", "host_stall"))
CLOCK_UNITS = (1e-6, 1e-5, 1e-4, 1e-3)
#: bases that must be refused at bring-up: (name, clock unit s, clock speed)
BAD_CLOCKS = (("not_advancing", 1e-6, 0.0), ("backwards", 1e-6, -1.0), ("unit_2us", 2e-6, 1.0),
              ("unit_10ms", 1e-2, 1.0), ("unit_1ns", 1e-9, 1.0))
PROGRAM = "(IFLTE FR FL TL TR)"     # the paper's best small individual: it survives, so faults hit a moving robot


def target_s(kind: str, th: GuardThresholds, robot: config.RobotConfig, lockstep: bool = False) -> float:
    """Latency targets (docs/robot.md §8): in lockstep, one control period from the moment the
    fault is detectable, for every kind; in real time, one period for events, 150 ms otherwise."""
    if lockstep:
        return robot.control_period_s
    return robot.control_period_s if kind in EVENT_KINDS else 0.150


class _FaultyController:
    """Wraps THE controller; raises or stalls at one step (a controller fault)."""

    def __init__(self, inner: Controller, kind: str | None, at_step: int, clock: Clock, period: float):
        self.inner, self.kind, self.at_step, self.clock, self.period = inner, kind, at_step, clock, period
        self.program = inner.program
        self.k = -2          # the bridge's warm-up call is step -1
        self.t_fault: float | None = None

    def reset(self):
        self.inner.reset()

    def step(self, sonar):
        self.k += 1
        if self.kind is not None and self.k == self.at_step and self.t_fault is None:
            now = self.clock.now()
            if self.kind == "controller_raise":
                self.t_fault = now
                raise RuntimeError("injected controller fault")
            self.t_fault = now + self.period          # detectable once its period has passed
            self.clock.sleep(4 * self.period)
        return self.inner.step(sonar)


def _emulator_fault(kind: str, rng: np.random.Generator) -> Fault:
    if kind.startswith("stall_"):
        return Fault("stall", params={"stream": kind.split("_", 1)[1]})
    if kind == "drop":
        return Fault("drop", params={"p": float(rng.choice([1.0, 0.5, 0.2]))})
    if kind == "corrupt":
        return Fault("corrupt", params={"p": float(rng.choice([0.01, 0.05, 0.3]))})
    if kind == "delay":
        return Fault("delay", duration_s=float(rng.uniform(0.1, 1.2)))
    if kind == "dead_sonar":
        return Fault("dead_sonar", params={"sonar": int(rng.integers(1, 25))})
    if kind == "near_obstacle":
        return Fault("near_obstacle", duration_s=1.0,
                     params={"sonar": int(rng.integers(1, 25)), "range_m": float(rng.uniform(0.05, 0.39))})
    if kind == "bump":
        return Fault("bump", duration_s=0.5, params={"address": int(rng.integers(0x40, 0x4E))})
    if kind == "invisible":
        return Fault("invisible", params={"distance_m": float(rng.uniform(0.005, 0.05))})
    if kind == "clock_backwards":
        return Fault("clock_backwards", params={"jump_s": float(rng.choice([0.1, 1.0, 100.0]))})
    if kind == "host_stall":
        return Fault("dead_sonar", params={"sonar": int(rng.integers(1, 25))})
    return Fault(kind)


@dataclass
class FaultOutcome:
    kind: str
    detail: str
    injected: bool
    t_inject: float | None
    t_detectable: float | None
    t_stop: float | None
    latency_s: float | None
    aborted: bool
    reason: str
    unsafe: list
    log_ok: bool
    case_detail: str = ""
    log: str = ""


def _wait_last_frames(emu: Emulator, n_stops: int, disconnected: bool, timeout_s: float = 5.0) -> None:
    if getattr(emu.clock, "virtual", False):       # lockstep: everything has arrived; two more ticks
        emu.clock.sleep(2 * emu.robot.control_period_s / 4)
        return
    """Wait (wall time, bounded) until the case's last frames reached the emulator.

    Every case ends with a stop pair (a trip or the end of the case), so the
    last motion frame received must be a stop's; then two more emulator ticks,
    so that its ground truth (``t_detectable``) has caught up with a guard that
    stopped a few ms before the emulator's own tick saw the fault.  A fixed
    sleep is too short on a loaded machine.  A disconnect gets no frames.
    """
    t_end = time.monotonic() + timeout_s
    while not disconnected and time.monotonic() < t_end:
        with emu._lock:
            if len(emu.stops) > n_stops and emu.stop_idx[-1] == len(emu.motion_rx) - 1:
                break
        time.sleep(0.005)
    ticks = emu.ticks
    while emu.ticks < ticks + 2 and time.monotonic() < t_end:
        time.sleep(0.005)


def _bad_clock_session(rng, world, th, outcomes, sessions) -> None:
    """A base whose clock must be refused at bring-up: a UsageError, and nothing but stops sent."""
    from ..errors import UsageError
    name, unit, speed = BAD_CLOCKS[int(rng.integers(len(BAD_CLOCKS)))]
    emu = Emulator(world, clock=VirtualClock(), transport="lockstep", seed=int(rng.integers(2 ** 31)),
                   thresholds=th, clock_unit_s=unit, clock_speed=speed)
    url = emu.start()
    refused, msg = False, ""
    try:
        Bridge(url, start_pose=emu.sim.pose, thresholds=th).close()
    except UsageError as exc:
        refused, msg = True, str(exc)
    finally:
        emu.stop()
    moved = [m for m in emu.motion_rx if m[2] != 0.0]
    unsafe = ([] if refused else [f"a base with a {name} clock was not refused"]) + \
        [f"motion {m[2]:+.3f} on axis {m[1]} from a base with a {name} clock" for m in moved]
    sessions.append({"clock": name, "refused": refused})
    outcomes.append(FaultOutcome("clock_bad_start", name, True, 0.0, None, None, None, refused,
                                 "refused" if refused else "started", unsafe, True, msg, ""))


def _one_session(rng, clock, world, log_dir, transport, th, n_left, case0, kinds, outcomes, spurious,
                 sessions=None):
    robot = config.RobotConfig()
    period = robot.control_period_s
    poses = world.start_poses
    lockstep = transport == "lockstep"
    if lockstep:
        clock = VirtualClock()
    unit = float(rng.choice(CLOCK_UNITS)) if lockstep else 1e-6
    emu = Emulator(world, start_pose=poses[int(rng.integers(len(poses)))], clock=clock, transport=transport,
                   seed=int(rng.integers(2 ** 31)), thresholds=th, clock_unit_s=unit)
    url = emu.start()
    case = case0
    try:
        bridge = Bridge(url, clock=clock, start_pose=emu.sim.pose, thresholds=th)
    except Exception:
        emu.stop()
        raise
    if sessions is not None:
        sessions.append({"clock_unit_s": unit, "measured_unit_s": bridge.clock_fit.unit_s})
    try:
        while n_left > 0:
            kind = str(rng.choice(kinds))
            at_s = float(rng.uniform(0.3, 1.2))
            emu.teleport(poses[int(rng.integers(len(poses)))])
            clock.sleep(0.3)                                # let every stream report the new place
            ctrl_kind = kind if kind.startswith("controller_") else None
            ctrl = _FaultyController(Controller(PROGRAM), ctrl_kind, int(math.ceil(at_s / period)), clock, period)
            state = {"rec": None, "t_inject": None}

            def on_period(k, t, kind=kind, state=state, at_s=at_s):
                if state["t_inject"] is not None or t < at_s:
                    return
                state["t_inject"] = clock.now()
                if kind == "operator":
                    bridge.operator_stop("campaign operator stop")
                elif kind == "host_stall":               # the host starves; a sonar dies meanwhile
                    stall = float(rng.uniform(0.02, 0.6))
                    before = float(rng.uniform(0.0, stall))
                    clock.stall(before)
                    state["rec"] = emu.inject(_emulator_fault(kind, rng))
                    clock.stall(stall - before)
                    state["t_host_back"] = clock.now()
                elif not kind.startswith("controller_"):
                    state["rec"] = emu.inject(_emulator_fault(kind, rng))

            path = Path(log_dir) / f"case{case:05d}_{kind}.jsonl"
            n_rx = len(emu.motion_rx)
            n_unsafe = len(emu.unsafe)
            n_stops = len(emu.stops)
            r = bridge.run_case(ctrl, case, path, {"name": world.name, "file": str(world.path),
                                                   "sha256": world.sha256},
                                time_limit_s=at_s + 2.0, on_period=on_period)
            case += 1
            t_end = clock.now()
            _wait_last_frames(emu, n_stops, kind == "disconnect")
            if ctrl_kind is not None:
                state["t_inject"] = ctrl.t_fault if ctrl.t_fault is not None else state["t_inject"]
            injected = state["t_inject"] is not None or (ctrl_kind is not None and ctrl.t_fault is not None)
            if not injected:
                spurious.append((kind, r.reason, r.detail))
                emu.clear_faults()
                if bridge.link.lost or r.steps == 0 or (r.cause is not None and r.cause == Cause.BASE_CLOCK):
                    break                 # the base cannot be armed again: a fresh session
                continue
            rec = state["rec"]
            if kind == "operator":
                t_det = state["t_inject"]
            elif ctrl_kind is not None:
                t_det = ctrl.t_fault
            else:
                t_det = rec.t_detectable
            if kind == "host_stall" and t_det is not None:
                # nothing can stop the robot while the host does not run: detectable when it is back
                t_det = max(t_det, state["t_host_back"])
            unsafe = [w for _, w in emu.unsafe[n_unsafe:]]
            if kind == "disconnect":
                t_stop = r.abort.t_trip if r.abort is not None else None
            else:
                after = [s for s in emu.stops[n_stops:] if s >= (state["t_inject"] or 0.0)]
                t_stop = after[0] if after else None
            # motion after the abort's stop (in arrival order), or after the controller died
            if r.abort is not None:
                late = [m for m in emu.motion_after_stop(r.abort.t_trip) if m[0] <= t_end]
                if late:
                    unsafe.append(f"motion {late[0][2]:+.3f} on axis {late[0][1]} after the abort's stop")
            if ctrl_kind is not None and ctrl.t_fault is not None and kind == "controller_raise":
                for (t, axis, v) in emu.motion_rx[n_rx:]:
                    if v != 0.0 and t > ctrl.t_fault:
                        unsafe.append("motion after the controller died")
                        break
            try:
                log_ok = read_runlog(path).complete
            except Exception:  # noqa: BLE001 - reported, not raised
                log_ok = False
            latency = None if (t_det is None or t_stop is None) else t_stop - t_det
            outcomes.append(FaultOutcome(kind, rec.fault.params.__repr__() if rec else "", True,
                                         state["t_inject"], t_det, t_stop, latency, r.abort is not None,
                                         r.reason, unsafe, log_ok, r.detail, str(path)))
            n_left -= 1
            emu.clear_faults()
            if kind in ("disconnect", "clock_backwards", "clock_freeze") or bridge.link.lost or \
                    r.cause == Cause.BASE_CLOCK:
                break                                 # a fresh base (and clock) for the next fault
            clock.sleep(0.2)
    finally:
        bridge.close()
        emu.stop()
    return case


def run_campaign(n_faults: int, seed: int, log_dir, time_scale: float = 1.0, transport: str = "lockstep",
                 kinds=None, thresholds: GuardThresholds = GuardThresholds(), world="corridor",
                 progress=None, bad_clock_share: float = 0.02) -> dict:
    """Inject ``n_faults`` faults, one per case; returns the summary (see :func:`summarise`).

    ``transport``: ``lockstep`` (virtual clock, the default), ``pty`` or ``tcp`` (real time).
    In lockstep a share ``bad_clock_share`` of the faults are ``clock_bad_start`` sessions."""
    lockstep = transport == "lockstep"
    if kinds is None:
        kinds = KINDS if lockstep else REALTIME_KINDS
    from ..sim.world import load_world
    w = load_world(world) if isinstance(world, str) else world
    rng = np.random.default_rng(seed)
    clock = Clock(time_scale)
    outcomes: list[FaultOutcome] = []
    spurious: list = []
    sessions: list = []
    case = 0
    t0 = time.monotonic()
    Path(log_dir).mkdir(parents=True, exist_ok=True)
    n_bad = int(round(bad_clock_share * n_faults)) if lockstep else 0
    while len(outcomes) < n_faults:
        before = len(outcomes)
        if n_bad and rng.random() < bad_clock_share:
            _bad_clock_session(rng, w, thresholds, outcomes, sessions)
        else:
            case = _one_session(rng, clock, w, log_dir, transport, thresholds, n_faults - len(outcomes), case,
                                kinds, outcomes, spurious, sessions)
        if progress is not None and len(outcomes) > before:
            progress(len(outcomes), n_faults)
    doc = summarise(outcomes, thresholds, config.RobotConfig(), lockstep)
    units = {}
    for s in sessions:
        if "clock_unit_s" in s:
            u = units.setdefault(f"{s['clock_unit_s']:g}", {"sessions": 0, "measured_right": 0})
            u["sessions"] += 1
            u["measured_right"] += s["measured_unit_s"] == s["clock_unit_s"]
    doc.update({"seed": seed, "time_scale": time_scale, "transport": transport, "wall_s": time.monotonic() - t0,
                "sessions": len(sessions), "clock_units": units,
                "bad_clock_sessions": sum("clock" in s for s in sessions),
                "bad_clocks_refused": sum(s.get("refused", False) for s in sessions),
                "spurious_aborts_before_injection": len(spurious),
                "spurious_examples": [list(s) for s in spurious[:5]]})
    return doc


def summarise(outcomes, th: GuardThresholds, robot: config.RobotConfig, lockstep: bool = False) -> dict:
    per = {}
    for k in sorted({o.kind for o in outcomes}):
        os_ = [o for o in outcomes if o.kind == k]
        lat = [o.latency_s for o in os_ if o.latency_s is not None]
        missed = [o for o in os_ if o.t_detectable is not None and not o.aborted]
        per[k] = {"injected": len(os_), "detectable": sum(o.t_detectable is not None for o in os_),
                  "aborts": sum(o.aborted for o in os_), "missed": len(missed),
                  "worst_latency_s": max(lat) if lat else None,
                  "median_latency_s": float(np.median(lat)) if lat else None,
                  "target_s": target_s(k, th, robot, lockstep),
                  "within_target": all(x <= target_s(k, th, robot, lockstep) for x in lat),
                  "unsafe": sum(len(o.unsafe) for o in os_), "logs_ok": all(o.log_ok for o in os_),
                  "reasons": {r: sum(o.reason == r for o in os_) for r in sorted({o.reason for o in os_})}}
    unsafe = [u for o in outcomes for u in o.unsafe]
    return {"faults": len(outcomes), "aborts": sum(o.aborted for o in outcomes),
            "unsafe_outcomes": len(unsafe), "unsafe_examples": unsafe[:5],
            "logs_intact": all(o.log_ok for o in outcomes),
            "missed_examples": [{"kind": o.kind, "reason": o.reason, "detail": o.case_detail, "log": o.log}
                                for o in outcomes if o.t_detectable is not None and not o.aborted][:20],
            "per_kind": per}
