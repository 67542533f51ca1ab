"""Dispatch: the core's commands become controller outputs and an :class:`Actuation`.

Rolling runs the MPC (path reference -> [a, w]), the yaw-rate loop (w -> yaw torque) and
allocation (a -> wheel torque; yaw torque -> four signed rotor thrusts); transitions run the
computed-torque controller (-> rotors 1 and 4); flying passes the core's setpoints and actions
to the flight controller. Pure apart from the controllers' own memory; time comes in.
The statuses it returns are the core's next ``TransitionStatus`` and ``RollStatus``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rqd.config import Config
from rqd.controllers import allocation, wheel
from rqd.controllers.base import Status
from rqd.controllers.corridor import CorridorSpec, usable_half_width
from rqd.controllers.mpc import RollingMpc
from rqd.controllers.paths import Path, build_path, polyline
from rqd.controllers.transition import Target, TransitionController
from rqd.controllers.yaw_loop import YawRateLoop, YawRateReference
from rqd.core.machine import (
    Command,
    Disarm,
    FlightAction,
    FlightSetpoint,
    RollReference,
    RollStatus,
    RotorsStop,
    TransitionGoal,
    TransitionStatus,
    WheelStop,
)
from rqd.pipeline.derived import Estimate
from rqd.pipeline.ports import Actuation, WheelMode

ZERO4 = (0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class DispatchResult:
    """One tick's actuation, the statuses fed back to the core, and what to log/publish."""

    actuation: Actuation
    transition: TransitionStatus
    roll: RollStatus
    controller: dict[str, Any] = field(default_factory=dict)
    """Per controller: ok, reason, solve time [s], iterations, saturated."""
    reference: dict[str, Any] = field(default_factory=dict)
    """The reference being tracked (position, yaw, speed, theta)."""
    preview: Preview | None = None
    """While rolling: what the MPC looks at (for the live view and the log, not the state)."""


@dataclass(frozen=True)
class Preview:
    """The rolling MPC's view of one tick: the path, the reference over the horizon, the
    state it started from and the inputs it planned (its predicted horizon follows from
    those: :func:`rqd.controllers.mpc.rollout`)."""

    path: np.ndarray
    """(M, 2) the whole path [m], world ENU."""
    reference: np.ndarray
    """(N+1, 2) the reference positions over the horizon [m]."""
    start: tuple[float, float, float, float]
    """[x, y, v, yaw] the MPC started from [m, m, m/s, rad]."""
    plan: np.ndarray
    """(N, 2) the planned inputs [a, w] [m/s^2, rad/s]."""
    dt: float
    """Horizon step [s]."""
    corridor: CorridorSpec | None = None


def _status_json(s: Status) -> dict[str, Any]:
    return {"ok": s.ok, "reason": s.reason, "solve_time_s": s.solve_time_s,
            "iterations": s.iterations, "saturated": list(s.saturated)}


