"""Rotor command chain: thrust -> speed -> DShot -> 3D band -> actuator value, and back."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rqd.config import Config
from rqd.config.vehicle import Vehicle
from rqd.controllers import dshot as ds
from rqd.controllers import rotor as rm
from rqd.drivers.base import LinkState, Measurement
from rqd.drivers.pwm import PWM_SPAN, dshot3d_from_pwm
from rqd.drivers.rotors import (
    RotorDriver,
    actuator_from_dshot3d,
    dshot3d_from_actuator,
    pwm_from_actuator,
    rotor_command,
    rotor_command_vector,
    speed_from_actuator,
)


def _with_band(v: Vehicle, band: str) -> Vehicle:
    return v.model_copy(update={"dshot": v.dshot.model_copy(update={"forward_band": band})})


def test_ardupilot_pwm_to_dshot3d_rule() -> None:
    # ArduPilot RCOutput for SERVO_BLH_3DMASK outputs: 1500 stop, above low band, below high
    pwm = [0, 1500, 1501, 1502, 1750, 1999, 2000, 2100, 1499, 1498, 1250, 1001, 1000, 900]
    want = [0, 0, 50, 52, 548, 1046, 1047, 1047, 1049, 1051, 1547, 2045, 2047, 2047]
    assert dshot3d_from_pwm(pwm).tolist() == want


def test_pwm_side_follows_forward_band(vehicle: Vehicle) -> None:
    hi, lo = _with_band(vehicle, "high"), _with_band(vehicle, "low")
    assert pwm_from_actuator(hi.dshot, [1.0, -1.0, 0.0, 0.5]).tolist() == [1000, 2000, 1500, 1250]
    assert pwm_from_actuator(lo.dshot, [1.0, -1.0, 0.0, 0.5]).tolist() == [2000, 1000, 1500, 1750]
    # forward spin lands in the configured forward band either way
    for v in (hi, lo):
        u, rev = ds.from_3d(v.dshot, dshot3d_from_actuator(v.dshot, [0.7, -0.7]))
        assert rev.tolist() == [False, True]
        assert np.all(u > ds.DSHOT_MIN)


@given(k=st.integers(-PWM_SPAN, PWM_SPAN), band=st.sampled_from(["high", "low"]))
def test_actuator_grid_is_exact_inverse(vehicle: Vehicle, k: int, band: str) -> None:
    v = _with_band(vehicle, band)
    a = k / PWM_SPAN
    v3 = dshot3d_from_actuator(v.dshot, a)
    assert float(actuator_from_dshot3d(v.dshot, v3)) == pytest.approx(a, abs=1e-12)
    assert (int(v3) == 0) == (k == 0)


@given(val=st.integers(ds.DSHOT_MIN, ds.DSHOT_MAX), band=st.sampled_from(["high", "low"]))
def test_3d_value_round_trip_within_one_step(vehicle: Vehicle, val: int, band: str) -> None:
    v = _with_band(vehicle, band)
    back = int(dshot3d_from_actuator(v.dshot, actuator_from_dshot3d(v.dshot, val)))
    same_band = (back >= ds.BAND_HIGH[0]) == (val >= ds.BAND_HIGH[0])
    assert same_band
    # ArduPilot reaches every other band step; the slowest step goes to the first PWM step
    assert abs(back - val) <= 2


def _slope(v: Vehicle, w: np.ndarray) -> np.ndarray:
    """dw/dU of Eq. 2 at the throttle that gives |w|."""
    u = ds.dshot_from_speed(v.dshot, w).value.astype(float)
    return np.abs(2 * v.dshot.p1 * u + v.dshot.p2)


@settings(max_examples=200)
@given(frac=st.lists(st.floats(-1.0, 1.0, allow_nan=False), min_size=4, max_size=4),
       band=st.sampled_from(["high", "low"]))
def test_thrust_round_trip_in_range(vehicle: Vehicle, frac: list[float], band: str) -> None:
    veh = _with_band(vehicle, band)
    r = veh.rotor
    f_lo = float(rm.thrust(r, ds.speed_from_dshot(veh.dshot, 60)))  # safely above DShot's floor
    w_top = ds.speed_max(veh.dshot) * 0.98
    f_hi, f_rev = min(r.thrust_max, r.k_f * w_top**2), min(r.thrust_rev_max, r.k_f_rev * w_top**2)
    f = np.array([x * f_hi if x >= 0 else x * f_rev for x in frac])
    f = np.where(np.abs(f) < f_lo, 0.0, f)
    cmd = rotor_command(veh, f)
    assert not cmd.any_saturated
    assert np.all(np.sign(cmd.actuator) == np.sign(f))
    assert np.all(np.abs(cmd.actuator) <= 1.0)
    want = rm.speed_for_thrust(r, f).omega
    # quantisation: one PWM step is two band steps, about 4 normal-mode throttle units
    tol = 5.0 * _slope(veh, want)
    assert np.all(np.abs(cmd.omega - want) <= tol + 1e-9)
    assert np.allclose(cmd.omega, speed_from_actuator(veh, cmd.actuator))
    assert np.allclose(cmd.thrust, rm.thrust(r, cmd.omega))


@given(f=st.floats(1.0, 1e6), neg=st.booleans())
def test_thrust_beyond_limits_is_flagged_and_clipped(vehicle: Vehicle, f: float,
                                                     neg: bool) -> None:
    r = vehicle.rotor
    demand = -(r.thrust_rev_max + f) if neg else r.thrust_max + f
    cmd = rotor_command(vehicle, [demand, 0.0, 0.0, 0.0])
    assert cmd.thrust_saturated.tolist() == [True, False, False, False]
    assert cmd.any_saturated
    assert np.sign(cmd.actuator[0]) == (-1 if neg else 1)
    limit = r.thrust_rev_max if neg else r.thrust_max
    assert abs(cmd.thrust[0]) <= limit * 1.01


def test_non_finite_demand_stops_and_flags(vehicle: Vehicle) -> None:
    cmd = rotor_command(vehicle, [np.nan, np.inf, -np.inf, 1.0])
    assert cmd.actuator[:3].tolist() == [0.0, 0.0, 0.0]
    assert cmd.thrust_saturated.tolist() == [True, True, True, False]
    assert cmd.dshot3d[:3].tolist() == [0, 0, 0]


def test_speed_beyond_dshot_is_flagged(vehicle: Vehicle) -> None:
    top = float(rm.thrust(vehicle.rotor, ds.speed_max(vehicle.dshot)))
    tiny = float(rm.thrust(vehicle.rotor, ds.speed_from_dshot(vehicle.dshot, 48))) / 4
    cmd = rotor_command(vehicle, [top * 1.05, tiny, 0.0, 0.0])
    # one truth for thrust: thrust_max is k_f at DShot's top speed, so a demand past the top
    # is a thrust saturation and the speed it asks for is the top one
    assert vehicle.rotor.thrust_max == pytest.approx(top)
    assert cmd.thrust_saturated[0]
    assert cmd.speed_saturated.tolist()[1:] == [True, False, False]
    assert abs(cmd.actuator[0]) == 1.0


def test_wrong_length_is_refused(vehicle: Vehicle) -> None:
    with pytest.raises(ValueError, match="need 4 thrust demands, got 3"):
        rotor_command(vehicle, [1.0, 2.0, 3.0])


def test_hover_command(sim_config: Config) -> None:
    v = sim_config.vehicle
    cmd = rotor_command(v, [v.weight / 4] * 4)
    assert not cmd.any_saturated
    assert cmd.thrust.sum() == pytest.approx(v.weight, rel=0.02)
    assert np.all(cmd.actuator > 0)


# ---- driver part ------------------------------------------------------------------------

class Sink:
    def __init__(self) -> None:
        self.sent: list[list[float]] = []
        self.ack: Measurement[int] | None = None
        self.sent_at: float | None = None
        self.now = 0.0
        self.armed: bool | None = True

    def send_actuators(self, values: Sequence[float]) -> None:
        self.sent.append(list(values))
        self.sent_at = self.now

    def actuator_ack(self) -> Measurement[int] | None:
        return self.ack

    def actuator_sent(self) -> float | None:
        return self.sent_at


def test_driver_sends_fresh_commands_only(sim_config: Config) -> None:
    sink = Sink()
    drv = RotorDriver(sim_config.vehicle, sim_config.links.rotors, sink, lambda: sink.now)
    assert not drv.tick()  # nothing commanded yet: nothing sent
    cmd = drv.command([1.0, -1.0, 0.0, 2.0])
    assert drv.tick()
    assert sink.sent[-1] == cmd.actuator.tolist()
    sink.now = sim_config.links.rotors.actuator_timeout * 1.01
    assert not drv.tick()  # stale: let the flight controller's timeout stop the rotors
    drv.stop_rotors()
    assert sink.sent[-1] == [0.0, 0.0, 0.0, 0.0]


@pytest.mark.parametrize("armed", [False, None])
def test_driver_sends_nothing_while_disarmed(sim_config: Config, armed: bool | None) -> None:
    """Disarmed (or before the FC's first heartbeat) no rotor command goes out, not even a
    stop: the FC's mixer holds zero thrust by itself (INSTALL.md)."""
    sink = Sink()
    sink.armed = armed
    drv = RotorDriver(sim_config.vehicle, sim_config.links.rotors, sink, lambda: sink.now)
    drv.command([1.0, 1.0, 1.0, 1.0])
    assert not drv.tick()
    drv.stop_rotors()
    assert sink.sent == [] and drv.sent == 0
    sink.armed = True
    assert drv.tick() and len(sink.sent) == 1


def test_driver_health_from_acks(sim_config: Config) -> None:
    sink = Sink()
    lk = sim_config.links.rotors
    drv = RotorDriver(sim_config.vehicle, lk, sink, lambda: sink.now)
    drv._started_at = 0.0
    assert drv.health().state is LinkState.CONNECTING
    drv.command([0.0] * 4)
    drv.tick()
    sink.now = 0.01
    sink.ack = Measurement(0, 0.01)
    assert drv.health().state is LinkState.OK
    sink.ack = Measurement(2, 0.02)  # denied by the script
    h = drv.health()
    assert h.state is LinkState.DEGRADED and "refused" in (h.last_error or "")
    # commands keep going out but acks stop: lost
    sink.ack = Measurement(0, 0.02)
    sink.now = 0.02 + lk.ack_timeout * 2
    sink.sent_at = sink.now
    assert drv.health().state is LinkState.LOST


# ---- through the fake flight controller onto the plant ----------------------------------------

def test_yaw_couple_on_the_plant_through_the_fake_fc(sim_config: Config) -> None:
    """Thrusts for a rolling yaw couple -> actuator values -> the fake FC's DO_SET_ACTUATOR
    handling -> the plant's rotor speeds: the couple the plant makes is the demanded one."""
    fake_fc = pytest.importorskip("rqd.drivers.fake.fc")
    plant_mod = pytest.importorskip("rqd.drivers.fake.plant")
    from pymavlink.dialects.v20 import ardupilotmega as mav

    from rqd.controllers.mixer import rolling_wrench

    v = sim_config.vehicle
    plant = plant_mod.Plant(v)
    fc = fake_fc.FakeFC(sim_config, plant, now=plant.t)

    def command_long(cmd: int, *p: float) -> object:
        q = [*p, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        return mav.MAVLink_command_long_message(1, 1, cmd, 0, *q)

    acks = fc.handle(command_long(400, 1.0, 21196.0), plant.t, (245, 191))  # force-arm
    assert acks[0].result == 0
    sink = Sink()
    drv = RotorDriver(v, sim_config.links.rotors, sink, lambda: plant.t)
    # a couple with no net sideways force: F1 + F2 = -(F3 + F4) = 1.2 N
    demand = np.array([0.7, 0.5, -0.6, -0.6])
    dt = 0.001
    for k in range(400):  # 0.4 s: many motor time constants, commands refreshed at 50 Hz
        if k % 20 == 0:
            drv.command(demand)
            assert drv.tick()
            values = sink.sent[-1]
            acks = fc.handle(command_long(187, *values, math.nan, math.nan, 0.0), plant.t,
                             (245, 191))
            assert acks[0].result == 0
        fc.tick(plant.t)
        plant.step(dt)
    got = rolling_wrench(v, rm.thrust(v.rotor, plant.rotor_speeds()))[0]
    want = rolling_wrench(v, demand)[0]
    assert got == pytest.approx(want, rel=0.02)


_DEMAND = st.one_of(st.floats(-20.0, 20.0), st.floats(-1e-3, 1e-3),
                    st.sampled_from([0.0, -0.0, math.nan, math.inf, -math.inf, 1e9, -1e9]))


@settings(max_examples=300, deadline=None)
@given(f=st.lists(_DEMAND, min_size=4, max_size=4), band=st.sampled_from(["high", "low"]))
def test_float_chain_equals_vector_chain(vehicle: Vehicle, f: list[float], band: str) -> None:
    """rotor_command's per-rotor float path gives exactly what the vector functions give."""
    veh = _with_band(vehicle, band)
    fast, ref = rotor_command(veh, f), rotor_command_vector(veh, f)
    for name in ("actuator", "dshot", "dshot3d", "omega", "thrust", "thrust_saturated",
                 "speed_saturated"):
        got, want = getattr(fast, name), getattr(ref, name)
        assert got.dtype.kind == want.dtype.kind, name
        assert got.tolist() == want.tolist(), name
    assert np.array_equal(fast.thrust_demand, ref.thrust_demand, equal_nan=True)
