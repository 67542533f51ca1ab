"""Fake RMD-X V3 servomotor: the motor's behaviour, without any transport.

:class:`FakeRmdx` answers request frames with reply frames exactly as the protocol says
(``rqd.drivers.rmdx``) and runs the motor's own loops in :meth:`FakeRmdx.tick`:

- current loop: iq follows its reference as a closed first-order loop (time constant
  ``current_time_constant``), limited by the configured current limit and by the voltage
  headroom ``(V_bat - k_t w) / R``;
- speed loop (0xA2 and 0x81): PI on the shaft speed producing the iq reference, with
  anti-windup;
- temperature: ``C dT/dt = iq^2 R - (T - T_amb) / R_th``;
- error bits: stall (high current, no motion for ``stall_time``; latched), over-temperature
  (latched, clears with hysteresis), low and over voltage (live); any of them cuts the output;
- comm-loss protection (0xB3): with a non-zero timeout, when no frame arrived for that long
  the output is cut and the motor brakes (a damping current opposing the speed); the next
  command resumes.

Torque reaches the plant through :class:`rqd.drivers.fake.ports.PlantPort`
(``set_servo_torque``, ``servo_speed``, ``servo_angle``, ``battery_voltage``). Motor constants
(k_t, R, current and speed limits) come from the vehicle config; :class:`FakeServoParams`
holds the fake's own behaviour parameters. Fault hooks: :meth:`FakeRmdx.inject_errors`,
:meth:`FakeRmdx.reboot`. :class:`FakeOdrive` is an ODrive CANSimple axis with the same
structure (cyclic heartbeat and encoder estimates, velocity and torque control).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Protocol

from rqd.config.vehicle import Wheel
from rqd.drivers import odrive, rmdx

Frame = tuple[int, bytes]


class ServoPlant(Protocol):
    """The part of PlantPort a fake servo uses."""

    def set_servo_torque(self, tau: float) -> None: ...
    def servo_speed(self) -> float: ...
    def servo_angle(self) -> float: ...
    def battery_voltage(self) -> float: ...


class CanDevice(Protocol):
    """A fake CAN device: a transport hands it frames and ticks it."""

    def handle(self, can_id: int, data: bytes, now: float) -> list[Frame]:
        """Answer one received frame (possibly with nothing)."""
        ...

    def tick(self, now: float) -> list[Frame]:
        """Run the device's loops at time ``now`` [s]; return frames it sends unprompted."""
        ...


@dataclass
class FakeServoParams:
    """Behaviour of the fake motor (not vehicle calibration)."""

    ambient: float = 25.0
    """Ambient temperature [degC]."""
    thermal_resistance: float = 3.0
    """Winding to ambient [K/W]."""
    thermal_capacity: float = 40.0
    """Winding heat capacity [J/K]."""
    over_temperature: float = 90.0
    """Over-temperature trip [degC]."""
    temperature_hysteresis: float = 10.0
    """The over-temperature error clears (on 0x80) only this far below the trip [K]."""
    low_voltage: float = 10.0
    """Low-voltage trip [V]."""
    over_voltage: float = 30.0
    """Over-voltage trip [V]."""
    current_time_constant: float = 0.0005
    """Closed current loop time constant [s]."""
    speed_kp: float = 2.0
    """Speed loop proportional gain [A/(rad/s)]."""
    speed_ki: float = 20.0
    """Speed loop integral gain [A/rad]."""
    brake_gain: float = 2.0
    """Comm-loss brake: current per shaft speed [A/(rad/s)]."""
    stall_fraction: float = 0.95
    """|iq ref| above this fraction of the limit counts toward a stall [-]."""
    stall_speed: float = 0.3
    """Shaft speed below which the motor counts as not moving [rad/s]."""
    stall_time: float = 1.0
    """Stall condition held this long trips the stall error [s]."""


class Mode(enum.Enum):
    """What the fake motor's output is doing."""

    OFF = "off"
    TORQUE = "torque"
    SPEED = "speed"
    STOP = "stop"
    BRAKE = "brake"


_CUTTING = (rmdx.ErrorBits.STALL | rmdx.ErrorBits.OVER_TEMPERATURE | rmdx.ErrorBits.LOW_VOLTAGE
            | rmdx.ErrorBits.OVER_VOLTAGE)
_CUTTING_INT = int(_CUTTING)
_LOW_VOLTAGE = int(rmdx.ErrorBits.LOW_VOLTAGE)
_OVER_VOLTAGE = int(rmdx.ErrorBits.OVER_VOLTAGE)


