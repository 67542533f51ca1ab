"""One control tick: snapshot -> estimate -> core.step -> dispatch -> actuation, plus the state
message. Pure apart from the memory it keeps (the core's state value, the controllers', the
energy counters); the real-time daemon and the fast simulation run this same object.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from rqd.config import Config
from rqd.config.vehicle import Vehicle
from rqd.controllers.estimator import MocapSample
from rqd.core.machine import (
    Attitude,
    Battery,
    Core,
    Envelope,
    Inputs,
    LandedState,
    Link,
    Output,
    Pose,
    RollStatus,
    State,
    Tilt,
    TransitionStatus,
    WheelSpeed,
)
from rqd.core.modes import Mode
from rqd.core.requests import Reply, Request
from rqd.drivers.rotors import rotor_command
from rqd.pipeline.collision import CollisionDetector, Impact
from rqd.pipeline.derived import Estimate, estimate
from rqd.pipeline.dispatch import Dispatcher, DispatchResult
from rqd.pipeline.ports import Actuation, Snapshot
from rqd.pipeline.pose_source import Fused, Fusion, MocapArrival

_LANDED = {s.value: s for s in LandedState}


@dataclass
class Energy:
    """Electrical energy drawn [J] and distance travelled [m], integrated per tick."""

    joules: float = 0.0
    metres: float = 0.0
    watts: float = 0.0
    _t: float | None = None
    _xy: tuple[float, float] | None = None

    def update(self, t: float, snap: Snapshot, est: Estimate | None) -> None:
        """Add what happened since the last call."""
        b = snap.battery
        dt = 0.0 if self._t is None else max(0.0, t - self._t)
        self._t = t
        if b is not None and math.isfinite(b.current) and math.isfinite(b.voltage):
            self.watts = b.voltage * b.current
            self.joules += self.watts * dt
        if est is not None:
            xy = (est.x, est.y)
            if self._xy is not None:
                d = math.hypot(xy[0] - self._xy[0], xy[1] - self._xy[1])
                if d < 1.0:  # a jump (pose reset) is not travel
                    self.metres += d
            self._xy = xy

    def as_json(self) -> dict[str, float | None]:
        """The state's ``energy`` field."""
        return {"joules": self.joules, "metres": self.metres, "watts": self.watts,
                "j_per_m": self.joules / self.metres if self.metres > 0.01 else None}


@dataclass(frozen=True)
class TickResult:
    """Everything one tick decided."""

    t: float
    output: Output
    dispatch: DispatchResult
    estimate: Estimate | None
    fused: Fused = field(default_factory=lambda: Fused(None))
    forward: tuple[MocapSample, ...] = ()
    """Mocap poses to forward to the flight controller's EKF this tick."""

    @property
    def actuation(self) -> Actuation:
        """What to send."""
        return self.dispatch.actuation


