"""Lockstep: the emulated base and the bridge on one virtual clock, in one process, in one thread.

Real bases run in real time (:class:`gprobot.b21.guards.Clock`, threads).  An
emulated base does not have to: with a :class:`VirtualClock` nothing runs by
itself.  The emulator's ticks, the link's reader and the guard's watchdog are
tasks on the clock, and time advances only when the one thread sleeps or
waits (``clock.sleep``, ``clock.wait``).  After each emulator tick the link
reads what the base sent, so the bridge has had every report before the base
goes on (the "lockstep"); a host write reaches the base at the same instant.
A run then takes as long as the machine needs and gives the same result on
any machine under any load: load cannot trip a guard or change a result.

The pairing is modelled on python-can's virtual bus (style.md 2): an
emulator with ``transport="lockstep"`` opens a channel and its ``start()``
returns a ``lockstep://emu-N`` URL; a :class:`~gprobot.b21.bridge.Bridge`
given that URL gets the channel's host end and its clock.  For the command
line and ``evolve --robot``, ``emulate://ENV?key=value&...`` (see
:func:`parse_emulate_url`) makes the emulator and the pairing in one step.

A host stall (a starved process) is :meth:`VirtualClock.stall`: the base runs
on while nothing of the host runs; then the reader gets the backlog first,
then the watchdog, then the caller - as a starved process wakes up.
"""
from __future__ import annotations

import itertools
import math
import threading
from dataclasses import dataclass
from urllib.parse import parse_qs, urlsplit

import serial

from ..errors import UsageError

SCHEME = "lockstep://"
EMULATE = "emulate://"


class _Task:
    __slots__ = ("period", "t0", "k", "fn", "order", "host", "seq", "due")

    def __init__(self, period, t0, fn, order, host, seq):
        self.period, self.t0, self.k, self.fn = period, t0, 0, fn
        self.order, self.host, self.seq = order, host, seq
        self.due = t0


class VirtualClock:
    """Robot time that advances only when the caller sleeps or waits; runs the tasks due meanwhile.

    Tasks (:meth:`every`) run in time order, ties by ``order`` then by
    registration; after each task the ``after_each`` hooks run (the link's
    reader).  ``host`` tasks and hooks are suppressed during :meth:`stall`.
    """

    virtual = True
    scale = math.inf

    def __init__(self, t0: float = 0.0):
        self._now = float(t0)
        self._tasks: list[_Task] = []
        self._hooks: list = []
        self._seq = itertools.count()
        self._busy = False
        self._paused = False

    def now(self) -> float:
        return self._now

    def every(self, period_s: float, fn, order: int = 0, host: bool = False, start: float | None = None):
        """Call ``fn(t)`` at ``start`` (default now) and every ``period_s`` after; returns a handle."""
        if not period_s > 0:
            raise ValueError(f"task period must be > 0, got {period_s!r}")
        t = self._now if start is None else float(start)
        task = _Task(float(period_s), t, fn, order, host, next(self._seq))
        self._tasks.append(task)
        return task

    def after_each(self, fn) -> object:
        """Call ``fn(t)`` after every task (a reader draining what the task produced)."""
        self._hooks.append(fn)
        return fn

    def cancel(self, handle) -> None:
        if handle in self._tasks:
            self._tasks.remove(handle)
        if handle in self._hooks:
            self._hooks.remove(handle)

    def sleep(self, robot_s: float) -> None:
        self._advance(self._now + max(0.0, robot_s), None)

    def sleep_until(self, t: float) -> None:
        self._advance(max(self._now, t), None)

    def wait(self, event: threading.Event, robot_s: float) -> bool:
        """Advance up to ``robot_s``, returning early (True) once ``event`` is set by a task."""
        return self._advance(self._now + max(0.0, robot_s), event)

    def stall(self, robot_s: float) -> None:
        """The host does not run for ``robot_s``: only base tasks run; then the host catches up."""
        self._paused = True
        try:
            self._advance(self._now + max(0.0, robot_s), None)
        finally:
            self._paused = False
        for h in list(self._hooks):          # the reader gets the backlog first ...
            h(self._now)
        for task in [x for x in self._tasks if x.host and x.due <= self._now]:
            self._run(task)                  # ... then the watchdog, once (missed ticks are skipped)

    def _run(self, task: _Task) -> None:
        task.fn(self._now)
        while task.due <= self._now:         # integer steps: no drift from adding floats
            task.k += 1
            task.due = task.t0 + task.k * task.period

    def _advance(self, t_end: float, event) -> bool:
        if self._busy:
            raise RuntimeError("VirtualClock: a task may not sleep or wait (it would advance time inside a tick)")
        self._busy = True
        try:
            while event is None or not event.is_set():
                best = None
                for task in self._tasks:
                    if task.due > t_end or (self._paused and task.host):
                        continue
                    if best is None or (task.due, task.order, task.seq) < (best.due, best.order, best.seq):
                        best = task
                if best is None:
                    break
                self._now = max(self._now, best.due)
                self._run(best)
                if not self._paused:
                    for h in list(self._hooks):
                        h(self._now)
            else:
                return True
            self._now = max(self._now, t_end)
            return event is not None and event.is_set()
        finally:
            self._busy = False


class Line:
    """An in-memory serial line: the base writes into ``to_host``; a host write calls ``on_base_rx``."""

    def __init__(self, clock: VirtualClock):
        self.clock = clock
        self.to_host = bytearray()
        self.on_base_rx = None
        self.closed = False
        self.host_open = False