def _wrap_int16_deg(deg: float) -> float:
    """Shaft angle folded into the int16 range of status 2 [deg]."""
    return ((round(deg) + 32768) % 65536) - 32768


def _clip(x: float, lim: float) -> float:
    return max(-lim, min(lim, x))


class FakeRmdx:
    """One RMD-X V3 motor on the bus (id ``motor_id``) driving ``plant``."""

    def __init__(self, motor_id: int, wheel: Wheel, plant: ServoPlant,
                 params: FakeServoParams | None = None) -> None:
        rmdx.request_id(motor_id)  # validates the id
        self.motor_id = motor_id
        self.wheel = wheel
        self.plant = plant
        self.p = params or FakeServoParams()
        self.temperature = self.p.ambient
        self.ignored = 0
        """Frames addressed to this motor that it could not parse."""
        self.received = 0
        """Valid requests handled."""
        self._injected = rmdx.ErrorBits.NONE
        self._reset()

    def _reset(self) -> None:
        self.mode = Mode.OFF
        self.iq = 0.0
        self.iq_ref = 0.0
        self.speed_ref = 0.0
        """rad/s at the shaft."""
        self.comm_loss_ms = 0
        self.comm_lost = False
        self._integ = 0.0
        self._latched = rmdx.ErrorBits.NONE
        self._stall_for = 0.0
        self._last_frame: float | None = None
        self._last_tick: float | None = None
        self._lag_dt = -1.0  # the dt and time constant of _lag_a (dt is nearly constant)
        self._lag_tau = 0.0
        self._lag_a = 0.0

    # ---- fault hooks ----------------------------------------------------------------------
    def inject_errors(self, bits: rmdx.ErrorBits) -> None:
        """Force error bits on (NONE clears the forced ones); cutting bits cut the output."""
        self._injected = rmdx.ErrorBits(bits)

    def reboot(self) -> None:
        """Power-cycle: output off, loops and comm-loss setting (volatile) reset."""
        self._reset()

    # ---- state ----------------------------------------------------------------------------
    @property
    def errors(self) -> rmdx.ErrorBits:
        """Error bits now (latched, live and injected)."""
        live = rmdx.ErrorBits.NONE
        v = self.plant.battery_voltage()
        if v < self.p.low_voltage:
            live |= rmdx.ErrorBits.LOW_VOLTAGE
        if v > self.p.over_voltage:
            live |= rmdx.ErrorBits.OVER_VOLTAGE
        return self._latched | live | self._injected

    @property
    def torque(self) -> float:
        """Shaft torque the motor applies [N m]."""
        return self.wheel.torque_constant * self.iq

    # ---- protocol -------------------------------------------------------------------------
    def handle(self, can_id: int, data: bytes, now: float) -> list[Frame]:
        """Answer a frame; frames for other ids are not ours (no reply)."""
        if can_id != rmdx.request_id(self.motor_id):
            return []
        try:
            req = rmdx.decode_request(self.motor_id, can_id, data)
        except rmdx.RmdxError:
            self.ignored += 1
            return []
        self.received += 1
        self._last_frame = now
        self.comm_lost = False
        cutting = bool(self.errors & _CUTTING)
        match req:
            case rmdx.TorqueCommand(iq=iq):
                if not cutting:
                    self.mode = Mode.TORQUE
                    self.iq_ref = _clip(iq, self.wheel.current_limit)
                return [self._status2(rmdx.CMD_TORQUE)]
            case rmdx.SpeedCommand(dps=dps):
                if not cutting:
                    if self.mode is not Mode.SPEED:
                        self._integ = self.iq
                    self.mode = Mode.SPEED
                    self.speed_ref = _clip(math.radians(dps), self.wheel.servo_speed_max)
                return [self._status2(rmdx.CMD_SPEED)]
            case rmdx.ReadStatus2():
                return [self._status2(rmdx.CMD_STATUS2)]
            case rmdx.ReadStatus1():
                return [rmdx.encode_reply(self.motor_id, rmdx.Status1(
                    round(self.temperature), self.mode is not Mode.OFF,
                    max(0.0, min(6553.5, self.plant.battery_voltage())), self.errors))]
            case rmdx.MotorOff():
                self.mode, self.iq_ref, self._integ = Mode.OFF, 0.0, 0.0
                self._clear_latched()
                return [rmdx.encode_reply(self.motor_id, rmdx.Ack(rmdx.CMD_MOTOR_OFF))]
            case rmdx.MotorStop():
                if not cutting:
                    self.mode, self.speed_ref = Mode.STOP, 0.0
                return [rmdx.encode_reply(self.motor_id, rmdx.Ack(rmdx.CMD_MOTOR_STOP))]
            case rmdx.CommLoss(timeout_ms=ms):
                self.comm_loss_ms = ms
                return [rmdx.encode_reply(self.motor_id, rmdx.Ack(rmdx.CMD_COMM_LOSS, ms))]
        return []  # pragma: no cover - every request kind is matched above

    def _clear_latched(self) -> None:
        keep = rmdx.ErrorBits.NONE
        if self._latched & rmdx.ErrorBits.OVER_TEMPERATURE and \
                self.temperature > self.p.over_temperature - self.p.temperature_hysteresis:
            keep |= rmdx.ErrorBits.OVER_TEMPERATURE
        self._latched = keep
        self._stall_for = 0.0

    def _status2(self, cmd: int) -> Frame:
        speed = math.degrees(self.plant.servo_speed())
        return rmdx.encode_reply(self.motor_id, rmdx.Status2(
            cmd, round(self.temperature), _clip(self.iq, 327.67), _clip(speed, 32767.0),
            _wrap_int16_deg(math.degrees(self.plant.servo_angle()))))

    # ---- loops ----------------------------------------------------------------------------
    def tick(self, now: float) -> list[Frame]:
        """Advance the motor's loops to ``now`` [s] and apply its torque to the plant."""
        # runs at the plant rate: attributes read once into locals
        last = self._last_tick
        dt = 0.0 if last is None else max(0.0, now - last)
        self._last_tick = now
        plant, p, wheel = self.plant, self.p, self.wheel
        w = plant.servo_speed()
        limit = wheel.current_limit
        mode = self.mode
        if (self.comm_loss_ms > 0 and self._last_frame is not None
                and mode is not Mode.OFF and mode is not Mode.BRAKE
                and now - self._last_frame > self.comm_loss_ms / 1000.0):
            mode = self.mode = Mode.BRAKE
            self.comm_lost, self._integ = True, 0.0
        ref = 0.0
        if mode is Mode.TORQUE:
            ref = self.iq_ref
        elif mode is Mode.SPEED or mode is Mode.STOP:
            target = self.speed_ref if mode is Mode.SPEED else 0.0
            err = target - w
            unsat = p.speed_kp * err + self._integ
            ref = _clip(unsat, limit)
            if ref == unsat or (unsat > limit) != (err > 0):  # anti-windup: clamp
                self._integ = _clip(self._integ + p.speed_ki * err * dt, limit)
        elif mode is Mode.BRAKE:
            ref = -p.brake_gain * w
        # _clip(ref, limit) inline (same comparisons as max(-lim, min(lim, x)))
        ref = ref if ref < limit else limit
        ref = ref if ref > -limit else -limit
        # stall: pushing hard without moving
        if (mode is Mode.TORQUE or mode is Mode.SPEED) and abs(ref) >= p.stall_fraction * limit \
                and abs(w) < p.stall_speed:
            self._stall_for += dt
            if self._stall_for >= p.stall_time:
                self._latched |= rmdx.ErrorBits.STALL
        else:
            self._stall_for = 0.0
        if self.temperature >= p.over_temperature:
            self._latched |= rmdx.ErrorBits.OVER_TEMPERATURE
        # the cutting error bits (as :attr:`errors` has them), in plain ints: this runs at the
        # plant rate and IntFlag arithmetic is slow
        v = plant.battery_voltage()
        bits = int(self._latched) | int(self._injected)
        if v < p.low_voltage:
            bits |= _LOW_VOLTAGE
        if v > p.over_voltage:
            bits |= _OVER_VOLTAGE
        if bits & _CUTTING_INT:
            ref, self._integ = 0.0, 0.0
            if mode is not Mode.OFF:
                mode = self.mode = Mode.OFF
        # voltage headroom: R iq + k_t w must stay within the supply
        r, kt = wheel.winding_resistance, wheel.torque_constant
        if r > 0:
            hi, lo = (v - kt * w) / r, (-v - kt * w) / r
            ref = max(min(ref, hi), lo)
            ref = ref if ref < limit else limit
            ref = ref if ref > -limit else -limit
        iq = self.iq
        if dt > 0:
            tau = p.current_time_constant
            if dt != self._lag_dt or tau != self._lag_tau:
                self._lag_dt, self._lag_tau = dt, tau
                self._lag_a = 1.0 - math.exp(-dt / tau)
            iq += (ref - iq) * self._lag_a
            heat = iq * iq * r
            temp = self.temperature
            cool = (temp - p.ambient) / p.thermal_resistance
            self.temperature = temp + (heat - cool) / p.thermal_capacity * dt
        if mode is Mode.OFF and ref == 0.0 and abs(iq) < 1e-3:
            iq = 0.0
        self.iq = iq
        plant.set_servo_torque(kt * iq)
        return []


