"""RMD-X V3 codec: frames checked byte by byte against the protocol facts."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from rqd.drivers import rmdx
from rqd.drivers.rmdx import ErrorBits, RmdxError


def test_ids() -> None:
    assert rmdx.request_id(1) == 0x141 and rmdx.reply_id(1) == 0x241
    assert rmdx.request_id(32) == 0x160 and rmdx.reply_id(32) == 0x260
    for bad in (0, 33, -1):
        with pytest.raises(RmdxError, match="motor id"):
            rmdx.request_id(bad)


def test_torque_request_bytes() -> None:
    # iq = 5.12 A -> 512 = 0x0200 little endian in DATA[4..5]
    assert rmdx.encode_request(1, rmdx.TorqueCommand(5.12)) == (
        0x141, bytes([0xA1, 0, 0, 0, 0x00, 0x02, 0, 0]))
    # negative: -1.00 A -> -100 = 0xFF9C
    assert rmdx.encode_request(2, rmdx.TorqueCommand(-1.0)) == (
        0x142, bytes([0xA1, 0, 0, 0, 0x9C, 0xFF, 0, 0]))


def test_speed_request_bytes() -> None:
    # 100 deg/s -> 10000 = 0x2710 in 0.01 deg/s, int32 DATA[4..7]
    assert rmdx.encode_request(1, rmdx.SpeedCommand(100.0))[1] == bytes(
        [0xA2, 0, 0, 0, 0x10, 0x27, 0, 0])
    assert rmdx.encode_request(1, rmdx.SpeedCommand(-0.01))[1] == bytes(
        [0xA2, 0, 0, 0, 0xFF, 0xFF, 0xFF, 0xFF])


def test_other_requests() -> None:
    assert rmdx.encode_request(1, rmdx.ReadStatus2())[1] == bytes([0x9C]) + bytes(7)
    assert rmdx.encode_request(1, rmdx.ReadStatus1())[1] == bytes([0x9A]) + bytes(7)
    assert rmdx.encode_request(1, rmdx.MotorOff())[1] == bytes([0x80]) + bytes(7)
    assert rmdx.encode_request(1, rmdx.MotorStop())[1] == bytes([0x81]) + bytes(7)
    # 0xB3: uint32 ms in DATA[4..7]; 200 ms = 0xC8
    assert rmdx.encode_request(1, rmdx.CommLoss(200))[1] == bytes(
        [0xB3, 0, 0, 0, 0xC8, 0, 0, 0])


def test_request_range_errors() -> None:
    with pytest.raises(RmdxError, match="iq"):
        rmdx.encode_request(1, rmdx.TorqueCommand(400.0))
    with pytest.raises(RmdxError, match="not finite"):
        rmdx.encode_request(1, rmdx.SpeedCommand(float("nan")))
    with pytest.raises(RmdxError, match="comm-loss"):
        rmdx.encode_request(1, rmdx.CommLoss(-1))


def test_status2_from_known_bytes() -> None:
    # temp 35 C, iq 0x0064 = 1.00 A, speed 0xFFF6 = -10 deg/s, angle 0x005A = 90 deg
    data = bytes([0x9C, 35, 0x64, 0x00, 0xF6, 0xFF, 0x5A, 0x00])
    rep = rmdx.decode_reply(1, 0x241, data)
    assert rep == rmdx.Status2(0x9C, 35, 1.0, -10.0, 90.0)
    # the same layout answers 0xA1 and 0xA2
    assert rmdx.decode_reply(1, 0x241, bytes([0xA1]) + data[1:]).command == 0xA1  # type: ignore[union-attr]
    assert rmdx.decode_reply(1, 0x241, bytes([0xA2]) + data[1:]).command == 0xA2  # type: ignore[union-attr]
    # negative temperature is int8
    assert rmdx.decode_reply(1, 0x241, bytes([0x9C, 0xF6]) + bytes(6)).temperature == -10  # type: ignore[union-attr]


def test_status1_from_known_bytes() -> None:
    # temp 40, brake released, voltage 0x00A0 = 16.0 V, errors stall | over temperature
    data = bytes([0x9A, 40, 0, 1, 0xA0, 0x00, 0x02, 0x10])
    rep = rmdx.decode_reply(3, 0x243, data)
    assert isinstance(rep, rmdx.Status1)
    assert rep.temperature == 40 and rep.brake_released
    assert rep.voltage == pytest.approx(16.0)
    assert rep.errors == ErrorBits.STALL | ErrorBits.OVER_TEMPERATURE
    assert ErrorBits.LOW_VOLTAGE not in rep.errors


def test_error_bit_values() -> None:
    assert (ErrorBits.STALL, ErrorBits.LOW_VOLTAGE, ErrorBits.OVER_VOLTAGE,
            ErrorBits.OVER_CURRENT, ErrorBits.POWER_OVERRUN, ErrorBits.SPEEDING,
            ErrorBits.OVER_TEMPERATURE) == (0x2, 0x4, 0x8, 0x10, 0x40, 0x100, 0x1000)


def test_acks() -> None:
    assert rmdx.decode_reply(1, 0x241, bytes([0x80]) + bytes(7)) == rmdx.Ack(0x80)
    assert rmdx.decode_reply(1, 0x241, bytes([0x81]) + bytes(7)) == rmdx.Ack(0x81)
    assert rmdx.decode_reply(1, 0x241, bytes([0xB3, 0, 0, 0, 0xC8, 0, 0, 0])) == \
        rmdx.Ack(0xB3, 200)


def test_clear_errors_on_bad_frames() -> None:
    with pytest.raises(RmdxError, match=r"DLC 7, expected 8"):
        rmdx.decode_reply(1, 0x241, bytes(7))
    with pytest.raises(RmdxError, match=r"CAN id 0x242, expected 0x241"):
        rmdx.decode_reply(1, 0x242, bytes([0x9C]) + bytes(7))
    with pytest.raises(RmdxError, match=r"unknown command 0x55"):
        rmdx.decode_reply(1, 0x241, bytes([0x55]) + bytes(7))
    with pytest.raises(RmdxError, match=r"unknown command 0x77"):
        rmdx.decode_request(1, 0x141, bytes([0x77]) + bytes(7))
    with pytest.raises(RmdxError, match="request: CAN id"):
        rmdx.decode_request(1, 0x241, bytes(8))


@given(st.integers(-32768, 32767), st.integers(-(2**31), 2**31 - 1), st.integers(0, 2**32 - 1))
def test_request_round_trip(iq: int, speed: int, ms: int) -> None:
    for req in (rmdx.TorqueCommand(iq * 0.01), rmdx.SpeedCommand(speed * 0.01),
                rmdx.CommLoss(ms), rmdx.ReadStatus1(), rmdx.ReadStatus2(), rmdx.MotorOff(),
                rmdx.MotorStop()):
        cid, data = rmdx.encode_request(5, req)
        back = rmdx.decode_request(5, cid, data)
        assert rmdx.encode_request(5, back) == (cid, data)


@given(st.integers(-128, 127), st.integers(-32768, 32767), st.integers(-32768, 32767),
       st.integers(-32768, 32767), st.sampled_from([0x9C, 0xA1, 0xA2]))
def test_status2_round_trip(t: int, iq: int, sp: int, ang: int, cmd: int) -> None:
    rep = rmdx.Status2(cmd, t, iq * 0.01, float(sp), float(ang))
    cid, data = rmdx.encode_reply(7, rep)
    back = rmdx.decode_reply(7, cid, data)
    assert isinstance(back, rmdx.Status2)
    assert (back.command, back.temperature, round(back.iq * 100), back.speed_dps,
            back.angle_deg) == (cmd, t, iq, sp, ang)


@given(st.integers(0, 0x7FF), st.binary(max_size=12))
def test_fuzz_decoders_only_raise_codec_errors(can_id: int, data: bytes) -> None:
    for decode in (rmdx.decode_reply, rmdx.decode_request):
        try:
            decode(1, can_id, data)
        except RmdxError:
            pass


@given(st.binary(min_size=8, max_size=8))
def test_fuzz_reply_payloads(data: bytes) -> None:
    try:
        rep = rmdx.decode_reply(1, 0x241, data)
    except RmdxError as e:
        assert "unknown command" in str(e)
    else:
        assert data[0] in (0x9C, 0xA1, 0xA2, 0x9A, 0x80, 0x81, 0xB3)
        assert rep is not None
