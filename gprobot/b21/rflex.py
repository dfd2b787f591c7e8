"""The rFLEX protocol of the RWI B21r base: a pure codec and framer (no port).

Bytes in, packets out, and back.  Nothing here touches a port or a clock, so
all of it is tested by feeding bytes (``tests/test_rflex.py``).  The facts and
their sources (Player's ``rflex`` driver, the ROS ``rflex`` package, CARMEN)
are in ``docs/rflex.md``; the section numbers below are its sections.

Frame (1.2)::

    1B 02 | port | id | opcode | len | data[len] | xor | 1B 03

``xor`` = XOR of the bytes from ``port`` to the end of ``data``; multi-byte
fields are big-endian.  The base sends a literal 0x1B inside a frame as
``1B 00`` (ROS ``readData``); ``1B 01`` is dropped (ROS: "Ignore SOHs").  No
public driver escapes on send and the firmware is reported to misparse a bare
0x1B, so :func:`encode` refuses host frames that would contain 0x1B between
``port`` and ``xor``, and the velocity builder nudges the value by one raw unit
until none does (Player/ROS "workaround for stupid hardware bug").

:class:`Framer` never raises on any input: a frame with a bad length, a bad
checksum or a broken escape is dropped and counted, and the framer
resynchronises on the next ``1B 02``.

Raises: ``ValueError`` for arguments that cannot be encoded (out of range,
unavoidable 0x1B); parsers raise :class:`ReportError` (a ``ValueError``) for a
well-framed packet whose payload does not have the layout of its opcode.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Iterable

ESC, NUL, SOH, STX, ETX = 0x1B, 0x00, 0x01, 0x02, 0x03

# ports (1.3)
SYS_PORT, MOT_PORT, JSTK_PORT, SONAR_PORT, DIO_PORT, IR_PORT = 1, 2, 3, 4, 5, 6
# opcodes (1.4)
SYS_STATUS = 1
MOT_AXIS_SET_DIR = 7
MOT_SET_DEFAULTS = 10
MOT_BRAKE_SET = 11
MOT_BRAKE_RELEASE = 12
MOT_SYSTEM_REPORT = 33
MOT_SYSTEM_REPORT_REQ = 34
SONAR_RUN = 0
SONAR_REPORT = 2
DIO_REPORTS_REQ = 0
DIO_REPORT = 1

TRANS_AXIS, ROT_AXIS = 0, 1                 # 1.4: "0 - translation, 1 - rotation"
STD_TRANS_TORQUE = 30000                    # 1.4 (Player rflex-info.h)
STD_ROT_ACC = 100000                        # 1.4
STD_ROT_TORQUE = 35000                      # 1.4

# B21r unit conversions (1.7)
TRANS_UNITS_PER_M = 103000.0                # odo_distance_conversion
ROT_UNITS_PER_RAD = 35000.0                 # odo_angle_conversion
SONAR_UNITS_PER_M = 1476.0                  # range_distance_conversion
SONAR_NO_ECHO_RAW = 32766                   # CARMEN maps this raw value to "no echo" (1.6)
DEFAULT_TRANS_ACC_MPS2 = 0.5                # Player B21r cfg default_trans_acceleration
DEFAULT_REPORT_PERIOD_US = 100000           # every public driver; unit assumed us (unverified, 1.5)
SONAR_ECHO_DELAY_US = 30000                 # B21r cfgs (1.5)

# B21r bumpers: DIO addresses 0x40..0x4D, pressed when data & 0x0F (1.6)
BUMPER_ADDR_MIN, BUMPER_ADDR_MAX = 0x40, 0x4D
BUMPER_MASK = 0x0F

MAX_DATA = 255
_U32 = struct.Struct(">I")


class ReportError(ValueError):
    """A well-framed packet whose payload does not fit its opcode's layout."""


@dataclass(frozen=True)
class Packet:
    """One decoded rFLEX packet (checksum verified, escapes removed)."""

    port: int
    opcode: int
    data: bytes = b""
    pkt_id: int = 0


def checksum(body: bytes) -> int:
    """XOR of ``port .. end of data`` (1.2: ``computeCRC(&cmd[2], len+4)``)."""
    c = 0
    for b in body:
        c ^= b
    return c


