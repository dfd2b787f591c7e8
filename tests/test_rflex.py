"""rFLEX codec and framer: golden frames from the research notes, and fuzzing."""
from __future__ import annotations

import pytest
from hypothesis import given, settings, strategies as st

from gprobot.b21 import rflex as r

H = bytes.fromhex

# research/rflex-and-b21-serial.md 1.5 (byte-exact frames)
GOLDEN = {
    "trans_0.1": ("1b 02 02 00 07 0e 00 00 00 28 3c 00 00 c9 2c 00 00 75 30 01 be 1b 03",
                  lambda: r.axis_set_dir(r.TRANS_AXIS, r.m_to_raw(0.1), r.m_to_raw(0.5), r.STD_TRANS_TORQUE)),
    "rot_-0.3": ("1b 02 02 00 07 0e 01 00 00 29 04 00 01 86 a0 00 00 88 b8 00 30 1b 03",
                 lambda: r.axis_set_dir(r.ROT_AXIS, r.rad_to_raw(-0.3), r.STD_ROT_ACC, r.STD_ROT_TORQUE)),
    "odometry_on": ("1b 02 02 00 22 08 00 01 86 a0 00 00 00 03 0c 1b 03", lambda: r.odometry_request(100000)),
    "sonar_on": ("1b 02 04 04 00 0d 00 00 75 30 00 00 00 00 00 00 00 00 02 4a 1b 03", lambda: r.sonar_run(True)),
    "dio_on": ("1b 02 05 00 00 04 00 01 86 a0 26 1b 03", lambda: r.dio_request(100000)),
}


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_golden_frames(name):
    hexstr, build = GOLDEN[name]
    assert build() == H(hexstr)
    # and the framer decodes them back
    pkts = r.Framer().feed(H(hexstr))
    assert len(pkts) == 1 and pkts[0].data == H(hexstr)[6:-3]


def test_velocity_pair_and_units():
    frames = r.velocity(0.1, -0.3)
    assert frames == H(GOLDEN["trans_0.1"][0]) + H(GOLDEN["rot_-0.3"][0])
    cmds = [r.parse(p) for p in r.Framer().feed(frames)]
    assert cmds == [r.AxisCommand(0, 10300, 51500, 30000), r.AxisCommand(1, -10500, 100000, 35000)]
    assert r.m_to_raw(0.1) == 10300 and r.rad_to_raw(1.0) == 35000


def test_stop_is_zero_on_both_axes_and_brake_frames():
    cmds = [r.parse(p) for p in r.Framer().feed(r.stop())]
    assert [(c.axis, c.velocity_raw) for c in cmds] == [(0, 0), (1, 0)]
    assert r.brake_set() == H("1b 02 02 00 0b 00 09 1b 03")
    assert r.brake_release() == H("1b 02 02 00 0c 00 0e 1b 03")


def test_0x1b_is_kept_out_of_host_frames():
    # 0x1B in the velocity's highest or 3rd-highest byte: Player/ROS nudge it
    for raw in (0x1B0000, 0x1B, 0x1B1B, -0x1B00, 27 * 35000):
        frame = r.axis_set_dir(r.ROT_AXIS, raw, r.STD_ROT_ACC, r.STD_ROT_TORQUE)
        assert r.ESC not in frame[2:-2]
        cmd = r.parse(r.Framer().feed(frame)[0])
        assert abs(cmd.velocity_raw - raw) < 256 and (cmd.velocity_raw > 0) == (raw > 0)
    with pytest.raises(ValueError, match="0x1B"):
        r.encode(r.MOT_PORT, 0x1B)


def test_base_stuffs_0x1b_and_framer_unstuffs():
    frame = r.sonar_report([(0x1B, 0x1B1B)], timestamp=0x1B)
    assert b"\x1b\x00" in frame
    rep = r.parse(r.Framer().feed(frame)[0])
    assert rep.readings == ((0x1B, 0x1B1B),) and rep.timestamp == 0x1B


def test_reports_round_trip():
    fr = r.Framer()
    data = (r.mot_report(0, -123456, 10300, 77) + r.mot_report(1, 2 ** 31 + 5, -7, 78)
            + r.sonar_report([(0, 590), (16, 7380)], 99) + r.dio_report(0x41, 0x0003, 100)
            + r.sys_status_report(5, 2400, True))
    reps = [r.parse(p) for p in fr.feed(data)]
    assert reps[0] == r.MotReport(0, -123456, 10300, 0, 0, 77)
    assert reps[1].position_raw == -(2 ** 31) + 5          # 32-bit wrap
    assert reps[2].readings == ((0, 590), (16, 7380))
    assert reps[3].pressed and reps[3].bumper
    assert not r.DioReport(0x31, 0xF, 0).pressed            # heading-home index, not a bumper
    assert not r.DioReport(0x40, 0x10, 0).pressed           # only the low 4 bits count
    assert reps[4] == r.SysStatus(5, 2400, True)
    assert fr.errors == 0 and fr.packets == 5


