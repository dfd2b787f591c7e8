"""The B21r emulator as a strict rFLEX backend, spoken to directly over a pty and TCP."""
from __future__ import annotations

import math
import socket
import struct
import time

import numpy as np
import pytest
import serial

from gprobot import config
from gprobot.b21 import rflex as r
from gprobot.b21.emulator import BUMPER_ADDRESSES, Emulator
from gprobot.b21.faults import Fault, parse_fault
from gprobot.errors import UsageError

ROBOT = config.RobotConfig()


@pytest.fixture(params=["pty", "tcp"])
def emu_port(request):
    emu = Emulator("corridor", transport=request.param)
    url = emu.start()
    port = serial.serial_for_url(url, baudrate=115200, timeout=0.05)
    yield emu, port
    port.close()
    emu.stop()


def read_packets(port, seconds):
    fr = r.Framer()
    out = []
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        out += fr.feed(port.read(4096))
    return out, fr


def test_nothing_is_reported_until_requested(emu_port):
    emu, port = emu_port
    pkts, _ = read_packets(port, 0.3)
    assert pkts == []
    port.write(r.odometry_request() + r.dio_request() + r.sonar_run(True))
    pkts, fr = read_packets(port, 0.4)
    reps = [r.parse(p) for p in pkts]
    assert fr.errors == 0
    assert {m.axis for m in reps if isinstance(m, r.MotReport)} == {0, 1}
    assert {d.address for d in reps if isinstance(d, r.DioReport)} == set(BUMPER_ADDRESSES)
    ids = {i for s in reps if isinstance(s, r.SonarReport) for i, _ in s.readings}
    assert ids == {b * 16 + k for b in range(6) for k in range(4)}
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
    time.sleep(0.3)
    p0 = emu.sim.pose
    port.write(r.velocity(0.1, 0.0))
    time.sleep(0.3)
    np.testing.assert_allclose(emu.sim.pose, p0)
    assert emu.unsafe and "braked" in emu.unsafe[0][1]
    port.write(r.brake_release())
    for _ in range(5):
        port.write(r.velocity(0.1, 0.0))
        time.sleep(0.1)
    moved = float(np.hypot(*(emu.sim.pose[:2] - p0[:2])))
    assert 0.02 < moved < 0.1


def test_firmware_failsafe_stops_a_silent_host():
    emu = Emulator("corridor", failsafe_s=0.2)
    url = emu.start()
    try:
        with serial.serial_for_url(url, baudrate=115200, timeout=0.05) as port:
            port.write(r.brake_release() + r.velocity(0.1, 0.5))
            time.sleep(0.6)
            assert emu.cmd == [0.0, 0.0] and emu.failsafe_stops == 1
    finally:
        emu.stop()


def test_bare_escape_and_out_of_range_commands_are_refused():
    emu = Emulator("corridor")
    url = emu.start()
    try:
        with serial.serial_for_url(url, baudrate=115200, timeout=0.05) as port:
            port.write(r.brake_release())
            data = struct.pack(">BIIIB", 1, 0x1B05, 100000, 35000, 1)      # a bare 0x1B in the velocity
            body = bytes((r.MOT_PORT, 0, r.MOT_AXIS_SET_DIR, len(data))) + data
            port.write(b"\x1b\x02" + body + bytes((r.checksum(body),)) + b"\x1b\x03")
            port.write(r.axis_set_dir(0, r.m_to_raw(2.0), 51500, 30000))     # 2 m/s: not a B21
            time.sleep(0.2)
            assert emu.misparsed == 1 and emu.rejected == 1 and emu.cmd == [0.0, 0.0]
    finally:
        emu.stop()


def test_tcp_is_exclusive():
    emu = Emulator("corridor", transport="tcp")
    url = emu.start()
    host, port = url[len("socket://"):].split(":")
    try:
        a = socket.create_connection((host, int(port)))
        time.sleep(0.1)
        b = socket.create_connection((host, int(port)))
        b.settimeout(1.0)
        assert b.recv(10) == b""                    # the second host is turned away
        a.close()
        b.close()
    finally:
        emu.stop()


def test_faults_change_what_the_host_sees(emu_port):
    emu, port = emu_port
    port.write(r.odometry_request() + r.dio_request() + r.sonar_run(True))
    read_packets(port, 0.2)
    emu.inject(Fault("stall", params={"stream": "sonar"}))
    read_packets(port, 0.1)                    # frames already on their way
    pkts, _ = read_packets(port, 0.3)
    assert pkts and not any(p.port == r.SONAR_PORT for p in pkts)
    emu.clear_faults()
    emu.inject(Fault("corrupt", params={"p": 0.2}))
    _, fr = read_packets(port, 0.3)
    assert fr.errors > 0
    emu.clear_faults()
    emu.inject(Fault("bump", params={"address": 0x47}))
    pkts, _ = read_packets(port, 0.3)
    assert any(d.address == 0x47 and d.pressed for d in map(r.parse, pkts) if isinstance(d, r.DioReport))
    emu.clear_faults()
    rec = emu.inject(Fault("disconnect"))
    assert rec.t_detectable is not None
    with pytest.raises(serial.SerialException):
        for _ in range(50):
            port.read(100)


def test_stall_gets_a_ground_truth_detection_time():
    emu = Emulator("corridor")
    url = emu.start()
    try:
        with serial.serial_for_url(url, baudrate=115200, timeout=0.05) as port:
            port.write(r.odometry_request() + r.dio_request() + r.sonar_run(True))
            read_packets(port, 0.3)
            rec = emu.inject(Fault("stall", params={"stream": "odometry"}))
            read_packets(port, 0.6)
            last_odo = float(np.min(emu.last_odo))   # the older axis
            assert rec.t_detectable == pytest.approx(last_odo + 0.35, abs=1e-9)
    finally:
        emu.stop()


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
