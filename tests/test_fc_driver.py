"""The flight-controller driver (MAVSDK) against an ArduCopter-like responder on loopback."""

from __future__ import annotations

import asyncio
import json
import math
import time
from collections.abc import AsyncIterator, Callable, Iterator
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from support.fault_harness import without_extnav
from support.mav_responder import MavResponder

from rqd.config import Config
from rqd.config.links import FlightControllerLink
from rqd.drivers.base import DriverError, DriverTimeout, LinkState
from rqd.drivers.fc import (
    FcCommandError,
    FcDriver,
    LandedState,
    actuator_json,
    enu_to_ned,
    euler_frd_ned_to_flu_enu,
    ned_to_enu,
    parse_ack,
    parse_esc,
    parse_heartbeat,
    preflight_problems,
    quaternion_from_euler,
    wrap_pi,
    yaw_enu_to_ned,
    yaw_ned_to_enu,
)
from rqd.drivers.rotors import RotorDriver

finite = st.floats(-1e3, 1e3, allow_nan=False)


# ---- pure parts -------------------------------------------------------------------------------

@given(v=st.lists(finite, min_size=3, max_size=3))
def test_ned_enu_round_trip(v: list[float]) -> None:
    assert np.allclose(enu_to_ned(ned_to_enu(v)), v)
    assert ned_to_enu([1.0, 2.0, 3.0]).tolist() == [2.0, 1.0, -3.0]


@given(yaw=st.floats(-10.0, 10.0))
def test_yaw_round_trip(yaw: float) -> None:
    assert math.isclose(wrap_pi(yaw_ned_to_enu(yaw_enu_to_ned(yaw)) - yaw), 0.0, abs_tol=1e-9)


def test_attitude_conventions() -> None:
    # heading north (NED yaw 0) is ENU yaw +90 deg; heading east is ENU yaw 0
    assert euler_frd_ned_to_flu_enu(0.0, 0.0, 0.0)[2] == pytest.approx(math.pi / 2)
    assert euler_frd_ned_to_flu_enu(0.0, 0.0, math.pi / 2)[2] == pytest.approx(0.0)
    # nose up is positive FRD pitch, negative FLU pitch (y axis points left)
    r, p, _ = euler_frd_ned_to_flu_enu(0.1, 0.2, 0.0)
    assert (r, p) == pytest.approx((0.1, -0.2))
    q = quaternion_from_euler(0.1, -0.2, 0.3)
    assert float(np.linalg.norm(q)) == pytest.approx(1.0)


def test_parsers_accept_good_and_name_the_bad() -> None:
    hb = parse_heartbeat('{"base_mode":129,"custom_mode":4,"system_status":4,"type":2}')
    assert hb.armed and hb.mode == "GUIDED"
    assert parse_heartbeat('{"base_mode":1,"custom_mode":99,"system_status":3}').mode == "MODE_99"
    esc = parse_esc(json.dumps({"rpm": [1, 2, 3, 4], "voltage": [1580] * 4,
                                "current": [120, 0, 0, 0], "temperature": [30] * 4}))
    assert esc.voltage[0] == pytest.approx(15.8) and esc.current[0] == pytest.approx(1.2)
    assert parse_ack('{"command":187,"result":0}') == (187, 0)
    with pytest.raises(ValueError, match="HEARTBEAT: fields are not JSON"):
        parse_heartbeat("{not json")
    with pytest.raises(ValueError, match=r"HEARTBEAT.custom_mode: expected a number"):
        parse_heartbeat('{"base_mode":1,"custom_mode":"x","system_status":3}')
    with pytest.raises(ValueError, match=r"ESC_TELEMETRY_1_TO_4.rpm: expected 4 numbers"):
        parse_esc('{"rpm":[1,2],"voltage":[0,0,0,0],"current":[0,0,0,0],'
                  '"temperature":[0,0,0,0]}')
    with pytest.raises(ValueError, match="COMMAND_ACK: fields are not a JSON object"):
        parse_ack("[1]")