class HostPort:
    """The host's end of a :class:`Line`, with the part of pyserial's interface the link uses."""

    def __init__(self, line: Line, url: str):
        self.line = line
        self.url = url
        self.is_open = True

    @property
    def in_waiting(self) -> int:
        return len(self.line.to_host)

    def read(self, n: int = 1) -> bytes:
        buf = self.line.to_host
        if not buf:
            if self.line.closed:
                raise serial.SerialException(f"{self.url}: the line is closed")
            return b""
        data = bytes(buf[:n])
        del buf[:n]
        return data

    def read_all(self) -> bytes:
        return self.read(len(self.line.to_host) or 1)

    def write(self, data: bytes) -> int:
        if self.line.closed or not self.is_open:
            raise serial.SerialException(f"{self.url}: the line is closed")
        if self.line.on_base_rx is not None:
            self.line.on_base_rx(bytes(data), self.line.clock.now())
        return len(data)

    def reset_input_buffer(self) -> None:
        self.line.to_host.clear()

    def cancel_read(self) -> None:
        pass

    def close(self) -> None:
        if self.is_open:
            self.is_open = False
            self.line.host_open = False


_CHANNELS: dict[str, Line] = {}
_COUNTER = itertools.count(1)


def open_channel(clock: VirtualClock) -> tuple[str, Line]:
    """A new channel on ``clock``; returns its ``lockstep://`` URL and the line."""
    if not getattr(clock, "virtual", False):
        raise ValueError("a lockstep channel needs a VirtualClock")
    url = f"{SCHEME}emu-{next(_COUNTER)}"
    line = Line(clock)
    _CHANNELS[url] = line
    return url, line


def close_channel(url: str) -> None:
    line = _CHANNELS.pop(url, None)
    if line is not None:
        line.closed = True


def open_host(url: str) -> HostPort:
    """The host end of a channel (exclusive, as a serial port); UsageError if there is none or it is busy."""
    line = _CHANNELS.get(url)
    if line is None:
        raise UsageError(f"cannot open port {url}: no emulator serves this lockstep channel in this process")
    if line.host_open:
        raise UsageError(f"port {url} is busy (another process holds it)")
    line.host_open = True
    return HostPort(line, url)


def clock_of(url: str) -> VirtualClock | None:
    line = _CHANNELS.get(url)
    return None if line is None else line.clock


#: the base clock units that a B21r's report timestamps may plausibly count (b21.md: unverified)
CLOCK_UNITS = {"1us": 1e-6, "10us": 1e-5, "100us": 1e-4, "1ms": 1e-3}


def parse_clock_unit(text) -> float:
    """``1us``, ``10us``, ``100us``, ``1ms`` (or a number of seconds) -> seconds per tick."""
    if isinstance(text, (int, float)):
        v = float(text)
    elif str(text) in CLOCK_UNITS:
        v = CLOCK_UNITS[str(text)]
    else:
        try:
            v = float(text)
        except ValueError:
            raise UsageError(f"bad clock unit {text!r}: use one of {', '.join(CLOCK_UNITS)} "
                             "or seconds per tick") from None
    if not (math.isfinite(v) and v > 0):
        raise UsageError(f"bad clock unit {text!r}: must be > 0 seconds per tick")
    return v


@dataclass(frozen=True)
class EmulateSpec:
    """What an ``emulate://ENV?...`` URL asks for (keys: see :func:`parse_emulate_url`)."""

    env: str = "corridor"
    seed: int = 0
    clock_unit_s: float = 1e-6
    clock_speed: float = 1.0
    effects: str | None = None
    faults: tuple = ()
    random_faults_per_hour: float = 0.0


def parse_emulate_url(url: str) -> EmulateSpec:
    """``emulate://corridor?clock_unit=1ms&seed=3&fault=bump@5+1&random_faults=30&effects=SPEC``.

    ``fault`` (repeatable) is a scripted fault as for ``gprobot emulate --fault``;
    ``random_faults`` is a rate per robot hour of random faults (:mod:`gprobot.b21.faults`).
    """
    from .faults import parse_fault
    if not url.startswith(EMULATE):
        raise UsageError(f"not an emulate:// URL: {url!r}")
    parts = urlsplit(url)
    env = (parts.netloc + parts.path).strip("/") or "corridor"
    q = parse_qs(parts.query, keep_blank_values=True)
    known = {"seed", "clock_unit", "clock_speed", "effects", "fault", "random_faults"}
    bad = set(q) - known
    if bad:
        raise UsageError(f"{url}: unknown key(s) {', '.join(sorted(bad))}; known: {', '.join(sorted(known))}")

    def one(key, default):
        return q[key][-1] if key in q else default
    try:
        seed = int(one("seed", 0))
        speed = float(one("clock_speed", 1.0))
        rate = float(one("random_faults", 0.0))
    except ValueError as exc:
        raise UsageError(f"{url}: {exc}") from None
    if not (math.isfinite(rate) and rate >= 0):
        raise UsageError(f"{url}: random_faults must be >= 0 per hour")
    return EmulateSpec(env, seed, parse_clock_unit(one("clock_unit", "1us")), speed,
                       one("effects", None), tuple(parse_fault(s) for s in q.get("fault", [])), rate)
