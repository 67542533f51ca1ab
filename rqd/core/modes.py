"""The mode machine as data: modes, substates, requirements, guards and the transition table.

Pure and small: no I/O, no clock. The core (``rqd.core.machine``) builds a :class:`Facts` snapshot from
its inputs each step and asks this module which row of :data:`TABLE` a trigger takes, and, when
none may, why not, in words a person understands ("cannot roll: servo link lost (age 1.2 s >
0.1 s)"). A mode cannot be entered unless every requirement in :data:`REQUIREMENTS` holds; the
FAILSAFE mode requires nothing, so the core can always fall back to it. A row with ``noop``
set answers a request for what the vehicle already does: it succeeds and changes nothing.

Angles: theta is the pivot angle of the transition [rad], 0 lying flat, pi/2 upright.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from enum import StrEnum

__all__ = ["CHECKS", "REQUIREMENTS", "TABLE", "Cond", "Facts", "LinkFact", "Mode", "Posture", "Row",
           "Substate", "Trigger", "check", "choose", "phrase", "unmet"]


class Mode(StrEnum):
    """The vehicle's top-level mode (``mode`` in the state)."""

    DISARMED = "disarmed"
    LANDED = "landed"
    """Armed, lying flat on the wheel face, on the floor."""
    TAKING_OFF = "taking_off"
    FLYING = "flying"
    LANDING = "landing"
    TRANSITIONING = "transitioning"
    ROLLING = "rolling"
    FAILSAFE = "failsafe"
    """Held safe by a failsafe; left by a documented request (see ``rqd.core.failsafe``)."""


class Substate(StrEnum):
    """``substate`` in the state; empty for modes without one."""

    NONE = ""
    TO_ROLL_LIFT = "to_roll.lift"
    TO_ROLL_SETTLE = "to_roll.settle"
    TO_FLY_LOWER = "to_fly.lower"
    TO_FLY_SETTLE = "to_fly.settle"
    HOLDING = "holding"
    TRACKING = "tracking"
    STOPPING = "stopping"
    HOLD = "hold"
    """FAILSAFE's only substate: held (position hold in the air, wheel and rotors stopped on
    the ground)."""


TO_ROLL = frozenset({Substate.TO_ROLL_LIFT, Substate.TO_ROLL_SETTLE})
TO_FLY = frozenset({Substate.TO_FLY_LOWER, Substate.TO_FLY_SETTLE})
SUBSTATES: Mapping[Mode, frozenset[Substate]] = {
    Mode.TRANSITIONING: TO_ROLL | TO_FLY,
    Mode.ROLLING: frozenset({Substate.HOLDING, Substate.TRACKING, Substate.STOPPING}),
    Mode.FAILSAFE: frozenset({Substate.HOLD}),
}
"""The substates each mode may have (others: only NONE)."""


class Posture(StrEnum):
    """How the vehicle sits, from theta and the flight controller's landed state."""

    AIRBORNE = "airborne"
    FLAT = "flat"
    UPRIGHT = "upright"
    TILTED = "tilted"
    UNKNOWN = "unknown"


class Trigger(StrEnum):
    """What can move the machine: a user verb, a fact reported by the vehicle or a
    controller, or a failsafe action."""

    # user requests
    ARM = "arm"
    DISARM = "disarm"
    TAKEOFF = "takeoff"
    LAND = "land"
    GOTO = "goto"
    VELOCITY = "velocity"
    TO_ROLLING = "transition.rolling"
    TO_FLYING = "transition.flying"
    ROLL = "roll"
    STOP = "stop"
    # reality
    FC_ARMED = "fc_armed"
    FC_DISARMED = "fc_disarmed"
    FC_LANDING = "fc_landing"
    """The flight controller switched itself to LAND or RTL (its own failsafe, a pilot)."""
    REACHED_ALTITUDE = "reached_altitude"
    TOUCHDOWN = "touchdown"
    PHASE_DONE = "phase_done"
    ABORT_FAILED = "abort_failed"
    PATH_DONE = "path_done"
    STOPPED = "stopped"
    # failsafe actions
    FS_HOLD = "fs.hold"
    FS_LIE_DOWN = "fs.lie_down"
    FS_LAND = "fs.land"
    FS_DISARM = "fs.disarm"


