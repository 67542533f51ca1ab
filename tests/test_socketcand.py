"""The fake socketcand server and virtual bridge, driven by unmodified python-can clients."""

from __future__ import annotations

import math
import socket
import time
from collections.abc import Iterator

import can
import pytest
from can.interfaces.socketcand.socketcand import convert_ascii_message_to_can_message
from support.servo_support import WheelPlant

from rqd.config import Config
from rqd.config.vehicle import Wheel
from rqd.drivers import odrive, rmdx
from rqd.drivers.fake.servo import FakeOdrive, FakeRmdx
from rqd.drivers.fake.socketcand import (
    DeviceHost,
    SocketcandServer,
    TransportFaults,
    VirtualBridge,
    format_frame,
    parse_send,
)


class Rig:
    def __init__(self, wheel: Wheel, odrive_: bool = False) -> None:
        self.plant = WheelPlant(wheel)
        self.motor: FakeRmdx | FakeOdrive = (FakeOdrive(1, wheel, self.plant) if odrive_
                                             else FakeRmdx(1, wheel, self.plant))
        self.host = DeviceHost(self.motor, plant_step=self.plant.step)
        self.server = SocketcandServer(self.host)


@pytest.fixture
def rig(sim_config: Config) -> Iterator[Rig]:
    r = Rig(sim_config.vehicle.wheel)
    r.server.start()
    yield r
    r.server.stop()


@pytest.fixture
def client(rig: Rig) -> Iterator[can.BusABC]:
    bus = can.Bus(interface="socketcand", channel="can0", host="127.0.0.1", port=rig.server.port)
    yield bus
    bus.shutdown()


def _raw(port: int) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=2.0)
    return s


def _req(bus: can.BusABC, req: rmdx.Request) -> None:
    cid, data = rmdx.encode_request(1, req)
    bus.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))


def _reply(bus: can.BusABC, timeout: float = 1.0) -> rmdx.Reply:
    msg = bus.recv(timeout)
    assert msg is not None, "no reply"
    assert not msg.is_extended_id and msg.dlc == 8
    return rmdx.decode_reply(1, msg.arbitration_id, bytes(msg.data))


def test_handshake_strings_are_exact(rig: Rig) -> None:
    s = _raw(rig.server.port)
    try:
        assert s.recv(256) == b"< hi >"
        s.sendall(b"< open can0 >")
        assert s.recv(256) == b"< ok >"
        s.sendall(b"< rawmode >")
        assert s.recv(256) == b"< ok >"
        s.sendall(b"< send 141 8 9c 0 0 0 0 0 0 0 >")
        got = s.recv(1024).decode()
        assert got.startswith("< frame 241 ") and got.endswith(" >")
        _, _, cid, stamp, hexdata, _ = got.split(" ")
        assert cid == "241" and len(stamp.split(".")[1]) == 6
        assert len(hexdata) == 16 and bytes.fromhex(hexdata)[0] == 0x9C
    finally:
        s.close()


def test_refused_channel(rig: Rig) -> None:
    s = _raw(rig.server.port)
    try:
        assert s.recv(256) == b"< hi >"
        s.sendall(b"< open vcan7 >")
        assert s.recv(256) == b"< error could not open bus >"
        assert s.recv(256) == b""  # closed
    finally:
        s.close()
    with pytest.raises(can.CanError):
        can.Bus(interface="socketcand", channel="vcan7", host="127.0.0.1", port=rig.server.port)


def test_unprompted_frames_wait_until_the_client_spoke(sim_config: Config) -> None:
    r = Rig(sim_config.vehicle.wheel, odrive_=True)  # sends cyclic frames every 10 ms
    with r.server:
        for _ in range(5):  # the python-can client raises if a frame shares the ok's read
            bus = can.Bus(interface="socketcand", channel="can0", host="127.0.0.1",
                          port=r.server.port)
            msg = bus.recv(1.0)
            bus.shutdown()
            assert msg is not None
            assert odrive.split_id(msg.arbitration_id)[0] == 1
        s = _raw(r.server.port)
        try:
            s.recv(256)
            s.sendall(b"< open can0 >")
            s.recv(256)
            time.sleep(0.03)
            s.sendall(b"< rawmode >")
            assert s.recv(256) == b"< ok >"
        finally:
            s.close()


def test_client_drives_fake_servo_in_speed_mode(rig: Rig, client: can.BusABC) -> None:
    target_dps = 573.0  # 10 rad/s at the shaft
    end = time.monotonic() + 1.0
    rep: rmdx.Reply | None = None
    while time.monotonic() < end:
        _req(client, rmdx.SpeedCommand(target_dps))
        rep = _reply(client)
        time.sleep(0.01)
    assert isinstance(rep, rmdx.Status2) and rep.command == rmdx.CMD_SPEED
    assert rep.speed_dps == pytest.approx(target_dps, rel=0.02)
    assert rig.plant.servo_speed() == pytest.approx(math.radians(target_dps), rel=0.02)
    _req(client, rmdx.ReadStatus1())
    st1 = _reply(client)
    assert isinstance(st1, rmdx.Status1) and st1.voltage == pytest.approx(16.0)
    assert st1.errors == rmdx.ErrorBits.NONE and st1.brake_released


def test_client_drives_fake_servo_in_torque_mode(rig: Rig, client: can.BusABC) -> None:
    rig.plant.locked = True
    for _ in range(20):
        _req(client, rmdx.TorqueCommand(-2.5))
        rep = _reply(client)
        time.sleep(0.01)
    assert isinstance(rep, rmdx.Status2) and rep.command == rmdx.CMD_TORQUE
    assert rep.iq == pytest.approx(-2.5, abs=0.011)
    assert rig.plant.tau_s == pytest.approx(-0.25, rel=0.01)
    _req(client, rmdx.MotorOff())
    assert _reply(client) == rmdx.Ack(rmdx.CMD_MOTOR_OFF)