def encode(port: int, opcode: int, data: bytes = b"", pkt_id: int = 0, stuff: bool = False) -> bytes:
    """One frame.  ``stuff=False`` (host side): refuse any 0x1B inside the frame.

    ``stuff=True`` (what the base sends): write each inner 0x1B as ``1B 00``.
    """
    data = bytes(data)
    for name, v in (("port", port), ("opcode", opcode), ("pkt_id", pkt_id)):
        if not 0 <= int(v) <= 255:
            raise ValueError(f"{name} must be a byte, got {v!r}")
    if len(data) > MAX_DATA:
        raise ValueError(f"rFLEX data is at most {MAX_DATA} bytes, got {len(data)}")
    body = bytes((port, pkt_id, opcode, len(data))) + data
    inner = body + bytes((checksum(body),))
    if stuff:
        inner = inner.replace(b"\x1b", b"\x1b\x00")
    elif ESC in inner:
        raise ValueError(f"host frame would contain 0x1B (port {port} opcode {opcode} data {data.hex()}): "
                         "the base misparses it; change the value")
    return b"\x1b\x02" + inner + b"\x1b\x03"


def has_escape(port: int, opcode: int, data: bytes, pkt_id: int = 0) -> bool:
    body = bytes((port, pkt_id, opcode, len(data))) + bytes(data)
    return ESC in body or checksum(body) == ESC


# --- host -> base commands (1.5) ---------------------------------------------------
def _axis_data(axis: int, velocity_raw: int, acc_raw: int, torque_raw: int) -> bytes:
    return struct.pack(">BIIIB", axis, abs(velocity_raw), acc_raw, torque_raw, 0 if velocity_raw < 0 else 1)


def axis_set_dir(axis: int, velocity_raw: int, acc_raw: int, torque_raw: int) -> bytes:
    """``MOT_AXIS_SET_DIR`` for one axis; the velocity is nudged toward zero by
    1 raw unit at a time (then away) until no 0x1B is in the frame (1.2)."""
    if axis not in (TRANS_AXIS, ROT_AXIS):
        raise ValueError(f"axis must be 0 (translation) or 1 (rotation), got {axis!r}")
    for name, v in (("acceleration", acc_raw), ("torque", torque_raw)):
        if not 0 <= v < 2 ** 32:
            raise ValueError(f"{name} must fit an unsigned 32-bit field, got {v}")
    if abs(velocity_raw) >= 2 ** 31:
        raise ValueError(f"velocity {velocity_raw} does not fit 32 bits")
    step = -1 if velocity_raw > 0 else 1
    for k in range(0, 512 if velocity_raw else 1):
        for v in ((velocity_raw + step * k, velocity_raw - step * k) if k else (velocity_raw,)):
            if v != 0 and (v > 0) != (velocity_raw > 0):
                continue        # never flip the direction to dodge 0x1B
            data = _axis_data(axis, v, acc_raw, torque_raw)
            if not has_escape(MOT_PORT, MOT_AXIS_SET_DIR, data):
                return encode(MOT_PORT, MOT_AXIS_SET_DIR, data)
    raise ValueError(f"cannot encode velocity {velocity_raw} without 0x1B; change acceleration or torque")


def m_to_raw(m: float) -> int:
    return int(round(m * TRANS_UNITS_PER_M))


def rad_to_raw(rad: float) -> int:
    return int(round(rad * ROT_UNITS_PER_RAD))


def velocity(speed_mps: float, turn_rps: float, trans_acc_mps2: float = DEFAULT_TRANS_ACC_MPS2) -> bytes:
    """Translation then rotation ``MOT_AXIS_SET_DIR`` frames, as Player sends them (1.5).

    Positive rotation = counter-clockwise (spec); the direction byte is 1 for
    ``>= 0`` (``sgn()``).  Whether the base's direction 1 is CCW is unverified.
    """
    if not (math.isfinite(speed_mps) and math.isfinite(turn_rps) and math.isfinite(trans_acc_mps2)):
        raise ValueError(f"velocity must be finite, got speed {speed_mps!r}, turn {turn_rps!r}")
    return (axis_set_dir(TRANS_AXIS, m_to_raw(speed_mps), m_to_raw(trans_acc_mps2), STD_TRANS_TORQUE)
            + axis_set_dir(ROT_AXIS, rad_to_raw(turn_rps), STD_ROT_ACC, STD_ROT_TORQUE))


def stop(trans_acc_mps2: float = DEFAULT_TRANS_ACC_MPS2) -> bytes:
    """Zero velocity on both axes (Player ``rflex_stop_robot``)."""
    return velocity(0.0, 0.0, trans_acc_mps2)


def brake_set() -> bytes:
    return encode(MOT_PORT, MOT_BRAKE_SET)


def brake_release() -> bytes:
    return encode(MOT_PORT, MOT_BRAKE_RELEASE)


def motion_set_defaults() -> bytes:
    return encode(MOT_PORT, MOT_SET_DEFAULTS)