def test_actuator_command_json(sim_config: Config) -> None:
    d = json.loads(actuator_json(sim_config.links.fc, [0.5, -0.25, 0.0, 1.0]))
    assert d["command"] == 187 and d["target_system"] == 1 and d["target_component"] == 1
    assert [d[f"param{i}"] for i in range(1, 8)] == [0.5, -0.25, 0.0, 1.0, None, None, 0.0]
    for bad, why in (([0.1, 0.2, 0.3], "need 4 values"), ([0.0, 1.5, 0.0, 0.0], "outside"),
                     ([math.nan, 0.0, 0.0, 0.0], "outside")):
        with pytest.raises(ValueError, match=why):
            actuator_json(sim_config.links.fc, bad)


# ---- against the responder ----------------------------------------------------------------------

def _cfg(url: str, **kw: float) -> FlightControllerLink:
    base: dict[str, float] = {"timeout": 0.6, "connect_timeout": 3.0, "command_timeout": 2.5}
    base.update(kw)
    return FlightControllerLink(url=url, **base)  # type: ignore[arg-type]


@pytest.fixture
def responder() -> Iterator[MavResponder]:
    with MavResponder(heartbeat_period=0.1) as r:
        yield r


@pytest.fixture
async def fc(responder: MavResponder) -> AsyncIterator[FcDriver]:
    d = FcDriver(_cfg(responder.url), time.monotonic)
    await d.start()
    await d.wait_state(LinkState.OK, timeout=5.0)
    yield d
    await d.stop()


async def until(pred: Callable[[], bool], timeout: float, what: str) -> None:
    """Poll ``pred`` until true; fail the test naming ``what`` after ``timeout`` [s]."""
    t_end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > t_end:
            pytest.fail(f"timed out waiting for {what}")
        await asyncio.sleep(0.02)


@pytest.mark.realtime
async def test_telemetry_arrives_with_ages_in_enu(fc: FcDriver) -> None:
    tel = fc.telemetry
    await until(lambda: all(m is not None for m in (
        tel.heartbeat, tel.attitude, tel.position_velocity, tel.landed, tel.battery, tel.esc)),
        3.0, "every telemetry kind")
    now = time.monotonic()
    assert tel.attitude is not None and tel.battery is not None and tel.esc is not None
    assert 0.0 <= tel.attitude.age(now) < 1.0
    # responder: ATTITUDE roll 0.01, pitch -0.02, yaw 0.5 rad (NED)
    assert tel.attitude.value.pitch == pytest.approx(0.02, abs=1e-6)
    assert tel.attitude.value.yaw == pytest.approx(math.pi / 2 - 0.5, abs=1e-6)
    assert tel.landed is not None and tel.landed.value is LandedState.ON_GROUND
    assert tel.battery.value.voltage == pytest.approx(15.8, abs=1e-3)
    assert tel.battery.value.consumed_mah == pytest.approx(321.0, abs=0.1)
    assert tel.esc.value.rpm == (10000, 11000, 12000, 13000)
    assert fc.mode == "STABILIZE" and fc.armed is False


@pytest.mark.realtime
async def test_arm_take_off_fly_setpoint_land(fc: FcDriver, responder: MavResponder,
                                              sim_config: Config) -> None:
    tel = fc.telemetry
    await fc.arm()
    await until(lambda: fc.armed is True, 2.0, "armed in the heartbeat")
    await fc.takeoff(1.0)
    await until(lambda: tel.position_velocity is not None
                and tel.position_velocity.value.position[2] > 0.9, 5.0, "1 m altitude")
    assert fc.mode == "GUIDED"
    target = np.array([1.0, -0.5, 1.5])  # ENU
    fc.set_position_target(target, yaw=0.0)
    await fc.start_offboard()
    await until(lambda: tel.position_velocity is not None and float(np.linalg.norm(
        tel.position_velocity.value.position - target)) < 0.1, 5.0, "the position setpoint")
    # the responder got it in NED
    assert responder.state.target == pytest.approx([-0.5, 1.0, -1.5])
    # rotor commands ride the same link and are acked
    rotors = RotorDriver(sim_config.vehicle, sim_config.links.rotors, fc, time.monotonic)
    cmd = rotors.command([1.0, -1.0, 0.5, 0.0])
    assert rotors.tick()
    await until(lambda: fc.actuator_ack() is not None, 2.0, "the DO_SET_ACTUATOR ack")
    assert responder.state.actuator[-1][:4] == pytest.approx(cmd.actuator.tolist(), abs=1e-6)
    assert rotors.health().state is LinkState.OK
    await fc.land()
    await until(lambda: tel.landed is not None and tel.landed.value is LandedState.ON_GROUND
                and fc.armed is False, 6.0, "landed and disarmed")
    assert fc.mode == "LAND"


