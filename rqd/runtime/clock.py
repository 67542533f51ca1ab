"""Clocks and deadline timing for the control loop.

Measured on this 2-core machine (see ``rqd bench``, loop section): ``asyncio.sleep`` wakes
about 0.65-0.75 ms late at the median, because the selector's timeout is rounded up to whole
milliseconds for epoll; a bare ``time.sleep`` wakes about 0.07-0.13 ms late. rqd therefore
wakes the loop with a Linux **timerfd** armed at the absolute deadline on CLOCK_MONOTONIC and
watched by the asyncio loop (``add_reader``): epoll returns as soon as the fd fires, so the
median lateness matches a bare ``time.sleep`` while the loop stays free for Zenoh and driver
tasks. Where timerfd is unavailable it falls back to ``asyncio.sleep`` to 1 ms before the
deadline and a short spin.
"""

from __future__ import annotations

import asyncio
import ctypes
import ctypes.util
import os
import sys
import time
from collections import deque
from dataclasses import dataclass
from typing import Protocol

_CLOCK_MONOTONIC = 1
_TFD_NONBLOCK = 0o4000
_TFD_CLOEXEC = 0o2000000
_TFD_TIMER_ABSTIME = 1


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


class Clock(Protocol):
    """Time source of the shell: ``now`` in seconds, ``sleep_until`` an absolute deadline."""

    def now(self) -> float:
        """Seconds on this clock."""
        ...

    async def sleep_until(self, deadline: float) -> None:
        """Return at (not before) ``deadline``."""
        ...


class _TimerFd:
    """One timerfd on CLOCK_MONOTONIC (which is what time.monotonic reads on Linux)."""

    def __init__(self) -> None:
        self._libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        fd = self._libc.timerfd_create(_CLOCK_MONOTONIC, _TFD_NONBLOCK | _TFD_CLOEXEC)
        if fd < 0:
            raise OSError(ctypes.get_errno(), "timerfd_create failed")
        self.fd: int = fd

    def arm(self, deadline: float) -> None:
        sec = int(deadline)
        spec = _Itimerspec(_Timespec(0, 0), _Timespec(sec, int((deadline - sec) * 1e9)))
        if self._libc.timerfd_settime(self.fd, _TFD_TIMER_ABSTIME, ctypes.byref(spec), None) != 0:
            raise OSError(ctypes.get_errno(), "timerfd_settime failed")

    def close(self) -> None:
        os.close(self.fd)


class MonotonicClock:
    """Wall-clock monotonic time with precise deadline sleeps (timerfd, see module doc)."""

    def __init__(self, use_timerfd: bool | None = None) -> None:
        self._tfd: _TimerFd | None = None
        if use_timerfd is None:
            use_timerfd = sys.platform.startswith("linux")
        if use_timerfd:
            try:
                self._tfd = _TimerFd()
            except (OSError, AttributeError):
                self._tfd = None

    @property
    def mechanism(self) -> str:
        """``timerfd`` or ``asyncio+spin``."""
        return "timerfd" if self._tfd is not None else "asyncio+spin"

    def now(self) -> float:
        """time.monotonic()."""
        return time.monotonic()

    async def sleep_until(self, deadline: float) -> None:
        """Wake at ``deadline`` (seconds of time.monotonic)."""
        if deadline <= time.monotonic():
            await asyncio.sleep(0)
            return
        if self._tfd is None:
            await asyncio.sleep(max(0.0, deadline - time.monotonic() - 0.001))
            while time.monotonic() < deadline:
                pass
            return
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[None] = loop.create_future()
        tfd = self._tfd

        def _ready() -> None:
            try:
                os.read(tfd.fd, 8)
            except BlockingIOError:
                return
            if not fut.done():
                fut.set_result(None)

        tfd.arm(deadline)
        loop.add_reader(tfd.fd, _ready)
        try:
            await fut
        finally:
            loop.remove_reader(tfd.fd)

    def close(self) -> None:
        """Release the timerfd."""
        if self._tfd is not None:
            self._tfd.close()
            self._tfd = None


class RelativeClock:
    """Another clock shifted so that it reads 0 when made: the daemon's time since start,
    which stamps every measurement, event and state message alike."""

    def __init__(self, base: Clock) -> None:
        self.base = base
        self.origin = base.now()

    def now(self) -> float:
        """Seconds since this clock was made."""
        return self.base.now() - self.origin

    async def sleep_until(self, deadline: float) -> None:
        """Sleep until ``deadline`` on this clock."""
        await self.base.sleep_until(deadline + self.origin)


class VirtualClock:
    """Virtual time for fast runs and tests: sleeping moves time forward at once."""

    def __init__(self, start: float = 0.0) -> None:
        self.t = start

    def now(self) -> float:
        """Virtual seconds."""
        return self.t

    async def sleep_until(self, deadline: float) -> None:
        """Jump to the deadline (never backwards) and yield once."""
        self.t = max(self.t, deadline)
        await asyncio.sleep(0)

    def advance(self, dt: float) -> None:
        """Move time forward by dt [s]."""
        self.t += max(0.0, dt)


@dataclass(frozen=True)
class TimingReport:
    """The loop's timing figures (lateness in seconds)."""

    period_s: float
    ticks: int
    late_median_s: float
    late_p99_s: float
    late_max_s: float
    missed: int
    stalls: int


PERCENTILE_EVERY = 25
"""Ticks between re-sorts of the lateness window (half a second at 50 Hz)."""


class LoopTiming:
    """Lateness statistics of a periodic loop: median/p99 over a window, missed deadlines
    (woke after the next deadline had passed) and host stalls (lateness above a threshold;
    counted apart so they don't hide in the percentiles)."""

    def __init__(self, period: float, stall_threshold: float, window: int = 2000) -> None:
        self.period = period
        self.stall_threshold = stall_threshold
        self._late: deque[float] = deque(maxlen=window)
        self.ticks = 0
        self.missed = 0
        self.stalls = 0
        self.late_max = 0.0
        self._pct: tuple[int, float, float] | None = None
        """(ticks when computed, median, p99): the percentiles are re-sorted at most every
        PERCENTILE_EVERY ticks (sorting the window at every state publish cost ~3 % of a fast
        simulation)."""

    def record(self, deadline: float, woke: float) -> None:
        """One wake-up at ``woke`` for ``deadline``."""
        late = max(0.0, woke - deadline)
        self.ticks += 1
        self.late_max = max(self.late_max, late)
        if late >= self.stall_threshold:
            self.stalls += 1
        else:
            self._late.append(late)
        if late >= self.period:
            self.missed += 1

    def report(self) -> TimingReport:
        """Figures so far (the percentiles at most PERCENTILE_EVERY ticks old)."""
        pct = self._pct
        if pct is None or self.ticks - pct[0] >= PERCENTILE_EVERY or self.ticks < pct[0]:
            xs = sorted(self._late)
            med = xs[len(xs) // 2] if xs else 0.0
            p99 = xs[min(len(xs) - 1, int(len(xs) * 0.99))] if xs else 0.0
            pct = self._pct = (self.ticks, med, p99)
        return TimingReport(self.period, self.ticks, pct[1], pct[2], self.late_max,
                            self.missed, self.stalls)
