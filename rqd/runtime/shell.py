"""The one shell step around the pure tick, for every way rqd runs.

``rqd run`` (the daemon on its clock), ``rqd sim --fast`` and the fault harness (virtual
time) all call :meth:`Shell.step` once per control tick with what arrived since the last one:
requests from a command source (:class:`~rqd.pipeline.ports.Incoming`: the Zenoh API, a
scenario's script, a test) and motion-capture samples. The step parses and wraps the
requests, runs :class:`~rqd.pipeline.tick.Tick`, sends the actuation and the validated poses
through the vehicle I/O port (:class:`~rqd.pipeline.ports.VehicleIO`), answers the requests,
emits events, writes the flight log's channels and, at ``zenoh.state_rate``, builds the state
message. What differs between runners is only where the inputs come from and where the
outputs go (the hooks), so whatever the daemon logs and publishes, a simulated run logs and
publishes too. The step never raises: a tick that fails commands :data:`SAFE`.
"""

from __future__ import annotations

import logging
import math
import sys
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

from rqd.config import Config
from rqd.core.machine import Envelope, Link
from rqd.core.requests import Reply, RequestError, parse_request
from rqd.pipeline.ports import Actuation, Incoming, Snapshot, VehicleIO
from rqd.pipeline.pose_source import MocapArrival
from rqd.pipeline.tick import Tick, TickResult, state_message
from rqd.runtime.channels import Extras, Other
from rqd.runtime.clock import LoopTiming
from rqd.runtime.procs import rss_mib as read_rss_mib
from rqd.runtime.recorder import Recorder

log = logging.getLogger(__name__)

SAFE = Actuation(wheel="hold", rotors=(0.0, 0.0, 0.0, 0.0))
"""What a failed tick commands: the wheel braked, the rotors at zero thrust."""

_LEVELS = {"info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR,
           "critical": logging.CRITICAL}


@dataclass
class LoopStats:
    """What the shell did, for the state's ``loop`` and ``api`` fields."""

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
    """What this process holds, sampled at most every ``period`` [s] (PX4's cpuload topic
    carries the same): resident memory [MiB] and the blocks Python's allocator has handed
    out (flat blocks with a growing RSS point below Python: native libraries or the C
    allocator)."""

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


EventHook = Callable[[dict[str, Any]], None]
StateHook = Callable[[float, dict[str, Any], Snapshot, TickResult], None]


