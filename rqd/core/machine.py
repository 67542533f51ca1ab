"""The core: ``Core.step(now, inputs, state) -> (state, output)``, pure and deterministic.

No I/O, no clock, no controllers: time comes in as ``now`` [s, monotonic], everything the
vehicle reported since the last step comes in as :class:`Inputs`, and the previous
:class:`State` (immutable) comes back. Out go the new state and an :class:`Output`: the mode
and substate, events ``{t, level, kind, message, ...}``, a reply to each request, and
high-level commands for the dispatcher, which maps them to controllers and drivers.

One step, in order (the inputs' :class:`Flags` computed once first; the mode requirements'
facts and the failsafes' inputs are both views of them and of the state):
1. reality: what the flight controller and the controllers report (armed, disarmed,
   altitude reached, touchdown, transition phase done, path done, wheel stopped) moves the
   mode machine, so it never drifts from the vehicle (per mode: :data:`WATCH`);
2. failsafes (:mod:`rqd.core.failsafe`): the most severe newly due action is applied;
3. requests, in arrival order: each gets a reply (arm and disarm once the flight controller
   confirms, or a timeout);
4. commands from the resulting state.

Entering a mode resets the state that belongs to other modes and does what :data:`ON_ENTER`
says for it (take-off altitude, land, disarm, the setpoint, the hold posture, the transition
leg, the roll reference).

Commands are either *one-shot* (:class:`FlightAction`, :class:`Disarm`: act once, on the
step they appear) or *standing* (:class:`FlightSetpoint`, :class:`RollReference`,
:class:`TransitionGoal`, :class:`WheelStop`, :class:`RotorsStop`: repeated every step while
they apply; a standing command with the same ``started_at`` is the same reference). Setpoints
to the flight controller are not sent while its link is lost.

Transition phases (:data:`PHASES`, as PX4's VTOL transitions): each has a minimum time, a done predicate
(theta at the target, or the controller's completion predicate for the current goal), a
timeout and a declared abort target: to_roll aborts back to lying flat (landed), to_fly back
to upright (rolling). An abort runs the opposite direction's phases; an abort that itself
fails holds the vehicle in FAILSAFE.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from enum import StrEnum
from typing import Any, Literal

from pydantic import ValidationError

from rqd.config import Config
from rqd.controllers.paths import CirclePath, LinePath
from rqd.core import failsafe as fs
from rqd.core.failsafe import Action, FailsafeState
from rqd.core.modes import (
    TABLE,
    TO_ROLL,
    Cond,
    Facts,
    LinkFact,
    Mode,
    Posture,
    Row,
    Substate,
    Trigger,
    check,
    choose,
    phrase,
    rows_for,
    secs,
)
from rqd.core.requests import (
    ArmRequest,
    DisarmRequest,
    ErrorCode,
    GotoRequest,
    LandRequest,
    Path,
    Reply,
    Request,
    RollRequest,
    StatusRequest,
    StopRequest,
    TakeoffRequest,
    TransitionRequest,
    VelocityRequest,
)

__all__ = ["ON_ENTER", "PHASES", "WATCH", "Attitude", "Battery", "Command", "Core", "Disarm",
           "Envelope", "Event", "Flags", "FlightAction", "FlightSetpoint", "Inputs", "LandedState",
           "Link", "Output", "PhaseSpec", "Pose", "ReplyTo", "RollReference", "RollStatus",
           "RotorsStop", "State", "Tilt", "TransitionGoal", "TransitionState", "TransitionStatus",
           "WheelSpeed", "WheelStop"]


# --- inputs ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Link:
    """A link's health from its driver: ``ok`` and the age of the last message [s]."""

    ok: bool = False
    age_s: float = math.inf


class LandedState(StrEnum):
    """The flight controller's landed state (MAVLink EXTENDED_SYS_STATE)."""

    UNKNOWN = "unknown"
    ON_GROUND = "on_ground"
    IN_AIR = "in_air"
    TAKING_OFF = "taking_off"
    LANDING = "landing"


@dataclass(frozen=True)
class Pose:
    """Position (ENU) [m] and yaw [rad] measured at ``t`` [s, core clock]."""

    t: float
    x: float
    y: float
    z: float
    yaw: float = 0.0


@dataclass(frozen=True)
class Attitude:
    """Body attitude [rad] and yaw rate [rad/s] measured at ``t`` [s]."""

    t: float
    roll: float
    pitch: float
    yaw: float
    yaw_rate: float = 0.0


@dataclass(frozen=True)
class Tilt:
    """The pivot angle theta [rad] (0 flat, pi/2 upright) and its rate [rad/s] at ``t``."""

    t: float
    theta: float
    theta_rate: float = 0.0


@dataclass(frozen=True)
class WheelSpeed:
    """Wheel spin rate at the wheel [rad/s] measured at ``t`` [s]."""

    t: float
    omega: float


@dataclass(frozen=True)
class Battery:
    """Pack voltage [V] and remaining charge [0..1, None unknown] at ``t`` [s]."""

    t: float
    voltage: float
    remaining: float | None = None


@dataclass(frozen=True)
class TransitionStatus:
    """The transition controller's last status, for the goal started at ``started_at``."""

    started_at: float | None = None
    done: bool = False
    """Its completion predicate holds (angle and rate in band for the minimum time)."""
    aborted: bool = False
    reason: str = ""


@dataclass(frozen=True)
class RollStatus:
    """The rolling controllers' last status, for the reference started at ``started_at``."""

    started_at: float | None = None
    path_done: bool = False
    mpc_failures: int = 0
    """Consecutive failed solves."""
    wheel_demand: float = 0.0
    """How hard the wheel is pushed: |torque| of the servo's limit or |accel| of the MPC's
    bound, the larger [-]."""


@dataclass(frozen=True)
class Envelope:
    """A validated request with the id its reply will carry."""

    id: int
    request: Request