def test_comm_loss_protection_stops_the_wheel(rig: Rig, client: can.BusABC) -> None:
    _req(client, rmdx.CommLoss(100))
    assert _reply(client) == rmdx.Ack(rmdx.CMD_COMM_LOSS, 100)
    for _ in range(60):
        _req(client, rmdx.SpeedCommand(573.0))
        _reply(client)
        time.sleep(0.01)
    assert rig.plant.servo_speed() > 9.0
    deadline = time.monotonic() + 3.0  # frames stop: the motor must stop the wheel by itself
    while time.monotonic() < deadline and abs(rig.plant.servo_speed()) > 0.05:
        time.sleep(0.02)
    assert abs(rig.plant.servo_speed()) < 0.05
    assert isinstance(rig.motor, FakeRmdx) and rig.motor.comm_lost


def test_bad_client_messages_are_counted_not_answered(rig: Rig) -> None:
    s = _raw(rig.server.port)
    try:
        s.recv(256)
        s.sendall(b"< open can0 >")
        s.recv(256)
        s.sendall(b"< rawmode >")
        s.recv(256)
        s.sendall(b"< bogus >< send 141 9 0 >< send zz 1 0 >")
        s.sendall(b"< send 141 8 9a 0 0 0 0 0 0 0 >")
        got = s.recv(1024)
        assert b"error" not in got and got.startswith(b"< frame 241 ")
        assert rig.server.bad_messages == 3
    finally:
        s.close()


def test_every_client_sees_the_bus(rig: Rig, client: can.BusABC) -> None:
    sniffer = can.Bus(interface="socketcand", channel="can0", host="127.0.0.1",
                      port=rig.server.port)
    try:
        time.sleep(0.06)
        _req(client, rmdx.ReadStatus2())
        assert isinstance(_reply(client), rmdx.Status2)
        seen = [sniffer.recv(1.0), sniffer.recv(1.0)]
        assert [m.arbitration_id for m in seen if m is not None] == [0x141, 0x241]
    finally:
        sniffer.shutdown()


def test_transport_faults(rig: Rig, client: can.BusABC) -> None:
    f = rig.host.faults
    f.drop = 1.0
    _req(client, rmdx.ReadStatus2())
    assert client.recv(0.1) is None
    f.drop, f.duplicate = 0.0, 1.0
    _req(client, rmdx.ReadStatus2())
    a, b = client.recv(1.0), client.recv(1.0)
    assert a is not None and b is not None and bytes(a.data) == bytes(b.data)
    f.duplicate, f.corrupt = 0.0, 1.0
    _req(client, rmdx.ReadStatus2())
    m = client.recv(1.0)
    assert m is not None
    good = rmdx.encode_reply(1, rmdx.Status2(0x9C, round(rig.motor.temperature), 0.0,  # type: ignore[union-attr]
                                             0.0, 0.0))[1]
    assert bytes(m.data) != good
    f.corrupt, f.delay = 0.0, 0.3
    _req(client, rmdx.ReadStatus2())
    assert client.recv(0.05) is None  # not before its delay
    assert client.recv(2.0) is not None
    f.delay, f.silent = 0.0, True
    _req(client, rmdx.ReadStatus2())
    assert client.recv(0.1) is None


def test_frame_formats_parse_in_python_can() -> None:
    m = convert_ascii_message_to_can_message(format_frame(0x241, bytes(range(8)), 12.5).decode())
    assert m.arbitration_id == 0x241 and not m.is_extended_id
    assert bytes(m.data) == bytes(range(8)) and m.timestamp == pytest.approx(12.5)
    empty = format_frame(0x123, b"", 1.0).decode()
    assert empty.endswith("  >")
    m = convert_ascii_message_to_can_message(empty)
    assert m.dlc == 0
    m = convert_ascii_message_to_can_message(format_frame(0x1ABCDEF, b"\x01", 1.0, True).decode())
    assert m.is_extended_id and m.arbitration_id == 0x1ABCDEF
    assert parse_send(["send", "7E0", "8", "2", "10", "3", "0", "0", "0", "0", "a"]) == (
        0x7E0, bytes([2, 0x10, 3, 0, 0, 0, 0, 0xA]), False)
    with pytest.raises(ValueError, match="length"):
        parse_send(["send", "7E0", "3", "1"])


def test_faults_are_deterministic_for_a_seed() -> None:
    frames = [(0x241, bytes([i] * 8)) for i in range(50)]
    a = TransportFaults(drop=0.3, duplicate=0.2, corrupt=0.2, seed=3).apply(frames)
    b = TransportFaults(drop=0.3, duplicate=0.2, corrupt=0.2, seed=3).apply(frames)
    assert a == b and a != frames


def test_virtual_bridge(sim_config: Config) -> None:
    wheel = sim_config.vehicle.wheel
    plant = WheelPlant(wheel)
    host = DeviceHost(FakeRmdx(1, wheel, plant), plant_step=plant.step)
    with VirtualBridge(host, "bridge-test"):
        bus = can.Bus(interface="virtual", channel="bridge-test")
        try:
            for _ in range(50):
                _req(bus, rmdx.SpeedCommand(286.5))
                rep = _reply(bus)
                time.sleep(0.01)
            assert isinstance(rep, rmdx.Status2)
            assert rep.speed_dps == pytest.approx(286.5, rel=0.03)
        finally:
            bus.shutdown()
