"""ODrive CANSimple (firmware 0.5.x): a pure codec.

``can_id = node_id << 5 | cmd_id`` (standard 11-bit ids, node 0..63, cmd 0..31), DLC 8,
little-endian; floats are IEEE-754 float32. Messages used by rqd (layout as in the official
DBC, ``../shared/protocols/odrive-cansimple.dbc``, which the tests check against):

- 0x001 Heartbeat (ODrive -> host, cyclic): uint32 axis error, uint8 axis state, then the
  motor-, encoder-, controller-error flags (bit 0 of bytes 5, 6, 7) and trajectory-done
  (bit 7 of byte 7).
- 0x007 Set_Axis_State: uint32 requested state (1 idle, 8 closed loop).
- 0x009 Get_Encoder_Estimates (ODrive -> host, cyclic): float32 position [rev], float32
  velocity [rev/s].
- 0x00B Set_Controller_Mode: uint32 control mode, uint32 input mode.
- 0x00D Set_Input_Vel: float32 velocity [rev/s], float32 torque feed-forward [N m].
- 0x00E Set_Input_Torque: float32 torque [N m].
- 0x014 Get_Iq: float32 setpoint [A], float32 measured [A].
- 0x017 Get_Bus_Voltage_Current: float32 voltage [V], float32 current [A].
- 0x018 Clear_Errors: no data.

Malformed input raises :class:`OdriveError` naming what was wrong; nothing else escapes.
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass

__all__ = [
    "CMD_CLEAR_ERRORS", "CMD_GET_BUS_VOLTAGE_CURRENT", "CMD_GET_ENCODER_ESTIMATES",
    "CMD_GET_IQ", "CMD_HEARTBEAT", "CMD_SET_AXIS_STATE", "CMD_SET_CONTROLLER_MODE",
    "CMD_SET_INPUT_TORQUE", "CMD_SET_INPUT_VEL", "NODE_ID_MAX", "AxisState", "BusVoltageCurrent",
    "ControlMode", "EncoderEstimates", "Frame", "Heartbeat", "InputMode", "Iq", "OdriveError",
    "arbitration_id", "clear_errors", "decode", "encode_bus_voltage_current",
    "encode_encoder_estimates", "encode_heartbeat", "encode_iq", "set_axis_state",
    "set_controller_mode", "set_input_torque", "set_input_vel", "split_id",
]

Frame = tuple[int, bytes]
"""A CAN frame as (11-bit arbitration id, data)."""

NODE_ID_MAX = 0x3F
CMD_MAX = 0x1F
DLC = 8

CMD_HEARTBEAT = 0x001
CMD_SET_AXIS_STATE = 0x007
CMD_GET_ENCODER_ESTIMATES = 0x009
CMD_SET_CONTROLLER_MODE = 0x00B
CMD_SET_INPUT_VEL = 0x00D
CMD_SET_INPUT_TORQUE = 0x00E
CMD_GET_IQ = 0x014
CMD_GET_BUS_VOLTAGE_CURRENT = 0x017
CMD_CLEAR_ERRORS = 0x018


class AxisState(enum.IntEnum):
    """Axis states (subset)."""

    UNDEFINED = 0
    IDLE = 1
    CLOSED_LOOP_CONTROL = 8


class ControlMode(enum.IntEnum):
    """Controller control modes."""

    VOLTAGE = 0
    TORQUE = 1
    VELOCITY = 2
    POSITION = 3


class InputMode(enum.IntEnum):
    """Controller input modes (subset)."""

    INACTIVE = 0
    PASSTHROUGH = 1
    VEL_RAMP = 2


class OdriveError(ValueError):
    """A frame or value that is not valid CANSimple; the message says what was wrong."""


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """Cyclic heartbeat."""

    axis_error: int
    axis_state: int
    motor_error: bool
    encoder_error: bool
    controller_error: bool
    trajectory_done: bool


@dataclass(frozen=True, slots=True)
class EncoderEstimates:
    """Position [rev] and velocity [rev/s] of the motor."""

    pos: float
    vel: float


@dataclass(frozen=True, slots=True)
class Iq:
    """Phase current setpoint and measurement [A]."""

    setpoint: float
    measured: float


@dataclass(frozen=True, slots=True)
class BusVoltageCurrent:
    """DC bus voltage [V] and current [A]."""

    voltage: float
    current: float


Message = Heartbeat | EncoderEstimates | Iq | BusVoltageCurrent


def arbitration_id(node_id: int, cmd: int) -> int:
    """``node_id << 5 | cmd``."""
    if not 0 <= node_id <= NODE_ID_MAX:
        raise OdriveError(f"node id {node_id} outside 0..{NODE_ID_MAX}")
    if not 0 <= cmd <= CMD_MAX:
        raise OdriveError(f"command 0x{cmd:03X} outside 0..0x{CMD_MAX:02X}")
    return node_id << 5 | cmd


def split_id(can_id: int) -> tuple[int, int]:
    """(node_id, cmd) of an 11-bit id."""
    if not 0 <= can_id <= 0x7FF:
        raise OdriveError(f"CAN id 0x{can_id:X} is not an 11-bit id")
    return can_id >> 5, can_id & CMD_MAX


def _f32(value: float, what: str) -> float:
    if not math.isfinite(value):
        raise OdriveError(f"{what} is not finite: {value}")
    if abs(value) > 3.4e38:
        raise OdriveError(f"{what} {value} does not fit a float32")
    return value


def set_input_vel(node_id: int, vel: float, torque_ff: float = 0.0) -> Frame:
    """Set_Input_Vel: velocity [rev/s] with torque feed-forward [N m]."""
    return (arbitration_id(node_id, CMD_SET_INPUT_VEL),
            struct.pack("<ff", _f32(vel, "velocity [rev/s]"), _f32(torque_ff, "torque ff [N m]")))


def set_input_torque(node_id: int, torque: float) -> Frame:
    """Set_Input_Torque: motor torque [N m] (DLC 8, bytes 4..7 zero)."""
    return (arbitration_id(node_id, CMD_SET_INPUT_TORQUE),
            struct.pack("<f4x", _f32(torque, "torque [N m]")))


def set_axis_state(node_id: int, state: int) -> Frame:
    """Set_Axis_State: requested axis state."""
    if not 0 <= state <= 0xFFFFFFFF:
        raise OdriveError(f"axis state {state} is not a uint32")
    return arbitration_id(node_id, CMD_SET_AXIS_STATE), struct.pack("<I4x", state)


def set_controller_mode(node_id: int, control: int, input_mode: int) -> Frame:
    """Set_Controller_Mode: control mode and input mode."""
    for v, what in ((control, "control mode"), (input_mode, "input mode")):
        if not 0 <= v <= 0xFFFFFFFF:
            raise OdriveError(f"{what} {v} is not a uint32")
    return arbitration_id(node_id, CMD_SET_CONTROLLER_MODE), struct.pack("<II", control, input_mode)


def clear_errors(node_id: int) -> Frame:
    """Clear_Errors (no data)."""
    return arbitration_id(node_id, CMD_CLEAR_ERRORS), b""


def encode_heartbeat(node_id: int, hb: Heartbeat) -> Frame:
    """Heartbeat frame (what an ODrive sends)."""
    if not 0 <= hb.axis_error <= 0xFFFFFFFF or not 0 <= hb.axis_state <= 0xFF:
        raise OdriveError(f"heartbeat fields out of range: {hb}")
    b7 = int(hb.controller_error) | (int(hb.trajectory_done) << 7)
    return (arbitration_id(node_id, CMD_HEARTBEAT),
            struct.pack("<IBBBB", hb.axis_error, hb.axis_state, int(hb.motor_error),
                        int(hb.encoder_error), b7))


def encode_encoder_estimates(node_id: int, est: EncoderEstimates) -> Frame:
    """Get_Encoder_Estimates reply frame."""
    return (arbitration_id(node_id, CMD_GET_ENCODER_ESTIMATES),
            struct.pack("<ff", _f32(est.pos, "position"), _f32(est.vel, "velocity")))


def encode_iq(node_id: int, iq: Iq) -> Frame:
    """Get_Iq reply frame."""
    return (arbitration_id(node_id, CMD_GET_IQ),
            struct.pack("<ff", _f32(iq.setpoint, "iq setpoint"), _f32(iq.measured, "iq")))


def encode_bus_voltage_current(node_id: int, bv: BusVoltageCurrent) -> Frame:
    """Get_Bus_Voltage_Current reply frame."""
    return (arbitration_id(node_id, CMD_GET_BUS_VOLTAGE_CURRENT),
            struct.pack("<ff", _f32(bv.voltage, "voltage"), _f32(bv.current, "current")))


def decode(node_id: int, can_id: int, data: bytes) -> Message:
    """Parse a frame an ODrive sends (heartbeat, estimates, iq, bus voltage)."""
    node, cmd = split_id(can_id)
    if node != node_id:
        raise OdriveError(f"frame 0x{can_id:03X} is from node {node}, expected {node_id}")
    d = bytes(data)
    if cmd not in (CMD_HEARTBEAT, CMD_GET_ENCODER_ESTIMATES, CMD_GET_IQ,
                   CMD_GET_BUS_VOLTAGE_CURRENT):
        raise OdriveError(f"frame 0x{can_id:03X}: command 0x{cmd:03X} is not one rqd decodes")
    if len(d) != DLC:
        raise OdriveError(f"frame 0x{can_id:03X}: DLC {len(d)}, expected {DLC}")
    if cmd == CMD_HEARTBEAT:
        err, state, m, e, b7 = struct.unpack("<IBBBB", d)
        return Heartbeat(err, state, bool(m & 1), bool(e & 1), bool(b7 & 1), bool(b7 & 0x80))
    a, b = struct.unpack("<ff", d)
    if not (math.isfinite(a) and math.isfinite(b)):
        raise OdriveError(f"frame 0x{can_id:03X}: non-finite float ({a}, {b})")
    if cmd == CMD_GET_ENCODER_ESTIMATES:
        return EncoderEstimates(a, b)
    if cmd == CMD_GET_IQ:
        return Iq(a, b)
    return BusVoltageCurrent(a, b)


def decode_command(node_id: int, can_id: int, data: bytes) -> tuple[int, tuple[float, ...]]:
    """Parse a host -> ODrive command: (cmd, values) for the fake ODrive.

    Set_Input_Vel -> (vel, torque_ff); Set_Input_Torque -> (torque,); Set_Axis_State ->
    (state,); Set_Controller_Mode -> (control, input); Clear_Errors -> ().
    """
    node, cmd = split_id(can_id)
    if node != node_id:
        raise OdriveError(f"frame 0x{can_id:03X} is for node {node}, expected {node_id}")
    d = bytes(data)
    if cmd == CMD_CLEAR_ERRORS:
        return cmd, ()
    if cmd not in (CMD_SET_INPUT_VEL, CMD_SET_INPUT_TORQUE, CMD_SET_AXIS_STATE,
                   CMD_SET_CONTROLLER_MODE):
        raise OdriveError(f"frame 0x{can_id:03X}: command 0x{cmd:03X} is not one rqd handles")
    if len(d) != DLC:
        raise OdriveError(f"frame 0x{can_id:03X}: DLC {len(d)}, expected {DLC}")
    if cmd == CMD_SET_INPUT_VEL:
        vals: tuple[float, ...] = struct.unpack("<ff", d)
    elif cmd == CMD_SET_INPUT_TORQUE:
        vals = struct.unpack_from("<f", d)
    elif cmd == CMD_SET_AXIS_STATE:
        vals = (float(struct.unpack_from("<I", d)[0]),)
    else:
        vals = tuple(float(x) for x in struct.unpack("<II", d))
    if not all(math.isfinite(v) for v in vals):
        raise OdriveError(f"frame 0x{can_id:03X}: non-finite value {vals}")
    return cmd, vals
