"""In-process adapters: the fakes' behaviours reached without sockets, for ``rqd sim --fast``.

They do what the real drivers' transports do, with the same protocol code: MAVLink messages
built with pymavlink and handed to the fake flight controller's ``handle`` (its telemetry
read back from ``tick``), and CAN frames built by the servo driver's protocol backend and
handed to the fake servo's ``handle``. Only the transport differs from ``rqd run`` against
``rqd fakes``: no sockets, no MAVSDK thread, virtual time.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav

from rqd.config import Config
from rqd.controllers import wheel as gear
from rqd.controllers.estimator import MocapSample
from rqd.core.machine import FlightAction, FlightSetpoint
from rqd.drivers.fake.fc import FakeFC
from rqd.drivers.fake.mocap import vision_message
from rqd.drivers.fc import (
    ARMABLE_MODES,
    STREAM_GAP,
    STREAMS,
    euler_frd_ned_to_flu_enu,
    ned_to_enu,
    quaternion_from_euler,
    yaw_enu_to_ned,
)
from rqd.drivers.rotors import rotor_command
from rqd.drivers.servo import fault_names, make_backend
from rqd.pipeline.ports import (
    Actuation,
    AttitudeSample,
    BatterySample,
    LinkHealth,
    PoseSample,
    Snapshot,
    WheelSample,
)

MAV_FRAME_LOCAL_NED = 1
MASK_POSITION = 0x9F8
MASK_VELOCITY = 0x9C7
LANDED = {0: "unknown", 1: "on_ground", 2: "in_air", 3: "taking_off", 4: "landing"}
COPTER_MODES = {0: "STABILIZE", 2: "ALT_HOLD", 4: "GUIDED", 5: "LOITER", 6: "RTL", 9: "LAND",
                16: "POSHOLD", 17: "BRAKE"}
GUIDED = 4
STABILIZE = 0


def _health(age: float, timeout: float) -> LinkHealth:
    if not math.isfinite(age):
        return LinkHealth("connecting", age)
    return LinkHealth("ok" if age <= timeout else "lost", age)


class InProcessFc:
    """rqd's side of the MAVLink link to a :class:`FakeFC`, in one process."""

    def __init__(self, cfg: Config, fc: FakeFC) -> None:
        self.cfg = cfg
        self.fc = fc
        self.link = cfg.links.fc
        self.src = (self.link.system_id, 191)
        self.last_rx = -math.inf
        self.armed = False
        self.mode = ""
        self.landed = "unknown"
        self.pose: PoseSample | None = None
        self.attitude: AttitudeSample | None = None
        self._att: tuple[float, float, float] | None = None
        self._rates = (0.0, 0.0, 0.0)
        self.battery: BatterySample | None = None
        self.esc: tuple[int, int, int, int] | None = None
        self.acks: dict[int, int] = {}
        self.statustext: list[str] = []
        self._next_hb = -math.inf
        self._next_streams = -math.inf
        self.refusal: tuple[str, float] = ("", -math.inf)
        """The FC's latest refusal to arm (as FcDriver.last_refusal) and when."""
        self._next_sp = -math.inf
        self.rotor_dshot: tuple[int, int, int, int] | None = None
        self.sent = 0
        self.custom_mode: int | None = None
        """HEARTBEAT custom_mode; with the raw NED/FRD telemetry below, what a pilot sees."""
        self.att_frd: tuple[float, float, float] | None = None
        self.pos_ned: tuple[float, float, float] | None = None
        self.vel_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)

    # -- to the FC -------------------------------------------------------------------------
    def _send(self, msg: Any, now: float) -> None:
        self.sent += 1
        self._absorb(self.fc.handle(msg, now, src=self.src), now)

    def _command(self, now: float, command: int, *params: float) -> None:
        p = [*params, *([0.0] * (7 - len(params)))]
        self._send(mav.MAVLink_command_long_message(1, 1, command, 0, *p), now)

    def heartbeat(self, now: float) -> None:
        """rqd's companion heartbeat, at 1 Hz; the FC driver's stream requests (and EKF
        origin with external navigation) at first and whenever the attitude stops."""
        if (self.attitude is None or now - self.attitude.t > STREAM_GAP) \
                and now >= self._next_streams:
            self._next_streams = now + STREAM_GAP
            for mid, rate in STREAMS.items():
                self._command(now, mav.MAV_CMD_SET_MESSAGE_INTERVAL, float(mid), 1e6 / rate)
            if self.fc.uses_extnav():
                lat, lon, alt = self.link.ekf_origin
                self._send(mav.MAVLink_set_gps_global_origin_message(
                    1, round(lat * 1e7), round(lon * 1e7), round(alt * 1000), 0), now)
        if now >= self._next_hb:
            self._next_hb = now + 1.0
            self._send(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_ONBOARD_CONTROLLER,
                                                     mav.MAV_AUTOPILOT_INVALID, 0, 0,
                                                     mav.MAV_STATE_ACTIVE, 3), now)

    def action(self, a: FlightAction, now: float) -> None:
        """Arm, disarm, take off or land, as the MAVSDK driver sends them."""
        if a.kind == "arm":
            if self.mode and self.mode not in ARMABLE_MODES:  # as FcDriver.arm
                mode = GUIDED if self.pose is not None and now - self.pose.t < \
                    self.link.timeout else STABILIZE
                self._command(now, mav.MAV_CMD_DO_SET_MODE, 1.0, float(mode))
            n_texts = len(self.statustext)
            self.acks.pop(mav.MAV_CMD_COMPONENT_ARM_DISARM, None)
            self._command(now, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
            result = self.acks.get(mav.MAV_CMD_COMPONENT_ARM_DISARM)
            if result not in (None, mav.MAV_RESULT_ACCEPTED):
                why = [t for t in self.statustext[n_texts:] if t.startswith(("PreArm", "Arm"))]
                name = mav.enums["MAV_RESULT"][result].name if result in \
                    mav.enums["MAV_RESULT"] else str(result)
                self.refusal = (name + (": " + "; ".join(why) if why else ""), now)
        elif a.kind == "disarm":
            self._command(now, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)
        elif a.kind == "takeoff":
            self._command(now, mav.MAV_CMD_DO_SET_MODE, 1.0, float(GUIDED))
            alt = a.altitude if a.altitude is not None else self.cfg.controllers.flight.takeoff_altitude
            self._command(now, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, float(alt))
        elif a.kind == "land":
            self._command(now, mav.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, 0, 0, 0)

    def setpoint(self, sp: FlightSetpoint, heading: float, now: float) -> None:
        """GUIDED SET_POSITION_TARGET_LOCAL_NED at the configured rate."""
        if now < self._next_sp:
            return
        self._next_sp = now + 1.0 / self.link.setpoint_rate
        yaw = yaw_enu_to_ned(heading)
        n, e, d = (sp.y, sp.x, -sp.z)
        if sp.kind == "position":
            msg = mav.MAVLink_set_position_target_local_ned_message(
                self.fc.time_boot_ms(now), 1, 1, MAV_FRAME_LOCAL_NED, MASK_POSITION,
                n, e, d, 0, 0, 0, 0, 0, 0, yaw, 0)
        else:
            msg = mav.MAVLink_set_position_target_local_ned_message(
                self.fc.time_boot_ms(now), 1, 1, MAV_FRAME_LOCAL_NED, MASK_VELOCITY,
                0, 0, 0, n, e, d, 0, 0, 0, yaw, 0)
        self._send(msg, now)

    def vision(self, sample: MocapSample, now: float) -> None:
        """VISION_POSITION_ESTIMATE, as the MAVSDK driver's mocap forwarding sends it."""
        self._send(vision_message(sample, max(0, int(now * 1e6))), now)

    def rotors(self, thrusts: tuple[float, float, float, float], now: float) -> None:
        """MAV_CMD_DO_SET_ACTUATOR through the rotor chain (every control tick), only while
        armed (as RotorDriver)."""
        if not self.armed:
            return
        rc = rotor_command(self.cfg.vehicle, np.asarray(thrusts))
        d = rc.dshot3d
        self.rotor_dshot = (int(d[0]), int(d[1]), int(d[2]), int(d[3]))
        a = [float(x) for x in rc.actuator]
        self._command(now, mav.MAV_CMD_DO_SET_ACTUATOR, a[0], a[1], a[2], a[3], math.nan,
                      math.nan, 0.0)

    # -- from the FC -----------------------------------------------------------------------
    def on_tick(self, msgs: list[Any], now: float) -> None:
        """Telemetry the FC streamed during its tick."""
        self._absorb(msgs, now)

    def _absorb(self, msgs: list[Any], now: float) -> None:
        for m in msgs:
            self.last_rx = now
            t = m.get_type()
            if t == "HEARTBEAT":
                self.armed = bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
                self.mode = COPTER_MODES.get(int(m.custom_mode), f"MODE_{m.custom_mode}")
                self.custom_mode = int(m.custom_mode)
            elif t == "ATTITUDE":
                self.att_frd = (float(m.roll), float(m.pitch), float(m.yaw))
                self._att = euler_frd_ned_to_flu_enu(m.roll, m.pitch, m.yaw)
                self._rates = (m.rollspeed, -m.pitchspeed, -m.yawspeed)
                q = quaternion_from_euler(*self._att)
                self.attitude = AttitudeSample(now, (float(q[0]), float(q[1]), float(q[2]),
                                                     float(q[3])), self._rates)
            elif t == "LOCAL_POSITION_NED":
                self.pos_ned = (float(m.x), float(m.y), float(m.z))
                self.vel_ned = (float(m.vx), float(m.vy), float(m.vz))
                p = ned_to_enu((m.x, m.y, m.z))
                v = ned_to_enu((m.vx, m.vy, m.vz))
                self.pose = PoseSample(now, (float(p[0]), float(p[1]), float(p[2])),
                                       (float(v[0]), float(v[1]), float(v[2])))
            elif t == "EXTENDED_SYS_STATE":
                self.landed = LANDED.get(int(m.landed_state), "unknown")
            elif t == "BATTERY_STATUS":
                cur = m.current_battery / 100.0 if m.current_battery >= 0 else math.nan
                volts = [v for v in m.voltages if v != 65535]
                vtot = sum(volts) / 1000.0 if volts else math.nan
                rem = m.battery_remaining / 100.0 if m.battery_remaining >= 0 else math.nan
                mah = float(m.current_consumed) if m.current_consumed >= 0 else math.nan
                self.battery = BatterySample(now, vtot, cur, mah, rem)
            elif t == "ESC_TELEMETRY_1_TO_4":
                self.esc = (int(m.rpm[0]), int(m.rpm[1]), int(m.rpm[2]), int(m.rpm[3]))
            elif t == "COMMAND_ACK":
                self.acks[int(m.command)] = int(m.result)
            elif t == "STATUSTEXT":
                text = m.text.decode() if isinstance(m.text, bytes) else str(m.text)
                self.statustext.append(text.rstrip("\x00"))

    def health(self, now: float) -> LinkHealth:
        """Link state from the age of the last message."""
        return _health(now - self.last_rx, self.link.timeout)


class InProcessServo:
    """rqd's side of the CAN link to a fake servo, in one process: the servo driver's own
    protocol backend encodes and decodes every frame."""

    def __init__(self, cfg: Config, device: Any) -> None:
        self.cfg = cfg
        self.link = cfg.links.servo
        self.wheel = cfg.vehicle.wheel
        self.device = device
        self.backend = make_backend(self.link, self.wheel)
        self.last_rx = -math.inf
        self.omega: float | None = None
        self.current = 0.0
        self.temperature = math.nan
        self.errors = 0
        self._mode = "off"
        self._n = 0
        self._next_poll = -math.inf
        self._started = False
        self.frames_sent = 0

    def _send(self, frames: list[Any], now: float) -> None:
        for can_id, data in frames:
            self.frames_sent += 1
            for rid, rdata in self.device.handle(can_id, bytes(data), now):
                self._rx(rid, bytes(rdata), now)

    def _rx(self, can_id: int, data: bytes, now: float) -> None:
        try:
            s = self.backend.decode(can_id, data)
        except ValueError:
            return
        if s is None:
            return
        self.last_rx = now
        d = self.link.direction
        if s.servo_speed is not None:
            self.omega = d * gear.wheel_speed(self.wheel, s.servo_speed)
        if s.current is not None:
            self.current = s.current
        if s.temperature is not None:
            self.temperature = s.temperature
        if s.errors is not None:
            self.errors = s.errors

    def start(self, now: float) -> None:
        """Comm-loss protection first, as the driver does at start."""
        self._send(self.backend.setup(self.link.comm_loss_timeout_ms), now)
        self._started = True

    def apply(self, mode: str, wheel_torque: float, now: float) -> None:
        """The wheel command of this tick."""
        if not self._started:
            self.start(now)
        d = self.link.direction
        if mode == "torque":
            lim = gear.servo_torque_limit(self.wheel)
            tau_s = max(-lim, min(lim, gear.servo_torque(self.wheel, d * wheel_torque)))
            self._send(self.backend.torque(tau_s), now)
        elif mode == "hold":
            self._send(self.backend.speed(0.0), now)
        elif self._mode != "off":
            self._send(self.backend.disable(), now)
        self._mode = mode

    def tick(self, now: float) -> None:
        """Device loops and the telemetry poll at the configured rate."""
        for rid, rdata in self.device.tick(now):
            self._rx(rid, bytes(rdata), now)
        if now >= self._next_poll:
            self._next_poll = now + 1.0 / self.link.telemetry_rate
            self._n += 1
            self._send(self.backend.poll(self._n), now)

    def sample(self, now: float) -> WheelSample | None:
        """The latest wheel reading."""
        if self.omega is None:
            return None
        tau = self.link.direction * gear.wheel_torque(
            self.wheel, gear.torque_for_current(self.wheel, self.current))
        return WheelSample(self.last_rx, self.omega, tau, self.temperature, self.errors,
                           fault_names(self.link.protocol, self.errors))

    def health(self, now: float) -> LinkHealth:
        """Link state from the age of the last reply."""
        return _health(now - self.last_rx, self.link.timeout)


class InProcessPilot:
    """The scripted RC pilot (:class:`rqd.sim.pilot.Pilot`) as a ground station with system id
    MAV_GCS_SYSID, its MAVLink messages handed to the fake FC in-process. The FC's replies and
    pending messages (which a UDP transport sends to every peer) go to rqd's adapter too."""

    def __init__(self, pilot: Any, fc: InProcessFc) -> None:
        self.pilot = pilot
        self.fc = fc
        self.src = (int(fc.fc.params.get("MAV_GCS_SYSID", 255)), 190)
        self._next = -math.inf
        self._next_hb = -math.inf

    def tick(self, now: float) -> None:
        """Send at the pilot's rate (and a GCS heartbeat at 1 Hz)."""
        from rqd.sim.pilot import PilotObs, mav_messages
        if now + 1e-9 < self._next:
            return
        self._next = now + 1.0 / self.pilot.spec.rate
        msgs: list[Any] = []
        if now >= self._next_hb:
            self._next_hb = now + 1.0
            msgs.append(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID,
                                                      0, 0, mav.MAV_STATE_ACTIVE, 3))
        f = self.fc
        if f.att_frd is not None:
            out = self.pilot.step(now, PilotObs(f.custom_mode, f.att_frd, f.pos_ned, f.vel_ned))
            msgs += mav_messages(mav, out)
        for m in msgs:
            f.on_tick(f.fc.handle(m, now, src=self.src), now)


