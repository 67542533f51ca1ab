"""``rqd sim --fast``: the whole stack in one process in virtual time, as fast as the CPU goes.

The very same tick (core, dispatcher, controllers, allocation) and the very same fake
behaviours (the ArduCopter-like flight controller's loops, the RMD-X servo's loops) and plant
as a real-time run; only the transports are in-process adapters (:mod:`rqd.inproc`). The
scenario's script goes through the same request parser and core as a Zenoh command would.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rqd.clock import LoopTiming
from rqd.config import Config
from rqd.drivers.fake.fc import FakeFC
from rqd.drivers.fake.plant import Plant
from rqd.drivers.fake.servo import FakeRmdx
from rqd.fakes import place, truth_sample
from rqd.inproc import InProcessFc, InProcessPilot, InProcessServo, apply, snapshot
from rqd.metrics import Metrics
from rqd.pilot import Pilot, angle_max_of
from rqd.recorder import Recorder, pose_message
from rqd.requests import RequestError, parse_request
from rqd.scenario import Scenario, ScriptRunner
from rqd.tick import Tick, state_message


@dataclass
class SimResult:
    """What a run produced."""

    scenario: str
    passed: bool
    sim_time: float
    wall_time: float
    figures: dict[str, Any]
    criteria: list[dict[str, Any]]
    steps: list[dict[str, Any]]
    failure: str = ""
    events: list[dict[str, Any]] = field(default_factory=list)
    trace: dict[str, list[float]] = field(default_factory=dict)
    modes: list[str] = field(default_factory=list)
    """mode/substate at each state sample."""
    paper: dict[str, Any] = field(default_factory=dict)
    """The scenario's reference figures (its ``paper`` table)."""
    boxes: list[Any] = field(default_factory=list)
    """The world's boxes (for the plan-view plot)."""

    @property
    def speedup(self) -> float:
        """Simulated seconds per wall second."""
        return self.sim_time / self.wall_time if self.wall_time > 0 else math.inf


READY_TIMEOUT = 10.0  # s: links and pose must be up by then


def _ready(state: dict[str, Any] | None) -> bool:
    """The links are up and the pose is known: what READY=1 means for the daemon."""
    if state is None or state.get("theta") is None or state.get("battery") is None:
        return False
    h = state.get("health", {})
    return all(h.get(k, {}).get("ok") for k in ("fc", "servo"))


def build_plant(cfg: Config, sc: Scenario) -> Plant:
    """The plant for a scenario, placed at its start."""
    plant = Plant(cfg.vehicle, rate=cfg.fakes.plant_rate, world=sc.world, seed=cfg.fakes.seed)
    place(plant, sc.start)
    return plant