@dataclass(frozen=True)
class Inputs:
    """Everything the core needs for one step. Stamps are on the core's clock [s]."""

    fc: Link = Link()
    servo: Link = Link()
    armed: bool = False
    """The flight controller's armed state."""
    landed: LandedState = LandedState.UNKNOWN
    pose: Pose | None = None
    pose_problem: str = ""
    """Why ``pose`` is None, when the pose source says (the estimator's verdict)."""
    attitude: Attitude | None = None
    tilt: Tilt | None = None
    wheel: WheelSpeed | None = None
    battery: Battery | None = None
    collision: bool = False
    """A contact or collision was detected since the last step."""
    collision_what: str = ""
    """What the detector saw (for the event)."""
    servo_faults: tuple[str, ...] = ()
    """The servo's reported faults by name (empty: none)."""
    operator: Link | None = None
    """Some operator's liveliness token is there (``age_s``: since the last one went); None
    when operators are not watched (``failsafe.operator_required`` off)."""
    fc_mode: str = ""
    """The flight controller's own flight mode (ArduCopter name, e.g. GUIDED, LAND)."""
    fc_preflight: tuple[str, ...] = ()
    """What the FC's preflight check found missing or wrong (the FC then refuses to arm)."""
    fc_refusal: str = ""
    """The FC's reason for its latest refusal to arm."""
    fc_refused_at: float = -math.inf
    """When it refused [s]."""
    requests: tuple[Envelope, ...] = ()
    transition: TransitionStatus = TransitionStatus()
    roll: RollStatus = RollStatus()


# --- flags: what this step's inputs say, once ---------------------------------------------------


@dataclass(frozen=True)
class Flags:
    """What one step's inputs say, computed once per step (as PX4 feeds its mode checks and
    its failsafe one ``FailsafeFlags``). The mode requirements' :class:`~rqd.core.modes.Facts`
    and the failsafe conditions' :class:`rqd.core.failsafe.Inputs` are both views of these
    flags and of the core's state at the moment they are asked for."""

    fc: LinkFact
    servo: LinkFact
    pose_age_s: float | None
    """Age of the pose [s]; None: no pose."""
    theta: float | None
    """Pivot angle [rad]; None: unknown."""
    wheel_speed: float | None
    """Ground speed of the wheel [m/s]; None: unknown."""
    battery_problem: str | None
    """What keeps the battery from being fine (unknown, critical or low), or None."""
    operator_lost: str | None
    """Why no operator is there (None: one is, or operators are not watched)."""

    @classmethod
    def of(cls, cfg: Config, th: fs.Thresholds, now: float, i: Inputs) -> Flags:
        """The flags of inputs ``i`` at time ``now`` [s]."""
        if i.battery is None:
            battery: str | None = "battery state unknown"
        else:
            crit, low = fs.pack_problems(i.battery.voltage, i.battery.remaining, th)
            battery = crit or low
        return cls(fc=LinkFact(i.fc.ok, i.fc.age_s, cfg.links.fc.timeout),
                   servo=LinkFact(i.servo.ok, i.servo.age_s, cfg.links.servo.timeout),
                   pose_age_s=None if i.pose is None else max(0.0, now - i.pose.t),
                   theta=None if i.tilt is None else i.tilt.theta,
                   wheel_speed=None if i.wheel is None
                   else i.wheel.omega * cfg.vehicle.geometry.wheel_radius,
                   battery_problem=battery, operator_lost=_operator_lost(i.operator))


def _operator_lost(op: Link | None) -> str | None:
    if op is None or op.ok:
        return None
    if math.isinf(op.age_s):
        return "no operator connected (no liveliness token under rqd/op/*/alive)"
    return f"operator link lost (the last operator left {secs(op.age_s)} s ago)"


# --- commands ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class FlightAction:
    """One-shot: ask the flight controller to arm, disarm, take off (to ``altitude`` m) or land."""

    kind: Literal["arm", "disarm", "takeoff", "land"]
    altitude: float | None = None


@dataclass(frozen=True)
class FlightSetpoint:
    """Standing: a GUIDED position [m] or velocity [m/s] setpoint, ENU."""

    kind: Literal["position", "velocity"]
    x: float
    y: float
    z: float


@dataclass(frozen=True)
class RollReference:
    """Standing: roll along ``path`` (a circle's centre resolved), started at ``started_at``."""

    path: Path
    started_at: float


@dataclass(frozen=True)
class TransitionGoal:
    """Standing: pivot toward ``to`` (rolling: upright, flying: flat); ``started_at`` names the
    goal (a new leg after an abort has a new one)."""

    to: Literal["rolling", "flying"]
    started_at: float
    abort: bool = False


@dataclass(frozen=True)
class WheelStop:
    """Standing: command zero wheel speed (braking within the servo's limits)."""


@dataclass(frozen=True)
class RotorsStop:
    """Standing: no rotor thrust from rqd (direct actuator commands at zero)."""


@dataclass(frozen=True)
class Disarm:
    """One-shot: disarm now, in any state (failsafe or forced)."""

    reason: str


Command = (FlightAction | FlightSetpoint | RollReference | TransitionGoal | WheelStop
           | RotorsStop | Disarm)


