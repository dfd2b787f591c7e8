"""The bridge and the guards against the emulator: in lockstep on one virtual clock that the tests
step (deterministic: no wall-clock assertion, no retry, no sleep), and over a real pty and a TCP
socket for the few tests marked ``realtime`` (left out of the default run)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from gprobot import cli, config
from gprobot.b21 import rflex as r
from gprobot.b21.bridge import Bridge
from gprobot.b21.campaign import run_campaign
from gprobot.b21.emulator import Emulator
from gprobot.b21.faults import Fault
from gprobot.b21.reasons import Cause
from gprobot.errors import UsageError
from gprobot.interpreter import Controller
from gprobot.runlog import read_runlog

PROG = "(IFLTE FR FL TL TR)"
ROOT = Path(__file__).resolve().parents[1]
ROBOT = config.RobotConfig()


@pytest.fixture
def session(request):
    transport = getattr(request, "param", "lockstep")
    emu = Emulator("corridor", transport=transport)
    url = emu.start()
    br = Bridge(url, start_pose=emu.sim.pose)
    yield emu, br
    br.close()
    emu.stop()


DEADLINE_S = 20.0        # real-time tests only: conditions are waited for, never assumed after a sleep
VIRTUAL_DEADLINE_S = 2.0  # lockstep: robot seconds the virtual clock may advance for a condition


def wait_until(cond, timeout=DEADLINE_S, what="condition", clock=None):
    """Lockstep: advance the virtual clock in 10 ms steps until ``cond`` (bounded in robot time);
    real time: poll the wall clock."""
    if clock is not None and getattr(clock, "virtual", False):
        t_end = clock.now() + VIRTUAL_DEADLINE_S
        while not cond():
            assert clock.now() < t_end, f"{what} not met within {VIRTUAL_DEADLINE_S} robot s"
            clock.sleep(0.01)
        return
    t_end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < t_end, f"{what} not met within {timeout} s"
        time.sleep(0.01)


def stopped_and_braked(emu, after=-np.inf):
    """The emulator has received a stop pair at or after ``after``, nothing moving since, and the brake."""
    return (bool(emu.stops) and emu.stops[-1] >= after and emu.braked and emu.cmd == [0.0, 0.0]
            and not [m for m in emu.motion_rx[emu.stop_idx[-1] + 1:] if m[2] != 0.0])


def wait_stopped(emu, after=-np.inf):
    wait_until(lambda: stopped_and_braked(emu, after), what="stop + brake on the wire", clock=emu.clock)


def motion_after(emu, t):
    """Nonzero motion frames that arrived after the first stop pair at or after t (arrival order)."""
    return emu.motion_after_stop(t)


@pytest.mark.parametrize("session", ["lockstep", pytest.param("pty", marks=pytest.mark.realtime),
                                     pytest.param("tcp", marks=pytest.mark.realtime)], indirect=True)
def test_a_case_runs_the_interpreter_and_logs_it(session, tmp_path):
    emu, br = session
    res = br.run_case(Controller(PROG), 0, tmp_path / "c0.jsonl", time_limit_s=1.0)
    assert res.reason == "time_limit" and res.survival_s == 1.0 and res.cause is None
    log = read_runlog(tmp_path / "c0.jsonl")
    assert log.complete and log.source == "b21-rflex" and log.controller == PROG
    assert log.header["base_clock"]["unit_s"] == 1e-6     # measured at bring-up, recorded
    if emu.transport == "lockstep":                       # nothing is late: every period runs
        assert log.n == res.steps == 10
    # one step per period that ran; a late period is skipped (a loaded machine), never caught up
    # in a burst, and 3 skipped in a row would have tripped the command timeout
    assert 4 <= log.n <= 10 and log.n <= res.steps <= 10
    slot = np.floor(log.t / ROBOT.control_period_s + 1e-9)
    assert (np.diff(slot) > 0).all() and log.t[-1] < 1.0     # at most one step per period
    assert (log.cmd_speed == 0.1).all()
    wait_stopped(emu)                         # the case ends with stop + brake; all frames have arrived
    # THE interpreter: replaying the logged sonar through a fresh Controller gives the logged commands
    c = Controller(PROG)
    np.testing.assert_array_equal([c.step(s) for s in log.sonar], log.cmd_turn)
    # the commands on the wire are the logged ones, translation at 0.1 m/s
    rx = emu.motion_rx
    rot = [rx[i + 1][2] for i in range(len(rx) - 1)
           if rx[i][1] == 0 and rx[i + 1][1] == 1 and rx[i][2] > 0]
    np.testing.assert_allclose(rot, log.cmd_turn, atol=1.0 / r.ROT_UNITS_PER_RAD)
    assert all(v == pytest.approx(0.1, abs=1e-5) for _, a, v in emu.motion_rx if a == 0 and v)
    # standing still now: once the reports made after the stop have arrived, the bridge's odometry
    # equals the base's (up to the raw units)
    wait_until(lambda: np.allclose(br.guard.sensors.pose[:2], emu.sim.odometry[:2], rtol=0, atol=1e-3),
               what="the bridge's odometry reaching the base's", clock=emu.clock)
    # and the last logged pose is less than a few periods of motion before it
    assert np.hypot(*(log.odometry[-1, :2] - emu.sim.odometry[:2])) < 0.05
    assert emu.unsafe == []


def test_sonar_abort_stops_on_the_wire(session, tmp_path):
    emu, br = session

    def inject(k, t):                     # k >= : a loaded machine may skip a period
        if k >= 5 and not hasattr(inject, "rec"):
            inject.rec = emu.inject(Fault("near_obstacle", params={"sonar": 13, "range_m": 0.3}))
    res = br.run_case(Controller(PROG), 0, tmp_path / "c.jsonl", time_limit_s=3.0, on_period=inject)
    assert res.reason == "sonar_abort" and res.cause == Cause.SONAR_RANGE and "sonar 13" in res.detail
    rec = inject.rec
    wait_until(lambda: rec.t_stop is not None, what="the stop's arrival", clock=emu.clock)
    wait_stopped(emu, rec.t_stop)
    assert rec.t_detectable is not None and rec.t_stop >= rec.t_detectable
    assert motion_after(emu, rec.t_stop) == [] and emu.unsafe == []
    log = read_runlog(tmp_path / "c.jsonl")
    assert log.end["reason"] == "sonar_abort" and log.end["sonar"][12] == pytest.approx(0.3, abs=1e-3)
    # reposition: away from the obstacle, 15 cm, then stopped again
    emu.clear_faults()
    rp = br.reposition()
    assert rp.ok and rp.moved_m == pytest.approx(0.15, abs=0.02)
    n = len(emu.stops)
    wait_until(lambda: len(emu.stops) > n or stopped_and_braked(emu), what="the reposition's stop",
               clock=emu.clock)
    wait_stopped(emu)
    assert emu.unsafe == []


@pytest.mark.parametrize("fault, cause", [
    (Fault("stall", params={"stream": "sonar"}), Cause.SONAR_STALE),
    (Fault("stall", params={"stream": "odometry"}), Cause.ODOMETRY_STALE),
    (Fault("stall", params={"stream": "dio"}), Cause.BUMPER_STALE),
    (Fault("freeze_sonar"), Cause.SONAR_FROZEN),
    (Fault("invisible", params={"distance_m": 0.01}), Cause.BUMPER),
    (Fault("disconnect"), (Cause.LINK_DOWN, Cause.WRITE_FAILED)),   # the reader or the next write sees it
    (Fault("corrupt", params={"p": 0.3}), Cause.BAD_FRAMES),
    (Fault("clock_backwards"), Cause.BASE_CLOCK),
    (Fault("clock_freeze"), Cause.ODOMETRY_STALE),
])
def test_faults_end_the_case_safely(session, tmp_path, fault, cause):
    causes = cause if isinstance(cause, tuple) else (cause,)
    reason = causes[0].end_reason
    emu, br = session

    def inject(k, t):                     # k >= : a loaded machine may skip a period
        if k >= 3 and not hasattr(inject, "rec"):
            inject.rec = emu.inject(fault)
    res = br.run_case(Controller(PROG), 0, tmp_path / "c.jsonl", time_limit_s=3.0, on_period=inject)
    assert res.reason == reason and res.cause in causes and res.counts == causes[0].counts, res
    rec = inject.rec
    if fault.kind != "disconnect":
        wait_until(lambda: rec.t_stop is not None, what="the stop's arrival", clock=emu.clock)
        wait_stopped(emu, rec.t_stop)
        assert motion_after(emu, rec.t_stop) == []
        wait_until(lambda: rec.t_detectable is not None, what="the ground truth", clock=emu.clock)
        # lockstep: the stop is on the wire within one watchdog tick of the fault being detectable
        # (a frozen sonar may be seen before the emulator's conservative ground truth)
        assert rec.t_start <= rec.t_stop <= rec.t_detectable + br.th.watchdog_tick_s + 1e-9
    assert emu.unsafe == [], emu.unsafe
    log = read_runlog(tmp_path / "c.jsonl")
    assert log.complete and log.end["reason"] == reason


def test_dead_sonar_stops_by_the_base_time_even_when_the_reader_starves(session, tmp_path):
    """The host is starved 0.14 s (the virtual clock's stall: the base runs on, the host's reader
    then gets the backlog in one burst, stamped late); a sonar dies in the middle.  Judged by the
    base's timestamps the stop is due when its last report is 0.5 s old, not when its receive time
    says so (later by the starvation)."""
    emu, br = session

    def on_period(k, t):
        if k == 3:
            emu.clock.stall(0.05)
            on_period.rec = emu.inject(Fault("dead_sonar", params={"sonar": 7}))
            emu.clock.stall(0.09)          # 0.14 s in all: the last command stays < 0.25 s old
    res = br.run_case(Controller(PROG), 0, tmp_path / "c.jsonl", time_limit_s=3.0, on_period=on_period)
    assert res.reason == "watchdog" and res.cause == Cause.SONAR_STALE and "sonar 7 stale" in res.detail, res
    rec = on_period.rec
    wait_stopped(emu, rec.t_stop)
    wait_until(lambda: rec.t_detectable is not None, what="the emulator's ground truth", clock=emu.clock)
    assert rec.t_detectable == pytest.approx(emu.last_sonar[6] + br.th.sonar_stale_s)
    assert rec.t_detectable <= rec.t_stop <= rec.t_detectable + br.th.watchdog_tick_s + 1e-9
    assert motion_after(emu, rec.t_stop) == [] and emu.unsafe == [], emu.unsafe


class Raising:
    def __init__(self, at, kind, clock):
        self.c = Controller(PROG)
        self.program = self.c.program
        self.k, self.at, self.kind, self.clock = -2, at, kind, clock

    def reset(self):
        self.c.reset()

    def step(self, s):
        self.k += 1
        if self.k == self.at:
            if self.kind == "raise":
                raise ZeroDivisionError("boom")
            self.clock.sleep(0.5)            # the controller takes 5 periods (virtual time)
        return self.c.step(s)


@pytest.mark.parametrize("kind, cause", [("raise", Cause.CONTROLLER_RAISED), ("overrun", Cause.CONTROLLER_OVERRUN)])
def test_controller_faults_stop_the_robot(session, tmp_path, kind, cause):
    emu, br = session
    res = br.run_case(Raising(4, kind, emu.clock), 0, tmp_path / "c.jsonl", time_limit_s=2.0)
    assert res.cause == cause and res.reason == cause.end_reason and res.counts
    wait_stopped(emu)
    # the controller's 5th call failed: 4 step lines, none for the stopped period
    assert read_runlog(tmp_path / "c.jsonl").n == 4 and res.steps == 4
    # the first stop after the motion began (the trip's) ends all motion
    assert motion_after(emu, emu.first_motion_t) == [] and emu.unsafe == []


def test_no_motion_when_starting_inside_the_abort_distance(tmp_path):
    emu = Emulator("corridor", start_pose=[1.2, 0.35, 0.0], transport="lockstep")
    url = emu.start()
    try:
        with Bridge(url, start_pose=[1.2, 0.35, 0.0]) as br:
            res = br.run_case(Controller(PROG), 0, tmp_path / "c.jsonl", time_limit_s=2.0)
            assert res.reason == "sonar_abort" and res.survival_s == 0.0 and res.steps == 0
            assert res.cause == Cause.SONAR_RANGE and res.counts
            assert [m for m in emu.motion_rx if m[2] != 0.0] == []
            rp = br.reposition()                              # turning away is allowed, and it gets out
            assert rp.ok
            res = br.run_case(Controller(PROG), 1, tmp_path / "c1.jsonl", time_limit_s=0.5)
            assert res.reason == "time_limit" and emu.unsafe == []
        assert read_runlog(tmp_path / "c.jsonl").end["reason"] == "sonar_abort"
    finally:
        emu.stop()


@pytest.mark.realtime
def test_not_a_b21_and_busy_port():
    master, slave = os.openpty()
    name = os.ttyname(slave)
    stop = threading.Event()

    def garbage():
        rng = np.random.default_rng(0)
        while not stop.is_set():
            try:
                os.write(master, rng.integers(0, 256, 64, dtype=np.uint8).tobytes().replace(b"\x1b", b""))
            except OSError:
                pass
            time.sleep(0.01)
    th = threading.Thread(target=garbage, daemon=True)
    th.start()
    try:
        t0 = time.monotonic()
        with pytest.raises(UsageError, match="no valid rFLEX frames"):
            Bridge(name)
        assert time.monotonic() - t0 < DEADLINE_S             # it gives up; it does not hang
    finally:
        stop.set()
        th.join()
    # what the bridge wrote: stop, brake, set-defaults and report requests - never motion
    os.set_blocking(master, False)
    written = b""
    try:
        while True:
            written += os.read(master, 4096)
    except (BlockingIOError, OSError):
        pass
    frames = [r.parse(p) or (p.port, p.opcode) for p in r.Framer().feed(written)]
    assert frames and not [f for f in frames if isinstance(f, r.AxisCommand) and f.velocity_raw != 0]
    os.close(master)
    os.close(slave)



def test_a_busy_port_is_refused():
    emu = Emulator("corridor", transport="lockstep")
    url = emu.start()
    try:
        with Bridge(url):
            with pytest.raises(UsageError, match="busy"):
                Bridge(url)
    finally:
        emu.stop()


def test_cli_bad_input_exits_2_and_never_moves(tmp_path, capsys):
    emu = Emulator("corridor", transport="lockstep")
    url = emu.start()
    try:
        assert cli.main(["run", PROG, "--port", url, "--log", "/proc/gprobot-x"]) == 2
        assert "cannot write run logs" in capsys.readouterr().err
        assert cli.main(["run", PROG, "--port", "/dev/gprobot-no-such-port", "--log", str(tmp_path)]) == 2
        assert cli.main(["run", PROG, "--port", "socket://127.0.0.1:1", "--log", str(tmp_path)]) == 2
        assert cli.main(["run", "(IFLTE FR", "--port", url, "--log", str(tmp_path)]) == 2
        assert emu.motion_rx == []
        out = tmp_path / "logs"
        assert cli.main(["run", PROG, "--port", url, "--cases", "2", "--log", str(out),
                         "--time-limit", "0.5"]) == 0
        logs = sorted(out.glob("*.jsonl"))
        assert [p.name for p in logs] == ["case000.jsonl", "case001.jsonl"]
        assert all(read_runlog(p).end["reason"] == "time_limit" for p in logs)
        assert emu.unsafe == []
    finally:
        emu.stop()


@pytest.mark.realtime
def test_sigterm_stops_the_robot_and_exits_3(tmp_path):
    emu = Emulator("corridor", transport="tcp")
    url = emu.start()
    log_dir = tmp_path / "logs"
    proc = subprocess.Popen([sys.executable, "-m", "gprobot.cli", "run", PROG, "--port", url, "--cases", "1",
                             "--log", str(log_dir)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        log = log_dir / "case000.jsonl"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if log.exists() and log.read_text().count("\n") >= 6:
                break
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
        assert proc.returncode == 3, err.decode()
        assert b"SIGTERM" in err
        rl = read_runlog(log)
        assert rl.complete and rl.end["reason"] == "operator"
        wait_stopped(emu)
        last_move = max(i for i, (t, a, v) in enumerate(emu.motion_rx) if v != 0.0)
        assert emu.stop_idx and emu.stop_idx[-1] > last_move and emu.braked and emu.unsafe == []
    finally:
        if proc.poll() is None:
            proc.kill()
        emu.stop()


def test_evolving_on_the_robot_repeats_no_finished_evaluation(tmp_path):
    from gprobot.b21.robot_fitness import make_robot_fitness
    from gprobot.tree import Population
    emu = Emulator("corridor", transport="lockstep")
    url = emu.start()
    pop = Population.from_sexprs([PROG, "(PROGN2 TL FM)"])
    try:
        fit = make_robot_fitness(url, tmp_path, cases=2, env_name="corridor", time_limit_s=0.4,
                                 reposition=False)
        res = fit(pop, 0)
        n_motion = len(emu.motion_rx)
        journal = (tmp_path / "robot_journal.jsonl").read_text().splitlines()
        assert len(journal) == 4
        again = fit(pop, 0)                                   # a resume: everything is in the journal
        np.testing.assert_array_equal(res.raw, again.raw)
        assert len(emu.motion_rx) == n_motion
        fit.close()
        # a kill in the middle of individual 1's second case: its journal line never got written
        (tmp_path / "robot_journal.jsonl").write_text("\n".join(journal[:3]) + "\n" + journal[3][:20])
        fit2 = make_robot_fitness(url, tmp_path, cases=2, env_name="corridor", time_limit_s=0.4,
                                  reposition=False)
        third = fit2(pop, 0)
        fit2.close()
        assert len(emu.motion_rx) > n_motion                  # exactly that case was driven again
        lines = (tmp_path / "robot_journal.jsonl").read_text().splitlines()
        assert len([ln for ln in lines if ln.startswith("{") and ln.endswith("}")]) == 4
        assert (tmp_path / "robot_logs/g000/i001_c1.unfinished-1").exists()
        np.testing.assert_allclose(third.raw, res.raw, atol=0.05)
        assert all(read_runlog(p).complete for p in (tmp_path / "robot_logs").rglob("*.jsonl"))
        with pytest.raises(UsageError, match="another run"):
            fit2(Population.from_sexprs(["TL", "TR"]), 0)
    finally:
        emu.stop()


def test_small_fault_campaign(tmp_path):
    """Lockstep: every kind of fault, every clock unit; all stopped within one control period."""
    from gprobot.b21.campaign import KINDS
    doc = run_campaign(len(KINDS) + 6, 3, tmp_path, bad_clock_share=0.2)
    assert doc["faults"] == len(KINDS) + 6
    assert doc["unsafe_outcomes"] == 0 and doc["logs_intact"]
    assert all(v["missed"] == 0 and v["within_target"] for v in doc["per_kind"].values()), doc["per_kind"]
    assert doc["aborts"] == doc["faults"] and doc["spurious_aborts_before_injection"] == 0
    assert doc["bad_clocks_refused"] == doc["bad_clock_sessions"] >= 1
    assert all(u["measured_right"] == u["sessions"] for u in doc["clock_units"].values())


@pytest.mark.realtime
def test_spy_url_traces_a_session(tmp_path):
    emu = Emulator("corridor")
    url = emu.start()
    trace = tmp_path / "trace.txt"
    try:
        with Bridge(f"spy://{url}?file={trace}", start_pose=emu.sim.pose) as br:
            res = br.run_case(Controller(PROG), 0, None, time_limit_s=0.3)
        assert res.reason == "time_limit"
        text = trace.read_text()
        assert "TX" in text and "RX" in text and "1B 02 02 00 07 0E" in text.upper()
    finally:
        emu.stop()