@dataclass
class Shell:
    """One vehicle's shell: the tick, the vehicle I/O it drives, and where outputs go.

    Hooks: ``on_event`` gets every event (the Zenoh API publishes it, a simulation keeps
    it); ``on_state`` every state message with the snapshot and tick result it was built
    from (the API publishes it, a simulation measures it); ``state_extras`` adds fields to
    the state (the daemon's API figures), ``health_extras`` items to its ``health`` (the
    daemon's certificates).
    """

    cfg: Config
    io: VehicleIO
    recorder: Recorder | None = None
    on_event: list[EventHook] = field(default_factory=list)
    on_state: list[StateHook] = field(default_factory=list)
    state_extras: Callable[[], dict[str, Any]] | None = None
    health_extras: Callable[[float], dict[str, dict[str, Any]]] | None = None
    """More items for the state's ``health`` at time t (the daemon's TLS certificates)."""
    others: tuple[Other, ...] = ()
    """The other vehicles of a fleet, for the live view's scene (a fleet simulation sets it)."""
    log_events: bool = True
    """Events also go to the process log (the daemon's journal); virtual-time runs keep
    theirs in their report instead."""
    tick: Tick = field(init=False)
    timing: LoopTiming = field(init=False)
    stats: LoopStats = field(default_factory=LoopStats)
    process: ProcessStats = field(default_factory=ProcessStats)
    last_state: dict[str, Any] | None = field(init=False, default=None)
    applied: int = field(init=False, default=0)
    """The newest request id the tick has answered: its effect is in every later state."""

    def __post_init__(self) -> None:
        self.tick = Tick(self.cfg)
        self.timing = LoopTiming(1.0 / self.cfg.loop.rolling_rate, self.cfg.loop.stall_threshold)
        self._pending: dict[int, Incoming] = {}
        self._next_state = 0.0

    # -- the step ------------------------------------------------------------------------
    def step(self, now: float, requests: Iterable[Incoming] = (),
             mocap: Sequence[MocapArrival] = (), operator: Link | None = None
             ) -> TickResult | None:
        """One control tick at ``now`` [s]; None when the tick failed (SAFE was sent)."""
        self.stats.ticks += 1
        snap = self.io.snapshot(now)
        envs = self._accept(now, requests)
        try:
            res = self.tick.step(now, snap, envs, list(mocap), operator)
        except Exception as e:  # the loop must survive, and the vehicle be made safe
            self.stats.tick_errors += 1
            self.stats.last_error = f"{type(e).__name__}: {e}"
            log.exception("tick failed")
            self.io.apply(SAFE, 0.0, now)
            failed = Reply.failure("internal", f"rqd tick failed: {self.stats.last_error}")
            for env in envs:
                req = self._pending.pop(env.id, None)
                if req is not None:
                    req.reply(failed.to_json())
            return None
        heading = res.estimate.heading if res.estimate is not None else 0.0
        self.io.apply(res.actuation, heading, now)
        for sample in res.forward:
            self.io.external_pose(sample, now)
            self.stats.mocap_forwarded += 1
        self._answer(now, res)
        for ev in res.output.events:
            self.event(ev.to_json())
        for err in self.io.take_errors():
            self.event({"t": now, "level": "error", "kind": "driver", "message": err})
        self._log_step(now, res)
        self._state_due(now, snap, res)
        return res

    def _accept(self, now: float, requests: Iterable[Incoming]) -> list[Envelope]:
        """Parse each request: refused ones are answered at once, the rest wrapped."""
        envs: list[Envelope] = []
        for req in requests:
            self.stats.requests += 1
            try:
                r = parse_request(req.verb, req.payload,
                                  speed_max=self.cfg.controllers.mpc.speed_max)
            except RequestError as e:
                self.stats.refused_parse += 1
                body = e.reply().to_json()
                req.reply(body)
                self._log("/request", now, {"verb": req.verb, "reply": body})
                continue
            env = self.tick.envelope(r)
            self._pending[env.id] = req
            envs.append(env)
            self._log("/request", now, {"id": env.id, "verb": req.verb, "args": req.payload})
        return envs

    def _answer(self, now: float, res: TickResult) -> None:
        for r in res.output.replies:
            self.applied = max(self.applied, r.request_id)
            req = self._pending.pop(r.request_id, None)
            if req is None:
                continue
            body = {**r.reply.to_json(), "request_id": r.request_id}
            req.reply(body)
            self._log("/request", now, {"id": r.request_id, "verb": r.verb, "reply": body})

    def _log(self, topic: str, t: float, msg: dict[str, Any]) -> None:
        if self.recorder is not None:
            self.recorder.write(topic, t, msg)

    def _log_step(self, now: float, res: TickResult) -> None:
        if self.recorder is None:
            return
        act = res.actuation
        self.recorder.write("/command", now, {"wheel": act.wheel, "wheel_torque": act.wheel_torque,
                                              "rotors": act.rotors})
        if res.dispatch.reference:
            self.recorder.write("/reference", now, res.dispatch.reference)
        if res.dispatch.controller:
            self.recorder.write("/controller", now, res.dispatch.controller)

    # -- outputs -------------------------------------------------------------------------
    def event(self, ev: dict[str, Any]) -> None:
        """Emit an event: the hooks, the flight log and the process log."""
        for hook in self.on_event:
            hook(ev)
        self._log("/event", float(ev.get("t", 0.0)), ev)
        if self.log_events:
            log.log(_LEVELS.get(str(ev.get("level")), logging.INFO), "%s: %s",
                    ev.get("kind"), ev.get("message"))

    def loop_figures(self) -> dict[str, Any]:
        """The state's ``loop`` field."""
        rep = self.timing.report()
        return {"period_s": self.tick.period(), "late_median_s": rep.late_median_s,
                "late_p99_s": rep.late_p99_s, "missed": rep.missed, "stalls": rep.stalls,
                "ticks": rep.ticks, "tick_errors": self.stats.tick_errors}

    def _state_due(self, t: float, snap: Snapshot, res: TickResult) -> None:
        if t + 1e-9 < self._next_state:
            return
        self._next_state = max(self._next_state + 1.0 / self.cfg.zenoh.state_rate, t)
        msg = state_message(t, snap, res, self.tick.energy, self.loop_figures(),
                            self.cfg.vehicle)
        msg["applied"] = self.applied
        msg["process"] = self.process.sample(t)
        if self.state_extras is not None:
            msg.update(self.state_extras())
        if self.health_extras is not None:
            msg["health"].update(self.health_extras(t))
        self.last_state = msg
        for hook in self.on_state:
            hook(t, msg, snap, res)
        if self.recorder is not None:  # the flight log and the live view: one call
            self.recorder.publish(t, msg, Extras(res.dispatch.preview, self.others))

    def cancel_pending(self, code: str, message: str) -> None:
        """Answer every request still waiting (at shutdown)."""
        for req in self._pending.values():
            req.reply(Reply.failure(code, message).to_json())
        self._pending.clear()


@dataclass
class ScriptedRequest:
    """A request from a script or a test, answered through ``on_reply(body)``."""

    verb: str
    payload: Any
    on_reply: Callable[[dict[str, Any]], None]

    def reply(self, body: dict[str, Any]) -> None:
        """Hand the reply over."""
        self.on_reply(body)
