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
import json
import logging
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from rqd.config import Config
from rqd.controllers.estimator import parse_mocap
from rqd.core.machine import Envelope, Link
from rqd.core.requests import VERBS, RequestError, parse_request
from rqd.net.api import CommandRequest, ZenohApi, error_reply
from rqd.pipeline.ports import Actuation, Snapshot
from rqd.pipeline.pose_source import MocapArrival
from rqd.pipeline.tick import Tick, TickResult, state_message
from rqd.runtime.clock import Clock, LoopTiming, MonotonicClock, RelativeClock
from rqd.runtime.procs import rss_mib as read_rss_mib
from rqd.runtime.recorder import Recorder, pose_message
from rqd.runtime.sdnotify import Notifier
from rqd.runtime.supervisor import Supervisor, tune_gc

log = logging.getLogger(__name__)


class VehicleIO(Protocol):
    """What the loop needs of the vehicle: the driver-backed IO or a test's stand-in."""

    async def start(self) -> None: ...
    async def stop(self) -> None: ...
    def ready(self) -> bool: ...
    def snapshot(self, now: float) -> Snapshot: ...
    def apply(self, act: Actuation, heading: float, now: float) -> None: ...
    def take_errors(self) -> list[str]: ...


MOCAP_MAX_BYTES = 4096
"""A mocap pose is ~150 bytes of JSON; anything above this is refused unparsed."""
MOCAP_ERROR_EVENT_PERIOD = 5.0
"""At most one event per this many seconds about refused mocap payloads [s]."""

SAFE = Actuation(wheel="hold", rotors=(0.0, 0.0, 0.0, 0.0))


@dataclass
class LoopStats:
    """What the loop did."""

    ticks: int = 0
    tick_errors: int = 0
    last_error: str = ""
    requests: int = 0
    refused_parse: int = 0
    tick_time_max: float = 0.0
    mocap_refused: int = 0
    last_mocap_error: str = ""
    mocap_forwarded: int = 0


@dataclass
class ProcessStats:
    """What the daemon's process holds, sampled at most every ``period`` [s] (PX4's
    cpuload topic carries the same): resident memory [MiB] and the blocks Python's allocator
    has handed out (flat blocks with a growing RSS point below Python: native libraries or
    the C allocator)."""

    period: float = 2.0
    rss_mib: float = math.nan
    py_blocks: int = 0
    _at: float = -math.inf

    def sample(self, t: float) -> dict[str, float | int]:
        """The figures at t [s] (fresh if ``period`` has passed)."""
        if t - self._at >= self.period:
            self._at = t
            self.rss_mib = read_rss_mib()
            self.py_blocks = sys.getallocatedblocks()
        return {"rss_mib": round(self.rss_mib, 2), "py_blocks": self.py_blocks}


