"""Failsafes, PX4-style: each a condition, an ordered action per mode, a clear rule, a way out.

Pure: :func:`update` is a function of the time, a snapshot of the inputs (:class:`Inputs`),
the thresholds (:class:`Thresholds`, from ``cfg.failsafe`` and the vehicle's battery) and the
previous :class:`FailsafeState`. It says which failsafes are active, what changed (for events)
and which action the core must apply now. Actions are ordered (:class:`Action`): when several
failsafes are active the most severe action wins. An action is applied once, when a failsafe
triggers or when its action for the current mode rises (battery critical: land while flying,
then disarm once landed); the core keeps the vehicle where the action put it until a request
takes it out (the documented way out).

Clear rules (:class:`Clear`): WHEN_CLEARED (as soon as the condition is false),
ON_MODE_CHANGE (condition false and the mode changed since the action, e.g. the user's way-out
request), ON_DISARM (condition false and disarmed) and NEVER (restart rqd).

The table :data:`SPECS` documents, for every failsafe, what it watches, what it does in each
mode, how it clears and what gets the vehicle going again.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from enum import IntEnum, StrEnum
from typing import Any

from rqd.config import Config
from rqd.core.modes import Mode, secs

__all__ = ["SPECS", "Action", "Change", "Clear", "Decision", "FailsafeState", "Inputs", "Spec",
           "Thresholds", "Track", "battery_problems", "blocking", "catalogue", "initial",
           "mark_applied", "pack_problems", "update"]


class Action(IntEnum):
    """What a failsafe does, in order of severity (a larger value wins)."""

    NONE = 0
    """Not watched in this mode."""
    WARN = 1
    """An event; nothing else."""
    HOLD = 2
    """Stop and hold: position hold in the air, wheel and rotors stopped on the ground, and
    in a transition an abort toward its declared side."""
    LIE_DOWN = 3
    """Upright: lie down flat (the to_fly transition)."""
    LAND = 4
    """In the air: land here."""
    DISARM = 5
    """Stop the wheel and rotors and disarm."""


class Clear(StrEnum):
    """When an active failsafe stops being active."""

    WHEN_CLEARED = "when_cleared"
    ON_MODE_CHANGE = "on_mode_change"
    ON_DISARM = "on_disarm"
    NEVER = "never"


@dataclass(frozen=True)
class Thresholds:
    """The limits the conditions use (units in ``rqd.config.runtime.Failsafe``)."""

    pose_timeout: float
    setpoint_timeout: float
    battery_low_voltage: float
    battery_critical_voltage: float
    battery_low_remaining: float
    battery_critical_remaining: float
    battery_delay: float
    tip_over_angle: float
    operator_timeout: float
    stall_time: float
    stall_speed: float
    stall_demand: float
    stall_yaw_rate: float
    overshoot_limit: float
    hold_then_land: float
    mpc_failures: int

    @classmethod
    def from_config(cls, cfg: Config) -> Thresholds:
        """Thresholds from ``cfg.failsafe``, ``cfg.vehicle.battery`` and the transition's
        overshoot limit."""
        f, b = cfg.failsafe, cfg.vehicle.battery
        return cls(pose_timeout=f.pose_timeout, setpoint_timeout=f.setpoint_timeout,
                   battery_low_voltage=b.low_voltage, battery_critical_voltage=b.critical_voltage,
                   battery_low_remaining=f.battery_low_remaining,
                   battery_critical_remaining=f.battery_critical_remaining,
                   battery_delay=f.battery_delay, tip_over_angle=f.tip_over_angle,
                   operator_timeout=f.operator_timeout,
                   stall_time=f.stall_time, stall_speed=f.stall_speed,
                   stall_demand=f.stall_demand, stall_yaw_rate=f.stall_yaw_rate,
                   overshoot_limit=cfg.controllers.transition.overshoot_limit,
                   hold_then_land=f.hold_then_land, mpc_failures=f.mpc_failures)


@dataclass(frozen=True)
class Inputs:
    """What the conditions look at, for one step. Ages in s, angles in rad, speeds in m/s."""

    fc_ok: bool = True
    fc_age_s: float = 0.0
    fc_limit_s: float = 1.0
    servo_ok: bool = True
    servo_age_s: float = 0.0
    servo_limit_s: float = 0.1
    pose_age_s: float | None = 0.0
    pose_problem: str = ""
    """Why there is no pose, when the pose source says (e.g. the estimator's verdict)."""
    setpoint_age_s: float | None = None
    """Age of the streamed velocity setpoint; None when no stream is expected."""
    voltage: float | None = None
    remaining: float | None = None
    theta: float | None = None
    transitioning: bool = False
    """A transition is under way (either direction)."""
    lying: bool = False
    """The mode expects the vehicle lying flat (landed, disarmed, or held flat)."""
    to_roll: bool = False
    """The transition under way heads toward upright."""
    aborting: bool = False
    phase_elapsed_s: float = 0.0
    phase_timeout_s: float = math.inf
    controller_aborted: str | None = None
    """The transition controller gave up on the current goal, and why."""
    wheel_speed: float | None = None
    wheel_demand: float = 0.0
    """Wheel torque demand as a fraction of the servo's limit [-]."""
    yaw_rate: float = 0.0
    tracking: bool = False
    """Rolling along a path (the stall check's 'driving')."""
    collision: bool = False
    collision_what: str = ""
    mpc_failures: int = 0
    servo_faults: tuple[str, ...] = ()
    """The servo's fault bits by name (over_temperature, stall, ...)."""
    operator_lost: str | None = None
    """Why no operator is there (None: one is, or operators are not watched)."""


Condition = Callable[[Inputs, Thresholds], "str | None"]


def battery_problems(i: Inputs, th: Thresholds) -> tuple[str | None, str | None]:
    """(critical, low): what is wrong with the battery now, or None for each."""
    return pack_problems(i.voltage, i.remaining, th)


def pack_problems(voltage: float | None, remaining: float | None,
                  th: Thresholds) -> tuple[str | None, str | None]:
    """(critical, low) for a pack at ``voltage`` [V] with ``remaining`` charge [0..1] (None:
    unknown): what is wrong, or None for each."""
    crit = low = None
    if voltage is not None:
        if voltage < th.battery_critical_voltage:
            crit = f"battery critical ({voltage:.2f} V < {th.battery_critical_voltage:.2f} V)"
        elif voltage < th.battery_low_voltage:
            low = f"battery low ({voltage:.2f} V < {th.battery_low_voltage:.2f} V)"
    if remaining is not None and crit is None:
        if remaining < th.battery_critical_remaining:
            crit = (f"battery critical ({100 * remaining:.0f} % < "
                    f"{100 * th.battery_critical_remaining:.0f} %)")
        elif remaining < th.battery_low_remaining and low is None:
            low = f"battery low ({100 * remaining:.0f} % < {100 * th.battery_low_remaining:.0f} %)"
    return crit, low


def _fc_lost(i: Inputs, th: Thresholds) -> str | None:
    if i.fc_ok:
        return None
    return f"flight-controller link lost (age {secs(i.fc_age_s)} s > {secs(i.fc_limit_s)} s)"


def _servo_lost(i: Inputs, th: Thresholds) -> str | None:
    if i.servo_ok:
        return None
    return f"servo link lost (age {secs(i.servo_age_s)} s > {secs(i.servo_limit_s)} s)"


def _operator_lost(i: Inputs, th: Thresholds) -> str | None:
    return i.operator_lost


def _servo_fault(i: Inputs, th: Thresholds) -> str | None:
    if not i.servo_faults:
        return None
    return f"servo reports {', '.join(i.servo_faults)}"


def _pose_stale(i: Inputs, th: Thresholds) -> str | None:
    if i.pose_age_s is None:
        return i.pose_problem or "no pose received"
    if i.pose_age_s > th.pose_timeout:
        return f"pose stale (age {i.pose_age_s:.2f} s > {th.pose_timeout:.2f} s)"
    return None


def _setpoint_stale(i: Inputs, th: Thresholds) -> str | None:
    if i.setpoint_age_s is None or i.setpoint_age_s <= th.setpoint_timeout:
        return None
    return (f"velocity setpoint stream stopped (last {i.setpoint_age_s:.1f} s ago > "
            f"{th.setpoint_timeout:.1f} s)")


def _battery_low(i: Inputs, th: Thresholds) -> str | None:
    return battery_problems(i, th)[1]


def _battery_critical(i: Inputs, th: Thresholds) -> str | None:
    return battery_problems(i, th)[0]


def _tip_over(i: Inputs, th: Thresholds) -> str | None:
    if i.theta is None:
        return None
    off = i.theta - math.pi / 2
    # past upright onto the far side (on its back): a tip-over in every mode; upright (not
    # transitioning, not lying flat): any departure from upright
    far = off > th.tip_over_angle
    fell = not i.transitioning and not i.lying and abs(off) > th.tip_over_angle
    if far or fell:
        return (f"tipped over (theta {i.theta:.2f} rad, {abs(off):.2f} rad from upright > "
                f"{th.tip_over_angle:.2f} rad)")
    return None


def _stall(i: Inputs, th: Thresholds) -> str | None:
    # ArduPilot Rover's crash check: pushing hard, yet neither rolling nor turning
    if not i.tracking or i.wheel_speed is None or i.wheel_demand < th.stall_demand:
        return None
    if abs(i.wheel_speed) >= th.stall_speed or abs(i.yaw_rate) >= th.stall_yaw_rate:
        return None
    return (f"stalled: wheel demand {100 * i.wheel_demand:.0f} % but speed "
            f"{abs(i.wheel_speed):.3f} m/s < {th.stall_speed:.3f} m/s")


def _transition_timeout(i: Inputs, th: Thresholds) -> str | None:
    if i.aborting or i.phase_elapsed_s <= i.phase_timeout_s:
        return None
    return (f"transition phase timed out ({i.phase_elapsed_s:.1f} s > "
            f"{i.phase_timeout_s:.1f} s)")


def _transition_overshoot(i: Inputs, th: Thresholds) -> str | None:
    if not i.to_roll or i.aborting or i.theta is None:
        return None
    over = i.theta - math.pi / 2
    if over > th.overshoot_limit:
        return f"transition overshoot ({over:.3f} rad past upright > {th.overshoot_limit:.3f} rad)"
    return None


def _transition_aborted(i: Inputs, th: Thresholds) -> str | None:
    if i.aborting or i.controller_aborted is None:
        return None
    return f"transition controller aborted: {i.controller_aborted}"


def _collision(i: Inputs, th: Thresholds) -> str | None:
    if not i.collision:
        return None
    return i.collision_what or "collision detected"


def _controller(i: Inputs, th: Thresholds) -> str | None:
    if i.mpc_failures < th.mpc_failures:
        return None
    return f"rolling MPC failed {i.mpc_failures} times in a row (limit {th.mpc_failures})"


M, A = Mode, Action


@dataclass(frozen=True)
class Spec:
    """One failsafe. ``actions`` maps the (effective) mode to the action; modes not listed are
    not watched. ``escalate``: after ``hold_then_land`` s active, the action in that mode
    becomes the given one. ``delay``: the condition must last this long to trigger [s]."""

    kind: str
    condition: Condition
    actions: Mapping[Mode, Action]
    clear: Clear
    way_out: str
    delay: Callable[[Thresholds], float] = lambda th: 0.0
    escalate: Mapping[Mode, Action] = field(default_factory=dict)

    def action_for(self, mode: Mode, active_for: float, th: Thresholds) -> Action:
        """The action in ``mode`` after being active for ``active_for`` s."""
        a = self.actions.get(mode, Action.NONE)
        up = self.escalate.get(mode)
        if up is not None and active_for >= th.hold_then_land:
            return max(a, up)
        return a


_GROUND_WARN = {M.DISARMED: A.WARN, M.LANDED: A.WARN}

SPECS: tuple[Spec, ...] = (
    Spec("fc_link_lost", _fc_lost,
         {**_GROUND_WARN, M.TAKING_OFF: A.WARN, M.FLYING: A.WARN, M.LANDING: A.WARN,
          M.TRANSITIONING: A.HOLD, M.ROLLING: A.HOLD},
         Clear.WHEN_CLEARED,
         "In the air the flight controller's own failsafe acts and rqd stops sending setpoints. "
         "On the ground the wheel stops and the rotors come to zero thrust by the flight "
         "controller itself (the rotor script's override expires into the 6DoF mixer's "
         "1500 us idle). Clears when the link is back; then stop, roll, goto or land leave "
         "the hold."),
    Spec("servo_link_lost", _servo_lost,
         {**_GROUND_WARN, M.TRANSITIONING: A.HOLD, M.ROLLING: A.HOLD},
         Clear.WHEN_CLEARED,
         "Rolling: rotors stop and the vehicle holds (the servo's comm-loss protection stops the "
         "wheel). Clears when the link is back; then stop or roll leave the hold."),
    Spec("servo_fault", _servo_fault,
         {**_GROUND_WARN, M.TRANSITIONING: A.HOLD, M.ROLLING: A.HOLD},
         Clear.WHEN_CLEARED,
         "The servo cut or limits its output (over-temperature, stall, voltage, current): the "
         "wheel holds and the rotors stop. Clears when the servo's fault bits clear (let it "
         "cool or free the wheel; RMD-X clears latched faults on motor-off); then stop or "
         "roll leave the hold."),
    Spec("pose_stale", _pose_stale,
         {M.LANDED: A.WARN, M.TAKING_OFF: A.LAND, M.FLYING: A.LAND, M.LANDING: A.WARN,
          M.TRANSITIONING: A.WARN, M.ROLLING: A.HOLD},
         Clear.WHEN_CLEARED,
         "Flying: lands. Rolling: stops and holds. Clears when poses arrive again; then stop or "
         "roll leave the hold."),
    Spec("setpoint_stale", _setpoint_stale,
         {M.FLYING: A.HOLD}, Clear.ON_MODE_CHANGE,
         "Holds position; lands after failsafe.hold_then_land s. Any of goto, velocity, stop or "
         "land leaves the hold.",
         escalate={M.FLYING: A.LAND}),
    Spec("battery_low", _battery_low,
         {**_GROUND_WARN, M.TAKING_OFF: A.WARN, M.FLYING: A.WARN, M.LANDING: A.WARN,
          M.TRANSITIONING: A.WARN, M.ROLLING: A.WARN},
         Clear.ON_DISARM,
         "A warning; take-off and standing up are refused until the battery is replaced. "
         "Clears on disarm.",
         delay=lambda th: th.battery_delay),
    Spec("battery_critical", _battery_critical,
         {M.DISARMED: A.WARN, M.LANDED: A.DISARM, M.TAKING_OFF: A.LAND, M.FLYING: A.LAND,
          M.LANDING: A.WARN, M.TRANSITIONING: A.HOLD, M.ROLLING: A.DISARM},
         Clear.ON_DISARM,
         "Flying: lands, then disarms. Rolling: stops and disarms. A transition aborts to its "
         "side first. Arming is refused until the battery is replaced; clears on disarm.",
         delay=lambda th: th.battery_delay),
    Spec("tip_over", _tip_over,
         {M.DISARMED: A.WARN, M.LANDED: A.DISARM, M.TRANSITIONING: A.DISARM,
          M.ROLLING: A.DISARM},
         Clear.ON_DISARM,
         "Disarms at once. Set the vehicle flat or upright, then arm; clears on disarm."),
    Spec("stall", _stall,
         {M.ROLLING: A.HOLD}, Clear.ON_MODE_CHANGE,
         "Stops the wheel and holds. stop, roll (another path) or transition leave the hold.",
         delay=lambda th: th.stall_time),
    Spec("transition_timeout", _transition_timeout,
         {M.TRANSITIONING: A.HOLD}, Clear.ON_MODE_CHANGE,
         "Aborts to the transition's declared side (lying flat or upright); clears when it "
         "gets there; then transition may be retried."),
    Spec("transition_overshoot", _transition_overshoot,
         {M.TRANSITIONING: A.HOLD}, Clear.ON_MODE_CHANGE,
         "Aborts back to lying flat; clears when flat; then transition may be retried."),
    Spec("transition_aborted", _transition_aborted,
         {M.TRANSITIONING: A.HOLD}, Clear.ON_MODE_CHANGE,
         "The controller heads back to the side it came from; clears when it gets there."),
    Spec("collision", _collision,
         {M.LANDED: A.WARN, M.TAKING_OFF: A.HOLD, M.FLYING: A.HOLD, M.LANDING: A.WARN,
          M.TRANSITIONING: A.HOLD, M.ROLLING: A.HOLD},
         Clear.ON_MODE_CHANGE,
         "Stops and holds (a transition aborts). stop, roll, goto or land leave the hold."),
    Spec("operator_lost", _operator_lost,
         {**_GROUND_WARN, M.TAKING_OFF: A.HOLD, M.FLYING: A.HOLD, M.LANDING: A.WARN,
          M.TRANSITIONING: A.WARN, M.ROLLING: A.HOLD},
         Clear.WHEN_CLEARED,
         "With failsafe.operator_required, no operator's liveliness token for "
         "failsafe.operator_timeout s: rolling stops and holds; flying holds, then lands after "
         "failsafe.hold_then_land s; a transition finishes to its side first (then holds "
         "upright, or stays landed). Clears when an operator is back; then stop, roll, goto "
         "or land leave the hold.",
         delay=lambda th: th.operator_timeout, escalate={M.FLYING: A.LAND, M.TAKING_OFF: A.LAND}),
    Spec("controller_failure", _controller,
         {M.ROLLING: A.HOLD}, Clear.ON_MODE_CHANGE,
         "The rolling MPC keeps failing: stops and holds. stop or roll leave the hold."),
)
"""Every failsafe rqd watches."""


@dataclass(frozen=True)
class Track:
    """One failsafe's progress: condition pending since, active since, what was applied."""

    kind: str
    pending_since: float | None = None
    active: bool = False
    since: float = 0.0
    message: str = ""
    applied: Action = Action.NONE
    mode_at_apply: Mode | None = None


@dataclass(frozen=True)
class FailsafeState:
    """The tracks of every spec, in the order of the spec table."""

    tracks: tuple[Track, ...]

    def active(self) -> tuple[Track, ...]:
        """The active failsafes."""
        return tuple(t for t in self.tracks if t.active)

    def get(self, kind: str) -> Track:
        """The track of failsafe ``kind``."""
        for t in self.tracks:
            if t.kind == kind:
                return t
        raise KeyError(kind)


def initial(specs: tuple[Spec, ...] = SPECS) -> FailsafeState:
    """Nothing pending, nothing active."""
    return FailsafeState(tuple(Track(s.kind) for s in specs))


@dataclass(frozen=True)
class Change:
    """Something to report: a failsafe triggered, cleared or escalated."""

    kind: str
    what: str
    """"triggered", "cleared" or "escalated"."""
    action: Action
    message: str
    way_out: str


@dataclass(frozen=True)
class Decision:
    """What :func:`update` concluded."""

    state: FailsafeState
    apply: Action
    """The action the core must apply now (NONE: nothing new)."""
    cause: str
    """The failsafe whose action is applied (the most severe)."""
    changes: tuple[Change, ...]
    conditions: Mapping[str, str | None]
    """Each failsafe's condition now: None, or what is wrong."""


def _cleared(spec: Spec, t: Track, mode: Mode) -> bool:
    match spec.clear:
        case Clear.WHEN_CLEARED:
            return True
        case Clear.ON_MODE_CHANGE:
            return t.applied < Action.HOLD or (t.mode_at_apply is not None
                                               and mode is not t.mode_at_apply)
        case Clear.ON_DISARM:
            return mode is Mode.DISARMED
        case Clear.NEVER:
            return False
    raise AssertionError(spec.clear)  # pragma: no cover


def _raised(spec: Spec, t: Track, msg: str, now: float, th: Thresholds, effective: Mode,
            changes: list[Change]) -> Track:
    """A track whose condition holds (``msg``): pending, then active once its delay is over."""
    # (replace only what changes: this runs for every failsafe on every tick)
    pending = t.pending_since if t.pending_since is not None else now
    if t.pending_since is None:
        t = replace(t, pending_since=pending)
    if not t.active and now - pending >= spec.delay(th) - 1e-9:
        t = replace(t, active=True, since=now, message=msg, applied=Action.NONE,
                    mode_at_apply=None)
        changes.append(Change(spec.kind, "triggered", spec.action_for(effective, 0.0, th), msg,
                              spec.way_out))
    elif t.active and t.message != msg:
        t = replace(t, message=msg)
    return t


def _quiet(spec: Spec, t: Track, mode: Mode, changes: list[Change]) -> Track:
    """A track whose condition does not hold: no longer pending, cleared when its rule says."""
    if t.pending_since is not None:
        t = replace(t, pending_since=None)
    if t.active and _cleared(spec, t, mode):
        changes.append(Change(spec.kind, "cleared", Action.NONE, f"{spec.kind} cleared",
                              spec.way_out))
        t = Track(spec.kind)
    return t


def _most_severe(specs: tuple[Spec, ...], tracks: list[Track], now: float, th: Thresholds,
                 effective: Mode, changes: list[Change]) -> tuple[Action, str, bool]:
    """(action, cause, rose): the most severe action among the active ``tracks``, the failsafe
    it is for, and whether any active track's action rose (recorded in ``tracks``)."""
    best, cause, rose = Action.NONE, "", False
    for i, (spec, t) in enumerate(zip(specs, tracks, strict=True)):
        if not t.active:
            continue
        a = spec.action_for(effective, now - t.since, th)
        if a > t.applied:
            rose = True
            if t.applied > Action.NONE:
                changes.append(Change(spec.kind, "escalated", a, t.message, spec.way_out))
            tracks[i] = replace(t, applied=a, mode_at_apply=None)
        if a > best:
            best, cause = a, spec.kind
    return best, cause, rose


def update(now: float, inp: Inputs, th: Thresholds, state: FailsafeState, mode: Mode,
           effective: Mode, specs: tuple[Spec, ...] = SPECS) -> Decision:
    """One step of every failsafe. ``mode`` is the core's mode (for clear rules), ``effective``
    the mode whose actions apply (FAILSAFE counts as the posture it holds)."""
    tracks: list[Track] = []
    changes: list[Change] = []
    conds: dict[str, str | None] = {}
    for spec, t in zip(specs, state.tracks, strict=True):
        # a failsafe is watched only in the modes its table lists
        watched = spec.action_for(effective, now - t.since if t.active else 0.0, th) > A.NONE
        msg = spec.condition(inp, th) if watched else None
        conds[spec.kind] = msg
        if msg is not None:
            t = _raised(spec, t, msg, now, th, effective, changes)
        elif t.pending_since is not None or t.active:  # (else nothing to do: the common case)
            t = _quiet(spec, t, mode, changes)
        tracks.append(t)
    # the most severe action among active failsafes; apply it if any of them rose
    best, cause, rose = _most_severe(specs, tracks, now, th, effective, changes)
    apply = best if rose and best >= Action.WARN else Action.NONE
    # the very same state when no track changed (the core then keeps its state value)
    same = all(a is b for a, b in zip(tracks, state.tracks, strict=True))
    return Decision(state if same else FailsafeState(tuple(tracks)), apply, cause,
                    tuple(changes), conds)


def catalogue(specs: tuple[Spec, ...] = SPECS) -> list[dict[str, Any]]:
    """The failsafe table for people (README, ``status``): per failsafe, the action in each
    mode it watches, the delay, the clear rule and the way out."""
    return [{"kind": s.kind,
                "actions": {m.value: a.name.lower() for m, a in s.actions.items()
                            if a > Action.NONE},
                "escalates": {m.value: a.name.lower() for m, a in s.escalate.items()},
                "clear": s.clear.value, "way_out": s.way_out} for s in specs]


def mark_applied(state: FailsafeState, mode: Mode) -> FailsafeState:
    """Record the mode the applied actions left the vehicle in (for ON_MODE_CHANGE); the very
    same state when there is nothing to record."""
    if not any(t.active and t.mode_at_apply is None and t.applied >= Action.HOLD
               for t in state.tracks):
        return state
    return FailsafeState(tuple(
        replace(t, mode_at_apply=mode) if t.active and t.mode_at_apply is None
        and t.applied >= Action.HOLD else t for t in state.tracks))


def blocking(state: FailsafeState, conditions: Mapping[str, str | None], target: Mode,
             th: Thresholds, now: float,
             specs: tuple[Spec, ...] = SPECS) -> list[tuple[Spec, Track]]:
    """The active failsafes that forbid entering ``target`` by request: those whose condition
    still holds (or that latch until disarm or forever) and whose action there is at least
    HOLD. The way-out requests get through because their target is safe for the failsafe."""
    out = []
    for spec, t in zip(specs, state.tracks, strict=True):
        if not t.active:
            continue
        latched = spec.clear in (Clear.ON_DISARM, Clear.NEVER)
        if conditions.get(spec.kind) is None and not latched:
            continue
        if spec.action_for(target, now - t.since, th) >= Action.HOLD:
            out.append((spec, t))
    return out
