"""The transport: an rFLEX byte stream over any pyserial URL, with a reader thread.

``Link(url)`` opens the port with :func:`serial.serial_for_url` (a device
path such as ``/dev/ttyUSB0``, a pty slave, ``socket://127.0.0.1:PORT``,
``spy://...?file=...`` for tracing a first hardware session), at 115200 8N1,
no flow control, exclusive access (POSIX ``flock``), a read timeout and a
write timeout (research 1.1, 3.1, 4.6).

The read and write timeouts are wall-clock I/O bounds and are not scaled by
the clock's time scale.  pyserial 3.5's POSIX ``write`` raises ``Write
timeout`` when its deadline has passed even after ``os.write`` wrote
everything (serialposix.py ``write``), so a process starved for longer than
the timeout read as a lost link; for ports with a file descriptor (devices,
ptys; not ``spy://``, which traces in its ``write``) :meth:`Link.write` therefore runs its own deadline
loop on the fd and times out only when the line really does not take the bytes.

The reader thread feeds the bytes through :class:`rflex.Framer` and hands each
packet with its receive time to ``on_packet``; a growth of the framer's error
count goes to ``on_bad``; any I/O error (a disconnect, EOF on a socket, EIO on
a pty) ends the thread and calls ``on_lost`` once.  As in pyserial's
``ReaderThread``, the port I/O and the user callbacks have separate ``try``
blocks, so a failing callback cannot look like a lost link and vice versa.

On a :class:`gprobot.b21.lockstep.VirtualClock` (a ``lockstep://`` URL, an
emulator in the same process) there is no reader thread: :meth:`Link.poll`
runs after every emulator tick and hands over everything the base sent, so
the bridge has had each report before the base goes on.

Raises: :class:`gprobot.errors.UsageError` when the port cannot be opened
(a wrong URL, no such device, busy); :class:`LinkError` when writing fails.
"""
from __future__ import annotations

import os
import select
import threading
import time
from typing import Callable

import serial

from ..errors import UsageError
from . import rflex
from . import lockstep
from .guards import Clock

BAUD = 115200      # research 1.1


class LinkError(IOError):
    """Writing to the link failed (timeout, disconnect, closed)."""


class Link:
    def __init__(self, url: str, clock: Clock, on_packet: Callable[[rflex.Packet, float], None],
                 on_bad: Callable[[int, float, str], None], on_lost: Callable[[BaseException, float], None],
                 read_timeout_s: float = 0.02, write_timeout_s: float = 0.05, exclusive: bool = True):
        self.url = url
        self.clock = clock
        self.framer = rflex.Framer()
        self._on_packet, self._on_bad, self._on_lost = on_packet, on_bad, on_lost
        self._wlock = threading.Lock()
        self._closing = threading.Event()
        self._lost = False
        self.bytes_in = 0
        self.bytes_out = 0
        self.callback_errors = 0
        self._write_timeout_s = write_timeout_s
        self._hook = None
        if url.startswith(lockstep.SCHEME):
            self.serial = lockstep.open_host(url)
            self._plain_posix = False
            self._thread = None
            return
        try:
            ser = serial.serial_for_url(url, do_not_open=True, baudrate=BAUD, bytesize=serial.EIGHTBITS,
                                        parity=serial.PARITY_NONE, stopbits=serial.STOPBITS_ONE,
                                        xonxoff=False, rtscts=False, dsrdtr=False,
                                        timeout=read_timeout_s, write_timeout=write_timeout_s,
                                        exclusive=exclusive)   # POSIX flock; ignored by socket://
            ser.open()
        except ValueError as exc:
            raise UsageError(f"bad port {url!r}: {exc}") from None
        except serial.SerialException as exc:
            msg = str(exc)
            if "exclusively lock" in msg:
                raise UsageError(f"port {url} is busy (another process holds it)") from None
            raise UsageError(f"cannot open port {url}: {msg}") from None
        self.serial = ser
        # a plain POSIX port (not spy://, whose write() does the tracing): our own write loop
        self._plain_posix = type(ser).__module__ == "serial.serialposix"
        self._thread = threading.Thread(target=self._read_loop, name="b21-link-reader", daemon=True)

    def start(self) -> None:
        if self._thread is None:                      # lockstep: drained after every base tick
            if self._hook is None:
                self._hook = self.clock.after_each(self.poll)
            return
        self._thread.start()

    def poll(self, t: float | None = None) -> None:
        """Lockstep: read and dispatch everything waiting (no thread)."""
        if self._closing.is_set() or self._lost:
            return
        ser = self.serial
        try:
            n = ser.in_waiting
            data = ser.read(n) if n else (ser.read(1) if ser.line.closed else b"")
        except Exception as exc:  # noqa: BLE001 - a closed line ends the link
            self._lost = True
            self._on_lost(exc, self.clock.now())
            return
        if data:
            self._dispatch(data, self.clock.now())

    @property
    def lost(self) -> bool:
        return self._lost

    def _read_loop(self) -> None:
        ser = self.serial
        err: BaseException | None = None
        while not self._closing.is_set():
            try:
                data = ser.read(ser.in_waiting or 1)
            except Exception as exc:  # noqa: BLE001 - any port error ends the link
                err = exc
                break
            if not data:
                continue
            self._dispatch(data, self.clock.now())
        if err is not None and not self._closing.is_set():
            self._lost = True
            self._on_lost(err, self.clock.now())

    def _dispatch(self, data: bytes, t: float) -> None:
        self.bytes_in += len(data)
        before = self.framer.errors
        pkts = self.framer.feed(data)
        try:
            bad = self.framer.errors - before
            if bad:
                self._on_bad(bad, t, "framing/checksum")
            for p in pkts:
                self._on_packet(p, t)
        except Exception:  # noqa: BLE001 - a callback bug must not kill the reader
            self.callback_errors += 1

    def write(self, data: bytes) -> None:
        """Write all of ``data`` within ``write_timeout_s`` or raise :class:`LinkError`."""
        if self._lost:
            raise LinkError("link is lost")
        with self._wlock:
            try:
                fd = getattr(self.serial, "fd", None) if self._plain_posix else None
                n = self._write_fd(fd, data) if isinstance(fd, int) else self.serial.write(data)
                self.bytes_out += len(data)
            except Exception as exc:  # noqa: BLE001
                self._lost = True
                raise LinkError(f"write to {self.url} failed: {exc}") from exc
        if n is not None and n != len(data):
            self._lost = True
            raise LinkError(f"short write to {self.url}: {n} of {len(data)} bytes")

    def _write_fd(self, fd: int, data: bytes) -> int:
        # our own deadline loop on the (non-blocking) POSIX fd: unlike pyserial 3.5 it never
        # reports a timeout for bytes that were all written
        deadline = time.monotonic() + self._write_timeout_s
        view = memoryview(data)
        while view:
            try:
                view = view[os.write(fd, view):]
                continue
            except (BlockingIOError, InterruptedError):
                pass
            left = deadline - time.monotonic()
            if left <= 0:
                raise serial.SerialTimeoutException("Write timeout (the line does not take the bytes)")
            select.select([], [fd], [], left)
        return len(data)

    def close(self) -> None:
        """Stop the reader, then close the port; safe to call twice."""
        if self._closing.is_set():
            return
        self._closing.set()
        if self._hook is not None:
            self.clock.cancel(self._hook)
            self._hook = None
        try:
            self.serial.cancel_read()
        except Exception:  # noqa: BLE001 - not every URL handler supports it
            pass
        if self._thread is not None and self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)
        try:
            self.serial.close()
        except Exception:  # noqa: BLE001
            pass
