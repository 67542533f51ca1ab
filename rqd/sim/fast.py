"""``rqd sim --fast``: the whole stack in one process in virtual time, as fast as the CPU goes.

The very same tick (core, dispatcher, controllers, allocation) and the very same fake
behaviours (the ArduCopter-like flight controller's loops, the RMD-X servo's loops) and plant
as a real-time run; only the transports are in-process adapters (:mod:`rqd.sim.inproc`). The
scenario's script goes through the same request parser and core as a Zenoh command would.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rqd.config import Config
from rqd.core.requests import RequestError, parse_request
from rqd.drivers.fake.fc import FakeFC
from rqd.drivers.fake.mocap import MocapSensor
from rqd.drivers.fake.plant import Plant
from rqd.drivers.fake.servo import FakeRmdx
from rqd.pipeline.pose_source import MocapArrival
from rqd.pipeline.tick import Tick, state_message
from rqd.runtime.clock import LoopTiming
from rqd.runtime.recorder import Recorder, pose_message
from rqd.sim.inproc import InProcessFc, InProcessPilot, InProcessServo, apply, snapshot
from rqd.sim.metrics import Metrics
from rqd.sim.pilot import Pilot, angle_max_of
from rqd.sim.rig import place, truth_sample
from rqd.sim.scenario import Scenario, ScriptRunner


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


def links_ready(state: dict[str, Any] | None) -> bool:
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


class FastVehicle:
    """One vehicle of a fast run, advanced one plant step at a time (:meth:`advance`): its
    plant, fake FC and servo, tick, script runner and metrics. :func:`run_fast` runs one;
    :mod:`rqd.sim.fleet` steps several together in one virtual time."""

    def __init__(self, cfg: Config, sc: Scenario, out: Path | None = None,
                 progress: Callable[[float, dict[str, Any]], None] | None = None,
                 plant: Plant | None = None) -> None:
        self.wall0 = time.perf_counter()
        self.cfg, self.sc, self.progress = cfg, sc, progress
        self.plant = plant if plant is not None else build_plant(cfg, sc)
        self.fake_fc = FakeFC(cfg, self.plant, now=0.0)
        self.fake_servo = FakeRmdx(cfg.links.servo.motor_id, cfg.vehicle.wheel, self.plant)
        self.fc = InProcessFc(cfg, self.fake_fc)
        self.servo = InProcessServo(cfg, self.fake_servo)
        self.tick = Tick(cfg)
        self.mocap = (MocapSensor(cfg.fakes.sensors, seed=cfg.fakes.seed)
                      if self.tick.fusion.enabled else None)
        """Motion capture of the plant, when the pose comes from it (estimator.pose_source)."""
        self.arrived: list[MocapArrival] = []
        self.runner = ScriptRunner(sc)
        self.metrics = Metrics(cfg, sc)
        self.rec: Recorder | None = None
        if out is not None and cfg.logging.enabled:
            self.rec = Recorder(out / "log.mcap", cfg.logging.chunk_seconds,
                                rotate_seconds=cfg.logging.rotate_seconds)
            self.rec.start()
        self.h = 1.0 / cfg.fakes.plant_rate
        self.state_dt = 1.0 / cfg.zenoh.state_rate
        self.timing = LoopTiming(1.0 / cfg.loop.rolling_rate, cfg.loop.stall_threshold)
        self.t = 0.0
        self.next_ctrl = 0.0
        self.next_state = 0.0
        self.last_state: dict[str, Any] | None = None
        self.events: list[dict[str, Any]] = []
        self.contacts: list[dict[str, Any]] = []
        """Every event of the plant (collisions name the box or vehicle touched)."""
        self.pending: dict[int, Any] = {}
        self.n = 0
        self.ready_at: float | None = None
        self.plant_events: list[dict[str, Any]] = []
        self.pilot: InProcessPilot | None = None
        self.running = True

    def advance(self) -> bool:
        """One plant step; False (and nothing done) once the run is over."""
        if not self.running:
            return False
        if not (self.t < self.sc.time_limit and not self.runner.finished) or (
                self.ready_at is None and self.t > READY_TIMEOUT):
            self.running = False
            return False
        self._step()
        return True

    def _step(self) -> None:
        cfg, t, rec, runner, tick = self.cfg, self.t, self.rec, self.runner, self.tick
        fc, servo, plant = self.fc, self.servo, self.plant
        if t + 1e-9 >= self.next_ctrl:
            self.timing.record(self.next_ctrl, t)
            fc.heartbeat(t)
            snap = snapshot(t, fc, servo)
            envs = []
            if self.ready_at is None and links_ready(self.last_state):
                self.ready_at = t
                self.metrics.ready_at = t
            step = runner.poll(t, self.last_state) if self.ready_at is not None else None
            if step is not None and step.pilot is not None:
                self.pilot = InProcessPilot(Pilot(step.pilot, angle_max_of(cfg)), fc)
                self.metrics.pilot = self.pilot.pilot
                if rec:
                    rec.write("/request", t, {"verb": "pilot",
                                              "args": step.pilot.model_dump(mode="json")})
            elif step is not None:
                try:
                    req = parse_request(step.verb, step.args,
                                        speed_max=cfg.controllers.mpc.speed_max)
                    env = tick.envelope(req)
                    envs.append(env)
                    self.pending[env.id] = step
                    if rec:
                        rec.write("/request", t, {"verb": step.verb, "args": step.args})
                except RequestError as e:
                    runner.on_reply(t, e.reply().to_json())
            res = tick.step(t, snap, envs, self.arrived)
            self.arrived = []
            for sample in res.forward:
                fc.vision(sample, t)
            for r in res.output.replies:
                if r.request_id in self.pending:
                    self.pending.pop(r.request_id)
                    runner.on_reply(t, r.reply.to_json())
                    if rec:
                        rec.write("/request", t, {"verb": r.verb, "reply": r.reply.to_json()})
            heading = res.estimate.heading if res.estimate is not None else 0.0
            apply(res.actuation, heading, t, fc, servo)
            for ev in res.output.events:
                self.events.append(ev.to_json())
                if rec:
                    rec.write("/event", t, ev.to_json())
            if t + 1e-9 >= self.next_state:
                self.next_state += self.state_dt
                rep = self.timing.report()
                self.last_state = state_message(t, snap, res, tick.energy,
                                                {"period_s": tick.period(),
                                                 "late_p99_s": rep.late_p99_s,
                                                 "missed": rep.missed}, cfg.vehicle)
                truth = truth_sample(plant, self.plant_events)
                truth.setdefault("yaw", plant.yaw())
                self.metrics.on_sample(t, self.last_state, truth)
                self.plant_events = []
                if rec:
                    rec.write("/state", t, self.last_state)
                    rec.write("/pose", t, pose_message(t, plant.position(), plant.attitude()))
                    rec.write("/controller", t, res.dispatch.controller)
                if self.progress is not None:
                    self.progress(t, self.last_state)
            self.next_ctrl += tick.period()
        if self.pilot is not None:
            self.pilot.tick(t)
            if self.pilot.pilot.finished:
                p = self.pilot.pilot
                runner.on_reply(t, {"ok": True} if p.phase == "done" else
                                {"ok": False, "error": {"code": "pilot",
                                                        "message": p.failure}})
                self.pilot = None
        fc.on_tick(self.fake_fc.tick(t), t)
        servo.tick(t)
        if self.mocap is not None:
            self.arrived.extend(self.mocap.poll(plant))
        plant.step(self.h)
        for ce in plant.drain_events():
            contact = {"kind": str(ce.kind), "t": ce.t, "detail": ce.detail}
            self.plant_events.append(contact)
            self.contacts.append(contact)
        self.n += 1
        self.t = self.n * self.h

    def close(self) -> None:
        """Close the flight log."""
        if self.rec:
            self.rec.close()
            self.rec = None

    def result(self) -> SimResult:
        """What the run produced (call once it is over)."""
        runner = self.runner
        if self.ready_at is None:
            runner.failed = "links never came up (fc and servo ok, pose and battery known)"
        if not runner.finished and not runner.failed:
            runner.failed = f"time limit {self.sc.time_limit:g} s reached at step {runner.index}"
        figures = self.metrics.figures(runner, self.events)
        crit = self.metrics.judge(figures)
        passed = not runner.failed and all(c["pass"] for c in crit)
        sc = self.sc
        return SimResult(sc.name, passed, self.t, time.perf_counter() - self.wall0, figures,
                         crit, runner.summary(), runner.failed, self.events,
                         self.metrics.trace, self.metrics.modes, dict(sc.paper),
                         list(sc.world.boxes))


def run_fast(cfg: Config, sc: Scenario, out: Path | None = None,
             progress: Callable[[float, dict[str, Any]], None] | None = None) -> SimResult:
    """Run ``sc`` in virtual time; write ``log.mcap`` into ``out`` when given."""
    v = FastVehicle(cfg, sc, out, progress)
    try:
        while v.advance():
            pass
    finally:
        v.close()
    return v.result()
