"""ODrive CANSimple codec, cross-checked with cantools against the official DBC."""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from rqd.drivers import odrive
from rqd.drivers.odrive import OdriveError

DBC = Path(__file__).resolve().parents[1] / ".." / "shared" / "protocols" / "odrive-cansimple.dbc"

f32 = st.floats(-1e6, 1e6, allow_nan=False, width=32)
nodes = st.integers(0, 7)  # the DBC describes axes 0..7


@pytest.fixture(scope="module")
def db() -> Any:
    if not DBC.is_file():
        pytest.skip(f"ODrive DBC not found at {DBC} (it lives in ../shared/protocols/)")
    cantools = pytest.importorskip("cantools")
    return cantools.database.load_file(str(DBC))


def _msg(db: Any, node: int, name: str) -> Any:
    m = db.get_message_by_name(f"Axis{node}_{name}")
    return m


def test_ids(db: Any) -> None:
    for node in range(8):
        for name, cmd in (("Heartbeat", 0x001), ("Set_Axis_State", 0x007),
                          ("Get_Encoder_Estimates", 0x009), ("Set_Controller_Mode", 0x00B),
                          ("Set_Input_Vel", 0x00D), ("Set_Input_Torque", 0x00E),
                          ("Get_Iq", 0x014), ("Get_Bus_Voltage_Current", 0x017),
                          ("Clear_Errors", 0x018)):
            assert _msg(db, node, name).frame_id == odrive.arbitration_id(node, cmd) \
                == node << 5 | cmd
    assert odrive.split_id(0x3 << 5 | 0x0D) == (3, 0x0D)
    with pytest.raises(OdriveError, match="node id 64"):
        odrive.arbitration_id(64, 1)


@given(nodes, f32, f32)
def test_set_input_vel_against_dbc(db: Any, node: int, vel: float, ff: float) -> None:
    cid, data = odrive.set_input_vel(node, vel, ff)
    m = db.get_message_by_frame_id(cid)
    assert m.name == f"Axis{node}_Set_Input_Vel"
    got = m.decode(data)
    assert got["Input_Vel"] == pytest.approx(vel, rel=1e-6, abs=1e-30)
    assert got["Input_Torque_FF"] == pytest.approx(ff, rel=1e-6, abs=1e-30)
    assert data == m.encode({"Input_Vel": vel, "Input_Torque_FF": ff})


@given(nodes, f32)
def test_set_input_torque_against_dbc(db: Any, node: int, tau: float) -> None:
    cid, data = odrive.set_input_torque(node, tau)
    m = db.get_message_by_frame_id(cid)
    assert m.name == f"Axis{node}_Set_Input_Torque" and len(data) == m.length
    assert m.decode(data)["Input_Torque"] == pytest.approx(tau, rel=1e-6, abs=1e-30)


@given(nodes, st.sampled_from([1, 8]), st.sampled_from([1, 2]), st.sampled_from([1, 2]))
def test_state_and_mode_against_dbc(db: Any, node: int, state: int, cm: int, im: int) -> None:
    cid, data = odrive.set_axis_state(node, state)
    assert db.get_message_by_frame_id(cid).decode(data, decode_choices=False) == {
        "Axis_Requested_State": state}
    cid, data = odrive.set_controller_mode(node, cm, im)
    assert db.get_message_by_frame_id(cid).decode(data, decode_choices=False) == {
        "Control_Mode": cm, "Input_Mode": im}


@given(nodes, st.integers(0, 2**32 - 1), st.integers(0, 255), st.booleans(), st.booleans(),
       st.booleans(), st.booleans())
def test_heartbeat_decoded_like_dbc(db: Any, node: int, err: int, state: int, me: bool,
                                    ee: bool, ce: bool, td: bool) -> None:
    m = _msg(db, node, "Heartbeat")
    data = m.encode({"Axis_Error": err, "Axis_State": state, "Motor_Error_Flag": int(me),
                     "Encoder_Error_Flag": int(ee), "Controller_Error_Flag": int(ce),
                     "Trajectory_Done_Flag": int(td)}, strict=False)
    hb = odrive.decode(node, m.frame_id, data)
    assert hb == odrive.Heartbeat(err, state, me, ee, ce, td)
    assert odrive.encode_heartbeat(node, hb) == (m.frame_id, data)


@given(nodes, f32, f32)
def test_estimates_iq_voltage_decoded_like_dbc(db: Any, node: int, a: float, b: float) -> None:
    m = _msg(db, node, "Get_Encoder_Estimates")
    data = m.encode({"Pos_Estimate": a, "Vel_Estimate": b})
    est = odrive.decode(node, m.frame_id, data)
    assert isinstance(est, odrive.EncoderEstimates)
    assert (est.pos, est.vel) == pytest.approx((a, b), rel=1e-6, abs=1e-30)
    assert odrive.encode_encoder_estimates(node, est) == (m.frame_id, data)
    m = _msg(db, node, "Get_Iq")
    iq = odrive.decode(node, m.frame_id, m.encode({"Iq_Setpoint": a, "Iq_Measured": b}))
    assert isinstance(iq, odrive.Iq) and iq.measured == pytest.approx(b, rel=1e-6, abs=1e-30)
    m = _msg(db, node, "Get_Bus_Voltage_Current")
    bv = odrive.decode(node, m.frame_id, m.encode({"Bus_Voltage": a, "Bus_Current": b}))
    assert isinstance(bv, odrive.BusVoltageCurrent)
    assert bv.voltage == pytest.approx(a, rel=1e-6, abs=1e-30)


def test_known_bytes() -> None:
    # node 1 velocity estimate 1.5 rev/s, position 2.0 rev
    est = odrive.decode(1, 0x029, bytes.fromhex("000000400000c03f"))
    assert est == odrive.EncoderEstimates(2.0, 1.5)
    # node 2: closed loop = 8
    assert odrive.set_axis_state(2, 8) == (0x047, bytes([8, 0, 0, 0, 0, 0, 0, 0]))


def test_clear_errors() -> None:
    with pytest.raises(OdriveError, match="DLC 4"):
        odrive.decode(1, 0x021, bytes(4))
    with pytest.raises(OdriveError, match="from node 2, expected 1"):
        odrive.decode(1, 0x041, bytes(8))
    with pytest.raises(OdriveError, match="not one rqd decodes"):
        odrive.decode(1, 0x02D, bytes(8))
    with pytest.raises(OdriveError, match="non-finite"):
        odrive.decode(1, 0x029, struct.pack("<ff", float("nan"), 0.0))
    with pytest.raises(OdriveError, match="not finite"):
        odrive.set_input_vel(1, float("inf"))


@given(st.integers(0, 0x7FF), st.binary(max_size=12))
def test_fuzz_decoders_only_raise_codec_errors(can_id: int, data: bytes) -> None:
    for fn in (odrive.decode, odrive.decode_command):
        try:
            fn(can_id >> 5, can_id, data)
        except OdriveError:
            pass