def snapshot(now: float, fc: InProcessFc, servo: InProcessServo) -> Snapshot:
    """The Snapshot the tick sees, from both adapters."""
    return Snapshot(t=now, fc=fc.health(now), servo=servo.health(now),
                    rotors=fc.health(now), armed=fc.armed, fc_mode=fc.mode, landed=fc.landed,
                    pose=fc.pose, attitude=fc.attitude, wheel=servo.sample(now),
                    battery=fc.battery, esc_rpm=fc.esc, fc_refusal=fc.refusal[0],
                    fc_refused_at=fc.refusal[1])


def apply(act: Actuation, heading: float, now: float, fc: InProcessFc,
          servo: InProcessServo) -> None:
    """Send one tick's actuation."""
    for a in act.flight_actions:
        fc.action(a, now)
    if act.disarm is not None:
        fc.action(FlightAction("disarm"), now)
    if act.setpoint is not None:
        fc.setpoint(act.setpoint, heading, now)
    if act.rotors is not None:
        fc.rotors(act.rotors, now)
    servo.apply(act.wheel, act.wheel_torque, now)


class InProcessIO:
    """The vehicle I/O port (:class:`rqd.pipeline.ports.VehicleIO`) over the in-process
    adapters: what the shell step drives in virtual-time runs."""

    def __init__(self, fc: InProcessFc, servo: InProcessServo) -> None:
        self.fc = fc
        self.servo = servo
        self._ready = False

    def ready(self) -> bool:
        """Both links were up at the last snapshot."""
        return self._ready

    def snapshot(self, now: float) -> Snapshot:
        """rqd's companion heartbeat when due, then what both adapters know."""
        self.fc.heartbeat(now)
        snap = snapshot(now, self.fc, self.servo)
        self._ready = snap.fc.ok and snap.servo.ok
        return snap

    def apply(self, act: Actuation, heading: float, now: float) -> None:
        """Send one tick's actuation."""
        apply(act, heading, now, self.fc, self.servo)

    def external_pose(self, sample: MocapSample, now: float) -> None:
        """VISION_POSITION_ESTIMATE to the fake FC."""
        self.fc.vision(sample, now)

    def take_errors(self) -> list[str]:
        """The in-process transports raise nothing to report."""
        return []