@dataclass
class Tick:
    """The control tick with its memory."""

    cfg: Config
    core: Core = field(init=False)
    dispatcher: Dispatcher = field(init=False)
    fusion: Fusion = field(init=False)
    collision: CollisionDetector = field(init=False)
    state: State = field(init=False)
    energy: Energy = field(default_factory=Energy)
    last: TickResult | None = None
    _next_id: int = 0

    def __post_init__(self) -> None:
        self.core = Core(self.cfg)
        self.dispatcher = Dispatcher(self.cfg)
        self.fusion = Fusion(self.cfg)
        self.collision = CollisionDetector(self.cfg.failsafe)
        self.state = self.core.initial_state(0.0)

    def new_request_id(self) -> int:
        """An id for a request's envelope."""
        self._next_id += 1
        return self._next_id

    def period(self) -> float:
        """The loop period the current mode wants [s]."""
        lp = self.cfg.loop
        m = self.state.mode
        if m == Mode.TRANSITIONING:
            return 1.0 / lp.transition_rate
        if m == Mode.ROLLING:
            return 1.0 / lp.rolling_rate
        return 1.0 / max(lp.flight_rate, 20.0)

    def inputs(self, snap: Snapshot, est: Estimate | None,
               requests: Sequence[Envelope], fused: Fused | None = None,
               operator: Link | None = None, impact: Impact | None = None) -> Inputs:
        """The core's inputs from a snapshot (and the pose source's verdict)."""
        prev = self.last.dispatch if self.last is not None else None
        att = snap.attitude
        pose = snap.pose
        problem = ""
        core_pose = (Pose(pose.t, est.x, est.y, pose.position[2], est.heading)
                     if pose is not None and est is not None else None)
        if fused is not None and fused.ekf_in_charge and est is not None:
            core_pose = Pose(est.t, est.x, est.y, est.z, est.heading) if fused.pose_ok else None
            problem = fused.problem
        return Inputs(
            fc=Link(snap.fc.ok, snap.fc.age_s),
            servo=Link(snap.servo.ok, snap.servo.age_s),
            armed=snap.armed,
            landed=_LANDED.get(snap.landed, LandedState.UNKNOWN),
            pose=core_pose, pose_problem=problem,
            attitude=(Attitude(att.t, est.roll, est.pitch, est.yaw, est.yaw_rate)
                      if att is not None and est is not None else None),
            tilt=(Tilt(att.t, est.theta, est.theta_rate)
                  if att is not None and est is not None else None),
            wheel=(WheelSpeed(snap.wheel.t, snap.wheel.omega) if snap.wheel is not None
                   else None),
            battery=(Battery(snap.battery.t, snap.battery.voltage,
                             snap.battery.remaining if math.isfinite(snap.battery.remaining)
                             else None) if snap.battery is not None else None),
            collision=snap.collision or impact is not None,
            collision_what=impact.describe() if impact is not None else "",
            servo_faults=snap.wheel.faults if snap.wheel is not None else (),
            operator=operator,
            fc_mode=snap.fc_mode,
            fc_preflight=snap.fc_preflight, fc_refusal=snap.fc_refusal,
            fc_refused_at=snap.fc_refused_at,
            requests=tuple(requests),
            transition=prev.transition if prev is not None else TransitionStatus(),
            roll=prev.roll if prev is not None else RollStatus(),
        )

    def step(self, now: float, snap: Snapshot, requests: Sequence[Envelope] = (),
             mocap: Sequence[MocapArrival] = (), operator: Link | None = None) -> TickResult:
        """One tick at ``now`` [s]; ``mocap``: the samples that arrived since the last one;
        ``operator``: whether an operator is there (None: not watched)."""
        self.fusion.mocap(mocap)
        fused = self.fusion.step(now, snap,
                                 estimate(snap, self.cfg.vehicle.geometry.wheel_radius),
                                 self.state.mode is Mode.ROLLING)
        est = fused.estimate
        driving = (self.state.mode is Mode.ROLLING and self.last is not None
                   and self.last.actuation.wheel == "torque")
        impact = self.collision.step(now, est.speed if est is not None else None, driving)
        self.state, out = self.core.step(
            now, self.inputs(snap, est, requests, fused, operator, impact), self.state)
        disp = self.dispatcher.step(now, est, out.commands)
        self.energy.update(now, snap, est)
        self.last = TickResult(now, out, disp, est, fused, self.fusion.forward())
        return self.last

    def replies(self, result: TickResult) -> dict[int, Reply]:
        """The replies of a tick by request id."""
        return {r.request_id: r.reply for r in result.output.replies}

    def envelope(self, req: Request) -> Envelope:
        """Wrap a validated request with a fresh id."""
        return Envelope(self.new_request_id(), req)