def test_bad_layout_raises_report_error():
    with pytest.raises(r.ReportError):
        r.parse(r.Packet(r.DIO_PORT, r.DIO_REPORT, b"\x00\x01"))
    with pytest.raises(r.ReportError):
        r.parse(r.Packet(r.SONAR_PORT, r.SONAR_REPORT, b"\x00" * 9))
    assert r.parse(r.Packet(r.IR_PORT, 1, b"")) is None


def test_bad_checksum_is_counted_and_next_frame_recovered():
    good = r.dio_report(0x40, 1, 5)
    bad = bytearray(good)
    bad[-3] ^= 0x55                               # the checksum byte
    fr = r.Framer()
    pkts = fr.feed(bytes(bad) + b"\x00garbage" + good)
    assert len(pkts) == 1 and fr.bad_checksum == 1 and fr.junk_bytes > 0


def test_length_mismatch_and_restart_inside_frame():
    good = r.dio_report(0x40, 1, 5)
    fr = r.Framer()
    pkts = fr.feed(good[:8] + good)               # a frame cut off by the next start
    assert len(pkts) == 1 and fr.bad_frame == 1
    short = bytearray(good)
    short[5] = 9                                  # wrong length byte
    assert r.Framer().feed(bytes(short)) == []


single_st = st.one_of(
    st.builds(lambda a, d, t: r.dio_report(a, d, t), st.integers(0, 255), st.integers(0, 0xFFFF),
              st.integers(0, 2 ** 32 - 1)),
    st.builds(lambda rd, t: r.sonar_report(rd, t),
              st.lists(st.tuples(st.integers(0, 255), st.integers(0, 0xFFFF)), max_size=24),
              st.integers(0, 2 ** 32 - 1)),
    st.builds(lambda ax, p, v: r.mot_report(ax, p, v, 1), st.integers(0, 1),
              st.integers(-2 ** 31, 2 ** 31 - 1), st.integers(-2 ** 31, 2 ** 31 - 1)),
    st.builds(lambda v: r.axis_set_dir(0, v, 51500, 30000), st.integers(-10 ** 6, 10 ** 6)),
)
frames_st = st.one_of(single_st, st.builds(lambda v, w: r.velocity(v, w), st.floats(-1, 1), st.floats(-2, 2)))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600))
def test_random_bytes_never_crash(data):
    fr = r.Framer()
    for p in fr.feed(data):
        assert len(p.data) <= r.MAX_DATA
        try:
            r.parse(p)
        except r.ReportError:
            pass


@settings(max_examples=200, deadline=None)
@given(st.lists(frames_st, min_size=1, max_size=6), st.data())
def test_frames_survive_any_chunking(frames, data):
    stream = b"".join(frames)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=8)))
    fr = r.Framer()
    out = []
    prev = 0
    for c in cuts + [len(stream)]:
        out += fr.feed(stream[prev:c])
        prev = c
    expected = [p for f in frames for p in r.Framer().feed(f)]
    assert out == expected and fr.errors == 0 and fr.junk_bytes == 0


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300), single_st)
def test_resynchronises_after_garbage(garbage, frame):
    pkts = r.Framer().feed(garbage + frame)
    assert pkts and pkts[-1] == r.Framer().feed(frame)[0]


@settings(max_examples=300, deadline=None)
@given(single_st, st.integers(0, 10 ** 6), st.integers(1, 255))
def test_corrupted_frame_is_dropped_or_counted(frame, pos, flip):
    bad = bytearray(frame)
    i = pos % len(bad)
    bad[i] ^= flip
    fr = r.Framer()
    pkts = fr.feed(bytes(bad))
    good = r.Framer().feed(frame)[0]
    # the XOR checksum catches any single changed byte: the original never comes out
    assert good not in pkts and len(pkts) <= 1
    # and the next good frame still does
    assert fr.feed(frame)[-1] == good


@settings(max_examples=200, deadline=None)
@given(single_st, st.integers(0, 10 ** 6))
def test_truncated_frame_yields_nothing_then_recovers(frame, pos):
    cut = frame[: pos % len(frame)]
    fr = r.Framer()
    assert fr.feed(cut) == []
    good = r.dio_report(0x40, 1, 2)
    assert fr.feed(good)[-1] == r.Framer().feed(good)[0]
