"""MyActuator RMD-X CAN protocol V3 ("Motor Motion Protocol V4.x"): a pure codec.

Frames are ``(can_id, data)`` pairs: standard 11-bit ids, DLC 8, little-endian values.
Requests to motor n (1..32) use id ``0x140 + n``, replies come from ``0x240 + n``; DATA[0] is
the command byte in both. Units on the wire (constants below are the only place they live):

- 0xA1 torque (current) control: DATA[4..5] int16 iq, 0.01 A/LSB.
- 0xA2 speed control: DATA[4..7] int32 speed, 0.01 deg/s/LSB at the output shaft.
- 0x9C read status 2 (request all zero); also the reply to 0xA1 and 0xA2: DATA[1] int8
  temperature degC, DATA[2..3] int16 iq 0.01 A, DATA[4..5] int16 speed 1 deg/s, DATA[6..7]
  int16 shaft angle 1 deg.
- 0x9A read status 1: DATA[1] temperature, DATA[3] brake released, DATA[4..5] uint16
  voltage 0.1 V, DATA[6..7] error bits (:class:`ErrorBits`).
- 0x80 motor off, 0x81 stop: the reply echoes the request.
- 0xB3 comm-loss protection: DATA[4..7] uint32 timeout ms (0 = off). The reply is taken to
  echo the request (one source only; the driver does not depend on it).

Everything malformed raises :class:`RmdxError` naming what was wrong; nothing else escapes.
Do not use with V2 firmware (RMD-X V1 series): it scales differently.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass

__all__ = [
    "CMD_COMM_LOSS", "CMD_MOTOR_OFF", "CMD_MOTOR_STOP", "CMD_SPEED", "CMD_STATUS1",
    "CMD_STATUS2", "CMD_TORQUE", "DLC", "IQ_LSB", "MOTOR_ID_MAX", "MOTOR_ID_MIN", "REPLY_BASE",
    "REQUEST_BASE", "SPEED_CMD_LSB", "SPEED_REPLY_LSB", "VOLTAGE_LSB", "Ack", "CommLoss",
    "ErrorBits", "Frame", "MotorOff", "MotorStop", "ReadStatus1", "ReadStatus2", "Reply",
    "Request", "RmdxError", "SpeedCommand", "Status1", "Status2", "TorqueCommand",
    "decode_reply", "decode_request", "encode_reply", "encode_request", "reply_id",
    "request_id",
]

Frame = tuple[int, bytes]
"""A CAN frame as (11-bit arbitration id, data)."""

REQUEST_BASE = 0x140
REPLY_BASE = 0x240
MOTOR_ID_MIN = 1
MOTOR_ID_MAX = 32
DLC = 8

CMD_TORQUE = 0xA1
CMD_SPEED = 0xA2
CMD_STATUS2 = 0x9C
CMD_STATUS1 = 0x9A
CMD_MOTOR_OFF = 0x80
CMD_MOTOR_STOP = 0x81
CMD_COMM_LOSS = 0xB3

IQ_LSB = 0.01
"""A per LSB of iq (commands and replies)."""
SPEED_CMD_LSB = 0.01
"""deg/s per LSB of the 0xA2 speed command."""
SPEED_REPLY_LSB = 1.0
"""deg/s per LSB of the speed in status 2."""
ANGLE_LSB = 1.0
"""deg per LSB of the shaft angle in status 2."""
VOLTAGE_LSB = 0.1
"""V per LSB of the voltage in status 1."""

_INT16 = (-32768, 32767)
_INT32 = (-(2**31), 2**31 - 1)


class ErrorBits(enum.IntFlag):
    """Status-1 error bits (DATA[6..7])."""

    NONE = 0
    STALL = 0x0002
    LOW_VOLTAGE = 0x0004
    OVER_VOLTAGE = 0x0008
    OVER_CURRENT = 0x0010
    POWER_OVERRUN = 0x0040
    SPEEDING = 0x0100
    OVER_TEMPERATURE = 0x1000


class RmdxError(ValueError):
    """A frame or value that is not valid RMD-X V3; the message says what was wrong."""


# ---- requests (controller -> motor) -----------------------------------------------------
@dataclass(frozen=True, slots=True)
class TorqueCommand:
    """0xA1: drive phase current iq [A] (torque = k_t iq)."""

    iq: float


@dataclass(frozen=True, slots=True)
class SpeedCommand:
    """0xA2: hold output shaft speed [deg/s]."""

    dps: float


@dataclass(frozen=True, slots=True)
class ReadStatus2:
    """0x9C: read temperature, iq, speed, angle."""


@dataclass(frozen=True, slots=True)
class ReadStatus1:
    """0x9A: read temperature, brake, voltage, error bits."""


@dataclass(frozen=True, slots=True)
class MotorOff:
    """0x80: output off, state cleared."""


@dataclass(frozen=True, slots=True)
class MotorStop:
    """0x81: stop, hold closed loop."""


@dataclass(frozen=True, slots=True)
class CommLoss:
    """0xB3: cut output after ``timeout_ms`` [ms] without a frame (0 = off)."""

    timeout_ms: int


Request = TorqueCommand | SpeedCommand | ReadStatus2 | ReadStatus1 | MotorOff | MotorStop | CommLoss


# ---- replies (motor -> controller) ------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Status2:
    """Reply to 0x9C, 0xA1 and 0xA2 (``command`` says which)."""

    command: int
    temperature: int
    """degC"""
    iq: float
    """A"""
    speed_dps: float
    """output shaft deg/s"""
    angle_deg: float
    """output shaft deg"""


@dataclass(frozen=True, slots=True)
class Status1:
    """Reply to 0x9A."""

    temperature: int
    """degC"""
    brake_released: bool
    voltage: float
    """V"""
    errors: ErrorBits


@dataclass(frozen=True, slots=True)
class Ack:
    """Echo of 0x80, 0x81 or 0xB3 (``value``: the 0xB3 timeout [ms], else 0)."""

    command: int
    value: int = 0


Reply = Status2 | Status1 | Ack


def _check_motor(motor_id: int) -> None:
    if not MOTOR_ID_MIN <= motor_id <= MOTOR_ID_MAX:
        raise RmdxError(f"motor id {motor_id} outside {MOTOR_ID_MIN}..{MOTOR_ID_MAX}")


def request_id(motor_id: int) -> int:
    """CAN id of requests to ``motor_id``."""
    _check_motor(motor_id)
    return REQUEST_BASE + motor_id


def reply_id(motor_id: int) -> int:
    """CAN id of replies from ``motor_id``."""
    _check_motor(motor_id)
    return REPLY_BASE + motor_id


def _to_int(value: float, lsb: float, lim: tuple[int, int], what: str) -> int:
    if value != value or value in (float("inf"), float("-inf")):
        raise RmdxError(f"{what} is not finite: {value}")
    n = round(value / lsb)
    if not lim[0] <= n <= lim[1]:
        raise RmdxError(f"{what} {value} out of range ({lim[0] * lsb:g}..{lim[1] * lsb:g})")
    return n


def encode_request(motor_id: int, req: Request) -> Frame:
    """Frame for ``req`` to motor ``motor_id``."""
    cid = request_id(motor_id)
    match req:
        case TorqueCommand(iq=iq):
            n = _to_int(iq, IQ_LSB, _INT16, "iq [A]")
            return cid, struct.pack("<B3xh2x", CMD_TORQUE, n)
        case SpeedCommand(dps=dps):
            n = _to_int(dps, SPEED_CMD_LSB, _INT32, "speed [deg/s]")
            return cid, struct.pack("<B3xi", CMD_SPEED, n)
        case CommLoss(timeout_ms=ms):
            if not 0 <= ms <= 0xFFFFFFFF:
                raise RmdxError(f"comm-loss timeout {ms} ms outside 0..{0xFFFFFFFF}")
            return cid, struct.pack("<B3xI", CMD_COMM_LOSS, ms)
        case ReadStatus2():
            return cid, bytes([CMD_STATUS2]) + bytes(7)
        case ReadStatus1():
            return cid, bytes([CMD_STATUS1]) + bytes(7)
        case MotorOff():
            return cid, bytes([CMD_MOTOR_OFF]) + bytes(7)
        case MotorStop():
            return cid, bytes([CMD_MOTOR_STOP]) + bytes(7)
    raise RmdxError(f"not an RMD-X request: {req!r}")


def _check_frame(can_id: int, data: bytes, want_id: int, what: str) -> None:
    if can_id != want_id:
        raise RmdxError(f"{what}: CAN id 0x{can_id:03X}, expected 0x{want_id:03X}")
    if len(data) != DLC:
        raise RmdxError(f"{what} 0x{can_id:03X}: DLC {len(data)}, expected {DLC}")


def decode_request(motor_id: int, can_id: int, data: bytes) -> Request:
    """Parse a request frame addressed to ``motor_id`` (what the motor receives)."""
    _check_frame(can_id, bytes(data), request_id(motor_id), "request")
    d = bytes(data)
    cmd = d[0]
    if cmd == CMD_TORQUE:
        return TorqueCommand(struct.unpack_from("<h", d, 4)[0] * IQ_LSB)
    if cmd == CMD_SPEED:
        return SpeedCommand(struct.unpack_from("<i", d, 4)[0] * SPEED_CMD_LSB)
    if cmd == CMD_COMM_LOSS:
        return CommLoss(struct.unpack_from("<I", d, 4)[0])
    if cmd == CMD_STATUS2:
        return ReadStatus2()
    if cmd == CMD_STATUS1:
        return ReadStatus1()
    if cmd == CMD_MOTOR_OFF:
        return MotorOff()
    if cmd == CMD_MOTOR_STOP:
        return MotorStop()
    raise RmdxError(f"request 0x{can_id:03X}: unknown command 0x{cmd:02X}")


def encode_reply(motor_id: int, rep: Reply) -> Frame:
    """Frame for a reply from motor ``motor_id`` (what the fake motor sends)."""
    cid = reply_id(motor_id)
    match rep:
        case Status2(command=cmd, temperature=t, iq=iq, speed_dps=sp, angle_deg=ang):
            if cmd not in (CMD_STATUS2, CMD_TORQUE, CMD_SPEED):
                raise RmdxError(f"status 2 cannot answer command 0x{cmd:02X}")
            return cid, struct.pack(
                "<Bbhhh", cmd, max(-128, min(127, int(t))),
                _to_int(iq, IQ_LSB, _INT16, "iq [A]"),
                _to_int(sp, SPEED_REPLY_LSB, _INT16, "speed [deg/s]"),
                _to_int(ang, ANGLE_LSB, _INT16, "angle [deg]"))
        case Status1(temperature=t, brake_released=br, voltage=v, errors=err):
            return cid, struct.pack(
                "<BbxBHH", CMD_STATUS1, max(-128, min(127, int(t))), int(br),
                _to_int(v, VOLTAGE_LSB, (0, 0xFFFF), "voltage [V]"), int(err) & 0xFFFF)
        case Ack(command=cmd, value=val):
            if cmd not in (CMD_MOTOR_OFF, CMD_MOTOR_STOP, CMD_COMM_LOSS):
                raise RmdxError(f"no echo reply for command 0x{cmd:02X}")
            if cmd == CMD_COMM_LOSS:
                return cid, struct.pack("<B3xI", cmd, val & 0xFFFFFFFF)
            return cid, bytes([cmd]) + bytes(7)
    raise RmdxError(f"not an RMD-X reply: {rep!r}")


def decode_reply(motor_id: int, can_id: int, data: bytes) -> Reply:
    """Parse a reply frame from ``motor_id`` into a :data:`Reply`."""
    d = bytes(data)
    _check_frame(can_id, d, reply_id(motor_id), "reply")
    cmd = d[0]
    if cmd in (CMD_STATUS2, CMD_TORQUE, CMD_SPEED):
        _, t, iq, sp, ang = struct.unpack("<Bbhhh", d)
        return Status2(cmd, t, iq * IQ_LSB, sp * SPEED_REPLY_LSB, ang * ANGLE_LSB)
    if cmd == CMD_STATUS1:
        _, t, brake, v, err = struct.unpack("<BbxBHH", d)
        return Status1(t, bool(brake), v * VOLTAGE_LSB, ErrorBits(err))
    if cmd == CMD_COMM_LOSS:
        return Ack(cmd, struct.unpack_from("<I", d, 4)[0])
    if cmd in (CMD_MOTOR_OFF, CMD_MOTOR_STOP):
        return Ack(cmd)
    raise RmdxError(f"reply 0x{can_id:03X}: unknown command 0x{cmd:02X}")
