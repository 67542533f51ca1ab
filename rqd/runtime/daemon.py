"""rqd, the daemon: the clocked control loop around the pure tick, the Zenoh API, the flight
log, systemd notification, supervision and clean shutdown.

The control loop wakes on absolute deadlines of the injected clock (``rqd.runtime.clock``: a timerfd
on Linux, median lateness close to a bare ``time.sleep``), at the rate the current mode wants
(rolling 50 Hz, transitions 200 Hz, otherwise the flight setpoint rate), and per tick:
snapshot of the drivers -> requests from Zenoh (validated) -> ``Tick.step`` -> actuation to
the drivers -> replies, events, state (at ``zenoh.state_rate``) -> log -> watchdog. It does no
blocking call: Zenoh and the drivers only hand data over. It feeds the systemd watchdog
itself, so a hung loop trips it; a tick that raises stops the vehicle safely and is counted.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from rqd.config import Config
from rqd.controllers.estimator import parse_mocap
from rqd.core.machine import Link
from rqd.core.requests import VERBS
from rqd.net.api import ZenohApi
from rqd.net.foxglove import FoxgloveError
from rqd.net.pki import CertificateWatch, tls_certificates
from rqd.pipeline.ports import Snapshot, VehicleIO
from rqd.pipeline.pose_source import MocapArrival
from rqd.pipeline.tick import Tick, TickResult
from rqd.runtime.channels import scene_for
from rqd.runtime.clock import Clock, LoopTiming, MonotonicClock, RelativeClock
from rqd.runtime.recorder import Recorder
from rqd.runtime.sdnotify import Notifier
from rqd.runtime.shell import LoopStats, Shell
from rqd.runtime.supervisor import Supervisor, tune_gc

log = logging.getLogger(__name__)


class DaemonIO(VehicleIO, Protocol):
    """The vehicle I/O port plus the drivers' life cycle (the daemon starts and stops it)."""

    async def start(self) -> None: ...
    async def stop(self) -> None: ...


MOCAP_MAX_BYTES = 4096
"""A mocap pose is ~150 bytes of JSON; anything above this is refused unparsed."""
MOCAP_ERROR_EVENT_PERIOD = 5.0
"""At most one event per this many seconds about refused mocap payloads [s]."""