@pytest.mark.realtime
async def test_mode_change_and_refusal(fc: FcDriver) -> None:
    await fc.set_mode("guided")
    await until(lambda: fc.mode == "GUIDED", 2.0, "GUIDED in the heartbeat")
    with pytest.raises(ValueError, match="unknown ArduCopter mode 'WARP'"):
        await fc.set_mode("WARP")
    with pytest.raises(FcCommandError, match="takeoff refused"):
        await fc.takeoff(1.0)  # not armed: the responder answers FAILED
    assert await fc.probe_actuators() == 0


@pytest.mark.realtime
async def test_unplugged_link_goes_lost_within_timeout_and_comes_back() -> None:
    r = MavResponder(heartbeat_period=0.1).start()
    port = r.port
    d = FcDriver(_cfg(r.url), time.monotonic)
    await d.start()
    try:
        await d.wait_state(LinkState.OK, timeout=5.0)
        r.stop()  # unplug
        await d.wait_state(LinkState.LOST, timeout=3 * d.cfg.timeout + 1.0)
        h = d.health()
        assert h.age is not None and h.age > d.cfg.timeout
        # the state is lost exactly when the last heartbeat is older than the timeout
        assert d.state_at(time.monotonic() - h.age + d.cfg.timeout * 0.99) is not LinkState.LOST
        with pytest.raises(DriverError, match=r"not connected|lost"):
            await until(lambda: not d.connected, 3.0, "the transport closed")
            await d.arm()
        r = MavResponder(heartbeat_period=0.1, port=port).start()  # plug back in
        await d.wait_state(LinkState.OK, timeout=10.0)
        assert d.health().reconnects >= 1
    finally:
        await d.stop()
        r.stop()


@pytest.mark.realtime
async def test_link_comes_back_after_heartbeats_only_stop() -> None:
    """Telemetry flows but HEARTBEAT stops: the link drops after the heartbeat-loss limit;
    when heartbeats return the reconnected link is ok again (a heartbeat from before the
    reconnect must not fail the new connection at once). 1 Hz heartbeats, as ArduPilot's."""
    with MavResponder(heartbeat_period=1.0) as r:
        d = FcDriver(_cfg(r.url), time.monotonic)
        await d.start()
        try:
            await d.wait_state(LinkState.OK, timeout=5.0)
            r.no_heartbeat.set()
            await until(lambda: d.health().reconnects >= 1, 10.0, "the link dropped")
            r.no_heartbeat.clear()
            await until(lambda: d.connected and d.state is LinkState.OK, 20.0, "back")
            await asyncio.sleep(4.0)  # longer than the heartbeat-loss limit: it stays up
            assert d.state is LinkState.OK
        finally:
            await d.stop()


@pytest.mark.realtime
async def test_command_never_acked_is_a_timeout_not_a_hang() -> None:
    with MavResponder(heartbeat_period=0.1, never_ack={400, 176}) as r:
        d = FcDriver(_cfg(r.url, command_timeout=0.6), time.monotonic)
        await d.start()
        try:
            await d.wait_state(LinkState.OK, timeout=5.0)
            t0 = time.monotonic()
            with pytest.raises(DriverTimeout, match="fc: arm") as e:
                await d.arm()
            assert e.value.seconds == 0.6
            with pytest.raises(DriverTimeout, match="fc: set mode GUIDED"):
                await d.set_mode("GUIDED")
            print(f"two unanswered commands gave up after {time.monotonic() - t0:.2f} s")
        finally:
            await d.stop()


@pytest.mark.realtime
async def test_mavsdk_own_timeout_is_reported_as_timeout() -> None:
    with MavResponder(heartbeat_period=0.1, never_ack={21}) as r:
        d = FcDriver(_cfg(r.url, command_timeout=3.0), time.monotonic)
        await d.start()
        try:
            await d.wait_state(LinkState.OK, timeout=5.0)
            with pytest.raises(DriverTimeout, match="no COMMAND_ACK"):
                await d.land()  # MAVSDK gives up after its 4 sends (2 s) first
        finally:
            await d.stop()