def state_message(t: float, snap: Snapshot, res: TickResult | None, energy: Energy,
                  loop: dict[str, Any], vehicle: Vehicle | None = None) -> dict[str, Any]:
    """The contract's state JSON (../shared/spec/interfaces.md) plus rqd's extra fields,
    one helper per field group; the shell adds its own (``applied``, ``process``, ``api``)."""
    msg: dict[str, Any] = {"t": t, **_mode_fields(res), **_motion_fields(snap, res),
                           "wheel": _wheel_fields(snap, res),
                           "rotors": _rotor_fields(snap, res, vehicle),
                           "battery": _battery_fields(snap), "energy": energy.as_json(),
                           "health": _health_fields(snap, res),
                           "pose_source": ("estimator" if res is not None
                                           and res.fused.ekf_in_charge else "fc"),
                           "armed": snap.armed, "fc_mode": snap.fc_mode, "loop": loop}
    if res is not None:
        msg["reference"] = res.dispatch.reference
        msg["controller"] = res.dispatch.controller
        msg["saturated"] = list(res.actuation.saturated)
    return msg


def _mode_fields(res: TickResult | None) -> dict[str, Any]:
    out = res.output if res is not None else None
    if out is None:
        return {"mode": "disarmed", "substate": "", "failsafes": []}
    return {"mode": str(out.mode), "substate": str(out.substate),
            "failsafes": list(out.failsafes)}


def _motion_fields(snap: Snapshot, res: TickResult | None) -> dict[str, Any]:
    """Position and velocity (the estimator's when it is in charge), attitude, heading,
    theta."""
    est = res.estimate if res is not None else None
    pos = list(snap.pose.position) if snap.pose is not None else None
    vel = list(snap.pose.velocity) if snap.pose is not None else None
    if est is not None and res is not None and res.fused.ekf_in_charge:
        pos = [est.x, est.y, pos[2] if pos is not None else est.z]
    return {"position": pos, "velocity": vel,
            "attitude": [est.roll, est.pitch, est.yaw] if est is not None else None,
            "heading": est.heading if est is not None else None,
            "theta": est.theta if est is not None else None}


def _wheel_fields(snap: Snapshot, res: TickResult | None) -> dict[str, Any]:
    act = res.actuation if res is not None else None
    return {"omega": snap.wheel.omega if snap.wheel else None,
            "torque": snap.wheel.torque if snap.wheel else None,
            "command": act.wheel if act is not None else "off",
            "torque_cmd": act.wheel_torque if act is not None else 0.0}


def _rotor_fields(snap: Snapshot, res: TickResult | None,
                  vehicle: Vehicle | None) -> list[dict[str, Any]]:
    """Each rotor's commanded thrust, the DShot value the ESCs are sent, the ESC's rpm."""
    act = res.actuation if res is not None else None
    rotors = act.rotors if act is not None and act.rotors is not None else None
    dshot = None
    if rotors is not None and vehicle is not None:
        dshot = [int(x) for x in rotor_command(vehicle, rotors).dshot3d]
    return [{"thrust": rotors[i] if rotors is not None else None,
             "dshot": dshot[i] if dshot is not None else None,
             "rpm": snap.esc_rpm[i] if snap.esc_rpm is not None else None} for i in range(4)]


def _battery_fields(snap: Snapshot) -> dict[str, Any] | None:
    b = snap.battery
    if b is None:
        return None
    return {"voltage": b.voltage, "current": _num(b.current),
            "consumed_mah": _num(b.consumed_mah), "remaining": _num(b.remaining)}


def _health_fields(snap: Snapshot, res: TickResult | None) -> dict[str, Any]:
    """Each link's state and age; the estimator's verdict when it runs."""
    health: dict[str, Any] = {name: {"ok": h.ok, "state": h.state, "age_s": _num(h.age_s)}
                              for name, h in (("fc", snap.fc), ("servo", snap.servo),
                                              ("rotors", snap.rotors))}
    health["fc"]["preflight"] = list(snap.fc_preflight)
    h = res.fused.health if res is not None else None
    if h is not None:
        health["estimator"] = {
            "ok": h.ok, "state": h.verdict, "age_s": _num(h.ages.get("mocap", math.inf)),
            "reasons": list(h.reasons), "position_std": _num(h.position_std),
            "yaw_std": _num(h.yaw_std), "latency": _num(h.latency)}
    return health


def _num(x: float) -> float | None:
    return x if math.isfinite(x) else None
