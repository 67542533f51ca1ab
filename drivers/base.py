"""What every rqd driver shares: link state, health, deadlines, measurements, reconnect.

A driver is a small transport under :class:`Driver`. The base owns the supervision loop
(connect with a deadline, serve, reconnect with exponential backoff, lock out after repeated
failures), the link state the core reads, and the error/reconnect counters. A subclass only
implements the transport:

``async _connect()``
    Open the link (every await inside under :func:`deadline`). Raise on failure.
``async _serve()``
    Run while the link is up: move data, call :meth:`Driver._mark_good` on every good message
    and :meth:`Driver._count_error` on every bad one. Return or raise when the link broke.
``async _close()``
    Release the transport; must not raise (errors are logged) and must be idempotent.

Time: the driver's clock is injected (a callable returning seconds, monotonic); every stamp
and age uses it. Sleeping (backoff) uses asyncio's own loop time.

Link state, evaluated from the clock (``Driver.state``):

- ``locked_out``: ``lockout_after`` consecutive attempts failed; no more tries until
  :meth:`Driver.reset_lockout`.
- ``connecting``: no good message yet and less than ``timeout`` since the driver started.
- ``lost``: the last good message is older than ``timeout`` (or none came within ``timeout``
  of the start).
- ``degraded``: a good message within ``timeout``, but an error was counted within the last
  ``timeout``, or the last good message is older than half of it, or the transport is
  down and being reconnected.
- ``ok``: otherwise.

An attempt counts as successful only once a good message arrived (a bus that opens but on
which the device never answers is a failure too).
"""

from __future__ import annotations

import abc
import asyncio
import enum
import logging
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Generic, TypeVar

__all__ = [
    "Backoff",
    "Clock",
    "Driver",
    "DriverError",
    "DriverTimeout",
    "Health",
    "LinkState",
    "Measurement",
    "deadline",
]

T = TypeVar("T")

Clock = Callable[[], float]
"""A callable returning the time in seconds (monotonic)."""


class LinkState(enum.Enum):
    """State of a hardware link, as the core sees it."""

    CONNECTING = "connecting"
    OK = "ok"
    DEGRADED = "degraded"
    LOST = "lost"
    LOCKED_OUT = "locked_out"


class DriverError(Exception):
    """A driver failure with a message saying what went wrong."""


class DriverTimeout(DriverError, TimeoutError):
    """An await in a driver exceeded its deadline; ``what`` names it, ``seconds`` its limit."""

    def __init__(self, what: str, seconds: float) -> None:
        self.what = what
        self.seconds = seconds
        super().__init__(f"{what}: no result within {seconds:g} s")


async def deadline(aw: Awaitable[T], seconds: float, what: str) -> T:
    """Await ``aw`` for at most ``seconds`` [s]; raise :class:`DriverTimeout` naming ``what``.

    Built on ``asyncio.timeout`` rather than ``asyncio.wait_for``: on Python 3.11 wait_for
    swallows a cancellation that arrives as the inner await completes, which would let a
    cancelled driver task run on. A timeout raised inside ``aw`` passes through unchanged.
    """
    cm = asyncio.timeout(seconds)
    try:
        async with cm:
            return await aw
    except TimeoutError:
        if cm.expired():
            raise DriverTimeout(what, seconds) from None
        raise


@dataclass(frozen=True, slots=True)
class Measurement(Generic[T]):
    """A value with the monotonic time [s] (driver clock) at which it was received."""

    value: T
    stamp: float

    def age(self, now: float) -> float:
        """Seconds since the measurement was taken (never negative)."""
        return max(0.0, now - self.stamp)


@dataclass(frozen=True, slots=True)
class Health:
    """Snapshot of a link's health for the core and the log."""

    state: LinkState
    age: float | None
    """Seconds since the last good message, None if none yet."""
    errors: int
    """Bad messages, bus errors and failed attempts counted since start."""
    reconnects: int
    """Connection attempts after the first one."""
    consecutive_failures: int
    last_error: str | None


@dataclass(frozen=True, slots=True)
class Backoff:
    """Exponential reconnect backoff: ``initial * factor**(n-1)`` capped at ``maximum`` [s]."""

    initial: float = 0.05
    factor: float = 2.0
    maximum: float = 2.0

    def delay(self, failures: int) -> float:
        """Delay [s] before the next attempt after ``failures`` consecutive failures (>= 1)."""
        if failures <= 0:
            return 0.0
        return min(self.maximum, self.initial * self.factor ** (failures - 1))