async def test_commands_without_link_fail_at_once_and_nothing_there_goes_lost() -> None:
    with MavResponder() as r:
        port = r.port  # a port nobody answers on once it is closed
    d = FcDriver(_cfg(f"udpout://127.0.0.1:{port}", timeout=0.3, connect_timeout=0.5),
                 time.monotonic)
    with pytest.raises(DriverError, match=r"driver not started|not connected"):
        await d.arm()
    await d.start()
    try:
        assert d.state is LinkState.CONNECTING
        with pytest.raises(DriverError, match="not connected"):
            await d.takeoff(1.0)
        d.send_actuators([0.0, 0.0, 0.0, 0.0])  # dropped, counted, no error
        assert d.actuators_dropped == 1
        await d.wait_state(LinkState.LOST, timeout=3.0)
        await until(lambda: d.health().consecutive_failures >= 1, 5.0, "a failed attempt")
        assert "no autopilot heartbeat" in (d.health().last_error or "")
    finally:
        await d.stop()


# ---- against the project's fake flight controller (drivers/fake) on the plant ------------------

@pytest.mark.realtime
@pytest.mark.slow
async def test_against_the_fake_fc_on_the_plant(sim_config: Config) -> None:
    """MAVSDK through the FC driver flies the fake ArduCopter on the plant, drives the rotors
    through DO_SET_ACTUATOR, and sees the link lost when the fake goes away."""
    fake_fc = pytest.importorskip("rqd.drivers.fake.fc")
    fc_link = pytest.importorskip("rqd.drivers.fake.fc_link")
    plant_mod = pytest.importorskip("rqd.drivers.fake.plant")

    plant = plant_mod.Plant(sim_config.vehicle)
    fake = fake_fc.FakeFC(without_extnav(sim_config), plant, now=plant.t)  # no mocap here
    server = fc_link.FcUdpServer(fake)
    runner = fc_link.RealTimeRunner(plant, fake, [server]).start()
    d = FcDriver(sim_config.links.fc.model_copy(update={"url": server.url}), time.monotonic)
    await d.start()
    try:
        tel = d.telemetry
        await d.wait_state(LinkState.OK, timeout=5.0)
        await d.arm()
        await until(lambda: d.armed is True, 3.0, "armed in the heartbeat")
        # rotors: accepted by the fake while armed and landed
        d.send_actuators([0.05, 0.05, 0.05, 0.05])
        await until(lambda: d.actuator_ack() is not None, 2.0, "the DO_SET_ACTUATOR ack")
        ack = d.actuator_ack()
        assert ack is not None and ack.value == 0
        await asyncio.sleep(1.2 * sim_config.links.rotors.actuator_timeout)  # let them lapse
        await d.takeoff(1.0)
        await until(lambda: tel.position_velocity is not None
                    and tel.position_velocity.value.position[2] > 0.9, 10.0, "1 m altitude")
        target = np.array([0.4, 0.2, 1.2])
        d.set_position_target(target, yaw=0.0)
        await d.start_offboard()
        await until(lambda: tel.position_velocity is not None and float(np.linalg.norm(
            tel.position_velocity.value.position - target)) < 0.1, 10.0, "the setpoint")
        await d.land()
        await until(lambda: tel.landed is not None and tel.landed.value is LandedState.ON_GROUND
                    and d.armed is False, 15.0, "landed and disarmed")
        assert runner.error is None
        runner.stop()
        server.close()  # unplug
        await d.wait_state(LinkState.LOST, timeout=3 * d.cfg.timeout + 1.0)
        h = d.health()
        assert h.age is not None and h.age > d.cfg.timeout
    finally:
        await d.stop()
        runner.stop()
        server.close()