@dataclass
class Daemon:
    """One vehicle's daemon."""

    cfg: Config
    io: VehicleIO
    clock: Clock = field(default_factory=lambda: RelativeClock(MonotonicClock()))
    """The daemon's clock (time since start); drivers must stamp with the same one."""
    api_enabled: bool = True
    log_path: Path | None = None
    notifier: Notifier = field(default_factory=Notifier)
    tick: Tick = field(init=False)
    api: ZenohApi | None = field(init=False, default=None)
    recorder: Recorder | None = field(init=False, default=None)
    supervisor: Supervisor = field(default_factory=Supervisor)
    stats: LoopStats = field(default_factory=LoopStats)
    process: ProcessStats = field(default_factory=ProcessStats)
    timing: LoopTiming = field(init=False)
    last_state: dict[str, Any] | None = field(init=False, default=None)
    ready_at: float | None = field(init=False, default=None)
    t0: float = field(init=False, default=0.0)

    def __post_init__(self) -> None:
        self.tick = Tick(self.cfg)
        self.timing = LoopTiming(1.0 / self.cfg.loop.rolling_rate, self.cfg.loop.stall_threshold)
        self._pending: dict[int, CommandRequest] = {}

    # -- life cycle ----------------------------------------------------------------------
    async def start(self) -> None:
        """Start the drivers, the API and the log (not the loop)."""
        self.t0 = 0.0
        if self.cfg.logging.enabled:
            path = self.log_path or (Path(self.cfg.logging.directory)
                                     / time.strftime("rqd-%Y%m%d-%H%M%S.mcap"))
            self.recorder = Recorder(path, self.cfg.logging.chunk_seconds,
                                     rotate_seconds=self.cfg.logging.rotate_seconds)
            self.recorder.start()
        await self.io.start()
        if self.api_enabled:
            self.api = ZenohApi(self.cfg.zenoh, VERBS, self.clock.now)
            await self.api.start()

    async def stop(self) -> None:
        """Stop safely: vehicle first, then API and log."""
        self.notifier.stopping()
        try:
            await self.io.stop()
        finally:
            if self.api is not None:
                for req in self._pending.values():
                    req.reply(error_reply("shutting_down", "rqd is shutting down"))
                self._pending.clear()
                await self.api.close()
            if self.recorder is not None:
                await asyncio.get_running_loop().run_in_executor(None, self.recorder.close)

    async def run(self) -> str:
        """Run until SIGTERM/SIGINT or a fatal failure; returns why it stopped."""
        sup = self.supervisor
        sup.install_signal_handlers()
        await self.start()
        tune_gc()
        sup.add("control", self.control_loop, critical=True)
        sup.on_shutdown("vehicle, api, log", self.stop)
        return await sup.run()

    # -- the loop ------------------------------------------------------------------------
    def _requests(self, now: float) -> list[Envelope]:
        envs: list[Envelope] = []
        if self.api is None:
            return envs
        for req in self.api.take_commands():
            self.stats.requests += 1
            try:
                r = parse_request(req.verb, req.payload,
                                  speed_max=self.cfg.controllers.mpc.speed_max)
            except RequestError as e:
                self.stats.refused_parse += 1
                req.reply(e.reply().to_json())
                if self.recorder:
                    self.recorder.write("/request", now,
                                        {"verb": req.verb, "reply": e.reply().to_json()})
                continue
            env = self.tick.envelope(r)
            self._pending[env.id] = req
            envs.append(env)
            if self.recorder:
                self.recorder.write("/request", now,
                                    {"id": env.id, "verb": req.verb, "args": req.payload})
        return envs

    _next_mocap_event: float = -math.inf

    def _mocap(self, now: float) -> list[MocapArrival]:
        """Mocap samples that arrived since the last tick, parsed; refused ones counted and
        reported (an event at most every MOCAP_ERROR_EVENT_PERIOD s). The newest is forwarded
        to the flight controller when the tick says (``TickResult.forward``)."""
        if self.api is None:
            return []
        raw = self.api.take_mocap()
        if not self.tick.fusion.enabled:
            return []
        out: list[MocapArrival] = []
        for arrival, payload in raw:
            try:
                if len(payload) > MOCAP_MAX_BYTES:
                    raise ValueError(f"mocap: payload of {len(payload)} bytes (limit "
                                     f"{MOCAP_MAX_BYTES})")
                out.append((arrival, parse_mocap(json.loads(payload))))
            except (ValueError, UnicodeDecodeError, RecursionError) as e:
                self.stats.mocap_refused += 1
                self.stats.last_mocap_error = str(e)[:200]
                if now >= self._next_mocap_event:
                    self._next_mocap_event = now + MOCAP_ERROR_EVENT_PERIOD
                    self._event({"t": now, "level": "warning", "kind": "mocap_refused",
                                 "message": f"mocap payload refused ({self.stats.mocap_refused} "
                                            f"so far): {self.stats.last_mocap_error}"})
        return out

    def step(self, now: float) -> TickResult | None:
        """One tick (public for tests): never raises; on an internal error commands SAFE."""
        t = now
        snap = self.io.snapshot(t)
        envs = self._requests(now)
        mocap = self._mocap(now)
        operator = None
        if self.cfg.failsafe.operator_required:
            ok, age = self.api.operator_link(now) if self.api is not None else (False, math.inf)
            operator = Link(ok, age)
        try:
            res = self.tick.step(t, snap, envs, mocap, operator)
        except Exception as e:  # the loop must survive, and the vehicle be made safe
            self.stats.tick_errors += 1
            self.stats.last_error = f"{type(e).__name__}: {e}"
            log.exception("tick failed")
            self.io.apply(SAFE, 0.0, t)
            for env in envs:
                req = self._pending.pop(env.id, None)
                if req is not None:
                    req.reply(error_reply("internal", f"rqd tick failed: {self.stats.last_error}"))
            return None
        heading = res.estimate.heading if res.estimate is not None else 0.0
        self.io.apply(res.actuation, heading, t)
        fwd = getattr(self.io, "external_pose", None)
        if fwd is not None:
            for sample in res.forward:
                fwd(sample, t)
                self.stats.mocap_forwarded += 1
        for r in res.output.replies:
            req = self._pending.pop(r.request_id, None)
            if req is not None:
                req.reply(r.reply.to_json())
                if self.recorder:
                    self.recorder.write("/request", t, {"id": r.request_id, "verb": r.verb,
                                                        "reply": r.reply.to_json()})
        for ev in res.output.events:
            self._event(ev.to_json())
        for err in self.io.take_errors():
            self._event({"t": t, "level": "error", "kind": "driver", "message": err})
        if self.recorder is not None:
            self.recorder.write("/command", t, {"wheel": res.actuation.wheel,
                                                "wheel_torque": res.actuation.wheel_torque,
                                                "rotors": res.actuation.rotors})
            if res.dispatch.reference:
                self.recorder.write("/reference", t, res.dispatch.reference)
            if res.dispatch.controller:
                self.recorder.write("/controller", t, res.dispatch.controller)
        self._state_due(t, snap, res)
        return res

    def _event(self, ev: dict[str, Any]) -> None:
        if self.api is not None:
            self.api.publish_event(ev)
        if self.recorder is not None:
            self.recorder.write("/event", float(ev.get("t", 0.0)), ev)
        lvl = {"info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR,
               "critical": logging.CRITICAL}.get(str(ev.get("level")), logging.INFO)
        log.log(lvl, "%s: %s", ev.get("kind"), ev.get("message"))

    _next_state: float = 0.0

    def _state_due(self, t: float, snap: Snapshot, res: TickResult) -> None:
        if t + 1e-9 < self._next_state:
            return
        self._next_state = max(self._next_state + 1.0 / self.cfg.zenoh.state_rate, t)
        rep = self.timing.report()
        msg = state_message(t, snap, res, self.tick.energy, {
            "period_s": self.tick.period(), "late_median_s": rep.late_median_s,
            "late_p99_s": rep.late_p99_s, "missed": rep.missed, "stalls": rep.stalls,
            "ticks": rep.ticks, "tick_errors": self.stats.tick_errors}, self.cfg.vehicle)
        msg["process"] = self.process.sample(t)
        if self.api is not None:
            msg["api"] = self.api.stats.__dict__.copy()
            msg["api"]["operators"] = sorted(self.api.operators)
            if self.tick.fusion.enabled:
                st = self.stats
                msg["api"].update(mocap_refused=st.mocap_refused,
                                  mocap_forwarded=st.mocap_forwarded,
                                  last_mocap_error=st.last_mocap_error)
        self.last_state = msg
        if self.api is not None:
            self.api.publish_state(msg)
        if self.recorder is not None:
            self.recorder.write("/state", t, msg)
            self.recorder.write("/health", t, msg["health"])
            if snap.pose is not None and snap.attitude is not None:
                self.recorder.write("/pose", t, pose_message(t, snap.pose.position,
                                                             snap.attitude.quaternion))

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
            self.stats.ticks += 1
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