class FakeOdrive:
    """ODrive CANSimple axis (node ``node_id``) with the same structure as :class:`FakeRmdx`.

    Sends Heartbeat and Get_Encoder_Estimates cyclically every ``cyclic_period`` [s], and
    Get_Iq and Get_Bus_Voltage_Current with them; accepts Set_Axis_State (closed loop/idle),
    Set_Controller_Mode, Set_Input_Vel [rev/s], Set_Input_Torque [N m], Clear_Errors.
    Velocities and torques are those of the servo output shaft. Uses the same loops as the
    RMD-X fake through an internal :class:`FakeRmdx` core (current, speed, temperature).
    """

    def __init__(self, node_id: int, wheel: Wheel, plant: ServoPlant,
                 params: FakeServoParams | None = None, cyclic_period: float = 0.01) -> None:
        odrive.arbitration_id(node_id, 0)
        self.node_id = node_id
        self.wheel = wheel
        self.plant = plant
        self.core = FakeRmdx(1, wheel, plant, params)
        self.cyclic_period = cyclic_period
        self.axis_state = odrive.AxisState.IDLE
        self.control_mode = odrive.ControlMode.VELOCITY
        self.ignored = 0
        self._next_cyclic: float | None = None

    def handle(self, can_id: int, data: bytes, now: float) -> list[Frame]:
        """Act on a host command (ODrive commands have no reply)."""
        try:
            node, _ = odrive.split_id(can_id)
            if node != self.node_id:
                return []
            cmd, vals = odrive.decode_command(self.node_id, can_id, data)
        except odrive.OdriveError:
            self.ignored += 1
            return []
        core = self.core
        if cmd == odrive.CMD_SET_AXIS_STATE:
            self.axis_state = odrive.AxisState(int(vals[0])) if int(vals[0]) in (1, 8) \
                else odrive.AxisState.IDLE
            if self.axis_state is odrive.AxisState.IDLE:
                core.mode, core.iq_ref = Mode.OFF, 0.0
        elif cmd == odrive.CMD_SET_CONTROLLER_MODE:
            self.control_mode = odrive.ControlMode(int(vals[0])) if int(vals[0]) in (1, 2) \
                else self.control_mode
        elif cmd == odrive.CMD_CLEAR_ERRORS:
            core._clear_latched()
        elif self.axis_state is odrive.AxisState.CLOSED_LOOP_CONTROL:
            if cmd == odrive.CMD_SET_INPUT_VEL and self.control_mode is odrive.ControlMode.VELOCITY:
                core.mode = Mode.SPEED
                core.speed_ref = _clip(vals[0] * 2 * math.pi, self.wheel.servo_speed_max)
            elif cmd == odrive.CMD_SET_INPUT_TORQUE and \
                    self.control_mode is odrive.ControlMode.TORQUE:
                core.mode = Mode.TORQUE
                core.iq_ref = _clip(vals[0] / self.wheel.torque_constant,
                                    self.wheel.current_limit)
        return []

    def tick(self, now: float) -> list[Frame]:
        """Run the loops; emit the cyclic messages when due."""
        self.core.tick(now)
        if self._next_cyclic is not None and now < self._next_cyclic:
            return []
        self._next_cyclic = now + self.cyclic_period
        err = int(self.core.errors)
        n = self.node_id
        return [
            odrive.encode_heartbeat(n, odrive.Heartbeat(
                err, int(self.axis_state), bool(err), False, False, True)),
            odrive.encode_encoder_estimates(n, odrive.EncoderEstimates(
                self.plant.servo_angle() / (2 * math.pi),
                self.plant.servo_speed() / (2 * math.pi))),
            odrive.encode_iq(n, odrive.Iq(self.core.iq_ref, self.core.iq)),
            odrive.encode_bus_voltage_current(n, odrive.BusVoltageCurrent(
                self.plant.battery_voltage(), 0.0)),
        ]