def test_preflight_problems_by_parameter_name() -> None:
    good = {"MAV_GCS_SYSID": 245.0, "DISARM_DELAY": 0.0, "FRAME_CLASS": 16.0,
            "EK3_SRC1_POSXY": 3.0}
    assert preflight_problems(good, (4, 7, 0), True) == []
    old = {**{k: v for k, v in good.items() if k != "MAV_GCS_SYSID"}, "SYSID_MYGCS": 245.0}
    assert preflight_problems(old, (4, 5, 7), True) == []  # 4.5 names are fine
    bad = preflight_problems({**good, "DISARM_DELAY": 10.0, "FRAME_CLASS": 1.0}, (4, 7, 0), True)
    assert [b.split(" ")[0] for b in bad] == ["DISARM_DELAY", "FRAME_CLASS"]
    assert "MAV_GCS_SYSID / SYSID_MYGCS: no such parameter" in preflight_problems(
        {k: v for k, v in good.items() if k != "MAV_GCS_SYSID"}, (4, 7, 0), True)[0]
    assert "older than 4.5" in preflight_problems(good, (4, 3, 0), True)[0]
    assert preflight_problems({}, None, False) == []  # not read yet: nothing to say


async def _driver_on_fake(sim_config: Config, **fc_params: float) -> tuple[Any, Any, Any, Any]:
    fake_fc = pytest.importorskip("rqd.drivers.fake.fc")
    fc_link = pytest.importorskip("rqd.drivers.fake.fc_link")
    plant_mod = pytest.importorskip("rqd.drivers.fake.plant")
    cfg = without_extnav(sim_config)
    cfg = cfg.model_copy(update={"fakes": cfg.fakes.model_copy(update={
        "fc_params": {**cfg.fakes.fc_params, **fc_params}})})
    plant = plant_mod.Plant(sim_config.vehicle)
    fake = fake_fc.FakeFC(cfg, plant, now=plant.t)
    server = fc_link.FcUdpServer(fake)
    runner = fc_link.RealTimeRunner(plant, fake, [server]).start()
    d = FcDriver(sim_config.links.fc.model_copy(update={"url": server.url}), time.monotonic)
    await d.start()
    return d, fake, runner, server


@pytest.mark.realtime
@pytest.mark.slow
async def test_streams_preflight_and_arming_against_the_strict_fake(sim_config: Config) -> None:
    """The fake streams only what is asked (as ArduCopter 4.7): the driver asks at connect
    and again after a reboot; it arms from LAND by switching mode first; the FC's refusal
    comes back at once with its PreArm text."""
    d, fake, runner, server = await _driver_on_fake(sim_config, BATT_ARM_VOLT=30.0)
    try:
        await d.wait_state(LinkState.OK, timeout=5.0)
        await until(lambda: d.telemetry.attitude is not None
                    and d.telemetry.position_velocity is not None, 3.0, "the asked streams")
        await until(lambda: d.preflight_complete, 5.0, "the preflight check")
        assert d.preflight == [] and d.telemetry.firmware == (4, 7, 0)
        assert d.telemetry.params["FRAME_CLASS"] == 16
        t0 = time.monotonic()
        with pytest.raises(FcCommandError, match="FAILED: Arm: Battery below minimum"):
            await d.arm()
        assert time.monotonic() - t0 < 1.5  # the FC's answer, not a timeout
        assert d.last_refusal is not None and "Arm: Battery" in d.last_refusal.value
        fake.params["BATT_ARM_VOLT"] = 0.0
        fake.mode = fake_mode("LAND")
        await until(lambda: d.mode == "LAND", 3.0, "LAND in the heartbeat")
        await d.arm()  # LAND is not armable: the driver switches to GUIDED first
        await until(lambda: d.armed is True, 3.0, "armed")
        assert d.mode == "GUIDED"
        await d.disarm()
        await until(lambda: d.armed is False, 3.0, "disarmed")
        asked = d.stream_requests
        fake.reboot(fake.plant.t)  # forgets the intervals
        await until(lambda: d.stream_requests > asked, 6.0, "streams asked again")
        await until(lambda: d.telemetry.attitude is not None
                    and d.telemetry.attitude.age(time.monotonic()) < 0.2, 3.0, "attitude back")
    finally:
        await d.stop()
        runner.stop()
        server.close()