def odometry_request(period_us: int = DEFAULT_REPORT_PERIOD_US) -> bytes:
    """``MOT_SYSTEM_REPORT_REQ``: period, axis mask 3 (both axes); period 0 = off."""
    return encode(MOT_PORT, MOT_SYSTEM_REPORT_REQ, struct.pack(">II", period_us, 3 if period_us else 0))


def dio_request(period_us: int = DEFAULT_REPORT_PERIOD_US) -> bytes:
    return encode(DIO_PORT, DIO_REPORTS_REQ, _U32.pack(period_us))


def sonar_run(on: bool = True, echo_delay_us: int = SONAR_ECHO_DELAY_US, ping_delay_us: int = 0,
              set_delay_us: int = 0) -> bytes:
    """``SONAR_RUN`` (port 4, id 4, as Player): mode 2 = on, 0 = off."""
    data = struct.pack(">IIIB", echo_delay_us, ping_delay_us, set_delay_us, 2 if on else 0)
    return encode(SONAR_PORT, SONAR_RUN, data, pkt_id=4)


def sys_status_request() -> bytes:
    return encode(SYS_PORT, SYS_STATUS)


# --- base -> host reports (1.6) ----------------------------------------------------
@dataclass(frozen=True)
class AxisCommand:
    axis: int
    velocity_raw: int      # signed
    acc_raw: int
    torque_raw: int


@dataclass(frozen=True)
class MotReport:
    axis: int
    position_raw: int      # axis 0: distance, axis 1: bearing (signed 32 bit)
    velocity_raw: int
    acc_raw: int
    torque_raw: int
    timestamp: int
    rv: int = 0


@dataclass(frozen=True)
class SonarReport:
    readings: tuple        # ((raw_id, raw_range), ...)
    timestamp: int
    rv: int = 0


@dataclass(frozen=True)
class DioReport:
    address: int
    data: int
    timestamp: int

    @property
    def bumper(self) -> bool:
        return BUMPER_ADDR_MIN <= self.address <= BUMPER_ADDR_MAX

    @property
    def pressed(self) -> bool:
        return self.bumper and (self.data & BUMPER_MASK) != 0


@dataclass(frozen=True)
class SysStatus:
    timestamp: int
    voltage_raw: int
    brake: bool


def mot_report(axis: int, position_raw: int, velocity_raw: int, timestamp: int,
               acc_raw: int = 0, torque_raw: int = 0, rv: int = 0) -> bytes:
    data = struct.pack(">IIBiiII", rv & 0xFFFFFFFF, timestamp & 0xFFFFFFFF, axis,
                       _wrap32(position_raw), _wrap32(velocity_raw), acc_raw, torque_raw)
    return encode(MOT_PORT, MOT_SYSTEM_REPORT, data, stuff=True)


def sonar_report(readings: Iterable[tuple[int, int]], timestamp: int, rv: int = 0) -> bytes:
    body = b"".join(struct.pack(">BH", i, r) for i, r in readings)
    return encode(SONAR_PORT, SONAR_REPORT, _U32.pack(rv) + _U32.pack(timestamp & 0xFFFFFFFF) + body,
                  stuff=True)


def dio_report(address: int, data: int, timestamp: int) -> bytes:
    return encode(DIO_PORT, DIO_REPORT, struct.pack(">IBH", timestamp & 0xFFFFFFFF, address, data), stuff=True)


def sys_status_report(timestamp: int, voltage_raw: int, brake: bool) -> bytes:
    return encode(SYS_PORT, SYS_STATUS, struct.pack(">IIB", timestamp & 0xFFFFFFFF, voltage_raw, int(brake)),
                  stuff=True)


def _wrap32(v: int) -> int:
    return ((int(v) + 2 ** 31) % 2 ** 32) - 2 ** 31