REQUESTS = frozenset({Trigger.ARM, Trigger.DISARM, Trigger.TAKEOFF, Trigger.LAND, Trigger.GOTO,
                      Trigger.VELOCITY, Trigger.TO_ROLLING, Trigger.TO_FLYING, Trigger.ROLL,
                      Trigger.STOP})


class Cond(StrEnum):
    """A named predicate on :class:`Facts`: mode requirements and row guards."""

    FC_LINK = "fc_link"
    SERVO_LINK = "servo_link"
    POSE_FRESH = "pose_fresh"
    UPRIGHT = "upright"
    FLAT = "flat"
    BATTERY_OK = "battery_ok"
    ARMED = "armed"
    AIRBORNE = "airborne"
    ON_GROUND = "on_ground"
    FORCED = "forced"
    WHEEL_STOPPED = "wheel_stopped"
    ABORTING = "aborting"
    NOT_ABORTING = "not_aborting"
    NO_Z = "no_z"
    HELD_AIRBORNE = "held_airborne"
    HELD_UPRIGHT = "held_upright"
    HELD_FLAT = "held_flat"


def secs(x: float) -> str:
    """A duration [s] for a message: one decimal when that is exact, else two (0.25, 1.2)."""
    if not math.isfinite(x):
        return str(x)
    return f"{x:.1f}" if abs(x * 10 - round(x * 10)) < 1e-6 else f"{x:.2f}"


@dataclass(frozen=True)
class LinkFact:
    """A link's health as the driver reports it, with the limit used in messages [s]."""

    ok: bool
    age_s: float
    limit_s: float


@dataclass(frozen=True)
class Facts:
    """Everything requirements and guards look at, for one step (and one request)."""

    fc: LinkFact
    servo: LinkFact
    pose_age_s: float | None
    """None: no pose received yet."""
    pose_limit_s: float
    theta: float | None
    """Pivot angle [rad]; None when unknown."""
    flat_tolerance: float
    upright_tolerance: float
    armed: bool
    airborne: bool
    battery_problem: str | None = None
    """None when the battery is fine; otherwise what is wrong, with figures."""
    wheel_speed: float | None = None
    """Ground speed of the wheel [m/s]."""
    stopped_speed: float = 0.0
    aborting: bool = False
    held: Posture = Posture.UNKNOWN
    """The posture FAILSAFE was entered in."""
    forced: bool = False
    has_z: bool = False
    pose_problem: str = ""
    """Why there is no pose, when the pose source says (e.g. the estimator's verdict)."""

    @property
    def posture(self) -> Posture:
        """The vehicle's posture now."""
        if self.airborne:
            return Posture.AIRBORNE
        if self.theta is None:
            return Posture.UNKNOWN
        if abs(self.theta) <= self.flat_tolerance:
            return Posture.FLAT
        if abs(self.theta - math.pi / 2) <= self.upright_tolerance:
            return Posture.UPRIGHT
        return Posture.TILTED


def _link(name: str, f: LinkFact) -> str | None:
    if f.ok:
        return None
    return f"{name} link lost (age {secs(f.age_s)} s > {secs(f.limit_s)} s)"


def _theta(f: Facts) -> str:
    return "unknown" if f.theta is None else f"{f.theta:.2f} rad"


def _pose_fresh(f: Facts) -> str | None:
    if f.pose_age_s is None:
        return f.pose_problem or "no pose received yet"
    if f.pose_age_s > f.pose_limit_s:
        return f"pose stale (age {secs(f.pose_age_s)} s > {secs(f.pose_limit_s)} s)"
    return None


def _upright(f: Facts) -> str | None:
    if f.posture is Posture.UPRIGHT:
        return None
    return (f"not upright (theta {_theta(f)}; upright is {math.pi / 2:.2f} "
            f"± {f.upright_tolerance:.2f} rad)")


