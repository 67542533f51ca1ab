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
from rqd.drivers.fake.plant import Plant
from rqd.net.foxglove import FoxgloveError
from rqd.runtime.channels import Other, scene_for
from rqd.runtime.recorder import Recorder
from rqd.runtime.shell import ScriptedRequest, Shell
from rqd.sim.inproc import InProcessPilot
from rqd.sim.metrics import Metrics
from rqd.sim.pilot import Pilot, angle_max_of
from rqd.sim.rig import place, truth_sample
from rqd.sim.scenario import Scenario, ScriptRunner
from rqd.sim.virtual import VirtualRig, uses_mocap, virtual_time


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
    plant = Plant.from_config(cfg, world=sc.world)
    place(plant, sc.start)
    return plant


class FastVehicle:
    """One vehicle of a fast run, advanced one plant step at a time (:meth:`advance`): its
    fakes (:class:`~rqd.sim.virtual.VirtualRig`), the shell step, the script runner and the
    metrics. :func:`run_fast` runs one; :mod:`rqd.sim.fleet` steps several together in one
    virtual time."""

    def __init__(self, cfg: Config, sc: Scenario, out: Path | None = None,
                 progress: Callable[[float, dict[str, Any]], None] | None = None,
                 plant: Plant | None = None, live: bool = False) -> None:
        """``live``: serve the run on the config's Foxglove server (``foxglove.listen``)."""
        self.wall0 = time.perf_counter()
        cfg = virtual_time(cfg)
        self.cfg, self.sc, self.progress = cfg, sc, progress
        self.plant = plant if plant is not None else build_plant(cfg, sc)
        rec: Recorder | None = None
        self.live_port: int | None = None
        """The live Foxglove server's port, when ``live``."""
        self.live_error = ""
        logged = out is not None and cfg.logging.enabled
        if logged or live:
            rec = Recorder(out / "log.mcap" if out is not None and logged else None,
                           cfg.logging.chunk_seconds, rotate_seconds=cfg.logging.rotate_seconds,
                           scene=scene_for(cfg.vehicle, sc.world.boxes, cfg.zenoh.vehicle_id),
                           scene_rate=cfg.foxglove.scene_rate)
            rec.start()
            if live:
                try:
                    self.live_port = rec.serve(cfg.foxglove, name=f"rqd sim {sc.name}")
                except FoxgloveError as e:
                    self.live_error = f"{e}; the run goes on without the live view"
        self.events: list[dict[str, Any]] = []
        self.rig = VirtualRig(cfg, self.plant, mocap=uses_mocap(cfg))
        self.shell = Shell(cfg, self.rig.io, recorder=rec, on_event=[self.events.append],
                           on_state=[self._on_state], log_events=False)
        self.fake_fc, self.fc = self.rig.fake_fc, self.rig.fc
        self.tick = self.shell.tick
        self.runner = ScriptRunner(sc)
        self.metrics = Metrics(cfg, sc)
        self.h = 1.0 / cfg.fakes.plant_rate
        self.t = 0.0
        self.next_ctrl = 0.0
        self.contacts: list[dict[str, Any]] = []
        """Every event of the plant (collisions name the box or vehicle touched)."""
        self.n = 0
        self.ready_at: float | None = None
        self.plant_events: list[dict[str, Any]] = []
        self.pilot: InProcessPilot | None = None
        self.running = True

    @property
    def others(self) -> tuple[Other, ...]:
        """The other vehicles of a fleet, in this one's frame (set by :mod:`rqd.sim.fleet`)."""
        return self.shell.others

    @others.setter
    def others(self, value: tuple[Other, ...]) -> None:
        self.shell.others = value

    @property
    def rec(self) -> Recorder | None:
        """The flight log (when the run writes one)."""
        return self.shell.recorder

    @property
    def last_state(self) -> dict[str, Any] | None:
        """The newest state message."""
        return self.shell.last_state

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

    def _requests(self, t: float) -> list[ScriptedRequest]:
        """The script's next step, as a request (or the scripted RC pilot, started here)."""
        if self.ready_at is None and links_ready(self.last_state):
            self.ready_at = t
            self.metrics.ready_at = t
        step = self.runner.poll(t, self.last_state) if self.ready_at is not None else None
        if step is None:
            return []
        if step.pilot is not None:
            self.pilot = InProcessPilot(Pilot(step.pilot, angle_max_of(self.cfg)), self.fc)
            self.metrics.pilot = self.pilot.pilot
            if self.rec:
                self.rec.write("/request", t, {"verb": "pilot",
                                               "args": step.pilot.model_dump(mode="json")})
            return []
        return [ScriptedRequest(step.verb, step.args,
                                lambda body: self.runner.on_reply(self.t, body))]

    def _on_state(self, t: float, msg: dict[str, Any], snap: Any, res: Any) -> None:
        truth = truth_sample(self.plant, self.plant_events)
        truth.setdefault("yaw", self.plant.yaw())
        self.metrics.on_sample(t, msg, truth)
        self.plant_events = []
        if self.progress is not None:
            self.progress(t, msg)

    def _step(self) -> None:
        t = self.t
        if t + 1e-9 >= self.next_ctrl:
            self.shell.timing.record(self.next_ctrl, t)
            self.shell.step(t, self._requests(t), self.rig.take_mocap())
            self.next_ctrl += self.tick.period()
        if self.pilot is not None:
            self.pilot.tick(t)
            if self.pilot.pilot.finished:
                p = self.pilot.pilot
                self.runner.on_reply(t, {"ok": True} if p.phase == "done" else
                                     {"ok": False, "error": {"code": "pilot",
                                                             "message": p.failure}})
                self.pilot = None
        self.rig.advance(t, self.h)
        for contact in self.rig.take_events():
            self.plant_events.append(contact)
            self.contacts.append(contact)
        self.n += 1
        self.t = self.n * self.h

    def close(self) -> None:
        """Close the flight log."""
        if self.shell.recorder:
            self.shell.recorder.close()
            self.shell.recorder = None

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
             progress: Callable[[float, dict[str, Any]], None] | None = None,
             live: bool = False,
             announce: Callable[[str], None] | None = None) -> SimResult:
    """Run ``sc`` in virtual time; write ``log.mcap`` into ``out`` when given; ``live``:
    serve it on the Foxglove server too (its address told to ``announce``)."""
    v = FastVehicle(cfg, sc, out, progress, live=live)
    if announce is not None and (v.live_port is not None or v.live_error):
        announce(v.live_error or f"rqd sim: foxglove ws://{cfg.foxglove.host}:{v.live_port} "
                                 "(layout configs/foxglove/rqd.json)")
    try:
        while v.advance():
            pass
    finally:
        v.close()
    return v.result()
