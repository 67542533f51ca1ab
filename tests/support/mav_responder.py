"""A tiny ArduCopter-like MAVLink responder for the FC driver's tests (pymavlink, UDP loopback).

Not the project's fake flight controller (drivers/fake/fc.py): just enough of ArduCopter for
MAVSDK to connect, arm, take off, follow GUIDED setpoints and land, with point-mass kinematics,
plus hooks the tests need: commands it never acks, going silent, and a record of the
MAV_CMD_DO_SET_ACTUATOR values it received.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

GUIDED, LAND, BRAKE, STABILIZE = 4, 9, 17, 0


@dataclass
class ResponderState:
    """Vehicle state of the responder (NED, metres)."""

    armed: bool = False
    mode: int = STABILIZE
    pos: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    vel: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    target: list[float] | None = None
    vel_target: list[float] | None = None
    landed_state: int = 1
    actuator: list[tuple[float, ...]] = field(default_factory=list)
    commands: list[int] = field(default_factory=list)
    setpoints: int = 0


class MavResponder:
    """ArduCopter-ish autopilot on 127.0.0.1:<port> (it binds; clients use udpout://)."""

    def __init__(self, *, heartbeat_period: float = 0.2, never_ack: set[int] | None = None,
                 actuator_result: int = 0, port: int = 0) -> None:
        self.conn: Any = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{port}", source_system=1, source_component=1,
            dialect="ardupilotmega")
        self.port: int = self.conn.port.getsockname()[1]
        self.url = f"udpout://127.0.0.1:{self.port}"
        self.state = ResponderState()
        self.heartbeat_period = heartbeat_period
        self.no_heartbeat = threading.Event()
        """Set: keep streaming telemetry but send no HEARTBEAT (a fault hook)."""
        self.never_ack = set(never_ack or ())
        self.actuator_result = actuator_result
        self.silent = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="mav-responder", daemon=True)

    def start(self) -> MavResponder:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.conn.close()

    def __enter__(self) -> MavResponder:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ---- protocol -------------------------------------------------------------------------

    def _send(self, msg: Any) -> None:
        if not self.silent.is_set() and self.conn.clients:
            self.conn.mav.send(msg)

    def _ack(self, cmd: int, result: int, m: Any) -> None:
        self._send(mav.MAVLink_command_ack_message(cmd, result, 0, 0, m.get_srcSystem(),
                                                   m.get_srcComponent()))

    def _handle(self, m: Any) -> None:
        s = self.state
        t = m.get_type()
        if t == "COMMAND_LONG":
            cmd = int(m.command)
            s.commands.append(cmd)
            if cmd in self.never_ack:
                return
            result = mav.MAV_RESULT_ACCEPTED
            if cmd in (mav.MAV_CMD_REQUEST_MESSAGE, 520):
                self._ack(cmd, result, m)
                want = int(m.param1) if cmd == mav.MAV_CMD_REQUEST_MESSAGE else 148
                if want == 148:
                    self._send(mav.MAVLink_autopilot_version_message(
                        0xFFFF, 0x04050000, 0, 0, 0, bytes(8), bytes(8), bytes(8), 0, 0, 1))
                elif want == 242:
                    self._send(mav.MAVLink_home_position_message(
                        0, 0, 0, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0))
                return
            if cmd == mav.MAV_CMD_DO_SET_MODE:
                s.mode = int(m.param2)
            elif cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
                s.armed = m.param1 > 0.5
            elif cmd == mav.MAV_CMD_NAV_TAKEOFF:
                if s.armed and s.mode == GUIDED:
                    s.target = [s.pos[0], s.pos[1], -float(m.param7)]
                    s.vel_target = None
                else:
                    result = mav.MAV_RESULT_FAILED
            elif cmd == mav.MAV_CMD_NAV_LAND:
                s.mode = LAND
            elif cmd == mav.MAV_CMD_DO_SET_ACTUATOR:
                vals = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6)
                s.actuator.append(tuple(float(v) for v in vals))
                result = self.actuator_result
            self._ack(cmd, result, m)
        elif t == "SET_POSITION_TARGET_LOCAL_NED":
            s.setpoints += 1
            if s.mode == GUIDED and s.armed:
                if not m.type_mask & 0b111:
                    s.target, s.vel_target = [m.x, m.y, m.z], None
                elif not m.type_mask & 0b111000:
                    s.target, s.vel_target = None, [m.vx, m.vy, m.vz]

    def _physics(self, dt: float) -> None:
        s = self.state
        vmax = 2.0
        if s.mode == LAND and s.armed:
            s.target, s.vel_target = None, [0.0, 0.0, 0.7]
        if not s.armed:
            s.vel = [0.0, 0.0, 0.0]
        elif s.target is not None:
            err = [a - b for a, b in zip(s.target, s.pos, strict=True)]
            s.vel = [max(-vmax, min(vmax, 2.0 * e)) for e in err]
        elif s.vel_target is not None:
            s.vel = list(s.vel_target)
        else:
            s.vel = [0.0, 0.0, 0.0]
        s.pos = [p + v * dt for p, v in zip(s.pos, s.vel, strict=True)]
        if s.pos[2] >= 0.0:
            s.pos[2] = 0.0
            if s.mode == LAND and s.armed:
                s.armed = False  # ArduCopter disarms after touchdown
            s.vel[2] = min(s.vel[2], 0.0)
        airborne = s.pos[2] < -0.05
        if s.mode == LAND and airborne:
            s.landed_state = 4
        elif airborne:
            s.landed_state = 2
        elif s.armed and s.target is not None and s.target[2] < -0.05:
            s.landed_state = 3
        else:
            s.landed_state = 1

    def _stream(self, now: float) -> None:
        s = self.state
        ms = int(now * 1000) & 0xFFFFFFFF
        self._send(mav.MAVLink_attitude_message(ms, 0.01, -0.02, 0.5, 0.0, 0.0, 0.0))
        self._send(mav.MAVLink_local_position_ned_message(ms, *s.pos, *s.vel))
        self._send(mav.MAVLink_global_position_int_message(
            ms, 473977420, 85455940, int(-s.pos[2] * 1000), int(-s.pos[2] * 1000),
            int(s.vel[0] * 100), int(s.vel[1] * 100), int(s.vel[2] * 100), 2865))
        self._send(mav.MAVLink_extended_sys_state_message(0, s.landed_state))
        self._send(mav.MAVLink_sys_status_message(0, 0, 0, 500, 15800, 1230, 80, 0, 0, 0, 0, 0,
                                                  0))
        cells = [4000, 4000, 4000, 3800] + [65535] * 6
        self._send(mav.MAVLink_battery_status_message(0, 0, 0, 25, cells, 1230, 321, -1, 80))
        self._send(mav.MAVLink_esc_telemetry_1_to_4_message(
            [30, 31, 32, 33], [1580, 1581, 1582, 1583], [120, 130, 140, 150], [1, 2, 3, 4],
            [10000, 11000, 12000, 13000], [5, 6, 7, 8]))

    def _run(self) -> None:
        last_hb = last_stream = last_phys = time.monotonic()
        while not self._stop.is_set():
            m = self.conn.recv_match(blocking=True, timeout=0.01)
            with self._lock:
                if m is not None and m.get_type() != "BAD_DATA" and not self.silent.is_set():
                    self._handle(m)
                now = time.monotonic()
                self._physics(now - last_phys)
                last_phys = now
                if now - last_hb >= self.heartbeat_period and not self.no_heartbeat.is_set():
                    last_hb = now
                    base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
                        mav.MAV_MODE_FLAG_SAFETY_ARMED if self.state.armed else 0)
                    self._send(mav.MAVLink_heartbeat_message(
                        mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, base,
                        self.state.mode, mav.MAV_STATE_STANDBY, 3))
                if now - last_stream >= 0.05:
                    last_stream = now
                    self._stream(now)


def distance(a: list[float], b: list[float]) -> float:
    """Euclidean distance [m]."""
    return math.dist(a, b)