@dataclass
class Daemon:
    """One vehicle's daemon: the shell step on the injected clock, fed by the Zenoh API."""

    cfg: Config
    io: DaemonIO
    clock: Clock = field(default_factory=lambda: RelativeClock(MonotonicClock()))
    """The daemon's clock (time since start); drivers must stamp with the same one."""
    api_enabled: bool = True
    log_path: Path | None = None
    notifier: Notifier = field(default_factory=Notifier)
    shell: Shell = field(init=False)
    api: ZenohApi | None = field(init=False, default=None)
    supervisor: Supervisor = field(default_factory=Supervisor)
    ready_at: float | None = field(init=False, default=None)
    t0: float = field(init=False, default=0.0)
    wall: Callable[[], dt.datetime] = field(default=lambda: dt.datetime.now(dt.UTC))
    """The wall clock (UTC) certificates expire on; injected for tests."""
    certificates: CertificateWatch | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        self.shell = Shell(self.cfg, self.io, on_event=[self._publish_event],
                           on_state=[self._publish_state], state_extras=self._api_figures,
                           health_extras=self._certificate_health)

    @property
    def tick(self) -> Tick:
        """The pure tick the shell runs."""
        return self.shell.tick

    @property
    def stats(self) -> LoopStats:
        """What the loop did."""
        return self.shell.stats

    @property
    def timing(self) -> LoopTiming:
        """The loop's lateness record."""
        return self.shell.timing

    @property
    def recorder(self) -> Recorder | None:
        """The flight log, once started."""
        return self.shell.recorder

    @property
    def last_state(self) -> dict[str, Any] | None:
        """The newest state message."""
        return self.shell.last_state

    # -- life cycle ----------------------------------------------------------------------
    async def start(self) -> None:
        """Start the drivers, the API and the log (not the loop)."""
        self.t0 = 0.0
        cfg = self.cfg
        if cfg.logging.enabled or cfg.foxglove.enabled:
            path = None
            if cfg.logging.enabled:
                path = self.log_path or (Path(cfg.logging.directory)
                                         / time.strftime("rqd-%Y%m%d-%H%M%S.mcap"))
            self.shell.recorder = Recorder(
                path, cfg.logging.chunk_seconds, rotate_seconds=cfg.logging.rotate_seconds,
                scene=scene_for(cfg.vehicle, vid=cfg.zenoh.vehicle_id),
                scene_rate=cfg.foxglove.scene_rate)
            self.shell.recorder.start()
            if cfg.foxglove.enabled:
                self._serve_foxglove(self.shell.recorder)
        await self.io.start()
        if self.api_enabled:
            self.api = ZenohApi(self.cfg.zenoh, VERBS, self.clock.now)
            await self.api.start()
            if self.cfg.zenoh.tls is not None:  # the session opened: the files were good
                self.certificates = CertificateWatch(tls_certificates(self.cfg.zenoh.tls),
                                                     self.cfg.zenoh.tls.expiry_warning_days)

    def _serve_foxglove(self, rec: Recorder) -> None:
        """Start the live view; a port that cannot be had is an event, never fatal."""
        fx = self.cfg.foxglove
        try:
            port = rec.serve(fx, name=f"rqd {self.cfg.zenoh.vehicle_id}")
        except FoxgloveError as e:
            self.shell.event({"t": 0.0, "level": "warning", "kind": "foxglove",
                              "message": str(e)})
            return
        self.foxglove_port = port
        self.shell.event({"t": 0.0, "level": "info", "kind": "foxglove",
                          "message": f"live view on ws://{fx.host}:{port}", "port": port})

    foxglove_port: int | None = None
    """The live Foxglove server's port while it runs."""

    async def stop(self) -> None:
        """Stop safely: vehicle first, then API and log."""
        self.notifier.stopping()
        try:
            await self.io.stop()
        finally:
            if self.api is not None:
                self.shell.cancel_pending("shutting_down", "rqd is shutting down")
                await self.api.close()
            rec = self.shell.recorder
            if rec is not None:
                await asyncio.get_running_loop().run_in_executor(None, rec.close)

    async def run(self) -> str:
        """Run until SIGTERM/SIGINT or a fatal failure; returns why it stopped."""
        sup = self.supervisor
        sup.install_signal_handlers()
        await self.start()
        tune_gc()
        sup.add("control", self.control_loop, critical=True)
        sup.on_shutdown("vehicle, api, log", self.stop)
        return await sup.run()

    # -- the command source and the outputs: Zenoh -----------------------------------------
    _next_mocap_event: float = -math.inf

    def _mocap(self, now: float) -> list[MocapArrival]:
        """Mocap samples that arrived since the last tick, parsed; refused ones counted and
        reported (an event at most every MOCAP_ERROR_EVENT_PERIOD s)."""
        if self.api is None:
            return []
        raw = self.api.take_mocap()
        if not self.tick.fusion.enabled:
            return []
        out: list[MocapArrival] = []
        st = self.stats
        for arrival, payload in raw:
            try:
                if len(payload) > MOCAP_MAX_BYTES:
                    raise ValueError(f"mocap: payload of {len(payload)} bytes (limit "
                                     f"{MOCAP_MAX_BYTES})")
                out.append((arrival, parse_mocap(json.loads(payload))))
            except (ValueError, UnicodeDecodeError, RecursionError) as e:
                st.mocap_refused += 1
                st.last_mocap_error = str(e)[:200]
                if now >= self._next_mocap_event:
                    self._next_mocap_event = now + MOCAP_ERROR_EVENT_PERIOD
                    self.shell.event({"t": now, "level": "warning", "kind": "mocap_refused",
                                      "message": f"mocap payload refused ({st.mocap_refused} "
                                                 f"so far): {st.last_mocap_error}"})
        return out

    def step(self, now: float) -> TickResult | None:
        """One tick (public for tests): never raises; on an internal error commands SAFE."""
        requests = self.api.take_commands() if self.api is not None else []
        mocap = self._mocap(now)
        operator = None
        if self.cfg.failsafe.operator_required:
            ok, age = self.api.operator_link(now) if self.api is not None else (False, math.inf)
            operator = Link(ok, age)
        return self.shell.step(now, requests, mocap, operator)

    def _event(self, ev: dict[str, Any]) -> None:
        """Emit an event (as the shell does)."""
        self.shell.event(ev)

    def _publish_event(self, ev: dict[str, Any]) -> None:
        if self.api is not None:
            self.api.publish_event(ev)

    def _publish_state(self, t: float, msg: dict[str, Any], snap: Snapshot,
                       res: TickResult) -> None:
        if self.api is not None:
            self.api.publish_state(msg)

    def _certificate_health(self, t: float) -> dict[str, dict[str, Any]]:
        """health.certificates (expired / expiring TLS certificates) and an event on each
        change."""
        if self.certificates is None:
            return {}
        health, events = self.certificates.update(self.wall(), t)
        for ev in events:
            self.shell.event(ev)
        return {"certificates": health}

    def _api_figures(self) -> dict[str, Any]:
        if self.api is None:
            return {}
        api: dict[str, Any] = self.api.stats.__dict__.copy()
        api["operators"] = sorted(self.api.operators)
        if self.tick.fusion.enabled:
            st = self.stats
            api.update(mocap_refused=st.mocap_refused, mocap_forwarded=st.mocap_forwarded,
                       last_mocap_error=st.last_mocap_error)
        return {"api": api}

    async def control_loop(self) -> None:
        """Wake on absolute deadlines, tick, feed the watchdog."""
        clock = self.clock
        nxt = clock.now()
        wd = self.notifier.watchdog_interval
        next_wd = 0.0
        while True:
            await clock.sleep_until(nxt)
            woke = clock.now()
            self.timing.period = self.tick.period()
            self.timing.record(nxt, woke)
            self.step(woke)
            spent = clock.now() - woke
            self.stats.tick_time_max = max(self.stats.tick_time_max, spent)
            if self.ready_at is None and self.io.ready():
                self.ready_at = woke
                self.notifier.ready(f"links up; mode {self.tick.state.mode}")
                log.info("READY: links up after %.2f s", woke - self.t0)
            if wd is not None and woke >= next_wd:
                next_wd = woke + wd / 3
                self.notifier.watchdog()
                self.notifier.status(f"mode {self.tick.state.mode}"
                                     f"{'/' + self.tick.state.substate if self.tick.state.substate else ''}")
            nxt += self.tick.period()
            after = clock.now()
            if nxt < after:  # behind (a stall): skip the missed ticks, never burst
                nxt = after + self.tick.period() * 0.5 if math.isfinite(after) else after