class Dispatcher:
    """Maps core commands to controllers, keeping their memory between ticks."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        v = cfg.vehicle
        self.vehicle = v
        self.mpc = RollingMpc(cfg.controllers.mpc, v,
                              corridor_margin=cfg.controllers.corridor.margin,
                              corridor_lead_in=cfg.controllers.corridor.lead_in)
        self.yaw = YawRateLoop(cfg.controllers.yaw, v, allocation.max_couple(v))
        self.transition = TransitionController(cfg.controllers.transition, v)
        self._path: Path | None = None
        self._path_key: float | None = None
        self._path_error = ""
        self._path_xy: np.ndarray | None = None
        self._goal_key: float | None = None
        self._mpc_failures = 0
        self._preview: Preview | None = None

    def step(self, now: float, est: Estimate | None,
             commands: tuple[Command, ...]) -> DispatchResult:
        """Controllers for ``commands`` at ``now`` [s]; ``est`` None when pose is missing."""
        actions: list[FlightAction] = []
        setpoint: FlightSetpoint | None = None
        disarm: str | None = None
        wheel_mode: WheelMode = "off"
        wheel_torque = 0.0
        rotors: tuple[float, float, float, float] | None = None
        saturated: list[str] = []
        ctrl: dict[str, Any] = {}
        ref: dict[str, Any] = {}
        tstat = TransitionStatus()
        rstat = RollStatus()
        rolling = False
        transitioning = False
        for c in commands:
            if isinstance(c, FlightAction):
                actions.append(c)
            elif isinstance(c, FlightSetpoint):
                setpoint = c
                ref = {"kind": c.kind, "target": [c.x, c.y, c.z]}
            elif isinstance(c, Disarm):
                disarm = c.reason
            elif isinstance(c, WheelStop):
                wheel_mode = "hold"
            elif isinstance(c, RotorsStop):
                rotors = ZERO4
            elif isinstance(c, RollReference):
                rolling = True
                wheel_mode, wheel_torque, rotors, rstat, r_ctrl, ref, sat = self._roll(now, est, c)
                ctrl.update(r_ctrl)
                saturated += sat
            elif isinstance(c, TransitionGoal):
                transitioning = True
                rotors, tstat, t_ctrl, ref, sat = self._transition(now, est, c)
                ctrl.update(t_ctrl)
                saturated += sat
                if wheel_mode == "off":
                    wheel_mode = "hold"
        if not rolling:
            if self.mpc.corridor is not None:
                self.mpc.set_corridor(None)
            self._path, self._path_key = None, None
            self._mpc_failures = 0
            self.yaw.reset(None)
        if not transitioning and self._goal_key is not None:
            self._goal_key = None
            self.transition.reset(None)
        act = Actuation(wheel=wheel_mode, wheel_torque=wheel_torque, rotors=rotors,
                        flight_actions=tuple(actions), setpoint=setpoint, disarm=disarm,
                        saturated=tuple(saturated))
        return DispatchResult(act, tstat, rstat, ctrl, ref, self._preview if rolling else None)

    # -- rolling -------------------------------------------------------------------------
    def _roll(self, now: float, est: Estimate | None, c: RollReference) -> tuple[
            WheelMode, float, tuple[float, float, float, float], RollStatus, dict[str, Any],
            dict[str, Any], list[str]]:
        self._preview = None
        if est is None:
            self._mpc_failures += 1
            rs = RollStatus(started_at=c.started_at, mpc_failures=self._mpc_failures)
            return "hold", 0.0, ZERO4, rs, {"mpc": {"ok": False, "reason": "no pose"}}, {}, []
        if self._path_key != c.started_at:
            self._path_key = c.started_at
            self._path_error = ""
            try:
                self._path = build_path(c.path, self.cfg.controllers,
                                        (est.x, est.y, est.heading), c.started_at, est.speed)
                self.mpc.set_corridor(self._corridor(c.path))
                self._path_xy = polyline(self._path)
            except ValueError as e:
                self._path = None
                self._path_error = str(e)
                self.mpc.set_corridor(None)
            self.mpc.reset([est.x, est.y, est.speed, est.heading])
            self.yaw.reset(None)
        if self._path is None:
            self._mpc_failures += 1
            rs = RollStatus(started_at=c.started_at, mpc_failures=self._mpc_failures)
            return "hold", 0.0, ZERO4, rs, {"mpc": {"ok": False,
                                                    "reason": f"path: {self._path_error}"}}, {}, []
        mcfg = self.cfg.controllers.mpc
        hz = self._path.horizon(now, mcfg.horizon, mcfg.dt)
        cmd, st = self.mpc.compute([est.x, est.y, est.speed, est.heading], hz, now)
        self._mpc_failures = 0 if st.ok else self._mpc_failures + 1
        wc = allocation.wheel_command(self.vehicle, cmd.accel, est.speed, cmd.speed)
        tau, yst = self.yaw.compute(est.yaw_rate, YawRateReference(cmd.yaw_rate, cmd.yaw_accel),
                                    now)
        rt = allocation.yaw_thrusts(self.vehicle, tau)
        lim = wheel.servo_torque_limit(self.vehicle.wheel)
        # how hard it pushes: of the servo's limit, or of the MPC's own acceleration bound
        # (which binds first: against a wall the MPC asks for all it may and nothing moves)
        demand = max(abs(wc.servo_torque) / lim if lim > 0 else 0.0,
                     abs(cmd.accel) / mcfg.accel_max)
        rstat = RollStatus(started_at=c.started_at, path_done=bool(hz.finished),
                           mpc_failures=self._mpc_failures, wheel_demand=demand)
        x0 = (est.x, est.y, est.speed, est.heading)
        if self._path_xy is not None:
            self._preview = Preview(self._path_xy, hz.x[:, :2], x0, cmd.plan, mcfg.dt,
                                    self.mpc.corridor)
        xr = hz.x[0]
        ref = {"kind": "path", "position": [float(xr[0]), float(xr[1])],
               "speed": float(xr[2]), "yaw": float(xr[3]),
               "error": [float(e) for e in cmd.error],
               "accel_cmd": cmd.accel, "yaw_rate_cmd": cmd.yaw_rate, "yaw_torque": tau}
        ctrl = {"mpc": _status_json(st), "yaw": _status_json(yst)}
        sat = [*st.saturated, *yst.saturated, *wc.saturated, *rt.saturated]
        thr = tuple(float(f) for f in rt.thrusts)
        return ("torque", wc.wheel_torque, (thr[0], thr[1], thr[2], thr[3]), rstat, ctrl, ref,
                sat)

    def _corridor(self, path: object) -> CorridorSpec | None:
        """The MPC's corridor for a PATH's optional ``corridor`` (ValueError: too narrow)."""
        cor = getattr(path, "corridor", None)
        if cor is None:
            return None
        spec = CorridorSpec(start=cor.start, end=cor.end, width=cor.width)
        if usable_half_width(spec, self.vehicle, self.cfg.controllers.corridor.margin) <= 0:
            raise ValueError(f"corridor {cor.width} m wide is too narrow for the "
                             f"{self.vehicle.geometry.width_rolling} m wide vehicle")
        return spec

    # -- transitions ---------------------------------------------------------------------
    def _transition(self, now: float, est: Estimate | None, c: TransitionGoal) -> tuple[
            tuple[float, float, float, float], TransitionStatus, dict[str, Any], dict[str, Any],
            list[str]]:
        target: Target = "upright" if c.to == "rolling" else "flat"
        if est is None:
            return (ZERO4, TransitionStatus(started_at=c.started_at),
                    {"transition": {"ok": False, "reason": "no attitude"}}, {}, [])
        if self._goal_key != c.started_at:
            self._goal_key = c.started_at
            self.transition.reset(None)
            self.transition.start(target, est.theta, est.theta_rate, now)
        cmd, st = self.transition.compute((est.theta, est.theta_rate), target, now,
                                          fresh=est.theta_fresh)
        phase = cmd.phase
        tstat = TransitionStatus(started_at=c.started_at, done=phase == "done",
                                 aborted=phase in ("aborting", "aborted", "failed"),
                                 reason=st.reason)
        f = np.asarray(cmd.thrusts, dtype=float)
        if not np.all(np.isfinite(f)):
            f = np.zeros(4)
        ref = {"kind": "transition", "theta": cmd.theta_ref, "theta_rate": cmd.rate_ref,
               "torque": cmd.torque, "phase": phase,
               "overshoot": float(getattr(self.transition, "max_overshoot", 0.0)),
               "touchdown_rate": getattr(self.transition, "touchdown_rate", None)}
        ctrl = {"transition": _status_json(st)}
        return ((float(f[0]), float(f[1]), float(f[2]), float(f[3])), tstat, ctrl, ref,
                list(st.saturated))
