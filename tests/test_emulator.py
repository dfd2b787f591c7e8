"""The B21r emulator as a strict rFLEX backend, spoken to directly: in lockstep on a virtual clock
(each read advances it 10 ms: deterministic, no wall clock), and over a pty and TCP (``realtime``)."""
from __future__ import annotations

import math
import socket
import struct
import time

import numpy as np
import pytest
import serial

from gprobot import config
from gprobot.b21 import lockstep
from gprobot.b21 import rflex as r
from gprobot.b21.emulator import BUMPER_ADDRESSES, Emulator
from gprobot.b21.faults import Fault, parse_fault
from gprobot.errors import UsageError

ROBOT = config.RobotConfig()


class StepPort:
    """The host end of a lockstep channel, as a serial port whose every read advances the clock 10 ms."""

    def __init__(self, url, clock):
        self.host, self.clock = lockstep.open_host(url), clock

    def read(self, n=1):
        self.clock.sleep(0.01)
        return self.host.read(max(n, self.host.in_waiting))

    def write(self, data):
        return self.host.write(data)

    def close(self):
        self.host.close()


def open_port(emu, url):
    if emu.transport == "lockstep":
        return StepPort(url, emu.clock)
    return serial.serial_for_url(url, baudrate=115200, timeout=0.05)


@pytest.fixture(params=["lockstep", pytest.param("pty", marks=pytest.mark.realtime),
                        pytest.param("tcp", marks=pytest.mark.realtime)])
def emu_port(request):
    emu = Emulator("corridor", transport=request.param)
    url = emu.start()
    port = open_port(emu, url)
    yield emu, port
    port.close()
    emu.stop()


@pytest.fixture
def lockstep_port():
    """An emulator on the virtual clock and a host port to it (tests that need no other transport)."""
    emu = Emulator("corridor", transport="lockstep")
    port = open_port(emu, emu.start())
    yield emu, port
    port.close()
    emu.stop()


DEADLINE_S = 20.0        # real time: generous; conditions are waited for, never assumed after a sleep
VIRTUAL_DEADLINE_S = 5.0  # lockstep: robot seconds


def now(port):
    return port.clock.now() if isinstance(port, StepPort) else time.monotonic()


def deadline(port):
    return VIRTUAL_DEADLINE_S if isinstance(port, StepPort) else DEADLINE_S


def pause(port, s):
    port.clock.sleep(s) if isinstance(port, StepPort) else time.sleep(s)


def read_packets(port, seconds):
    fr = r.Framer()
    out = []
    t_end = now(port) + seconds
    while now(port) < t_end:
        out += fr.feed(port.read(4096))
    return out, fr


def read_until(port, done, fr=None):
    """Read packets until ``done(packets, framer)`` holds; fails the test after the deadline."""
    fr = fr or r.Framer()
    out = []
    t_end = now(port) + deadline(port)
    while not done(out, fr):
        assert now(port) < t_end, f"condition not met within {deadline(port)} s ({len(out)} packets)"
        out += fr.feed(port.read(4096))
    return out, fr


def wait_until(cond, port, what="condition"):
    t_end = now(port) + deadline(port)
    while not cond():
        assert now(port) < t_end, f"{what} not met within {deadline(port)} s"
        pause(port, 0.01)


def sync(port, fr=None):
    """Ask for a SYS_STATUS report and read up to it: everything after it was sent after this call."""
    port.write(r.sys_status_request())
    return read_until(port, lambda pk, f: any(p.port == r.SYS_PORT for p in pk), fr)


def all_streams(reps):
    ids = {i for s in reps if isinstance(s, r.SonarReport) for i, _ in s.readings}
    return ({m.axis for m in reps if isinstance(m, r.MotReport)} == {0, 1}
            and {d.address for d in reps if isinstance(d, r.DioReport)} == set(BUMPER_ADDRESSES)
            and ids == {b * 16 + k for b in range(6) for k in range(4)})


