"""Safety guards, unit level: packets fed by hand, a hand-moved clock, frames captured."""
from __future__ import annotations

import math

import numpy as np
import pytest

from gprobot import config
from gprobot.b21 import rflex as r
from gprobot.b21.guards import Guard, GuardThresholds
from gprobot.errors import SafetyStop

ROBOT = config.RobotConfig()
TH = GuardThresholds()


class FakeClock:
    scale = 1.0

    def __init__(self):
        self.t = 100.0

    def now(self):
        return self.t

    def sleep(self, s):
        self.t += s


class Wire:
    """Captures what the guard writes, decoded."""

    def __init__(self):
        self.bytes = b""
        self.fail = False

    def write(self, data):
        if self.fail:
            raise OSError("gone")
        self.bytes += data

    def frames(self):
        out = []
        for p in r.Framer().feed(self.bytes):
            out.append(r.parse(p) if p.opcode == r.MOT_AXIS_SET_DIR else (p.port, p.opcode))
        return out

    def motion(self):
        return [f for f in self.frames() if isinstance(f, r.AxisCommand) and f.velocity_raw != 0]

    def clear(self):
        self.bytes = b""


def us(t):
    """The base's timestamp for robot time t (the fake base's clock reads the host's, microseconds)."""
    return int(round(t * 1e6))


