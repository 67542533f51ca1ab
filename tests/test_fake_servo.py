"""The fake RMD-X servo's behaviour in virtual time (no transport)."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from support.servo_support import WheelPlant

from rqd.config import Config
from rqd.config.vehicle import Wheel
from rqd.drivers import odrive, rmdx
from rqd.drivers.fake.servo import FakeOdrive, FakeRmdx, FakeServoParams, Mode

DT = 0.001


class Sim:
    """Fake motor + stand-in wheel stepped in virtual time."""

    def __init__(self, wheel: Wheel, params: FakeServoParams | None = None, **plant: Any) -> None:
        self.plant = WheelPlant(wheel, **plant)
        self.motor = FakeRmdx(1, wheel, self.plant, params)
        self.wheel = wheel
        self.t = 0.0

    def send(self, req: rmdx.Request) -> rmdx.Reply:
        cid, data = rmdx.encode_request(1, req)
        (rid, rdata), = self.motor.handle(cid, data, self.t)
        return rmdx.decode_reply(1, rid, rdata)

    def run(self, seconds: float, every: float | None = None,
            feed: Callable[[], object] | None = None) -> None:
        next_feed = self.t
        end = self.t + seconds
        while self.t < end - 1e-12:
            if feed is not None and every is not None and self.t >= next_feed - 1e-12:
                feed()
                next_feed += every
            self.motor.tick(self.t)
            self.plant.step(DT)
            self.t += DT


@pytest.fixture
def wheel(sim_config: Config) -> Wheel:
    return sim_config.vehicle.wheel


def test_speed_loop_reaches_and_reports_speed(wheel: Wheel) -> None:
    s = Sim(wheel)
    target = 8.0  # rad/s at the shaft
    cmd = rmdx.SpeedCommand(math.degrees(target))
    s.run(1.5, every=0.01, feed=lambda: s.send(cmd))
    assert s.plant.servo_speed() == pytest.approx(target, rel=0.01)
    rep = s.send(cmd)
    assert isinstance(rep, rmdx.Status2) and rep.command == rmdx.CMD_SPEED
    assert rep.speed_dps == pytest.approx(math.degrees(target), abs=1.0)
    assert rep.angle_deg == pytest.approx(
        ((round(math.degrees(s.plant.servo_angle())) + 32768) % 65536) - 32768)


def test_speed_is_limited(wheel: Wheel) -> None:
    s = Sim(wheel)
    s.send(rmdx.SpeedCommand(math.degrees(10 * wheel.servo_speed_max)))
    assert s.motor.speed_ref == pytest.approx(wheel.servo_speed_max)


def test_torque_mode_applies_kt_iq_within_the_limit(wheel: Wheel) -> None:
    s = Sim(wheel, locked=True)
    s.send(rmdx.TorqueCommand(2.0))
    s.run(0.02)
    assert s.plant.tau_s == pytest.approx(wheel.torque_constant * 2.0, rel=1e-3)
    rep = s.send(rmdx.TorqueCommand(50.0))
    assert isinstance(rep, rmdx.Status2)
    s.run(0.02)
    assert s.motor.iq == pytest.approx(wheel.current_limit, rel=1e-3)
    rep = s.send(rmdx.ReadStatus2())
    assert isinstance(rep, rmdx.Status2) and rep.iq == pytest.approx(wheel.current_limit)


def test_temperature_follows_i2r_heating_and_cools(wheel: Wheel) -> None:
    p = FakeServoParams()
    s = Sim(wheel, p, locked=True)  # held still, below the stall threshold
    iq = 0.8 * wheel.current_limit
    s.send(rmdx.TorqueCommand(iq))
    s.run(20.0, every=0.05, feed=lambda: s.send(rmdx.TorqueCommand(iq)))
    power = iq * iq * wheel.winding_resistance
    tau = p.thermal_resistance * p.thermal_capacity
    expect = p.ambient + power * p.thermal_resistance * (1 - math.exp(-20.0 / tau))
    assert s.motor.temperature == pytest.approx(expect, rel=0.01)
    hot = s.motor.temperature
    s.send(rmdx.MotorOff())
    s.run(20.0, every=0.05, feed=lambda: s.send(rmdx.ReadStatus2()))
    assert p.ambient < s.motor.temperature < hot
    rep = s.send(rmdx.ReadStatus1())
    assert isinstance(rep, rmdx.Status1) and rep.temperature == round(s.motor.temperature)


def test_over_temperature_trips_and_latches(wheel: Wheel) -> None:
    p = FakeServoParams(over_temperature=30.0)
    s = Sim(wheel, p, locked=True)
    iq = 0.8 * wheel.current_limit
    s.run(10.0, every=0.05, feed=lambda: s.send(rmdx.TorqueCommand(iq)))
    rep = s.send(rmdx.ReadStatus1())
    assert isinstance(rep, rmdx.Status1)
    assert rmdx.ErrorBits.OVER_TEMPERATURE in rep.errors
    assert s.motor.iq == pytest.approx(0.0, abs=1e-3) and s.plant.tau_s == pytest.approx(0.0,
                                                                                         abs=1e-4)
    s.send(rmdx.MotorOff())  # not cooled below trip - hysteresis: stays latched
    assert rmdx.ErrorBits.OVER_TEMPERATURE in s.motor.errors
    s.motor.temperature = p.over_temperature - p.temperature_hysteresis - 0.5
    s.send(rmdx.MotorOff())
    assert s.motor.errors == rmdx.ErrorBits.NONE


def test_stall_trips_cuts_and_motor_off_clears(wheel: Wheel) -> None:
    p = FakeServoParams()
    s = Sim(wheel, p, locked=True)  # it cannot turn
    s.run(p.stall_time + 0.2, every=0.05,
          feed=lambda: s.send(rmdx.TorqueCommand(wheel.current_limit)))
    assert rmdx.ErrorBits.STALL in s.motor.errors
    assert s.motor.mode is Mode.OFF and s.motor.iq == pytest.approx(0.0, abs=1e-3)
    s.send(rmdx.TorqueCommand(1.0))  # refused while latched
    assert s.motor.mode is Mode.OFF
    s.send(rmdx.MotorOff())
    assert rmdx.ErrorBits.STALL not in s.motor.errors
    s.send(rmdx.TorqueCommand(1.0))
    assert s.motor.mode.value == "torque"


def test_low_voltage_cuts_output_while_it_lasts(wheel: Wheel) -> None:
    s = Sim(wheel, locked=True)
    s.send(rmdx.TorqueCommand(3.0))
    s.run(0.01)
    assert s.motor.iq > 2.9
    s.plant.voltage = 9.0
    s.run(0.01)
    rep = s.send(rmdx.ReadStatus1())
    assert isinstance(rep, rmdx.Status1) and rmdx.ErrorBits.LOW_VOLTAGE in rep.errors
    assert rep.voltage == pytest.approx(9.0)
    assert s.motor.iq == pytest.approx(0.0, abs=1e-3)
    s.plant.voltage = 16.0
    s.send(rmdx.TorqueCommand(3.0))
    s.run(0.01)
    assert s.motor.errors == rmdx.ErrorBits.NONE and s.motor.iq > 2.9


def test_comm_loss_protection_stops_the_wheel_when_frames_stop(wheel: Wheel) -> None:
    s = Sim(wheel)
    ack = s.send(rmdx.CommLoss(100))
    assert ack == rmdx.Ack(rmdx.CMD_COMM_LOSS, 100)
    cmd = rmdx.SpeedCommand(math.degrees(10.0))
    s.run(1.0, every=0.01, feed=lambda: s.send(cmd))
    assert s.plant.servo_speed() == pytest.approx(10.0, rel=0.02)
    s.run(0.09)  # frames stop: still running inside the timeout
    assert not s.motor.comm_lost and s.motor.mode is Mode.SPEED
    s.run(2.0)
    assert s.motor.comm_lost and s.motor.mode is Mode.BRAKE
    assert abs(s.plant.servo_speed()) < 0.05
    # without the protection the wheel keeps turning when frames stop
    s2 = Sim(wheel)
    s2.run(1.0, every=0.01, feed=lambda: s2.send(cmd))
    s2.run(2.0)
    assert s2.plant.servo_speed() == pytest.approx(10.0, rel=0.02)


def test_reboot_forgets_volatile_state(wheel: Wheel) -> None:
    s = Sim(wheel)
    s.send(rmdx.CommLoss(100))
    s.send(rmdx.SpeedCommand(100.0))
    s.motor.reboot()
    assert s.motor.mode is Mode.OFF and s.motor.comm_loss_ms == 0


def test_injected_errors_show_and_cut(wheel: Wheel) -> None:
    s = Sim(wheel, locked=True)
    s.send(rmdx.TorqueCommand(3.0))
    s.motor.inject_errors(rmdx.ErrorBits.OVER_TEMPERATURE | rmdx.ErrorBits.SPEEDING)
    s.run(0.01)
    rep = s.send(rmdx.ReadStatus1())
    assert isinstance(rep, rmdx.Status1)
    assert rep.errors == rmdx.ErrorBits.OVER_TEMPERATURE | rmdx.ErrorBits.SPEEDING
    assert s.motor.iq == pytest.approx(0.0, abs=1e-3)
    s.motor.inject_errors(rmdx.ErrorBits.NONE)
    assert s.motor.errors == rmdx.ErrorBits.NONE


def test_garbage_is_ignored_and_counted(wheel: Wheel) -> None:
    s = Sim(wheel)
    assert s.motor.handle(0x141, bytes([0x42]) + bytes(7), 0.0) == []
    assert s.motor.handle(0x141, bytes(3), 0.0) == []
    assert s.motor.handle(0x142, bytes([0x9C]) + bytes(7), 0.0) == []  # another motor
    assert s.motor.ignored == 2 and s.motor.received == 0


@settings(max_examples=300)
@given(st.integers(0, 0x7FF), st.binary(max_size=8))
def test_fuzz_handle_never_raises(can_id: int, data: bytes) -> None:
    w = Wheel()
    m = FakeRmdx(1, w, WheelPlant(w))
    for cid, d in m.handle(can_id, data, 0.0):
        rmdx.decode_reply(1, cid, d)  # every reply it makes is valid
    m.tick(0.001)


def test_fake_odrive_velocity_and_cyclic_telemetry(wheel: Wheel) -> None:
    plant = WheelPlant(wheel)
    od = FakeOdrive(3, wheel, plant)
    t = 0.0
    for f in (odrive.set_controller_mode(3, odrive.ControlMode.VELOCITY,
                                         odrive.InputMode.PASSTHROUGH),
              odrive.set_axis_state(3, odrive.AxisState.CLOSED_LOOP_CONTROL),
              odrive.set_input_vel(3, 1.0)):
        assert od.handle(*f, t) == []
    out: list[tuple[int, bytes]] = []
    while t < 1.5:
        out += od.tick(t)
        plant.step(DT)
        t += DT
    assert plant.servo_speed() == pytest.approx(2 * math.pi, rel=0.01)
    msgs = [odrive.decode(3, c, d) for c, d in out[-4:]]
    est = next(m for m in msgs if isinstance(m, odrive.EncoderEstimates))
    assert est.vel == pytest.approx(1.0, rel=0.01)
    hb = next(m for m in msgs if isinstance(m, odrive.Heartbeat))
    assert hb.axis_state == odrive.AxisState.CLOSED_LOOP_CONTROL
    # ~ every 10 ms, four messages
    assert len(out) == pytest.approx(4 * 150, rel=0.05)