def test_nothing_is_reported_until_requested(emu_port):
    emu, port = emu_port
    pkts, _ = read_packets(port, 0.3)
    assert pkts == []
    port.write(r.odometry_request() + r.dio_request() + r.sonar_run(True))
    pkts, fr = read_until(port, lambda pk, f: all_streams([r.parse(p) for p in pk]))
    reps = [r.parse(p) for p in pkts]
    assert fr.errors == 0
    # the ranges are the simulator's, from the transducer, 1476 per metre
    last = {}
    for s in reps:
        if isinstance(s, r.SonarReport):
            last.update(dict(s.readings))
    sim = emu.sim.sonar()
    for i in range(24):
        raw = last[(i // 4) * 16 + i % 4]
        if raw != r.SONAR_NO_ECHO_RAW:
            assert raw / r.SONAR_UNITS_PER_M + ROBOT.radius_m == pytest.approx(sim[i], abs=2e-3)


def test_braked_base_does_not_move_and_motion_is_audited(emu_port):
    emu, port = emu_port
    port.write(r.odometry_request() + r.dio_request() + r.sonar_run(True))
    read_until(port, lambda pk, f: all_streams([r.parse(p) for p in pk]))
    p0 = emu.sim.pose
    port.write(r.velocity(0.1, 0.0))
    wait_until(lambda: emu.unsafe, port, what="the audit of motion while braked")
    sync(port)
    read_until(port, lambda pk, f: sum(p.port == r.MOT_PORT for p in pk) >= 8)   # >= 0.3 s emulated
    np.testing.assert_allclose(emu.sim.pose, p0)
    assert "braked" in emu.unsafe[0][1]
    port.write(r.brake_release())
    wait_until(lambda: not emu.braked, port, what="brake release")
    n0 = len(emu.motion_rx)
    t_end = now(port) + deadline(port)
    while float(np.hypot(*(emu.sim.pose[:2] - p0[:2]))) <= 0.02:   # 0.1 m/s, a command each 0.1 s
        assert now(port) < t_end, "the released base did not move"
        port.write(r.velocity(0.1, 0.0))
        pause(port, 0.1)
    port.write(r.stop())
    wait_until(lambda: emu.stops and emu.stops[-1] > emu.motion_rx[n0][0], port, what="the stop")
    moved = float(np.hypot(*(emu.sim.pose[:2] - p0[:2])))
    # no faster than commanded: at most 0.1 m/s x (emulated time from the first command to the stop + 1 step)
    assert 0.02 < moved <= 0.1 * (emu.stops[-1] - emu.motion_rx[n0][0] + ROBOT.control_period_s) + 1e-3


def test_firmware_failsafe_stops_a_silent_host():
    emu = Emulator("corridor", failsafe_s=0.2, transport="lockstep")
    port = open_port(emu, emu.start())
    try:
        port.write(r.brake_release() + r.velocity(0.1, 0.5))
        t_cmd = emu.motion_rx[-1][0]                  # lockstep: received at once
        wait_until(lambda: emu.failsafe_stops == 1, port, what="the failsafe")
        assert emu.cmd == [0.0, 0.0] and 0.2 < emu.clock.now() - t_cmd <= 0.2 + 2 * ROBOT.control_period_s
    finally:
        port.close()
        emu.stop()


def test_bare_escape_and_out_of_range_commands_are_refused(lockstep_port):
    emu, port = lockstep_port
    port.write(r.brake_release())
    data = struct.pack(">BIIIB", 1, 0x1B05, 100000, 35000, 1)      # a bare 0x1B in the velocity
    body = bytes((r.MOT_PORT, 0, r.MOT_AXIS_SET_DIR, len(data))) + data
    port.write(b"\x1b\x02" + body + bytes((r.checksum(body),)) + b"\x1b\x03")
    port.write(r.axis_set_dir(0, r.m_to_raw(2.0), 51500, 30000))     # 2 m/s: not a B21
    sync(port)                                                      # both were handled
    assert emu.misparsed == 1 and emu.rejected == 1 and emu.cmd == [0.0, 0.0]


@pytest.mark.realtime
def test_tcp_is_exclusive():
    emu = Emulator("corridor", transport="tcp")
    url = emu.start()
    host, port = url[len("socket://"):].split(":")
    try:
        a = socket.create_connection((host, int(port)))
        wait_until(lambda: emu._sock is not None, None, what="the first host's acceptance")
        b = socket.create_connection((host, int(port)))
        b.settimeout(DEADLINE_S)
        assert b.recv(10) == b""                    # the second host is turned away
        a.settimeout(DEADLINE_S)
        a.sendall(r.sys_status_request())                   # ... and the first one still served
        fr = r.Framer()
        while not any(p.port == r.SYS_PORT for p in fr.feed(a.recv(4096))):
            pass
        a.close()
        b.close()
    finally:
        emu.stop()


def test_faults_change_what_the_host_sees(emu_port):
    emu, port = emu_port
    port.write(r.odometry_request() + r.dio_request() + r.sonar_run(True))
    read_until(port, lambda pk, f: all_streams([r.parse(p) for p in pk]))
    emu.inject(Fault("stall", params={"stream": "sonar"}))
    sync(port)                                 # frames sent before the fault are read past
    # at least 0.3 s of the emulator's own time (4 odometry reports at 100 ms, 2 axes each): no sonar
    pkts, _ = read_until(port, lambda pk, f: sum(p.port == r.MOT_PORT for p in pk) >= 8)
    assert not any(p.port == r.SONAR_PORT for p in pkts)
    emu.clear_faults()
    read_until(port, lambda pk, f: any(p.port == r.SONAR_PORT for p in pk))     # and it resumes
    emu.inject(Fault("corrupt", params={"p": 0.2}))
    read_until(port, lambda pk, f: f.errors > 0)
    emu.clear_faults()
    _, fr = sync(port)
    pkts, _ = read_until(port, lambda pk, f: sum(p.port == r.MOT_PORT for p in pk) >= 8, fr)
    assert not any(d.pressed for d in map(r.parse, pkts) if isinstance(d, r.DioReport))
    emu.inject(Fault("bump", params={"address": 0x47}))
    read_until(port, lambda pk, f: any(d.address == 0x47 and d.pressed for d in map(r.parse, pk)
                                       if isinstance(d, r.DioReport)))
    emu.clear_faults()
    rec = emu.inject(Fault("disconnect"))
    assert rec.t_detectable is not None
    with pytest.raises(serial.SerialException):
        for _ in range(50):
            port.read(100)


def test_stall_gets_a_ground_truth_detection_time(lockstep_port):
    emu, port = lockstep_port
    port.write(r.odometry_request() + r.dio_request() + r.sonar_run(True))
    read_until(port, lambda pk, f: all_streams([r.parse(p) for p in pk]))
    rec = emu.inject(Fault("stall", params={"stream": "odometry"}))
    read_until(port, lambda pk, f: rec.t_detectable is not None)
    last_odo = float(np.min(emu.last_odo))   # the older axis
    assert rec.t_detectable == pytest.approx(last_odo + 0.35, abs=1e-9)


def test_parse_fault():
    f = parse_fault("corrupt@2.5+1:p=0.05")
    assert (f.kind, f.at_s, f.duration_s, f.param("p")) == ("corrupt", 2.5, 1.0, 0.05)
    assert parse_fault("bump@5:address=0x41").param("address") == 0x41
    assert parse_fault("disconnect@10").duration_s == math.inf
    for bad, word in (("explode@1", "unknown fault kind"), ("bump", "expected"),
                      ("stall@1:stream=sideways", "stream"), ("drop@1:p=3", "p must"),
                      ("bump@1:colour=red", "no parameter")):
        with pytest.raises(UsageError, match=word):
            parse_fault(bad)


@pytest.mark.realtime
def test_emulate_command_serves_and_reports(tmp_path):
    import json
    import signal
    import subprocess
    import sys
    from pathlib import Path

    from gprobot import cli
    from gprobot.b21.bridge import Bridge
    from gprobot.interpreter import Controller

    assert cli.main(["emulate", "--fault", "explode@1"]) == 2
    report = tmp_path / "wire.json"
    proc = subprocess.Popen([sys.executable, "-m", "gprobot.cli", "emulate", "--tcp", "0", "--report", str(report),
                             "--fault", "bump@0.5+1"], cwd=Path(__file__).resolve().parents[1],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = proc.stdout.readline().strip()
        assert url.startswith("socket://127.0.0.1:")
        with Bridge(url, start_pose=[1.2, 0.78, 0.0]) as br:
            res = br.run_case(Controller("(IFLTE FR FL TL TR)"), 0, None, time_limit_s=3.0)
        assert res.reason == "bump" and "0x40" in res.detail
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=20)
        doc = json.loads(report.read_text())
        assert doc["unsafe"] == [] and doc["faults"][0]["kind"] == "bump"
        assert doc["faults"][0]["t_stop"] >= doc["faults"][0]["t_detectable"]
    finally:
        if proc.poll() is None:
            proc.kill()


@pytest.mark.parametrize("unit", [1e-6, 1e-5, 1e-4, 1e-3])
def test_report_timestamps_count_in_the_clock_unit(unit):
    emu = Emulator("corridor", transport="lockstep", clock_unit_s=unit, clock_start=2 ** 32 - 1000)
    port = open_port(emu, emu.start())
    port.write(r.odometry_request())
    pkts, _ = read_until(port, lambda pk, f: sum(p.port == r.MOT_PORT for p in pk) >= 20)
    reps = [r.parse(p) for p in pkts if p.port == r.MOT_PORT]
    ts = [m.timestamp for m in reps if m.axis == 0]
    steps = [(b - a) % 2 ** 32 for a, b in zip(ts, ts[1:])]     # it wraps: 1000 ticks after the start
    assert all(abs(k - round(0.1 / unit)) <= 1 for k in steps)  # 100 ms apart, in ticks of the unit
    port.close()
    emu.stop()


def test_emulate_command_refuses_lockstep_and_bad_clock_units():
    from gprobot import cli
    assert cli.main(["emulate", "--lockstep"]) == 2
    assert cli.main(["emulate", "--clock-unit", "fortnight"]) == 2
    assert cli.main(["emulate", "--sonar-jitter", "-1"]) == 2