def _flat(f: Facts) -> str | None:
    if f.posture is Posture.FLAT:
        return None
    if f.airborne:
        return "in the air"
    return f"not lying flat (theta {_theta(f)}; flat is 0 ± {f.flat_tolerance:.2f} rad)"


def _wheel_stopped(f: Facts) -> str | None:
    if f.wheel_speed is None:
        return "wheel speed unknown"
    if abs(f.wheel_speed) > f.stopped_speed:
        return f"still rolling at {abs(f.wheel_speed):.2f} m/s (send stop first)"
    return None


def _held(want: Posture) -> Callable[[Facts], str | None]:
    def held(f: Facts) -> str | None:
        if f.held is want:
            return None
        if want is Posture.AIRBORNE:
            return "held on the ground"
        return f"held {f.held.value}, not {want.value}"
    return held


CHECKS: Mapping[Cond, Callable[[Facts], str | None]] = {
    Cond.FC_LINK: lambda f: _link("flight-controller", f.fc),
    Cond.SERVO_LINK: lambda f: _link("servo", f.servo),
    Cond.POSE_FRESH: _pose_fresh,
    Cond.UPRIGHT: _upright,
    Cond.FLAT: _flat,
    Cond.BATTERY_OK: lambda f: f.battery_problem,
    Cond.ARMED: lambda f: None if f.armed else "not armed (the flight controller reports disarmed)",
    Cond.AIRBORNE: lambda f: None if f.airborne else "not in the air",
    Cond.ON_GROUND: lambda f: "in the air" if f.airborne else None,
    Cond.FORCED: lambda f: None if f.forced else (
        "in the air: disarming would drop the vehicle "
        "(send disarm with force=true for an emergency stop)"),
    Cond.WHEEL_STOPPED: _wheel_stopped,
    Cond.ABORTING: lambda f: None if f.aborting else "not aborting",
    Cond.NOT_ABORTING: lambda f: "an abort is under way" if f.aborting else None,
    Cond.NO_Z: lambda f: "z applies to flying only" if f.has_z else None,
    Cond.HELD_AIRBORNE: _held(Posture.AIRBORNE),
    Cond.HELD_UPRIGHT: _held(Posture.UPRIGHT),
    Cond.HELD_FLAT: _held(Posture.FLAT),
}
"""Each condition's test: None when it holds, otherwise why not (every :class:`Cond` has one)."""


def check(cond: Cond, f: Facts) -> str | None:
    """None when ``cond`` holds; otherwise the reason it does not, for a person."""
    return CHECKS[cond](f)


REQUIREMENTS: Mapping[Mode, tuple[Cond, ...]] = {
    Mode.DISARMED: (),
    Mode.LANDED: (Cond.FC_LINK, Cond.ARMED, Cond.FLAT),
    Mode.TAKING_OFF: (Cond.FC_LINK, Cond.ARMED, Cond.POSE_FRESH, Cond.BATTERY_OK),
    Mode.FLYING: (Cond.FC_LINK, Cond.ARMED, Cond.POSE_FRESH),
    Mode.LANDING: (Cond.FC_LINK, Cond.ARMED),
    Mode.TRANSITIONING: (Cond.FC_LINK, Cond.ARMED),
    Mode.ROLLING: (Cond.FC_LINK, Cond.SERVO_LINK, Cond.POSE_FRESH, Cond.UPRIGHT, Cond.ARMED),
    Mode.FAILSAFE: (),
}
"""What each mode needs to be entered (PX4's mode requirements). FAILSAFE needs nothing."""


def unmet(mode: Mode, f: Facts, skip: tuple[Cond, ...] = ()) -> list[str]:
    """The reasons ``mode`` cannot be entered now (empty: it can), ignoring ``skip``."""
    return [r for c in REQUIREMENTS[mode] if c not in skip and (r := check(c, f)) is not None]


