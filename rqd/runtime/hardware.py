"""The vehicle through the real drivers: the wheel servo (CAN), the flight controller
(MAVSDK) and the rotors (DO_SET_ACTUATOR through the flight controller).

:meth:`DriverIO.snapshot` reads the drivers' latest measurements (no await);
:meth:`DriverIO.apply` hands one tick's actuation to them (no await on the loop: commands
that need the flight controller's answer run as tasks with the drivers' own deadlines, one
at a time per kind; their failures are counted and reported as events).
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable
from typing import Any

from rqd.config import Config
from rqd.controllers.estimator import MocapSample
from rqd.core.machine import FlightAction
from rqd.drivers.base import LinkState
from rqd.drivers.fc import FcDriver
from rqd.drivers.rotors import RotorDriver
from rqd.drivers.servo import ServoDriver, fault_names
from rqd.pipeline.ports import (
    Actuation,
    AttitudeSample,
    BatterySample,
    LinkHealth,
    PoseSample,
    Snapshot,
    WheelSample,
)
from rqd.runtime.secrets import read_signing_key

log = logging.getLogger(__name__)


def _health(state: LinkState, age: float | None) -> LinkHealth:
    return LinkHealth(state.value, math.inf if age is None else age)


class DriverIO:
    """Snapshot and actuation over the hardware drivers."""

    def __init__(self, cfg: Config, clock: Callable[[], float]) -> None:
        self.cfg = cfg
        self.clock = clock
        key = (read_signing_key(cfg.links.fc.signing.key_file)
               if cfg.links.fc.signing is not None else None)
        self.fc = FcDriver(cfg.links.fc, clock, signing_key=key)
        self.servo = ServoDriver(cfg.links.servo, cfg.vehicle.wheel, clock)
        self.rotors = RotorDriver(cfg.vehicle, cfg.links.rotors, self.fc, clock)
        self._wheel_mode = "off"
        self._tasks: dict[str, asyncio.Task[None]] = {}
        self._offboard = False
        self.errors: list[str] = []
        """Failures of background commands since the last :meth:`take_errors`."""

    async def start(self) -> None:
        """Start the drivers (they connect in the background; watch the snapshot's links)."""
        await self.fc.start()
        await self.servo.start()
        await self.rotors.start()

    async def stop(self) -> None:
        """Safe stop: wheel output off, rotors stopped, then the drivers closed."""
        try:
            self.servo.disable()
        except Exception as e:
            log.warning("servo disable at stop failed: %s", e)
        for t in self._tasks.values():
            t.cancel()
        await self.rotors.stop()
        await self.servo.stop()
        await self.fc.stop()

    def ready(self) -> bool:
        """Both links up (what READY=1 means)."""
        ok = (LinkState.OK, LinkState.DEGRADED)
        return self.fc.state in ok and self.servo.state in ok

    def snapshot(self, now: float) -> Snapshot:
        """The drivers' latest, with ages."""
        tel = self.fc.telemetry
        fh = self.fc.health()
        sh = self.servo.health()
        rh = self.rotors.health()
        pose = att = bat = None
        if tel.position_velocity is not None:
            pv = tel.position_velocity
            p, v = pv.value.position, pv.value.velocity
            pose = PoseSample(pv.stamp, (float(p[0]), float(p[1]), float(p[2])),
                              (float(v[0]), float(v[1]), float(v[2])))
        if tel.attitude is not None:
            a = tel.attitude
            q = a.value.quaternion
            rates = (0.0, 0.0, 0.0)
            if tel.rates is not None:
                r = tel.rates.value
                rates = (r.p, r.q, r.r)
            att = AttitudeSample(a.stamp, (float(q[0]), float(q[1]), float(q[2]), float(q[3])),
                                 rates)
        if tel.battery is not None:
            b = tel.battery.value
            bat = BatterySample(tel.battery.stamp, b.voltage, b.current, b.consumed_mah,
                                b.remaining)
        st = self.servo.telemetry
        wheel = None
        errs = int(st.errors.value) if st.errors is not None else 0
        if st.wheel_speed is not None:
            wheel = WheelSample(
                st.wheel_speed.stamp, st.wheel_speed.value,
                st.wheel_torque.value if st.wheel_torque is not None else math.nan,
                st.temperature.value if st.temperature is not None else math.nan,
                errs, fault_names(self.cfg.links.servo.protocol, errs))
        hb = tel.heartbeat
        refusal = self.fc.last_refusal
        landed = tel.landed.value.value if tel.landed is not None else "unknown"
        esc = tel.esc.value.rpm if tel.esc is not None else None
        return Snapshot(t=now, fc=_health(fh.state, fh.age), servo=_health(sh.state, sh.age),
                        rotors=_health(rh.state, rh.age),
                        armed=bool(hb.value.armed) if hb is not None else False,
                        fc_mode=hb.value.mode if hb is not None else "", landed=landed,
                        fc_preflight=tuple(self.fc.preflight),
                        fc_refusal=refusal.value if refusal is not None else "",
                        fc_refused_at=refusal.stamp if refusal is not None else -math.inf,
                        pose=pose, attitude=att, wheel=wheel, battery=bat, esc_rpm=esc)

    def _background(self, kind: str, make: Callable[[], Any]) -> None:
        t = self._tasks.get(kind)
        if t is not None and not t.done():
            return  # the previous one still runs (MAVSDK resends); core retries if needed

        async def run() -> None:
            try:
                await make()
            except Exception as e:
                self.errors.append(f"{kind}: {e}")
                log.warning("fc %s failed: %s", kind, e)

        self._tasks[kind] = asyncio.get_running_loop().create_task(run(), name=f"fc-{kind}")

    def take_errors(self) -> list[str]:
        """Background command failures since the last call."""
        out, self.errors = self.errors, []
        return out

    def _action(self, a: FlightAction) -> None:
        alt = a.altitude if a.altitude is not None else self.cfg.controllers.flight.takeoff_altitude
        if a.kind == "arm":
            self._background("arm", self.fc.arm)
        elif a.kind == "disarm":
            self._background("disarm", self.fc.disarm)
        elif a.kind == "takeoff":
            self._offboard = False
            self._background("takeoff", lambda: self.fc.takeoff(alt))
        elif a.kind == "land":
            self._offboard = False
            self._background("land", self.fc.land)

    def external_pose(self, sample: MocapSample, now: float) -> None:
        """Forward a mocap pose (arrived at ``now`` [s]) to the flight controller's EKF."""
        try:
            self.fc.send_vision(now, sample.position, sample.orientation)
        except ValueError as e:
            self.errors.append(f"vision: {e}")

    def apply(self, act: Actuation, heading: float, now: float) -> None:
        """Hand one tick's actuation to the drivers (non-blocking)."""
        for a in act.flight_actions:
            self._action(a)
        if act.disarm is not None:
            self._action(FlightAction("disarm"))
        sp = act.setpoint
        if sp is not None:
            try:
                if sp.kind == "position":
                    self.fc.set_position_target((sp.x, sp.y, sp.z), heading)
                else:
                    self.fc.set_velocity_target((sp.x, sp.y, sp.z), heading)
            except ValueError as e:
                self.errors.append(f"setpoint: {e}")
            if not self._offboard and self.fc.mode == "GUIDED":
                self._offboard = True
                self._background("offboard", self.fc.start_offboard)
        if act.rotors is not None:
            self.rotors.command(act.rotors)
        if act.wheel == "torque":
            self.servo.command_torque(act.wheel_torque)
        elif act.wheel == "hold":
            self.servo.command_speed(0.0)
        elif self._wheel_mode != "off":
            self.servo.disable()
        self._wheel_mode = act.wheel