@pytest.mark.realtime
@pytest.mark.slow
async def test_preflight_refuses_arming_by_parameter_name(sim_config: Config) -> None:
    d, fake, runner, server = await _driver_on_fake(sim_config, DISARM_DELAY=10.0)
    try:
        await d.wait_state(LinkState.OK, timeout=5.0)
        await until(lambda: d.preflight_complete, 5.0, "the preflight check")
        assert [p.split(" ")[0] for p in d.preflight] == ["DISARM_DELAY"]
        with pytest.raises(FcCommandError, match="preflight: DISARM_DELAY is 10, must be 0"):
            await d.arm()
        assert not fake.armed
    finally:
        await d.stop()
        runner.stop()
        server.close()


def fake_mode(name: str) -> Any:
    from rqd.drivers.fake.fc import Mode
    return Mode[name]


@pytest.mark.realtime
@pytest.mark.slow
async def test_serial_url_through_a_pseudo_terminal(sim_config: Config) -> None:
    """The Jetson's URL form (serial:///dev/...:921600) against the fake FC on a pty."""
    fake_fc = pytest.importorskip("rqd.drivers.fake.fc")
    fc_link = pytest.importorskip("rqd.drivers.fake.fc_link")
    plant_mod = pytest.importorskip("rqd.drivers.fake.plant")
    plant = plant_mod.Plant(sim_config.vehicle)
    fake = fake_fc.FakeFC(without_extnav(sim_config), plant, now=plant.t)  # no mocap here
    server = fc_link.FcPtyServer(fake)
    assert server.url.startswith("serial:///dev/")
    runner = fc_link.RealTimeRunner(plant, fake, [server]).start()
    d = FcDriver(sim_config.links.fc.model_copy(update={"url": server.url}), time.monotonic)
    await d.start()
    try:
        await d.wait_state(LinkState.OK, timeout=5.0)
        await d.arm()
        await until(lambda: d.armed is True, 3.0, "armed in the heartbeat")
        await d.disarm()
        await until(lambda: d.armed is False, 3.0, "disarmed in the heartbeat")
    finally:
        await d.stop()
        runner.stop()
        server.close()


async def test_missing_serial_device_is_a_clear_error() -> None:
    d = FcDriver(_cfg("serial:///dev/rqd-no-such-tty:921600", timeout=0.3, connect_timeout=0.5),
                 time.monotonic)
    await d.start()
    try:
        await until(lambda: d.health().last_error is not None, 3.0, "a failed attempt")
        assert "cannot open serial:///dev/rqd-no-such-tty:921600" in (d.health().last_error or "")
        await d.wait_state(LinkState.LOST, timeout=2.0)
    finally:
        await d.stop()


async def test_an_open_that_outlives_its_deadline_is_destroyed_not_leaked(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """MAVSDK taking longer to open than the connect deadline (a loaded host): the connect
    gives up, and the Mavsdk the pool thread finishes building afterwards is destroyed by the
    driver, on the driver's thread, instead of being left to the garbage collector (whose
    call of its destructor aborted a CI run)."""
    import threading

    import mavsdk

    made: list[SlowMavsdk] = []

    class SlowMavsdk:
        def __init__(self, _conf: object) -> None:
            time.sleep(0.4)
            self.destroyed_on: str | None = None
            made.append(self)

        def add_any_connection_with_handle(self, _url: str) -> None:
            pass

        def destroy(self) -> None:
            assert self.destroyed_on is None, "destroyed twice"
            self.destroyed_on = threading.current_thread().name

    monkeypatch.setattr(mavsdk, "Mavsdk", SlowMavsdk)
    d = FcDriver(_cfg("udpin://127.0.0.1:1", timeout=0.3, connect_timeout=0.2), time.monotonic)
    await d.start()
    try:
        await until(lambda: len(made) >= 2, 5.0, "two slow opens")
        await until(lambda: made[0].destroyed_on is not None, 2.0, "the first destroyed")
        assert "timeout" in (d.health().last_error or "").lower() or \
            "given up" in (d.health().last_error or "")
    finally:
        await d.stop()
    await asyncio.sleep(0.6)  # a build still running when stop() returned finishes
    assert made and all(m.destroyed_on is not None for m in made)
    assert all(m.destroyed_on != threading.main_thread().name for m in made)