def parse(pkt: Packet):
    """Decode a packet into a report/command dataclass, or return None for packets we do not use."""
    d = pkt.data
    key = (pkt.port, pkt.opcode)
    if key == (MOT_PORT, MOT_SYSTEM_REPORT):
        if len(d) != 25:
            raise ReportError(f"MOT_SYSTEM_REPORT has {len(d)} data bytes, expected 25")
        rv, ts, axis, pos, vel, acc, trq = struct.unpack(">IIBiiII", d)
        if axis not in (TRANS_AXIS, ROT_AXIS):
            raise ReportError(f"MOT_SYSTEM_REPORT for unknown axis {axis}")
        return MotReport(axis, pos, vel, acc, trq, ts, rv)
    if key == (SONAR_PORT, SONAR_REPORT):
        if len(d) < 8 or (len(d) - 8) % 3:
            raise ReportError(f"SONAR_REPORT has {len(d)} data bytes, expected 8 + 3k")
        rv, ts = struct.unpack_from(">II", d)
        readings = tuple(struct.unpack_from(">BH", d, 8 + 3 * k) for k in range((len(d) - 8) // 3))
        return SonarReport(readings, ts, rv)
    if key == (DIO_PORT, DIO_REPORT):
        if len(d) != 7:
            raise ReportError(f"DIO_REPORT has {len(d)} data bytes, expected 7")
        ts, addr, val = struct.unpack(">IBH", d)
        return DioReport(addr, val, ts)
    if key == (SYS_PORT, SYS_STATUS) and len(d) == 9:
        ts, volt, brake = struct.unpack(">IIB", d)
        return SysStatus(ts, volt, bool(brake))
    if key == (MOT_PORT, MOT_AXIS_SET_DIR):
        if len(d) != 14:
            raise ReportError(f"MOT_AXIS_SET_DIR has {len(d)} data bytes, expected 14")
        axis, vel, acc, trq, direction = struct.unpack(">BIIIB", d)
        if axis not in (TRANS_AXIS, ROT_AXIS) or direction not in (0, 1):
            raise ReportError(f"MOT_AXIS_SET_DIR with axis {axis} direction {direction}")
        return AxisCommand(axis, vel if direction else -vel, acc, trq)
    return None


# --- the framer ----------------------------------------------------------------
_HUNT, _HUNT_ESC, _BODY, _BODY_ESC = range(4)


class Framer:
    """Bytes in, verified :class:`Packet` s out; never raises on any input.

    Counters: ``packets`` (good), ``bad_checksum``, ``bad_frame`` (wrong
    length, broken escape, restart inside a frame, overlong), ``junk_bytes``
    (bytes skipped between frames) and ``junk_runs`` (runs of them: a clean
    stream has none).  ``errors`` = bad_checksum + bad_frame + junk_runs.
    """

    def __init__(self) -> None:
        self._state = _HUNT
        self._buf = bytearray()
        self.packets = 0
        self.bad_checksum = 0
        self.bad_frame = 0
        self.junk_bytes = 0
        self.bare_escapes = 0     # 0x1B not followed by an escape code (an unstuffed sender)
        self.junk_runs = 0
        self._in_junk = False

    @property
    def errors(self) -> int:
        return self.bad_checksum + self.bad_frame + self.junk_runs

    def reset(self) -> None:
        self._state = _HUNT
        self._buf.clear()

    def feed(self, data: bytes) -> list[Packet]:
        out: list[Packet] = []
        buf = self._buf
        st = self._state
        for b in bytes(data):
            if st == _HUNT:
                if b == ESC:
                    st = _HUNT_ESC
                else:
                    self._junk(1)
            elif st == _HUNT_ESC:
                if b == STX:
                    buf.clear()
                    self._in_junk = False
                    st = _BODY
                elif b != ESC:
                    self._junk(2)
                    st = _HUNT
                else:
                    self._junk(1)
            elif st == _BODY:
                if b == ESC:
                    st = _BODY_ESC
                else:
                    buf.append(b)
                    if len(buf) > MAX_DATA + 5:
                        self.bad_frame += 1
                        st = _HUNT
            else:  # _BODY_ESC
                if b == NUL:                    # stuffed literal 0x1B
                    buf.append(ESC)
                    st = _BODY
                elif b == SOH:                  # ROS: "Ignore SOHs by deleting them"
                    st = _BODY
                elif b == ETX:
                    pkt = self._finish(buf)
                    if pkt is not None:
                        out.append(pkt)
                    st = _HUNT
                elif b == STX:                  # a new frame starts inside this one
                    self.bad_frame += 1
                    buf.clear()
                    st = _BODY
                elif b == ESC:                  # bare 0x1B in data, then maybe an escape
                    buf.append(ESC)
                    self.bare_escapes += 1
                    st = _BODY_ESC
                else:                           # bare 0x1B (unstuffed base): keep both
                    buf.append(ESC)
                    buf.append(b)
                    self.bare_escapes += 1
                    st = _BODY
                if st == _BODY and len(buf) > MAX_DATA + 5:
                    self.bad_frame += 1
                    st = _HUNT
        self._state = st
        return out

    def _junk(self, n: int) -> None:
        self.junk_bytes += n
        if not self._in_junk:
            self._in_junk = True
            self.junk_runs += 1

    def _finish(self, buf: bytearray) -> Packet | None:
        if len(buf) < 5 or len(buf) != buf[3] + 5:
            self.bad_frame += 1
            return None
        if checksum(buf[:-1]) != buf[-1]:
            self.bad_checksum += 1
            return None
        self.packets += 1
        return Packet(port=buf[0], opcode=buf[2], data=bytes(buf[4:-1]), pkt_id=buf[1])