def run_fast(cfg: Config, sc: Scenario, out: Path | None = None,
             progress: Callable[[float, dict[str, Any]], None] | None = None) -> SimResult:
    """Run ``sc`` in virtual time; write ``log.mcap`` into ``out`` when given."""
    wall0 = time.perf_counter()
    plant = build_plant(cfg, sc)
    fake_fc = FakeFC(cfg, plant, now=0.0)
    fake_servo = FakeRmdx(cfg.links.servo.motor_id, cfg.vehicle.wheel, plant)
    fc = InProcessFc(cfg, fake_fc)
    servo = InProcessServo(cfg, fake_servo)
    tick = Tick(cfg)
    runner = ScriptRunner(sc)
    metrics = Metrics(cfg, sc)
    rec: Recorder | None = None
    if out is not None and cfg.logging.enabled:
        rec = Recorder(out / "log.mcap", cfg.logging.chunk_seconds)
        rec.start()
    h = 1.0 / cfg.fakes.plant_rate
    state_dt = 1.0 / cfg.zenoh.state_rate
    timing = LoopTiming(1.0 / cfg.loop.rolling_rate, cfg.loop.stall_threshold)
    t = 0.0
    next_ctrl = 0.0
    next_state = 0.0
    last_state: dict[str, Any] | None = None
    events: list[dict[str, Any]] = []
    pending: dict[int, Any] = {}
    n = 0
    ready_at: float | None = None
    plant_events: list[dict[str, Any]] = []
    pilot: InProcessPilot | None = None
    try:
        while t < sc.time_limit and not runner.finished:
            if ready_at is None and t > READY_TIMEOUT:
                break
            if t + 1e-9 >= next_ctrl:
                timing.record(next_ctrl, t)
                fc.heartbeat(t)
                snap = snapshot(t, fc, servo)
                envs = []
                if ready_at is None and _ready(last_state):
                    ready_at = t
                    metrics.ready_at = t
                step = runner.poll(t, last_state) if ready_at is not None else None
                if step is not None and step.pilot is not None:
                    pilot = InProcessPilot(Pilot(step.pilot, angle_max_of(cfg)), fc)
                    metrics.pilot = pilot.pilot
                    if rec:
                        rec.write("/request", t, {"verb": "pilot",
                                                  "args": step.pilot.model_dump(mode="json")})
                elif step is not None:
                    try:
                        req = parse_request(step.verb, step.args,
                                            speed_max=cfg.controllers.mpc.speed_max)
                        env = tick.envelope(req)
                        envs.append(env)
                        pending[env.id] = step
                        if rec:
                            rec.write("/request", t, {"verb": step.verb, "args": step.args})
                    except RequestError as e:
                        runner.on_reply(t, e.reply().to_json())
                res = tick.step(t, snap, envs)
                for r in res.output.replies:
                    if r.request_id in pending:
                        pending.pop(r.request_id)
                        runner.on_reply(t, r.reply.to_json())
                        if rec:
                            rec.write("/request", t, {"verb": r.verb, "reply": r.reply.to_json()})
                heading = res.estimate.heading if res.estimate is not None else 0.0
                apply(res.actuation, heading, t, fc, servo)
                for ev in res.output.events:
                    events.append(ev.to_json())
                    if rec:
                        rec.write("/event", t, ev.to_json())
                if t + 1e-9 >= next_state:
                    next_state += state_dt
                    rep = timing.report()
                    last_state = state_message(t, snap, res, tick.energy,
                                               {"period_s": tick.period(),
                                                "late_p99_s": rep.late_p99_s,
                                                "missed": rep.missed}, cfg.vehicle)
                    truth = truth_sample(plant, plant_events)
                    truth.setdefault("yaw", plant.yaw())
                    metrics.on_sample(t, last_state, truth)
                    plant_events = []
                    if rec:
                        rec.write("/state", t, last_state)
                        rec.write("/pose", t, pose_message(t, plant.position(), plant.attitude()))
                        rec.write("/controller", t, res.dispatch.controller)
                    if progress is not None:
                        progress(t, last_state)
                next_ctrl += tick.period()
            if pilot is not None:
                pilot.tick(t)
                if pilot.pilot.finished:
                    p = pilot.pilot
                    runner.on_reply(t, {"ok": True} if p.phase == "done" else
                                    {"ok": False, "error": {"code": "pilot",
                                                            "message": p.failure}})
                    pilot = None
            fc.on_tick(fake_fc.tick(t), t)
            servo.tick(t)
            plant.step(h)
            for ce in plant.drain_events():
                plant_events.append({"kind": str(ce.kind), "t": ce.t, "detail": ce.detail})
            n += 1
            t = n * h
    finally:
        if rec:
            rec.close()
    if ready_at is None:
        runner.failed = "links never came up (fc and servo ok, pose and battery known)"
    if not runner.finished and not runner.failed:
        runner.failed = f"time limit {sc.time_limit:g} s reached at step {runner.index}"
    figures = metrics.figures(runner, events)
    crit = metrics.judge(figures)
    passed = not runner.failed and all(c["pass"] for c in crit)
    return SimResult(sc.name, passed, t, time.perf_counter() - wall0, figures, crit,
                     runner.summary(), runner.failed, events, metrics.trace, metrics.modes,
                     dict(sc.paper), list(sc.world.boxes))
