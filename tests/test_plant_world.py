"""The plant's world (boxes, collisions), sensors and battery."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from rqd.bench.plant import CircleDriver
from rqd.config import Config
from rqd.config.runtime import Sensors as SensorsConfig
from rqd.config.vehicle import Vehicle
from rqd.drivers.fake.battery import Battery, PowerModel
from rqd.drivers.fake.plant import EventKind, Mode, Plant
from rqd.drivers.fake.sensors import (
    BatteryReading,
    EscTelemetry,
    ImuSample,
    MocapPose,
    SensorSuite,
    WheelSpeed,
)
from rqd.drivers.fake.world import Box, Collider, World, obstacle, tunnel


def mode(p: Plant) -> Mode:
    return p.mode


# -- world ------------------------------------------------------------------------------------------
def test_box_description_is_validated() -> None:
    b = Box(center=(1.0, 0.0, 0.2), size=(0.4, 0.4, 0.4))
    assert b.yaw == 0.0
    with pytest.raises(ValidationError):
        Box(center=(0.0, 0.0, 0.0), size=(0.0, 1.0, 1.0))
    with pytest.raises(ValidationError):
        Box(center=(0.0, 0.0, 0.0), size=(1.0, 1.0, 1.0), colour="red")  # type: ignore[call-arg]
    with pytest.raises(ValidationError):
        b.yaw = 1.0  # type: ignore[misc]
    w = World.model_validate({"boxes": [{"center": [0, 0, 0], "size": [1, 1, 1]}]})
    assert len(w.boxes) == 1


def test_tunnel_of_experiment_4_has_an_18_cm_gap() -> None:
    w = tunnel(yaw=0.0)
    left, right = w.boxes
    gap = (left.center[1] - left.size[1] / 2) - (right.center[1] + right.size[1] / 2)
    assert gap == pytest.approx(0.18)
    assert left.size[0] == pytest.approx(0.5)
    # the upright vehicle (0.12 m wide) fits with yaw 0, not across it
    c = Collider(w, radius=0.18, half_width=0.06)
    mid = (left.center[0], 0.0, 0.18)
    assert c.collide(mid, (0.0, -1.0, 0.0)) == []          # axle sideways: 0.12 m wide
    hits = c.collide(mid, (1.0, 0.0, 0.0))                 # turned 90 deg: 0.36 m wide
    assert {h.box for h in hits} == {0, 1}
    for h in hits:  # normals push the vehicle away from each wall
        assert h.normal[1] * (0.0 - w.boxes[h.box].center[1]) > 0


def test_rolling_through_the_tunnel_and_into_a_wall(vehicle: Vehicle) -> None:
    w = tunnel(start=0.3)
    p = Plant(vehicle, world=w)
    p.place_upright(heading=0.0, wheel_rate=1.5)
    drv = CircleDriver(vehicle, wheel_rate=1.5, radius=math.inf)
    for _ in range(250):
        drv.apply(p)
        p.step(0.02)
    assert p.position()[0] > 0.3 + 0.5 + 0.18  # through and out
    assert not p.events and mode(p) is Mode.UPRIGHT
    # inside the tunnel, heading 5 deg off: the rim's front meets the left wall
    p = Plant(vehicle, world=w)
    p.place_upright(x=0.35, heading=math.radians(5.0), wheel_rate=1.5)
    for _ in range(150):
        drv.apply(p)
        p.step(0.02)
    hits = [e for e in p.events if e.kind is EventKind.COLLISION]
    assert len(hits) >= 1 and hits[0].detail == "tunnel-left"
    assert hits[0].point[1] == pytest.approx(0.09, abs=0.01)
    assert 0.3 < hits[0].point[0] < 0.8 and 0.3 < hits[0].t < 1.0
    assert p.position()[1] < 0.09 - 0.06 + 0.005  # held out of the wall


def test_flying_into_the_obstacle_box(vehicle: Vehicle) -> None:
    w = obstacle(distance=1.0, size=(0.4, 0.8, 0.3))
    p = Plant(vehicle, world=w)
    p.place_airborne((0.0, 0.0, 0.2), velocity=(2.0, 0.0, 0.0))
    w_h = math.sqrt(vehicle.weight / 4 / vehicle.rotor.k_f)
    p.set_rotor_speeds([w_h] * 4)
    p.step(0.6)
    ev = [e for e in p.events if e.kind is EventKind.COLLISION]
    assert len(ev) == 1 and ev[0].detail == "obstacle"
    assert ev[0].point[0] == pytest.approx(0.8, abs=0.01)  # the box's near face
    assert p.velocity()[0] <= 1e-9 and p.position()[0] < 0.8 - 0.18 + 0.01
    # flying over it does not touch
    p = Plant(vehicle, world=w)
    p.place_airborne((0.0, 0.0, 0.5), velocity=(2.0, 0.0, 0.0))
    p.set_rotor_speeds([w_h] * 4)
    p.step(1.0)
    assert not p.events and p.position()[0] > 1.5


# -- sensors ----------------------------------------------------------------------------------------
def _poll(s: SensorSuite, p: Plant, seconds: float) -> list[object]:
    out: list[object] = []
    for _ in range(round(seconds / p.h)):
        p.run_steps(1)
        out.extend(s.poll(p))
    return out


def test_sensor_rates_latency_and_noise(vehicle: Vehicle) -> None:
    cfg = SensorsConfig(mocap_latency=0.02)
    p = Plant(vehicle)
    p.place_upright(x=1.0, y=2.0, heading=0.4)
    s = SensorSuite(cfg, gravity=vehicle.gravity, seed=3)
    got = _poll(s, p, 2.0)
    mocap = [m for m in got if isinstance(m, MocapPose)]
    assert len(mocap) == pytest.approx(100 * 2.0 - 2, abs=1)  # 100 Hz, 20 ms late
    assert mocap[0].t == pytest.approx(p.h)
    pos = np.array([m.position for m in mocap])
    np.testing.assert_allclose(pos.mean(axis=0), [1.0, 2.0, 0.18], atol=3e-4)
    assert pos.std(axis=0) == pytest.approx([0.001] * 3, rel=0.2)
    imu = [m for m in got if isinstance(m, ImuSample)]
    assert len(imu) == pytest.approx(400, abs=2)
    acc = np.array([m.accel for m in imu[1:]])
    # at rest the accelerometer reads +g along world up: body +y when upright
    np.testing.assert_allclose(acc.mean(axis=0), [0.0, vehicle.gravity, 0.0], atol=0.02)
    assert sum(isinstance(m, WheelSpeed) for m in got) == pytest.approx(400, abs=2)
    assert sum(isinstance(m, EscTelemetry) for m in got) == pytest.approx(100, abs=2)
    bat = [m for m in got if isinstance(m, BatteryReading)]
    assert len(bat) == pytest.approx(20, abs=1)
    assert bat[-1].voltage == pytest.approx(p.battery_voltage(), abs=0.1)


def test_sensors_repeat_for_a_seed(vehicle: Vehicle, sim_config: Config) -> None:
    def run(seed: int) -> list[object]:
        p = Plant(vehicle)
        s = SensorSuite(sim_config.fakes.sensors, gravity=vehicle.gravity, seed=seed)
        return _poll(s, p, 0.3)

    assert run(5) == run(5)
    assert run(5) != run(6)
    assert SensorSuite.from_config(sim_config).cfg is sim_config.fakes.sensors


# -- battery and power ------------------------------------------------------------------------------
def test_battery_ocv_sag_and_charge(vehicle: Vehicle) -> None:
    b = Battery(vehicle.battery)
    assert b.ocv() == pytest.approx(4.2 * 4)
    e = b.ocv()
    b.draw(300.0, 1.0)
    r = vehicle.battery.internal_resistance
    assert b.voltage == pytest.approx(e - b.current * r, rel=1e-9)
    assert b.voltage * b.current == pytest.approx(300.0, rel=1e-9)
    for _ in range(99):
        b.draw(300.0, 1.0)
    assert b.consumed_mah == pytest.approx(100 * 300.0 / 16.3 / 3.6, rel=0.03)
    assert b.soc == pytest.approx(1.0 - b.consumed_mah / 2000.0)
    assert b.ocv() < 4.2 * 4
    for _ in range(400):  # run it flat: the voltage falls below the critical level
        b.draw(300.0, 1.0)
    assert b.voltage < vehicle.battery.critical_voltage
    with pytest.raises(ValueError, match="soc"):
        Battery(vehicle.battery, soc=1.5)


def test_power_model_parts(vehicle: Vehicle) -> None:
    pm = PowerModel.from_vehicle(vehicle)
    pw = vehicle.power
    assert pm.total((0.0,) * 4, (0.0,) * 4, 0.0, 0.0) == pytest.approx(
        pw.avionics_w + pw.flight_controller_w + pw.servo_idle_w)
    # momentum theory: P = F^1.5 / sqrt(2 rho A) / eta
    area = math.pi * (pw.prop_diameter / 2) ** 2
    ideal = 3.0**1.5 / math.sqrt(2 * pw.air_density * area)
    assert pm.rotor_power(3.0, 2000.0) == pytest.approx(pw.rotor_idle_w
                                                         + ideal / pw.rotor_efficiency
                                                         + pm.rotor_copper_w(2000.0))
    # servo: mechanical / efficiency + copper loss
    tau, w = 0.2, 10.0
    i = tau / vehicle.wheel.torque_constant
    assert pm.servo_power(tau, w) == pytest.approx(tau * w / pw.servo_efficiency
                                                   + i * i * vehicle.wheel.winding_resistance)


def test_sliding_flat_into_a_wall(vehicle: Vehicle) -> None:
    w = World(boxes=(Box(center=(0.5, 0.0, 0.1), size=(0.1, 1.0, 0.2), name="wall"),))
    p = Plant(vehicle, world=w)
    p.place_airborne((0.0, 0.0, 0.001), velocity=(3.0, 0.0, -0.1))
    p.step(0.5)
    assert mode(p) is Mode.FLAT
    kinds = [e.kind for e in p.events]
    assert kinds == [EventKind.TOUCH_DOWN, EventKind.COLLISION]
    assert p.position()[0] == pytest.approx(0.45 - 0.18, abs=2e-3)
    assert p.velocity()[0] == 0.0


def test_walls_and_world_files(tmp_path: object) -> None:
    from pathlib import Path

    from rqd.drivers.fake.world import load_world, wall

    b = wall((0.0, 0.0), (0.0, 2.0), height=0.3)
    assert b.size[0] == pytest.approx(2.0) and b.yaw == pytest.approx(math.pi / 2)
    assert b.center == pytest.approx((0.0, 1.0, 0.15))
    d = Path(str(tmp_path))
    f = d / "w.toml"
    f.write_text('name = "lab"\n[[boxes]]\ncenter = [1, 0, 0.1]\nsize = [0.2, 0.2, 0.2]\n')
    assert load_world(f).boxes[0].center == (1.0, 0.0, 0.1)
    f.write_text('[[boxes]]\ncenter = [1, 0, 0.1]\nsize = [0.2, -1, 0.2]\n')
    with pytest.raises(ValueError, match=r"boxes\.0\.size\.1"):
        load_world(f)
    with pytest.raises(ValueError, match="not found"):
        load_world(d / "missing.toml")