class Driver(abc.ABC):
    """Base of every driver: supervision, link state, counters. Subclasses are transports.

    Args:
        name: used in log lines and error texts.
        clock: injected monotonic clock [s].
        timeout: silence that declares the link lost [s].
        connect_timeout: deadline on one :meth:`_connect` [s].
        backoff: reconnect delays.
        lockout_after: consecutive failed attempts before ``locked_out`` (0 = never).
    """

    def __init__(self, name: str, clock: Clock, *, timeout: float,
                 connect_timeout: float = 2.0, backoff: Backoff | None = None,
                 lockout_after: int = 10) -> None:
        self.name = name
        self.clock = clock
        self.timeout = timeout
        self.connect_timeout = connect_timeout
        self.backoff = backoff or Backoff()
        self.lockout_after = lockout_after
        self.log = logging.getLogger(f"rqd.drivers.{name}")
        self._started_at: float | None = None
        self._last_good: float | None = None
        self._last_error_at: float | None = None
        self._last_error: str | None = None
        self._errors = 0
        self._reconnects = 0
        self._consecutive = 0
        self._attempt_good = False
        self._locked = False
        self._connected = False
        self._generation = 0
        self._task: asyncio.Task[None] | None = None
        self._unlock = asyncio.Event()
        self._stopping = False

    # ---- what the core reads -------------------------------------------------------------
    @property
    def state(self) -> LinkState:
        """Link state now (see the module docstring)."""
        return self.state_at(self.clock())

    def state_at(self, now: float) -> LinkState:
        """Link state at time ``now`` [s]."""
        if self._locked:
            return LinkState.LOCKED_OUT
        if self._last_good is None:
            if self._started_at is not None and now - self._started_at > self.timeout:
                return LinkState.LOST
            return LinkState.CONNECTING
        age = now - self._last_good
        if age > self.timeout or not self._connected:
            return LinkState.LOST if age > self.timeout else LinkState.DEGRADED
        recent_error = (self._last_error_at is not None
                        and now - self._last_error_at <= self.timeout)
        if recent_error or age > 0.5 * self.timeout:
            return LinkState.DEGRADED
        return LinkState.OK

    def health(self) -> Health:
        """Snapshot of state, age of the last good message and counters."""
        now = self.clock()
        return Health(
            state=self.state_at(now),
            age=None if self._last_good is None else max(0.0, now - self._last_good),
            errors=self._errors, reconnects=self._reconnects,
            consecutive_failures=self._consecutive, last_error=self._last_error)

    @property
    def connected(self) -> bool:
        """True while the transport is up (between a successful connect and its failure)."""
        return self._connected

    @property
    def generation(self) -> int:
        """Incremented on every (re)connection: data stamped with an older one is stale."""
        return self._generation

    # ---- lifecycle ------------------------------------------------------------------------
    async def start(self) -> None:
        """Start the supervision task (returns at once; watch :attr:`state`)."""
        if self._task is not None:
            return
        self._stopping = False
        self._started_at = self.clock()
        self._task = asyncio.get_running_loop().create_task(self._supervise(),
                                                            name=f"{self.name}-supervisor")

    async def stop(self) -> None:
        """Stop supervision and close the transport."""
        task, self._task = self._task, None
        self._stopping = True
        while task is not None and not task.done():
            task.cancel()  # again if a cancellation got lost in a library's await
            await asyncio.wait({task}, timeout=0.1)
        if task is not None and not task.cancelled() and task.exception() is not None:
            self.log.error("%s: supervisor failed: %r", self.name, task.exception())
        await self._safe_close()

    def reset_lockout(self) -> None:
        """Leave ``locked_out``: the supervisor tries again at once."""
        self._locked = False
        self._consecutive = 0
        self._unlock.set()

    async def wait_state(self, *states: LinkState, timeout: float) -> LinkState:
        """Wait until the link is in one of ``states``; DriverTimeout after ``timeout`` [s]."""
        async def poll() -> LinkState:
            while (s := self.state) not in states:
                await asyncio.sleep(0.005)
            return s
        return await deadline(poll(), timeout, f"{self.name}: waiting for "
                              + "/".join(s.value for s in states))

    # ---- for subclasses -------------------------------------------------------------------
    def _mark_good(self, now: float | None = None) -> None:
        """Record a good message (at ``now``, default the clock)."""
        self._last_good = self.clock() if now is None else now
        if not self._attempt_good:
            self._attempt_good = True
            self._consecutive = 0

    def _count_error(self, why: str, now: float | None = None) -> None:
        """Count a bad message or bus error, keep its text as ``last_error``."""
        self._errors += 1
        self._last_error = why
        self._last_error_at = self.clock() if now is None else now
        self.log.debug("%s: %s", self.name, why)

    @abc.abstractmethod
    async def _connect(self) -> None:
        """Open the transport (raise on failure)."""

    @abc.abstractmethod
    async def _serve(self) -> None:
        """Run the open transport; return or raise when it broke."""

    @abc.abstractmethod
    async def _close(self) -> None:
        """Close the transport (idempotent)."""

    # ---- the supervision loop -------------------------------------------------------------
    async def _safe_close(self) -> None:
        self._connected = False
        try:
            await deadline(self._close(), self.connect_timeout, f"{self.name}: close")
        except Exception as e:  # closing must never take the driver down
            self.log.warning("%s: close failed: %s", self.name, e)

    async def _supervise(self) -> None:
        first = True
        while not self._stopping:
            if not first:
                self._reconnects += 1
            first = False
            self._attempt_good = False
            try:
                await deadline(self._connect(), self.connect_timeout, f"{self.name}: connect")
                self._generation += 1
                self._connected = True
                await self._serve()
                why = "transport ended"
            except asyncio.CancelledError:
                raise
            except Exception as e:
                why = f"{type(e).__name__}: {e}"
            self._count_error(why)
            self.log.warning("%s: link down: %s", self.name, why)
            await self._safe_close()
            if not self._attempt_good:
                self._consecutive += 1
            if self.lockout_after and self._consecutive >= self.lockout_after:
                self._locked = True
                self.log.error("%s: locked out after %d consecutive failures",
                               self.name, self._consecutive)
                self._unlock.clear()
                await self._unlock.wait()
                continue
            await asyncio.sleep(self.backoff.delay(max(1, self._consecutive)))