# --- outputs -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Event:
    """An event for ``rqd/<vid>/event``: time [s], level, kind, message and extra fields."""

    t: float
    level: Literal["info", "warning", "error", "critical"]
    kind: str
    message: str
    data: Mapping[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """The contract's JSON object."""
        return {"t": self.t, "level": self.level, "kind": self.kind, "message": self.message,
                **self.data}


@dataclass(frozen=True)
class ReplyTo:
    """The reply to request ``request_id``."""

    request_id: int
    verb: str
    reply: Reply


@dataclass(frozen=True)
class Output:
    """What one step decided."""

    mode: Mode
    substate: Substate
    commands: tuple[Command, ...]
    events: tuple[Event, ...]
    replies: tuple[ReplyTo, ...]
    failsafes: tuple[str, ...]
    """The active failsafes."""
    action: Action
    """The most severe action among the active failsafes in the current mode."""


# --- state -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TransitionState:
    """A transition under way: direction, phase, when the leg and the phase began [s]."""

    to: Literal["rolling", "flying"]
    phase: Substate
    started_at: float
    phase_since: float
    aborting: bool = False


@dataclass(frozen=True)
class Pending:
    """A request whose reply waits for the flight controller (arm, disarm)."""

    request_id: int
    verb: str
    want_armed: bool
    deadline: float


@dataclass(frozen=True)
class State:
    """The core's whole memory between steps."""

    mode: Mode = Mode.DISARMED
    substate: Substate = Substate.NONE
    since: float = 0.0
    """When the current mode was entered [s]."""
    transition: TransitionState | None = None
    roll: RollReference | None = None
    setpoint: FlightSetpoint | None = None
    stream_t: float | None = None
    """When the last velocity setpoint of a stream arrived [s]."""
    altitude: float | None = None
    """Take-off target altitude [m]."""
    held: Posture = Posture.UNKNOWN
    pending: tuple[Pending, ...] = ()
    disarm_until: float | None = None
    """Waiting for the flight controller to confirm a disarm until then [s]."""
    failsafe: FailsafeState = field(default_factory=fs.initial)


# --- transition phases -------------------------------------------------------------------------


class Done(StrEnum):
    """How a transition phase knows it is done."""

    AT_TARGET = "at_target"
    """theta within the posture tolerance of the leg's target."""
    CONTROLLER_DONE = "controller_done"
    """The controller's completion predicate holds for the current goal."""


@dataclass(frozen=True)
class PhaseSpec:
    """A transition phase: minimum time [s], done predicate, timeout [s], abort target."""

    min_time: Callable[[Config], float]
    done: Done
    timeout: Callable[[Config], float]
    abort_to: Mode


PHASES: Mapping[Substate, PhaseSpec] = {
    Substate.TO_ROLL_LIFT: PhaseSpec(lambda c: c.controllers.transition.duration, Done.AT_TARGET,
                                     lambda c: c.controllers.transition.timeout, Mode.LANDED),
    Substate.TO_ROLL_SETTLE: PhaseSpec(lambda c: c.controllers.transition.done_time,
                                       Done.CONTROLLER_DONE, lambda c: c.failsafe.settle_timeout,
                                       Mode.LANDED),
    Substate.TO_FLY_LOWER: PhaseSpec(lambda c: c.controllers.transition.duration, Done.AT_TARGET,
                                     lambda c: c.controllers.transition.timeout, Mode.ROLLING),
    Substate.TO_FLY_SETTLE: PhaseSpec(lambda c: c.controllers.transition.done_time,
                                      Done.CONTROLLER_DONE, lambda c: c.failsafe.settle_timeout,
                                      Mode.ROLLING),
}
"""Every transition phase (PX4 VTOL's lesson)."""

_ACTION_TRIGGER = {Action.HOLD: Trigger.FS_HOLD, Action.LIE_DOWN: Trigger.FS_LIE_DOWN,
                   Action.LAND: Trigger.FS_LAND, Action.DISARM: Trigger.FS_DISARM}
_LEVEL: Mapping[Action, Literal["info", "warning", "error", "critical"]] = {
    Action.NONE: "info", Action.WARN: "warning", Action.HOLD: "error",
    Action.LIE_DOWN: "error", Action.LAND: "error", Action.DISARM: "critical"}
_AIR_MODES = (Mode.TAKING_OFF, Mode.FLYING, Mode.LANDING)
FC_LANDING_MODES = frozenset({"LAND", "RTL", "SMART_RTL"})
"""ArduCopter modes in which the flight controller brings the vehicle down by itself."""


def _trigger_of(req: Request) -> Trigger | None:
    match req:
        case ArmRequest():
            return Trigger.ARM
        case DisarmRequest():
            return Trigger.DISARM
        case TakeoffRequest():
            return Trigger.TAKEOFF
        case LandRequest():
            return Trigger.LAND
        case GotoRequest():
            return Trigger.GOTO
        case VelocityRequest():
            return Trigger.VELOCITY
        case TransitionRequest():
            return Trigger.TO_ROLLING if req.to == "rolling" else Trigger.TO_FLYING
        case RollRequest():
            return Trigger.ROLL
        case StopRequest():
            return Trigger.STOP
    return None


# --- per-mode tables: what entering a mode sets, what reality is watched for in it -------------

_MEMORY: Mapping[str, Any] = {"transition": None, "roll": None, "setpoint": None,
                              "stream_t": None, "altitude": None, "held": Posture.UNKNOWN}
"""The state fields that belong to some mode, at their value outside it."""
_KEEPS: Mapping[Mode, frozenset[str]] = {
    Mode.TAKING_OFF: frozenset({"altitude"}),
    Mode.FLYING: frozenset({"setpoint", "stream_t"}),
    Mode.FAILSAFE: frozenset({"setpoint", "stream_t", "held"}),
    Mode.TRANSITIONING: frozenset({"transition"}),
    Mode.ROLLING: frozenset({"roll"}),
}
"""The fields of :data:`_MEMORY` a mode keeps on entry (rolling: ``roll`` while tracking)."""


@dataclass(frozen=True)
class _Entry:
    """One mode change under way: from ``src`` into ``dst``/``sub``, why, and the request."""

    src: Mode
    dst: Mode
    sub: Substate
    trigger: Trigger
    reason: str
    req: Request | None


def _resets(e: _Entry) -> dict[str, Any]:
    keep = _KEEPS.get(e.dst, frozenset())
    if e.dst is Mode.ROLLING and e.sub is not Substate.TRACKING:
        keep = frozenset()
    return {k: v for k, v in _MEMORY.items() if k not in keep}


def _enter_taking_off(st: _Step, e: _Entry) -> dict[str, Any]:
    req = e.req
    alt = req.altitude if isinstance(req, TakeoffRequest) and req.altitude else None
    if alt is None:
        alt = st.s.altitude or st.core.cfg.controllers.flight.takeoff_altitude
    st.cmds.append(FlightAction("takeoff", alt))
    return {"altitude": alt}


def _enter_landing(st: _Step, e: _Entry) -> dict[str, Any]:
    st.cmds.append(FlightAction("land"))
    return {}


def _enter_disarmed(st: _Step, e: _Entry) -> dict[str, Any]:
    if e.trigger is Trigger.FC_DISARMED:  # it is disarmed already
        return {}
    req = e.req
    if e.trigger is Trigger.DISARM and not (isinstance(req, DisarmRequest) and req.force):
        st.cmds.append(FlightAction("disarm"))
    else:
        st.cmds.append(Disarm(e.reason))
    return {"disarm_until": st.now + st.core.cfg.links.fc.command_timeout}


def _enter_flying(st: _Step, e: _Entry) -> dict[str, Any]:
    return st.flight_setpoint(e.trigger, e.req)


def _enter_failsafe(st: _Step, e: _Entry) -> dict[str, Any]:
    held = Posture.AIRBORNE if e.src in _AIR_MODES else st.facts().posture
    pose = st.inp.pose
    setpoint = None
    if held is Posture.AIRBORNE and pose is not None:
        setpoint = FlightSetpoint("position", pose.x, pose.y, pose.z)
    return {"held": held, "setpoint": setpoint, "stream_t": None}


def _enter_transitioning(st: _Step, e: _Entry) -> dict[str, Any]:
    to: Literal["rolling", "flying"] = "rolling" if e.sub in TO_ROLL else "flying"
    tr, now = st.s.transition, st.now
    if e.src is Mode.TRANSITIONING and tr is not None and tr.to == to:
        return {"transition": replace(tr, phase=e.sub, phase_since=now)}
    return {"transition": TransitionState(to=to, phase=e.sub, started_at=now, phase_since=now,
                                          aborting=e.src is Mode.TRANSITIONING)}


def _enter_rolling(st: _Step, e: _Entry) -> dict[str, Any]:
    if e.sub is Substate.TRACKING and isinstance(e.req, RollRequest | GotoRequest):
        return {"roll": RollReference(st.path(e.req), st.now)}
    return {}


ON_ENTER: Mapping[Mode, Callable[[_Step, _Entry], dict[str, Any]]] = {
    Mode.TAKING_OFF: _enter_taking_off,
    Mode.LANDING: _enter_landing,
    Mode.DISARMED: _enter_disarmed,
    Mode.FLYING: _enter_flying,
    Mode.FAILSAFE: _enter_failsafe,
    Mode.TRANSITIONING: _enter_transitioning,
    Mode.ROLLING: _enter_rolling,
}
"""Per mode, what entering it commands and sets beyond :func:`_resets` (LANDED: nothing)."""


def _watch_taking_off(st: _Step) -> None:
    s, i, pose = st.s, st.inp, st.inp.pose
    if s.altitude is not None and pose is not None \
            and i.landed in (LandedState.IN_AIR, LandedState.UNKNOWN) \
            and pose.z >= s.altitude - st.core.cfg.failsafe.altitude_tolerance:
        st.take(Trigger.REACHED_ALTITUDE, f"reached {pose.z:.2f} m")


def _watch_landing(st: _Step) -> None:
    i, pose = st.inp, st.inp.pose
    if i.landed is LandedState.ON_GROUND or (
            i.landed is LandedState.UNKNOWN and pose is not None
            and pose.z <= st.core.cfg.controllers.flight.landed_altitude):
        st.take(Trigger.TOUCHDOWN, "touched down")


def _watch_transitioning(st: _Step) -> None:
    if st.s.transition is not None:
        st.transition_phase(st.s.transition)


def _watch_rolling(st: _Step) -> None:
    s, i = st.s, st.inp
    if s.substate is Substate.TRACKING and s.roll is not None:
        if i.roll.path_done and i.roll.started_at == s.roll.started_at:
            st.take(Trigger.PATH_DONE, "end of the path")
    elif s.substate is Substate.STOPPING:
        v = st.flags.wheel_speed
        if v is not None and abs(v) <= st.core.cfg.failsafe.stall_speed:
            st.take(Trigger.STOPPED, "wheel stopped")


WATCH: Mapping[Mode, Callable[[_Step], None]] = {
    Mode.TAKING_OFF: _watch_taking_off,
    Mode.LANDING: _watch_landing,
    Mode.TRANSITIONING: _watch_transitioning,
    Mode.ROLLING: _watch_rolling,
}
"""Per mode, what the vehicle or a controller reports that moves the machine on in it (every
mode also follows the flight controller's arming and its own landing)."""


def _label(mode: Mode, sub: Substate) -> str:
    return mode.value + (f".{sub.value}" if sub is not Substate.NONE else "")


class _Step:
    """The mutable scratchpad of one step (local to :meth:`Core.step`; never escapes)."""

    def __init__(self, core: Core, now: float, inp: Inputs, state: State, flags: Flags) -> None:
        self.core, self.now, self.inp, self.s, self.flags = core, now, inp, state, flags
        self.cmds: list[Command] = []
        self.events: list[Event] = []
        self.replies: list[ReplyTo] = []
        self.conditions: Mapping[str, str | None] = {}
        self._facts: tuple[State, Facts] | None = None

    # -- the flags seen with the state --------------------------------------------------------
    def facts(self, forced: bool = False, has_z: bool = False) -> Facts:
        """The mode requirements' view of the flags and the state now (built once per state)."""
        if self._facts is None or self._facts[0] is not self.s:
            self._facts = (self.s, self._facts_now())
        f = self._facts[1]
        return replace(f, forced=forced, has_z=has_z) if forced or has_z else f

    def _facts_now(self) -> Facts:
        c, fl, s = self.core.cfg.failsafe, self.flags, self.s
        return Facts(
            fc=fl.fc, servo=fl.servo, pose_age_s=fl.pose_age_s, pose_limit_s=c.pose_timeout,
            pose_problem=self.inp.pose_problem, theta=fl.theta,
            flat_tolerance=c.flat_tolerance, upright_tolerance=c.upright_tolerance,
            armed=self.inp.armed, airborne=self.airborne(),
            battery_problem=fl.battery_problem, wheel_speed=fl.wheel_speed,
            stopped_speed=c.stall_speed,
            aborting=s.transition is not None and s.transition.aborting, held=s.held)

    def airborne(self) -> bool:
        lands = self.inp.landed
        if lands is LandedState.UNKNOWN:  # the flight controller does not say: go by the mode
            return self.s.mode in (Mode.TAKING_OFF, Mode.FLYING) or (
                self.s.mode is Mode.FAILSAFE and self.s.held is Posture.AIRBORNE)
        return lands in (LandedState.IN_AIR, LandedState.TAKING_OFF, LandedState.LANDING)

    def fs_inputs(self) -> fs.Inputs:
        """The failsafe conditions' view of the flags and the state now."""
        c, fl, i, s, now = self.core.cfg, self.flags, self.inp, self.s, self.now
        tr = s.transition if s.mode is Mode.TRANSITIONING else None
        phase_elapsed, phase_timeout, ctrl_abort = 0.0, math.inf, None
        if tr is not None:
            phase_elapsed = now - tr.phase_since
            phase_timeout = PHASES[tr.phase].timeout(c)
            st = i.transition
            if st.aborted and st.started_at == tr.started_at:
                ctrl_abort = st.reason or "no reason given"
        stream = None
        if s.stream_t is not None and s.setpoint is not None and s.setpoint.kind == "velocity":
            stream = now - s.stream_t
        tracking = s.mode is Mode.ROLLING and s.substate is Substate.TRACKING
        return fs.Inputs(
            fc_ok=fl.fc.ok, fc_age_s=fl.fc.age_s, fc_limit_s=fl.fc.limit_s,
            servo_ok=fl.servo.ok, servo_age_s=fl.servo.age_s, servo_limit_s=fl.servo.limit_s,
            pose_age_s=fl.pose_age_s, pose_problem=i.pose_problem, setpoint_age_s=stream,
            voltage=None if i.battery is None else i.battery.voltage,
            remaining=None if i.battery is None else i.battery.remaining,
            theta=fl.theta, transitioning=s.mode is Mode.TRANSITIONING,
            lying=self.effective(s.mode) in (Mode.LANDED, Mode.DISARMED),
            to_roll=tr is not None and tr.to == "rolling",
            aborting=s.transition is not None and s.transition.aborting,
            phase_elapsed_s=phase_elapsed, phase_timeout_s=phase_timeout,
            controller_aborted=ctrl_abort, wheel_speed=fl.wheel_speed,
            wheel_demand=i.roll.wheel_demand if tracking else 0.0,
            yaw_rate=0.0 if i.attitude is None else i.attitude.yaw_rate,
            tracking=tracking, collision=i.collision, collision_what=i.collision_what,
            servo_faults=i.servo_faults, operator_lost=fl.operator_lost,
            mpc_failures=i.roll.mpc_failures if tracking else 0)

    def effective(self, mode: Mode, held: Posture | None = None) -> Mode:
        """The mode whose failsafe actions apply: FAILSAFE counts as what it holds."""
        if mode is not Mode.FAILSAFE:
            return mode
        h = self.s.held if held is None else held
        return {Posture.AIRBORNE: Mode.FLYING, Posture.UPRIGHT: Mode.ROLLING}.get(h, Mode.LANDED)

    # -- events -------------------------------------------------------------------------------
    def event(self, level: Literal["info", "warning", "error", "critical"], kind: str,
              message: str, **data: Any) -> None:
        self.events.append(Event(self.now, level, kind, message, data))

    def reply(self, env_id: int, verb: str, reply: Reply) -> None:
        self.replies.append(ReplyTo(env_id, verb, reply))

    # -- moving the machine -------------------------------------------------------------------
    def take(self, trigger: Trigger, reason: str, req: Request | None = None) -> bool:
        """Take the row ``trigger`` leads to; if it exists but its destination cannot be
        entered, hold in FAILSAFE. Returns True when the mode or substate changed."""
        f = self.facts()
        row = choose(self.s.mode, self.s.substate, trigger, f, self.core.table)
        if isinstance(row, Row):
            if row.noop:
                return False
            self.enter(row.dst, row.dst_sub, trigger, reason, req)
            return True
        if rows_for(self.s.mode, self.s.substate, trigger, self.core.table) and \
                self.s.mode not in (Mode.FAILSAFE, Mode.DISARMED):
            self.event("error", "mode", f"{reason}, but {row.removeprefix('cannot ')}: holding")
            self.enter(Mode.FAILSAFE, Substate.HOLD, trigger, reason, None)
            return True
        return False

    def enter(self, dst: Mode, sub: Substate, trigger: Trigger, reason: str,
              req: Request | None) -> None:
        """Enter ``dst``/``sub``: the fields other modes own reset, then :data:`ON_ENTER`."""
        s = self.s
        e = _Entry(s.mode, dst, sub, trigger, reason, req)
        upd: dict[str, Any] = {"mode": dst, "substate": sub, **_resets(e)}
        if dst is not s.mode:
            upd["since"] = self.now
        hook = ON_ENTER.get(dst)
        if hook is not None:
            upd.update(hook(self, e))
        self.s = replace(s, **upd)
        a, b = _label(s.mode, s.substate), _label(dst, sub)
        if a != b:
            self.event("info", "mode", f"{a} -> {b}: {reason}", mode=dst.value,
                       substate=sub.value, previous=s.mode.value, trigger=trigger.value)

    def flight_setpoint(self, trigger: Trigger, req: Request | None) -> dict[str, Any]:
        s, pose = self.s, self.inp.pose
        if isinstance(req, VelocityRequest):
            return {"setpoint": FlightSetpoint("velocity", req.vx, req.vy, req.vz),
                    "stream_t": self.now}
        if isinstance(req, GotoRequest):
            z = req.z
            if z is None:
                z = s.setpoint.z if s.setpoint is not None and s.setpoint.kind == "position" \
                    else (pose.z if pose is not None else 0.0)
            return {"setpoint": FlightSetpoint("position", req.x, req.y, z), "stream_t": None}
        if pose is None:
            return {"setpoint": None, "stream_t": None}
        z = pose.z
        if trigger is Trigger.REACHED_ALTITUDE and s.altitude is not None:
            z = s.altitude
        return {"setpoint": FlightSetpoint("position", pose.x, pose.y, z), "stream_t": None}

    def path(self, req: RollRequest | GotoRequest) -> Path:
        pose = self.inp.pose
        assert pose is not None  # rolling requires a fresh pose
        if isinstance(req, GotoRequest):
            speed = min(req.speed or self.core.cfg.controllers.mpc.speed_max,
                        self.core.cfg.controllers.mpc.speed_max)
            return LinePath.model_validate({"kind": "line", "from": (pose.x, pose.y),
                                            "to": (req.x, req.y), "speed": speed})
        p = req.path
        if isinstance(p, CirclePath) and p.center is None:
            sgn = -1.0 if p.clockwise else 1.0  # centre to the right when clockwise
            cx = pose.x - sgn * p.radius * math.sin(pose.yaw)
            cy = pose.y + sgn * p.radius * math.cos(pose.yaw)
            return p.model_copy(update={"center": (cx, cy)})
        return p

    # -- 1. reality ---------------------------------------------------------------------------
    def reality(self) -> None:
        """The flight controller's arming and landing, then what :data:`WATCH` says for the
        mode."""
        self._disarm_confirmed()
        i = self.inp
        if i.fc.ok and not i.armed and self.s.mode is not Mode.DISARMED:
            self.take(Trigger.FC_DISARMED, "the flight controller reports disarmed")
        if i.fc.ok and i.armed and self.s.mode is Mode.DISARMED and self.s.disarm_until is None:
            self.take(Trigger.FC_ARMED, "the flight controller reports armed")
        if self.s.mode in (Mode.FLYING, Mode.TAKING_OFF) and i.fc.ok \
                and i.fc_mode in FC_LANDING_MODES:
            self.event("warning", "fc_failsafe",
                       f"the flight controller switched itself to {i.fc_mode} (its own failsafe "
                       "or a pilot): rqd follows it and lands", fc_mode=i.fc_mode)
            self.take(Trigger.FC_LANDING, f"the flight controller is in {i.fc_mode}")
        watch = WATCH.get(self.s.mode)
        if watch is not None:
            watch(self)

    def _disarm_confirmed(self) -> None:
        until, i = self.s.disarm_until, self.inp
        if until is None:
            return
        if i.fc.ok and not i.armed:
            self.s = replace(self.s, disarm_until=None)
        elif self.now > until:
            self.event("error", "fc", "the flight controller did not confirm the disarm within "
                       f"{self.core.cfg.links.fc.command_timeout:.1f} s")
            self.s = replace(self.s, disarm_until=None)

    def transition_phase(self, tr: TransitionState) -> None:
        c, now, i = self.core.cfg, self.now, self.inp
        spec = PHASES[tr.phase]
        elapsed = now - tr.phase_since
        if tr.aborting:
            st = i.transition
            if st.aborted and st.started_at == tr.started_at:
                self.take(Trigger.ABORT_FAILED, f"the abort failed: {st.reason}")
                return
            if elapsed > spec.timeout(c):
                self.take(Trigger.ABORT_FAILED,
                          f"the abort timed out in {tr.phase.value} ({elapsed:.1f} s)")
                return
        if elapsed < spec.min_time(c) - 1e-9:
            return
        if spec.done is Done.AT_TARGET:
            want = Posture.UPRIGHT if tr.to == "rolling" else Posture.FLAT
            done = self.facts().posture is want
        else:
            st = i.transition
            done = st.done and not st.aborted and st.started_at == tr.started_at
        if done:
            self.take(Trigger.PHASE_DONE, f"{tr.phase.value} done")

    # -- 2. failsafes -------------------------------------------------------------------------
    def failsafes(self) -> None:
        core, s = self.core, self.s
        dec = fs.update(self.now, self.fs_inputs(), core.th, s.failsafe, s.mode,
                        self.effective(s.mode), core.specs)
        self.conditions = dec.conditions
        if dec.state is not s.failsafe:
            self.s = replace(s, failsafe=dec.state)
        for ch in dec.changes:
            if ch.what == "cleared":
                self.event("info", "failsafe", f"failsafe {ch.kind} cleared", failsafe=ch.kind,
                           what=ch.what)
            else:
                self.event(_LEVEL[ch.action], "failsafe",
                           f"failsafe {ch.kind} {ch.what}: {ch.message} -> "
                           f"{ch.action.name.lower()}. Way out: {ch.way_out}",
                           failsafe=ch.kind, what=ch.what, action=ch.action.name.lower(),
                           way_out=ch.way_out)
        apply, cause = dec.apply, dec.cause
        if apply is Action.NONE and self.s.mode is not Mode.DISARMED:
            # a disarm the vehicle undid (the flight controller re-armed) is applied again
            for spec, t in zip(core.specs, dec.state.tracks, strict=True):
                if t.active and spec.action_for(self.effective(self.s.mode), self.now - t.since,
                                                core.th) is Action.DISARM:
                    apply, cause = Action.DISARM, spec.kind
                    break
        if apply >= Action.HOLD:
            reason = f"failsafe {cause}"
            act = apply
            while act >= Action.HOLD:
                trig = _ACTION_TRIGGER[act]
                if rows_for(self.s.mode, self.s.substate, trig, core.table):
                    self.take(trig, reason)
                    break
                act = Action(act - 1)
        marked = fs.mark_applied(self.s.failsafe, self.s.mode)
        if marked is not self.s.failsafe:
            self.s = replace(self.s, failsafe=marked)

    # -- 3. requests --------------------------------------------------------------------------
    def request(self, env: Envelope) -> None:
        """Answer request ``env``: refused, a no-op, accepted, or (arm, disarm) pending until
        the flight controller confirms."""
        req = env.request
        if isinstance(req, StatusRequest):
            self.reply(env.id, req.verb, Reply.success(**self.status()))
            return
        trig = _trigger_of(req)
        assert trig is not None
        row = self._admit(env, trig)
        if row is not None:
            self._accept(env, trig, row)

    def _admit(self, env: Envelope, trig: Trigger) -> Row | None:
        """The row request ``env`` takes, or None when it has been answered already (refused,
        or nothing to do)."""
        req, s, core = env.request, self.s, self.core
        if isinstance(req, RollRequest) and req.path.speed > core.cfg.controllers.mpc.speed_max:
            self.refuse(env, f"cannot roll: path speed {req.path.speed:g} m/s is above the "
                        f"rolling limit {core.cfg.controllers.mpc.speed_max:g} m/s",
                        ErrorCode.INVALID)
            return None
        f = self.facts(forced=isinstance(req, DisarmRequest) and req.force,
                       has_z=isinstance(req, GotoRequest) and req.z is not None)
        row = choose(s.mode, s.substate, trig, f, core.table)
        if isinstance(row, str):
            self.refuse(env, row)
            return None
        if row.noop:
            self.reply(env.id, req.verb, Reply.success(note=row.note, mode=s.mode.value,
                                                       substate=s.substate.value))
            return None
        if self._blocked(env, trig, row, f) or self._already_there(env, row):
            return None
        if row.dst is Mode.ROLLING and isinstance(req, RollRequest | GotoRequest):
            try:
                self.path(req)
            except (ValidationError, ValueError) as e:
                self.refuse(env, f"cannot {phrase(trig)}: {e}", ErrorCode.INVALID)
                return None
        return row

    def _blocked(self, env: Envelope, trig: Trigger, row: Row, f: Facts) -> bool:
        """Refuse ``env`` (and say True) when an active failsafe forbids where ``row`` leads."""
        core = self.core
        held = f.posture if row.dst is Mode.FAILSAFE else None
        blk = fs.blocking(self.s.failsafe, self.conditions, self.effective(row.dst, held),
                          core.th, self.now, core.specs)
        if not blk:
            return False
        spec, t = blk[0]
        self.refuse(env, f"cannot {phrase(trig)}: failsafe {spec.kind} is active "
                    f"({t.message}). Way out: {spec.way_out}")
        return True

    def _already_there(self, env: Envelope, row: Row) -> bool:
        """Answer a goto on the ground to where the vehicle stands (and say True)."""
        req, s = env.request, self.s
        if not (isinstance(req, GotoRequest) and row.dst is Mode.ROLLING
                and s.mode is not Mode.FLYING):
            return False
        pose = self.inp.pose
        assert pose is not None
        if math.hypot(req.x - pose.x, req.y - pose.y) >= 1e-3:
            return False
        self.reply(env.id, req.verb, Reply.success(note="already there", mode=s.mode.value))
        return True

    def _accept(self, env: Envelope, trig: Trigger, row: Row) -> None:
        """Act on admitted request ``env``: arm and disarm wait for the flight controller."""
        verb, timeout = env.request.verb, self.core.cfg.links.fc.command_timeout
        if row.deferred:
            self._supersede(want_armed=False)
            self.cmds.append(FlightAction("arm"))
            self.s = replace(self.s, pending=(*self.s.pending, Pending(
                env.id, verb, True, self.now + timeout)))
            return
        if trig is Trigger.DISARM:
            self._supersede(want_armed=True)
        self.enter(row.dst, row.dst_sub, trig, f"{verb} requested", env.request)
        if trig is Trigger.DISARM:
            self.s = replace(self.s, pending=(*self.s.pending, Pending(
                env.id, verb, False, self.now + timeout)))
            return
        self.reply(env.id, verb, Reply.success(mode=self.s.mode.value,
                                               substate=self.s.substate.value))

    def _supersede(self, want_armed: bool) -> None:
        keep = []
        for p in self.s.pending:
            if p.want_armed == want_armed:
                self.reply(p.request_id, p.verb, Reply.failure(
                    ErrorCode.SUPERSEDED, f"{p.verb} superseded by a later request"))
            else:
                keep.append(p)
        self.s = replace(self.s, pending=tuple(keep))

    def refuse(self, env: Envelope, message: str, code: ErrorCode = ErrorCode.REFUSED) -> None:
        self.reply(env.id, env.request.verb, Reply.failure(code, message))
        self.event("warning", "refused", message, verb=env.request.verb, request_id=env.id)

    def status(self) -> dict[str, Any]:
        s, core = self.s, self.core
        active = []
        for spec, t in zip(core.specs, s.failsafe.tracks, strict=True):
            if t.active:
                a = spec.action_for(self.effective(s.mode), self.now - t.since, core.th)
                active.append({"kind": t.kind, "action": a.name.lower(), "message": t.message,
                               "since": t.since, "clear": spec.clear.value,
                               "way_out": spec.way_out})
        return {"mode": s.mode.value, "substate": s.substate.value, "since": s.since,
                "failsafes": active,
                "health": {"fc": {"ok": self.inp.fc.ok, "age_s": self.inp.fc.age_s,
                                  "preflight": list(self.inp.fc_preflight)},
                           "servo": {"ok": self.inp.servo.ok, "age_s": self.inp.servo.age_s}}}

    # -- 4. pending replies and commands ------------------------------------------------------
    def settle_pending(self) -> None:
        keep = [p for p in self.s.pending if not self.settle(p)]
        if len(keep) != len(self.s.pending):
            self.s = replace(self.s, pending=tuple(keep))

    def settle(self, p: Pending) -> bool:
        """Reply to the pending arm or disarm p once it is settled: done, refused by the
        flight controller or past its deadline; False while it is still waiting."""
        i, c = self.inp, self.core.cfg
        if p.want_armed and self.s.mode is not Mode.DISARMED:
            self.reply(p.request_id, p.verb, Reply.success(mode=self.s.mode.value,
                                                           substate=self.s.substate.value))
        elif not p.want_armed and i.fc.ok and not i.armed:
            self.reply(p.request_id, p.verb, Reply.success(mode=self.s.mode.value))
        elif p.want_armed and not i.armed and i.fc_refusal \
                and i.fc_refused_at >= p.deadline - c.links.fc.command_timeout:
            self.reply(p.request_id, p.verb, Reply.failure(
                ErrorCode.REFUSED, f"the flight controller refused to arm: {i.fc_refusal}"))
        elif self.now > p.deadline:
            self.timed_out(p)
        else:
            return False
        return True

    def timed_out(self, p: Pending) -> None:
        """Fail the pending p on its deadline (naming why an armed vehicle was not taken: it
        is neither flat nor upright); an arm the FC took while the core stayed disarmed is
        undone."""
        i, c = self.inp, self.core.cfg
        what = "arm" if p.want_armed else "disarm"
        why = ""
        if p.want_armed and i.armed:
            bad = [r for g in (Cond.FLAT, Cond.UPRIGHT)
                   if (r := check(g, self.facts())) is not None]
            why = " (" + "; ".join(bad) + ")" if len(bad) == 2 else ""
        self.reply(p.request_id, p.verb, Reply.failure(
            ErrorCode.TIMEOUT, f"the flight controller did not {what} within "
            f"{c.links.fc.command_timeout:.1f} s{why}"))
        if p.want_armed and i.fc.ok and i.armed and self.s.mode is Mode.DISARMED:
            self.cmds.append(FlightAction("disarm"))

    def standing(self) -> list[Command]:
        s, fc_ok = self.s, self.inp.fc.ok
        out: list[Command] = []
        match s.mode:
            case Mode.FLYING:
                if s.setpoint is not None and fc_ok:
                    out.append(s.setpoint)
            case Mode.FAILSAFE:
                if s.held is Posture.AIRBORNE:
                    if s.setpoint is not None and fc_ok:
                        out.append(s.setpoint)
                else:
                    out += [WheelStop(), RotorsStop()]
            case Mode.ROLLING:
                if s.substate is Substate.TRACKING and s.roll is not None:
                    out.append(s.roll)
                elif s.substate is Substate.STOPPING:
                    out.append(WheelStop())
                else:
                    out += [WheelStop(), RotorsStop()]
            case Mode.TRANSITIONING:
                tr = s.transition
                if tr is not None:
                    out += [TransitionGoal(tr.to, tr.started_at, tr.aborting), WheelStop()]
            case Mode.DISARMED | Mode.LANDED:
                out += [WheelStop(), RotorsStop()]
            case _:
                pass
        return out


class Core:
    """The pure core. ``step(now, inputs, state)`` returns the next state and the output;
    the same arguments always give the same result."""

    def __init__(self, cfg: Config, specs: tuple[fs.Spec, ...] = fs.SPECS,
                 table: tuple[Row, ...] = TABLE) -> None:
        self.cfg = cfg
        self.th = fs.Thresholds.from_config(cfg)
        self.specs = specs
        self.table = table

    def initial_state(self, now: float = 0.0) -> State:
        """Disarmed, nothing pending, no failsafe active: where rqd always starts (a restart
        after a kill comes up here, never where it left off)."""
        return State(since=now, failsafe=fs.initial(self.specs))

    def step(self, now: float, inputs: Inputs, state: State) -> tuple[State, Output]:
        """One decision at time ``now`` [s]."""
        st = _Step(self, now, inputs, state, Flags.of(self.cfg, self.th, now, inputs))
        st.reality()
        st.failsafes()
        for env in inputs.requests:
            st.request(env)
        st.settle_pending()
        s = st.s
        active = tuple(t.kind for t in s.failsafe.tracks if t.active)
        worst = max((spec.action_for(st.effective(s.mode), now - t.since, self.th)
                     for spec, t in zip(self.specs, s.failsafe.tracks, strict=True)
                     if t.active), default=Action.NONE)
        out = Output(mode=s.mode, substate=s.substate,
                     commands=(*st.cmds, *st.standing()), events=tuple(st.events),
                     replies=tuple(st.replies), failsafes=active, action=worst)
        return s, out

    def requirements_unmet(self, mode: Mode, now: float, inputs: Inputs,
                           state: State) -> list[str]:
        """Why ``mode`` could not be entered with these inputs (for tests and status)."""
        from rqd.core.modes import unmet
        flags = Flags.of(self.cfg, self.th, now, inputs)
        return unmet(mode, _Step(self, now, inputs, state, flags).facts())