@dataclass(frozen=True)
class Row:
    """One transition: in ``src`` (and one of ``src_subs`` if given), ``trigger`` with every
    ``guard`` holding goes to ``dst``/``dst_sub``. ``noop``: succeed without changing anything.
    ``deferred``: accept the request, command the vehicle and enter ``dst`` only when the
    vehicle confirms (arming)."""

    src: Mode
    trigger: Trigger
    dst: Mode
    dst_sub: Substate = Substate.NONE
    guards: tuple[Cond, ...] = ()
    src_subs: frozenset[Substate] | None = None
    noop: bool = False
    deferred: bool = False
    note: str = ""


M, S, T, C = Mode, Substate, Trigger, Cond
_ARMED_MODES = (M.LANDED, M.TAKING_OFF, M.FLYING, M.LANDING, M.TRANSITIONING, M.ROLLING,
                M.FAILSAFE)
_HOLDABLE = (M.TAKING_OFF, M.FLYING, M.ROLLING)


def _noop(src: Mode, trig: Trigger, note: str, subs: frozenset[Substate] | None = None,
          guards: tuple[Cond, ...] = ()) -> Row:
    return Row(src, trig, src, guards=guards, src_subs=subs, noop=True, note=note)


TABLE: tuple[Row, ...] = (
    # -- disarmed ----------------------------------------------------------------------------
    Row(M.DISARMED, T.ARM, M.LANDED, guards=(C.FLAT, C.BATTERY_OK), deferred=True,
        note="arm lying flat"),
    Row(M.DISARMED, T.ARM, M.ROLLING, S.HOLDING, guards=(C.UPRIGHT, C.BATTERY_OK),
        deferred=True, note="arm standing upright"),
    Row(M.DISARMED, T.FC_ARMED, M.LANDED, guards=(C.FLAT,)),
    Row(M.DISARMED, T.FC_ARMED, M.ROLLING, S.HOLDING, guards=(C.UPRIGHT,)),
    _noop(M.DISARMED, T.DISARM, "already disarmed"),
    _noop(M.DISARMED, T.STOP, "disarmed: nothing moves"),
    # -- landed (armed, lying flat) -------------------------------------------------------------
    _noop(M.LANDED, T.ARM, "already armed"),
    Row(M.LANDED, T.DISARM, M.DISARMED),
    Row(M.LANDED, T.TAKEOFF, M.TAKING_OFF, guards=(C.FLAT, C.BATTERY_OK)),
    _noop(M.LANDED, T.LAND, "already landed"),
    _noop(M.LANDED, T.STOP, "landed: nothing moves"),
    Row(M.LANDED, T.TO_ROLLING, M.TRANSITIONING, S.TO_ROLL_LIFT,
        guards=(C.FLAT, C.BATTERY_OK, C.SERVO_LINK)),
    _noop(M.LANDED, T.TO_FLYING, "already lying flat, ready to take off"),
    # -- taking off ---------------------------------------------------------------------------
    _noop(M.TAKING_OFF, T.ARM, "already armed"),
    _noop(M.TAKING_OFF, T.TAKEOFF, "already taking off"),
    _noop(M.TAKING_OFF, T.TO_FLYING, "already taking off"),
    Row(M.TAKING_OFF, T.REACHED_ALTITUDE, M.FLYING),
    Row(M.TAKING_OFF, T.LAND, M.LANDING),
    Row(M.TAKING_OFF, T.FC_LANDING, M.LANDING, note="the FC lands by itself: follow it"),
    Row(M.TAKING_OFF, T.STOP, M.FLYING, note="hold here"),
    Row(M.TAKING_OFF, T.GOTO, M.FLYING),
    Row(M.TAKING_OFF, T.DISARM, M.DISARMED, guards=(C.FORCED,)),
    # -- flying -------------------------------------------------------------------------------
    _noop(M.FLYING, T.ARM, "already armed"),
    _noop(M.FLYING, T.TAKEOFF, "already flying"),
    _noop(M.FLYING, T.TO_FLYING, "already flying"),
    Row(M.FLYING, T.GOTO, M.FLYING),
    Row(M.FLYING, T.VELOCITY, M.FLYING),
    Row(M.FLYING, T.STOP, M.FLYING, note="hold here"),
    Row(M.FLYING, T.LAND, M.LANDING),
    Row(M.FLYING, T.FC_LANDING, M.LANDING, note="the FC lands by itself: follow it"),
    Row(M.FLYING, T.DISARM, M.DISARMED, guards=(C.FORCED,)),
    # -- landing ------------------------------------------------------------------------------
    _noop(M.LANDING, T.ARM, "already armed"),
    _noop(M.LANDING, T.LAND, "already landing"),
    Row(M.LANDING, T.TOUCHDOWN, M.LANDED),
    Row(M.LANDING, T.TAKEOFF, M.TAKING_OFF),
    Row(M.LANDING, T.GOTO, M.FLYING),
    Row(M.LANDING, T.STOP, M.FLYING, note="hold here"),
    Row(M.LANDING, T.DISARM, M.DISARMED, guards=(C.FORCED,)),
    # -- transitioning ------------------------------------------------------------------------
    _noop(M.TRANSITIONING, T.ARM, "already armed"),
    _noop(M.TRANSITIONING, T.TO_ROLLING, "already standing up", subs=TO_ROLL),
    _noop(M.TRANSITIONING, T.TO_FLYING, "already lying down", subs=TO_FLY),
    Row(M.TRANSITIONING, T.TO_ROLLING, M.TRANSITIONING, S.TO_ROLL_LIFT, src_subs=TO_FLY,
        guards=(C.NOT_ABORTING,), note="reverse: stand back up"),
    Row(M.TRANSITIONING, T.TO_FLYING, M.TRANSITIONING, S.TO_FLY_LOWER, src_subs=TO_ROLL,
        guards=(C.NOT_ABORTING,), note="reverse: lie back down"),
    _noop(M.TRANSITIONING, T.STOP, "already aborting", guards=(C.ABORTING,)),
    Row(M.TRANSITIONING, T.STOP, M.TRANSITIONING, S.TO_FLY_LOWER, src_subs=TO_ROLL,
        guards=(C.NOT_ABORTING,), note="abort: lie back down"),
    Row(M.TRANSITIONING, T.STOP, M.TRANSITIONING, S.TO_ROLL_LIFT, src_subs=TO_FLY,
        guards=(C.NOT_ABORTING,), note="abort: stand back up"),
    Row(M.TRANSITIONING, T.PHASE_DONE, M.TRANSITIONING, S.TO_ROLL_SETTLE,
        src_subs=frozenset({S.TO_ROLL_LIFT})),
    Row(M.TRANSITIONING, T.PHASE_DONE, M.ROLLING, S.HOLDING,
        src_subs=frozenset({S.TO_ROLL_SETTLE})),
    Row(M.TRANSITIONING, T.PHASE_DONE, M.TRANSITIONING, S.TO_FLY_SETTLE,
        src_subs=frozenset({S.TO_FLY_LOWER})),
    Row(M.TRANSITIONING, T.PHASE_DONE, M.LANDED, src_subs=frozenset({S.TO_FLY_SETTLE})),
    Row(M.TRANSITIONING, T.ABORT_FAILED, M.FAILSAFE, S.HOLD),
    Row(M.TRANSITIONING, T.DISARM, M.DISARMED, guards=(C.FORCED,)),
    # -- rolling ------------------------------------------------------------------------------
    _noop(M.ROLLING, T.ARM, "already armed"),
    _noop(M.ROLLING, T.TO_ROLLING, "already rolling"),
    Row(M.ROLLING, T.ROLL, M.ROLLING, S.TRACKING),
    Row(M.ROLLING, T.GOTO, M.ROLLING, S.TRACKING, guards=(C.NO_Z,)),
    Row(M.ROLLING, T.STOP, M.ROLLING, S.STOPPING, src_subs=frozenset({S.TRACKING})),
    _noop(M.ROLLING, T.STOP, "already stopping", subs=frozenset({S.STOPPING})),
    _noop(M.ROLLING, T.STOP, "already holding", subs=frozenset({S.HOLDING})),
    Row(M.ROLLING, T.PATH_DONE, M.ROLLING, S.STOPPING, src_subs=frozenset({S.TRACKING})),
    Row(M.ROLLING, T.STOPPED, M.ROLLING, S.HOLDING, src_subs=frozenset({S.STOPPING})),
    Row(M.ROLLING, T.TO_FLYING, M.TRANSITIONING, S.TO_FLY_LOWER, guards=(C.WHEEL_STOPPED,)),
    Row(M.ROLLING, T.DISARM, M.DISARMED),
    # -- failsafe (held) ----------------------------------------------------------------------
    _noop(M.FAILSAFE, T.ARM, "armed and held by a failsafe"),
    Row(M.FAILSAFE, T.STOP, M.FLYING, guards=(C.HELD_AIRBORNE,), note="way out: hold here"),
    Row(M.FAILSAFE, T.STOP, M.ROLLING, S.HOLDING, guards=(C.HELD_UPRIGHT,),
        note="way out: stand still"),
    Row(M.FAILSAFE, T.STOP, M.LANDED, guards=(C.HELD_FLAT,), note="way out: lie still"),
    Row(M.FAILSAFE, T.GOTO, M.FLYING, guards=(C.HELD_AIRBORNE,)),
    Row(M.FAILSAFE, T.VELOCITY, M.FLYING, guards=(C.HELD_AIRBORNE,)),
    Row(M.FAILSAFE, T.LAND, M.LANDING, guards=(C.HELD_AIRBORNE,)),
    Row(M.FAILSAFE, T.ROLL, M.ROLLING, S.TRACKING, guards=(C.HELD_UPRIGHT,)),
    Row(M.FAILSAFE, T.GOTO, M.ROLLING, S.TRACKING, guards=(C.HELD_UPRIGHT, C.NO_Z)),
    Row(M.FAILSAFE, T.TO_FLYING, M.TRANSITIONING, S.TO_FLY_LOWER,
        guards=(C.HELD_UPRIGHT, C.WHEEL_STOPPED)),
    Row(M.FAILSAFE, T.TO_ROLLING, M.TRANSITIONING, S.TO_ROLL_LIFT,
        guards=(C.HELD_FLAT, C.BATTERY_OK, C.SERVO_LINK)),
    Row(M.FAILSAFE, T.TAKEOFF, M.TAKING_OFF, guards=(C.HELD_FLAT, C.FLAT, C.BATTERY_OK)),
    Row(M.FAILSAFE, T.DISARM, M.DISARMED, guards=(C.ON_GROUND,)),
    Row(M.FAILSAFE, T.DISARM, M.DISARMED, guards=(C.FORCED,)),
    # -- everywhere: the flight controller disarmed (its own failsafe, a pilot, a crash) ------
    *(Row(m, T.FC_DISARMED, M.DISARMED) for m in _ARMED_MODES),
    # -- failsafe actions ---------------------------------------------------------------------
    *(Row(m, T.FS_HOLD, M.FAILSAFE, S.HOLD) for m in _HOLDABLE),
    Row(M.TRANSITIONING, T.FS_HOLD, M.TRANSITIONING, S.TO_FLY_LOWER, src_subs=TO_ROLL,
        guards=(C.NOT_ABORTING,), note="hold in to_roll = abort back to lying flat"),
    Row(M.TRANSITIONING, T.FS_HOLD, M.TRANSITIONING, S.TO_ROLL_LIFT, src_subs=TO_FLY,
        guards=(C.NOT_ABORTING,), note="hold in to_fly = abort back to upright"),
    Row(M.TRANSITIONING, T.FS_HOLD, M.FAILSAFE, S.HOLD, guards=(C.ABORTING,),
        note="the abort itself failed"),
    _noop(M.LANDING, T.FS_HOLD, "landing is already safer than holding"),
    Row(M.ROLLING, T.FS_LIE_DOWN, M.TRANSITIONING, S.TO_FLY_LOWER),
    Row(M.FAILSAFE, T.FS_LIE_DOWN, M.TRANSITIONING, S.TO_FLY_LOWER, guards=(C.HELD_UPRIGHT,)),
    Row(M.FLYING, T.FS_LAND, M.LANDING),
    Row(M.TAKING_OFF, T.FS_LAND, M.LANDING),
    Row(M.FAILSAFE, T.FS_LAND, M.LANDING, guards=(C.HELD_AIRBORNE,)),
    _noop(M.LANDING, T.FS_LAND, "already landing"),
    *(Row(m, T.FS_DISARM, M.DISARMED) for m in _ARMED_MODES),
)
"""The transition table (Aerostack2's flat {from, event, to}, with PX4-style guards). Rows
are tried in order; the first whose source, substate and guards match is taken."""