def sonar_packet(ranges_centre_m, only=None, ts=0):
    readings = []
    for i, m in enumerate(ranges_centre_m):
        if only is not None and i not in only:
            continue
        raw = r.SONAR_NO_ECHO_RAW if m is None else int(round((m - ROBOT.radius_m) * r.SONAR_UNITS_PER_M))
        readings.append(((i // 4) * 16 + i % 4, raw))
    return r.Framer().feed(r.sonar_report(readings, ts))[0]


def feed(g, clock, sonar=1.5, bump=False, dist=0, bear=0, skip=()):
    t = clock.now()
    s = [sonar] * 24 if not isinstance(sonar, list) else sonar
    if "sonar" not in skip:
        g.on_packet(sonar_packet(s, ts=us(t)), t)
    if "odo" not in skip:
        g.on_packet(r.Framer().feed(r.mot_report(0, dist, 0, us(t)))[0], t)
        g.on_packet(r.Framer().feed(r.mot_report(1, bear, 0, us(t)))[0], t)
    if "dio" not in skip:
        g.on_packet(r.Framer().feed(r.dio_report(0x40, 1 if bump else 0, us(t)))[0], t)


@pytest.fixture
def rig():
    clock, wire = FakeClock(), Wire()
    g = Guard(wire.write, clock, ROBOT, TH)
    g.base_time.set_unit(1e-6)                # as bring-up measures it for this fake base (us)
    return g, clock, wire


def ends_with_stop_and_brake(wire):
    f = wire.frames()
    return (len(f) >= 3 and isinstance(f[-3], r.AxisCommand) and f[-3].axis == 0 and f[-3].velocity_raw == 0
            and isinstance(f[-2], r.AxisCommand) and f[-2].axis == 1 and f[-2].velocity_raw == 0
            and f[-1] == (r.MOT_PORT, r.MOT_BRAKE_SET))


def test_no_motion_before_all_streams_reported(rig):
    g, clock, wire = rig
    feed(g, clock, skip=("dio",))
    with pytest.raises(SafetyStop, match="not every sensor"):
        g.arm()
    assert not g.command(0.0, 0.1, g.begin_period())[0]
    assert wire.motion() == []


def test_command_only_for_the_current_period(rig):
    g, clock, wire = rig
    feed(g, clock)
    g.arm()
    old = g.begin_period()
    new = g.begin_period()            # a stalled period: its command must never go out
    assert not g.command(0.3, 0.1, old)[0]
    sent, turn, speed, clamped = g.command(0.3, 0.1, new)
    assert sent and not clamped
    assert wire.motion()[-2:] == [r.AxisCommand(0, 10300, 51500, 30000), r.AxisCommand(1, 10500, 100000, 35000)]
    assert not g.command(0.3, 0.1, new)[0]   # one command per period, not "the last command forever"


def test_sonar_abort_stops_brakes_and_latches(rig):
    g, clock, wire = rig
    feed(g, clock)
    g.arm()
    assert g.command(0.0, 0.1, g.begin_period())[0]
    clock.t += 0.05
    s = [1.5] * 24
    s[11] = 0.39
    g.on_packet(sonar_packet(s, only={11}, ts=us(clock.now())), clock.now())
    assert g.tripped and g.last_abort.reason == "sonar_abort" and "sonar 12" in g.last_abort.detail
    assert ends_with_stop_and_brake(wire)
    n = len(wire.motion())
    feed(g, clock)                                    # the reading recovers: still latched
    assert not g.command(0.0, 0.1, g.begin_period())[0]
    clock.t += 0.2
    g.check(clock.now())                              # while latched the stop is repeated
    assert ends_with_stop_and_brake(wire) and len(wire.motion()) == n


def test_no_start_inside_the_abort_distance(rig):
    g, clock, wire = rig
    s = [1.5] * 24
    s[3] = 0.35
    feed(g, clock, sonar=s)
    with pytest.raises(SafetyStop, match="abort distance"):
        g.arm()
    assert wire.motion() == [] and not g.armed


def test_bumper_abort_and_dio_addresses(rig):
    g, clock, wire = rig
    feed(g, clock)
    g.arm()
    g.on_packet(r.Framer().feed(r.dio_report(0x31, 0xF, us(clock.now())))[0], clock.now())  # heading index, not a bump
    assert g.armed
    g.on_packet(r.Framer().feed(r.dio_report(0x4D, 0x8, us(clock.now())))[0], clock.now())
    assert g.tripped and g.last_abort.reason == "bump" and "0x4D" in g.last_abort.detail
    assert ends_with_stop_and_brake(wire)


@pytest.mark.parametrize("skip, threshold, word", [(("sonar",), TH.sonar_stale_s, "sonar"),
                                                   (("odo",), TH.odometry_stale_s, "odometry"),
                                                   (("dio",), TH.bumper_stale_s, "bumper")])
def test_stale_stream_trips_at_its_threshold(rig, skip, threshold, word):
    g, clock, wire = rig
    feed(g, clock)
    t_last = clock.now()
    g.arm()
    # the other streams keep coming, commands keep flowing
    while clock.now() - t_last < threshold - 0.02:
        clock.t += 0.02
        feed(g, clock, skip=skip)
        g.check(clock.now())
        assert g.command(0.0, 0.1, g.begin_period())[0], clock.now() - t_last
    clock.t = t_last + threshold + 0.01
    feed(g, clock, skip=skip)
    g.check(clock.now())
    ab = g.last_abort
    assert g.tripped and ab.reason == "watchdog" and word in ab.detail
    assert ab.t_detect == pytest.approx(t_last + threshold)
    assert ends_with_stop_and_brake(wire)


def test_silence_is_a_lost_link(rig):
    g, clock, wire = rig
    feed(g, clock)
    g.arm()
    g._last_command_t = math.inf            # isolate the silence check from the command timeout
    clock.t += TH.link_silence_s + 0.01
    g.check(clock.now())
    assert g.last_abort.reason == "link_lost" and "no valid rFLEX packet" in g.last_abort.detail


def test_command_timeout_and_overrun(rig):
    g, clock, wire = rig
    feed(g, clock)
    g.arm()
    g.begin_period()                         # the controller starts and never returns
    clock.t += ROBOT.control_period_s + 0.005
    feed(g, clock)
    g.check(clock.now())
    assert g.last_abort.reason == "watchdog" and "overran" in g.last_abort.detail
    g.arm()
    clock.t += TH.command_timeout_s + 0.01
    feed(g, clock)
    g.check(clock.now())
    assert "no controller command" in g.last_abort.detail


def test_bad_packet_burst(rig):
    g, clock, wire = rig
    feed(g, clock)
    g.arm()
    for k in range(TH.bad_packet_burst - 1):
        g.on_bad_packets(1, clock.now())
    assert g.armed
    g.on_bad_packets(1, clock.now())
    assert g.last_abort.reason == "link_lost" and "bad rFLEX frames" in g.last_abort.detail


def test_bad_packets_spread_out_are_tolerated(rig):
    g, clock, wire = rig
    feed(g, clock)
    g.arm()
    for k in range(20):
        clock.t += TH.bad_packet_window_s / (TH.bad_packet_burst - 1) + 0.01
        feed(g, clock)
        g.on_bad_packets(1, clock.now())
        assert g.command(0.0, 0.1, g.begin_period())[0]
    assert g.armed


def test_clamped_and_counted(rig):
    g, clock, wire = rig
    feed(g, clock)
    g.arm()
    sent, turn, speed, clamped = g.command(5.0, 0.3, g.begin_period())
    assert sent and clamped and turn == TH.max_turn_rps and speed == TH.max_speed_mps
    assert g.clamped == 1 and any(e[1] == "clamp" for e in g.events)
    sent, turn, speed, clamped = g.command(float("nan"), 0.1, g.begin_period())
    assert sent and clamped and turn == 0.0


def test_write_failure_is_a_lost_link(rig):
    g, clock, wire = rig
    feed(g, clock)
    g.arm()
    wire.fail = True
    assert not g.command(0.0, 0.1, g.begin_period())[0]
    assert g.tripped and g.last_abort.reason == "link_lost"
    wire.fail = False
    with pytest.raises(SafetyStop, match="link is down"):
        g.arm()


def test_link_lost_callback(rig):
    g, clock, wire = rig
    feed(g, clock)
    g.arm()
    g.on_link_lost(OSError("EIO"), clock.now())
    assert g.last_abort.reason == "link_lost" and ends_with_stop_and_brake(wire)


def test_operator_stop_from_a_signal_handler_is_done_by_the_watchdog(rig):
    g, clock, wire = rig
    feed(g, clock)
    g.arm()
    g.request_operator_stop("SIGTERM received")
    assert g.armed                            # the handler itself writes nothing
    g.check(clock.now())
    assert g.last_abort.reason == "operator" and ends_with_stop_and_brake(wire)


def test_freshness_goes_by_the_base_timestamp_not_the_receive_time(rig):
    """A starved reader gets a report late: its age is counted from when the base made it."""
    g, clock, wire = rig
    for _ in range(3):                        # reports received 1 ms after they were made: offset known
        feed(g, clock)
        clock.t += 0.025
    g.arm()
    t_made = clock.now()
    feed(g, clock)                            # the last report of sonar 12 before it goes dead ...
    s = [1.5] * 24
    others = set(range(24)) - {11}
    clock.t += 0.3                            # ... received by the starved reader 0.3 s late
    g.on_packet(sonar_packet(s, only=others, ts=us(t_made)), clock.now())
    g.on_packet(sonar_packet(s, only={11}, ts=us(t_made)), clock.now())
    while clock.now() < t_made + TH.sonar_stale_s - 0.02:
        clock.t += 0.02
        feed(g, clock, skip=("sonar",))
        g.on_packet(sonar_packet(s, only=others, ts=us(clock.now())), clock.now())
        assert g.command(0.0, 0.1, g.begin_period())[0]
    clock.t = t_made + TH.sonar_stale_s + 0.005   # by receive time it is only 0.205 s old
    n = len(wire.motion())
    assert not g.command(0.0, 0.1, g.begin_period())[0]
    ab = g.last_abort
    assert g.tripped and "sonar 12 stale" in ab.detail
    assert ab.t_detect == pytest.approx(t_made + TH.sonar_stale_s, abs=1e-6)
    assert len(wire.motion()) == n and ends_with_stop_and_brake(wire)


@pytest.mark.parametrize("ts_of", [lambda t: 0, lambda t: us(t) // 1000, lambda t: us(t) * 10,
                                   lambda t: us(t) + 3_000_000_000])
def test_no_base_clock_makes_data_look_fresher_than_its_receive_time(rig, ts_of):
    """Frozen, slow, fast or far-off base clocks: never a later data time than the receive time."""
    g, clock, wire = rig
    for k in range(40):
        t = clock.now()
        g.on_packet(r.Framer().feed(r.mot_report(0, 0, 0, ts_of(t)))[0], t)
        assert g.sensors.odo_t[0] <= t
        clock.t += 0.025 + 0.01 * (k % 3)
    t_last = g.sensors.odo_t[0]
    clock.t += TH.odometry_stale_s
    feed(g, clock, skip=("odo",))
    assert g.stale(clock.now()) is not None and clock.now() - t_last >= TH.odometry_stale_s


def test_base_timestamps_unwrap_across_32_bits(rig):
    g, clock, wire = rig
    clock.t = 4294.9                          # the microsecond counter wraps at 4294.967296 s
    for _ in range(8):
        feed(g, clock)
        g.check(clock.now())
        clock.t += 0.025
    g.arm()
    for _ in range(20):
        feed(g, clock)
        g.check(clock.now())
        assert g.command(0.0, 0.0, g.begin_period())[0]
        clock.t += 0.025
    assert g.armed and g.sensors.sonar_t.min() == pytest.approx(clock.now() - 0.025)


def test_frozen_sonar_while_moving(rig):
    g, clock, wire = rig
    feed(g, clock, dist=0)
    g.arm()
    dist = 0
    for k in range(10):
        clock.t += 0.1
        dist += int(0.01 * r.TRANS_UNITS_PER_M)
        feed(g, clock, dist=dist)             # identical ranges although the robot moves
        g.command(0.0, 0.1, g.begin_period())
    assert g.tripped and "frozen" in g.last_abort.detail


def test_frozen_values_while_standing_still_are_fine(rig):
    g, clock, wire = rig
    feed(g, clock)
    g.arm()
    for k in range(20):
        clock.t += 0.1
        feed(g, clock)
        assert g.command(0.0, 0.0, g.begin_period())[0]
    # it starts moving after standing still for 2 s: the window starts with the motion
    dist = 0
    for k in range(5):
        clock.t += 0.1
        dist += int(0.01 * r.TRANS_UNITS_PER_M)
        feed(g, clock, dist=dist)
        assert g.command(0.0, 0.1, g.begin_period())[0], k
    for k in range(3):
        clock.t += 0.1
        dist += int(0.01 * r.TRANS_UNITS_PER_M)
        feed(g, clock, dist=dist)
        g.command(0.0, 0.1, g.begin_period())
    assert g.tripped and "frozen" in g.last_abort.detail


def test_reposition_mode_relaxations(rig):
    g, clock, wire = rig
    s = [1.5] * 24
    s[0] = 0.30                               # something close behind (sonar 1 at 172.5 deg)
    feed(g, clock, sonar=s, bump=True)
    with pytest.raises(SafetyStop):
        g.arm("case")
    g.arm("reposition")                       # the pressed bumper is tolerated, the close sonar too
    assert g.command(0.698, 0.0, g.begin_period())[0]      # turn in place
    feed(g, clock, sonar=s, bump=True)
    assert g.armed
    assert g.command(0.0, 0.1, g.begin_period())[0]        # move away: obstacle behind does not abort
    feed(g, clock, sonar=s, bump=True)
    assert g.armed
    s2 = list(s)
    s2[11] = 0.35                             # now something in front
    g.on_packet(sonar_packet(s2, only={11}, ts=us(clock.now())), clock.now())
    assert g.tripped and g.last_abort.reason == "sonar_abort"
    g.arm("reposition")
    g.on_packet(r.Framer().feed(r.dio_report(0x45, 1, us(clock.now())))[0], clock.now())   # a newly pressed panel
    assert g.tripped and g.last_abort.reason == "bump"


def test_odometry_integration():
    clock, wire = FakeClock(), Wire()
    g = Guard(wire.write, clock, ROBOT, TH, start_pose=(1.0, 2.0, math.pi / 2))
    feed(g, clock, dist=1000, bear=5000)
    feed(g, clock, dist=1000 + 10300, bear=5000)           # 0.1 m straight ahead (north)
    np.testing.assert_allclose(g.sensors.pose, [1.0, 2.1, math.pi / 2], atol=1e-9)
    feed(g, clock, dist=11300, bear=5000 + 35000)           # turn 1 rad in place
    assert g.sensors.pose[2] == pytest.approx(math.pi / 2 + 1.0)
    feed(g, clock, dist=11300 - 2 ** 32 + 2 ** 32, bear=5000 + 35000)
    assert g.sensors.odo_dist_m == pytest.approx(0.1)


def test_no_echo_reads_as_maximum(rig):
    g, clock, wire = rig
    s = [None] * 24
    feed(g, clock, sonar=s)
    snap = g.snapshot()
    assert snap.complete and snap.no_echo.all() and (snap.sonar == ROBOT.sonar_limit_m).all()


def test_thresholds_are_validated():
    with pytest.raises(ValueError, match="sonar_stale_s"):
        GuardThresholds(sonar_stale_s=0)
