"""Supervision of the daemon's long-running tasks: restart with backoff, clean shutdown.

Each supervised task is a coroutine factory. When one fails it is restarted after an
exponentially growing delay (reset once it has run for ``healthy_after`` seconds); a task
that is ``critical`` and fails more than ``max_restarts`` times in a row stops the daemon.
SIGTERM, SIGINT and SIGHUP set the stop event; :meth:`Supervisor.run` then cancels every task
and runs the shutdown hooks (servo disabled, rotors stopped, log closed) in order, each under
a deadline.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import signal
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field

log = logging.getLogger(__name__)

TaskFactory = Callable[[], Awaitable[None]]
Hook = Callable[[], Awaitable[None]]


@dataclass
class _Entry:
    name: str
    factory: TaskFactory
    critical: bool
    restarts: int = 0
    failures_in_row: int = 0
    last_error: str = ""
    task: asyncio.Task[None] | None = None


@dataclass
class Supervisor:
    """Runs named tasks until stopped; restarts what fails."""

    backoff_initial: float = 0.2
    backoff_max: float = 5.0
    healthy_after: float = 10.0
    max_restarts: int = 5
    hook_timeout: float = 3.0
    stop_event: asyncio.Event = field(default_factory=asyncio.Event)
    _entries: dict[str, _Entry] = field(default_factory=dict)
    _hooks: list[tuple[str, Hook]] = field(default_factory=list)
    exit_reason: str = ""

    def add(self, name: str, factory: TaskFactory, critical: bool = False) -> None:
        """Supervise ``factory()`` under ``name``."""
        self._entries[name] = _Entry(name, factory, critical)

    def on_shutdown(self, name: str, hook: Hook) -> None:
        """Run ``hook`` at shutdown (in the order added), under a deadline."""
        self._hooks.append((name, hook))

    def stop(self, reason: str = "stop requested") -> None:
        """Ask everything to stop."""
        if not self.exit_reason:
            self.exit_reason = reason
        self.stop_event.set()

    def status(self) -> dict[str, dict[str, object]]:
        """Per task: running, restarts, last error."""
        return {e.name: {"running": e.task is not None and not e.task.done(),
                         "restarts": e.restarts, "last_error": e.last_error}
                for e in self._entries.values()}

    def install_signal_handlers(self) -> None:
        """SIGTERM and SIGINT stop the daemon cleanly, and so does SIGHUP (a closed terminal)
        unless it is ignored (``nohup``)."""
        loop = asyncio.get_running_loop()
        sigs = [signal.SIGTERM, signal.SIGINT]
        if signal.getsignal(signal.SIGHUP) != signal.SIG_IGN:
            sigs.append(signal.SIGHUP)
        for sig in sigs:
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, self.stop, f"signal {sig.name}")

    async def _keep(self, e: _Entry) -> None:
        delay = self.backoff_initial
        while not self.stop_event.is_set():
            started = time.monotonic()
            try:
                await e.factory()
                if self.stop_event.is_set():
                    return
                e.last_error = "returned"
            except asyncio.CancelledError:
                raise
            except Exception as ex:  # supervised: log, count, restart
                e.last_error = f"{type(ex).__name__}: {ex}"
                log.error("task %s failed: %s", e.name, e.last_error, exc_info=ex)
            ran = time.monotonic() - started
            if ran >= self.healthy_after:
                delay, e.failures_in_row = self.backoff_initial, 0
            e.failures_in_row += 1
            if e.critical and e.failures_in_row > self.max_restarts:
                self.stop(f"{e.name} failed {e.failures_in_row} times: {e.last_error}")
                return
            e.restarts += 1
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.stop_event.wait(), delay)
            delay = min(self.backoff_max, delay * 2)

    async def run(self) -> str:
        """Run until stopped; then cancel the tasks and run the shutdown hooks."""
        for e in self._entries.values():
            e.task = asyncio.create_task(self._keep(e), name=e.name)
        await self.stop_event.wait()
        for e in self._entries.values():
            if e.task is not None:
                e.task.cancel()
        await asyncio.gather(*(e.task for e in self._entries.values() if e.task),
                             return_exceptions=True)
        for name, hook in self._hooks:
            try:
                await asyncio.wait_for(hook(), self.hook_timeout)
            except Exception as ex:
                log.error("shutdown step %s failed: %s", name, ex)
        return self.exit_reason or "stopped"


def tune_gc() -> None:
    """Keep the collector from stalling the control loop: move everything alive after
    start-up into the permanent generation and collect young objects less often."""
    gc.collect()
    gc.freeze()
    gc.set_threshold(50_000, 20, 100)