PHRASES: Mapping[Trigger, str] = {
    T.ARM: "arm", T.DISARM: "disarm", T.TAKEOFF: "take off", T.LAND: "land", T.GOTO: "go to",
    T.VELOCITY: "fly a velocity", T.TO_ROLLING: "transition to rolling",
    T.TO_FLYING: "transition to flying", T.ROLL: "roll", T.STOP: "stop",
}

HINTS: Mapping[tuple[Mode, Trigger], str] = {
    (M.DISARMED, T.TAKEOFF): "arm first",
    (M.DISARMED, T.ROLL): "arm first",
    (M.DISARMED, T.TO_ROLLING): "arm first",
    (M.DISARMED, T.TO_FLYING): "arm first",
    (M.DISARMED, T.GOTO): "arm first",
    (M.DISARMED, T.LAND): "not flying",
    (M.LANDED, T.ROLL): "stand up first with transition {to: rolling}",
    (M.LANDED, T.GOTO): "take off first",
    (M.LANDED, T.VELOCITY): "take off first",
    (M.ROLLING, T.TAKEOFF): "lie down first with transition {to: flying}",
    (M.ROLLING, T.LAND): "it is on the ground, rolling",
    (M.ROLLING, T.VELOCITY): "velocity is for flying; use roll or goto",
    (M.FLYING, T.ROLL): "land, then transition {to: rolling}",
    (M.FLYING, T.TO_ROLLING): "land first, then transition {to: rolling}",
    (M.TRANSITIONING, T.ROLL): "wait until rolling",
    (M.TRANSITIONING, T.TAKEOFF): "wait until the transition completes",
    (M.TAKING_OFF, T.ROLL): "land, then transition {to: rolling}",
}


def phrase(trigger: Trigger) -> str:
    """How a person says the request ("take off")."""
    return PHRASES.get(trigger, trigger.value)


def _matches(row: Row, mode: Mode, sub: Substate, trigger: Trigger) -> bool:
    return (row.src is mode and row.trigger is trigger
            and (row.src_subs is None or sub in row.src_subs))


def rows_for(mode: Mode, sub: Substate, trigger: Trigger,
             table: Iterable[Row] = TABLE) -> list[Row]:
    """The rows of ``table`` that ``trigger`` may take from (mode, sub), in order."""
    return [r for r in table if _matches(r, mode, sub, trigger)]


def choose(mode: Mode, sub: Substate, trigger: Trigger, f: Facts,
           table: Iterable[Row] = TABLE) -> Row | str:
    """The row ``trigger`` takes now, or why it may not (a sentence for a person).

    A row whose guards hold but whose destination's requirements do not is refused with the
    requirement's reason (a noop row has no requirements to meet)."""
    rows = rows_for(mode, sub, trigger, table)
    what = phrase(trigger)
    if not rows:
        hint = HINTS.get((mode, trigger))
        where = f"while {mode.value}" + (f" ({sub.value})" if sub is not Substate.NONE else "")
        return f"cannot {what} {where}" + (f": {hint}" if hint else "")
    reasons: list[str] = []
    for r in rows:
        bad = [x for g in r.guards if (x := check(g, f)) is not None]
        if not bad and not r.noop:  # a deferred row waits for the vehicle to arm
            bad = unmet(r.dst, f, (Cond.ARMED,) if r.deferred else ())
        if not bad:
            return r
        for b in bad:
            if b not in reasons:
                reasons.append(b)
    if len(rows) > 1 and len(reasons) > 1:
        return f"cannot {what}: " + "; or ".join(reasons)
    return f"cannot {what}: " + "; ".join(reasons)
