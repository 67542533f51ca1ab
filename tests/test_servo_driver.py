"""The servo driver against the fake servo, over python-can's virtual bus and socketcand."""

from __future__ import annotations

import asyncio
import itertools
import math
import threading
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass

import can
import pytest
from support.servo_support import WheelPlant, free_port

from rqd.config import Config
from rqd.config.links import ServoLink
from rqd.controllers import wheel as gear
from rqd.drivers import odrive, rmdx
from rqd.drivers.base import Backoff, Driver, DriverTimeout, LinkState, Measurement, deadline
from rqd.drivers.fake.servo import FakeOdrive, FakeRmdx
from rqd.drivers.fake.socketcand import DeviceHost, SocketcandServer, VirtualBridge
from rqd.drivers.servo import ServoDriver

_chan = itertools.count()


class Recorder:
    """Wraps a device and records every frame it receives (with the time)."""

    def __init__(self, device: FakeRmdx | FakeOdrive) -> None:
        self.device = device
        self.frames: list[tuple[float, int, bytes]] = []
        self.lock = threading.Lock()

    def handle(self, can_id: int, data: bytes, now: float) -> list[tuple[int, bytes]]:
        with self.lock:
            self.frames.append((time.monotonic(), can_id, bytes(data)))
        return self.device.handle(can_id, data, now)

    def tick(self, now: float) -> list[tuple[int, bytes]]:
        return self.device.tick(now)

    def since(self, t: float) -> list[tuple[int, bytes]]:
        with self.lock:
            return [(c, d) for ts, c, d in self.frames if ts >= t]


@dataclass
class Rig:
    link: ServoLink
    plant: WheelPlant
    device: FakeRmdx | FakeOdrive
    rec: Recorder
    host: DeviceHost
    server: SocketcandServer | None
    driver: ServoDriver


def _make(cfg: Config, interface: str, protocol: str = "rmdx", **drv: object
          ) -> tuple[Rig, SocketcandServer | VirtualBridge]:
    wheel = cfg.vehicle.wheel
    plant = WheelPlant(wheel)
    device: FakeRmdx | FakeOdrive = (FakeRmdx(1, wheel, plant) if protocol == "rmdx"
                                     else FakeOdrive(1, wheel, plant))
    rec = Recorder(device)
    host = DeviceHost(rec, plant_step=plant.step)
    if interface == "socketcand":
        port = free_port()
        transport: SocketcandServer | VirtualBridge = SocketcandServer(host, port=port)
        link = cfg.links.servo.model_copy(update={"interface": "socketcand", "port": port,
                                                  "protocol": protocol})
    else:
        ch = f"servo-test-{next(_chan)}"
        transport = VirtualBridge(host, ch)
        link = cfg.links.servo.model_copy(update={"interface": "virtual", "channel": ch,
                                                  "protocol": protocol})
    transport.start()
    kw: dict[str, object] = {"backoff": Backoff(0.02, 2.0, 0.2), "connect_timeout": 1.0}
    kw.update(drv)
    driver = ServoDriver(link, wheel, **kw)  # type: ignore[arg-type]
    server = transport if isinstance(transport, SocketcandServer) else None
    return Rig(link, plant, device, rec, host, server, driver), transport


@pytest.fixture(params=["virtual", "socketcand"])
async def rig(request: pytest.FixtureRequest, sim_config: Config) -> AsyncIterator[Rig]:
    r, transport = _make(sim_config, request.param)
    await r.driver.start()
    try:
        await r.driver.wait_state(LinkState.OK, timeout=3.0)
        yield r
    finally:
        await r.driver.stop()
        transport.stop()


async def _hold(cmd: object, seconds: float, period: float = 0.02) -> None:
    """Call ``cmd()`` every ``period`` for ``seconds`` (as the control loop would)."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        cmd()  # type: ignore[operator]
        await asyncio.sleep(period)


async def test_spins_wheel_to_commanded_speed(rig: Rig) -> None:
    target = 3.0  # rad/s at the wheel
    res = rig.driver.command_speed(target)
    assert res.sent and not res.saturated and res.value == pytest.approx(target)
    await _hold(lambda: rig.driver.command_speed(target), 1.0)
    assert rig.plant.omega_w == pytest.approx(target, rel=0.03)
    tel = rig.driver.telemetry
    assert tel.wheel_speed is not None
    assert tel.wheel_speed.value == pytest.approx(target, rel=0.03)
    assert tel.wheel_speed.age(rig.driver.clock()) < 0.1
    assert tel.temperature is not None and tel.voltage is not None
    assert tel.voltage.value == pytest.approx(rig.plant.voltage, abs=0.1)
    assert tel.errors is not None and tel.errors.value == 0
    assert rig.driver.comm_loss_acked == rig.link.comm_loss_timeout_ms


async def test_holds_a_torque(rig: Rig) -> None:
    tau_w = 0.3  # N m at the wheel, against an equal load so the wheel stays slow
    rig.plant.external = -tau_w
    res = rig.driver.command_torque(tau_w)
    assert res.sent and res.value == pytest.approx(tau_w)
    await _hold(lambda: rig.driver.command_torque(tau_w), 0.5)
    applied = gear.wheel_torque(rig.driver.wheel, rig.plant.tau_s)
    assert applied == pytest.approx(tau_w, rel=0.01)
    tel = rig.driver.telemetry
    assert tel.wheel_torque is not None and tel.current is not None
    # iq travels in 0.01 A steps
    assert tel.wheel_torque.value == pytest.approx(tau_w, abs=0.002)
    assert tel.current.value == pytest.approx(
        gear.current_for_torque(rig.driver.wheel, gear.servo_torque(rig.driver.wheel, tau_w)),
        abs=0.011)


async def test_torque_saturates_and_says_so(rig: Rig) -> None:
    res = rig.driver.command_torque(100.0)
    assert res.sent and res.saturated
    lim = gear.wheel_torque(rig.driver.wheel, gear.servo_torque_limit(rig.driver.wheel))
    assert res.value == pytest.approx(lim)
    assert not rig.driver.command_torque(math.nan).sent


async def test_each_frame_sent_matches_the_protocol(sim_config: Config) -> None:
    r, transport = _make(sim_config, "virtual")
    wheel = sim_config.vehicle.wheel
    await r.driver.start()
    try:
        await r.driver.wait_state(LinkState.OK, timeout=3.0)
        t0 = time.monotonic()
        r.driver.enable()
        r.driver.command_speed(2.5)
        r.driver.command_torque(-0.4)
        r.driver.disable()
        await asyncio.sleep(0.1)
    finally:
        await r.driver.stop()
        transport.stop()
    frames = r.rec.frames
    # every frame: to 0x141, DLC 8
    assert all(c == 0x141 and len(d) == 8 for _, c, d in frames)
    # first thing on a connection: the comm-loss protection in ms
    _, _, first = frames[0]
    assert first[0] == 0xB3
    assert int.from_bytes(first[4:8], "little") == r.link.comm_loss_timeout_ms > 0
    assert first[1:4] == bytes(3)
    later = [(c, d) for ts, c, d in frames if ts >= t0]
    cmds = [d for _, d in later if d[0] not in (0x9C, 0x9A)]
    assert [d[0] for d in cmds[:4]] == [0x81, 0xA2, 0xA1, 0x80]
    # 0xA2: int32 0.01 deg/s at the shaft = wheel speed * gear ratio
    dps100 = int.from_bytes(cmds[1][4:8], "little", signed=True)
    assert dps100 == round(math.degrees(2.5 * wheel.gear_ratio) * 100)
    # 0xA1: int16 iq in 0.01 A, iq = tau_w / (eta i) / k_t
    iq = int.from_bytes(cmds[2][4:6], "little", signed=True) * 0.01
    assert iq == pytest.approx(-0.4 / (wheel.gear_efficiency * wheel.gear_ratio)
                               / wheel.torque_constant, abs=0.006)
    assert cmds[1][1:4] == bytes(3) and cmds[2][1:4] == bytes(3) and cmds[2][6:] == bytes(2)
    # polls: 0x9C all zero, 0x9A all zero
    polls = [d for _, d in later if d[0] in (0x9C, 0x9A)]
    assert polls and all(d[1:] == bytes(7) for d in polls)
    assert any(d[0] == 0x9A for _, _, d in frames)


async def test_silent_motor_goes_lost_within_timeout(rig: Rig) -> None:
    await _hold(lambda: rig.driver.command_speed(1.0), 0.1)
    await rig.driver.wait_state(LinkState.OK, timeout=2.0)
    rig.host.faults.silent = True
    t_silent = rig.driver.clock()
    await rig.driver.wait_state(LinkState.LOST, timeout=3.0)
    h = rig.driver.health()
    last_good = t_silent - (h.age or 0.0) + (rig.driver.clock() - t_silent)
    assert last_good <= t_silent + 0.05
    # the state is a function of the clock: lost exactly once the timeout has passed
    assert rig.driver.state_at(t_silent + rig.link.timeout + 0.01) is LinkState.LOST
    assert rig.driver.state_at(t_silent) is not LinkState.LOST
    rig.host.faults.silent = False
    await rig.driver.wait_state(LinkState.OK, LinkState.DEGRADED, timeout=5.0)


async def test_garbage_frames_are_counted_not_fatal(sim_config: Config) -> None:
    r, transport = _make(sim_config, "virtual")
    await r.driver.start()
    inject = can.Bus(interface="virtual", channel=r.link.channel)
    try:
        await r.driver.wait_state(LinkState.OK, timeout=3.0)
        bad = [bytes([0x55]) + bytes(7), bytes([0x9C, 1, 2]), b"", bytes([0xA1] * 8)[:5]]
        for d in bad:
            inject.send(can.Message(arbitration_id=0x241, data=d, is_extended_id=False))
        inject.send(can.Message(arbitration_id=0x242, data=bytes(8), is_extended_id=False))
        inject.send(can.Message(arbitration_id=0x241, data=bytes(8), is_extended_id=True))
        await asyncio.sleep(0.03)
        assert r.driver.bad_frames == len(bad)
        h = r.driver.health()
        assert h.errors >= len(bad) and "0x241" in (h.last_error or "")
        assert r.driver.state is LinkState.DEGRADED  # errors within the timeout window
        await _hold(lambda: r.driver.command_speed(2.0), 0.6)
        assert r.plant.omega_w == pytest.approx(2.0, rel=0.05)
        await r.driver.wait_state(LinkState.OK, timeout=2.0)
    finally:
        inject.shutdown()
        await r.driver.stop()
        transport.stop()


async def test_bus_error_frame_is_surfaced(sim_config: Config) -> None:
    r, transport = _make(sim_config, "socketcand")
    await r.driver.start()
    try:
        await r.driver.wait_state(LinkState.OK, timeout=3.0)
        assert r.server is not None
        r.server.send_error_frame(0x004)
        await asyncio.sleep(0.1)
        assert r.driver.bus_errors == 1
        assert "error frame" in (r.driver.health().last_error or "")
    finally:
        await r.driver.stop()
        transport.stop()


async def test_server_restart_recovers_without_stale_commands(sim_config: Config) -> None:
    r, transport = _make(sim_config, "socketcand")
    assert r.server is not None
    await r.driver.start()
    try:
        await r.driver.wait_state(LinkState.OK, timeout=3.0)
        await _hold(lambda: r.driver.command_speed(2.0), 0.3)
        r.server.stop()
        stale = 7.0
        refused = 0
        for _ in range(20):  # commands while the link dies: queued on the dead link or refused
            refused += not r.driver.command_speed(stale).sent
            await asyncio.sleep(0.01)
        await r.driver.wait_state(LinkState.LOST, timeout=3.0)
        assert not r.driver.command_speed(stale).sent
        assert refused > 0
        t_back = time.monotonic()
        r.server.start()
        await r.driver.wait_state(LinkState.OK, timeout=5.0)
        assert r.driver.health().reconnects >= 1
        await asyncio.sleep(0.1)
        after = r.rec.since(t_back)
        stale_dps = round(math.degrees(stale * sim_config.vehicle.wheel.gear_ratio) * 100)
        speeds = [int.from_bytes(d[4:8], "little", signed=True)
                  for _, d in after if d[0] == rmdx.CMD_SPEED]
        assert stale_dps not in speeds
        assert after[0][1][0] == rmdx.CMD_COMM_LOSS  # the new connection starts with 0xB3
        # and the link works again
        await _hold(lambda: r.driver.command_speed(1.5), 0.8)
        assert r.plant.omega_w == pytest.approx(1.5, rel=0.05)
    finally:
        await r.driver.stop()
        transport.stop()


async def test_server_that_never_greets_times_out(sim_config: Config) -> None:
    r, transport = _make(sim_config, "socketcand", connect_timeout=0.3, lockout_after=0)
    assert r.server is not None
    r.server.stop()
    r.server.greet = False
    r.server.start()
    await r.driver.start()
    try:
        await asyncio.sleep(0.8)
        h = r.driver.health()
        assert h.state is LinkState.LOST
        assert "greeting" in (h.last_error or "")
        assert h.reconnects >= 1
    finally:
        await r.driver.stop()
        transport.stop()


async def test_locks_out_after_repeated_failures(sim_config: Config) -> None:
    link = sim_config.links.servo.model_copy(update={"port": free_port()})
    d = ServoDriver(link, sim_config.vehicle.wheel, backoff=Backoff(0.01, 1.0, 0.01),
                    lockout_after=3, connect_timeout=0.5)
    await d.start()
    try:
        await d.wait_state(LinkState.LOCKED_OUT, timeout=3.0)
        h = d.health()
        assert h.consecutive_failures == 3 and h.reconnects == 2
        assert not d.command_speed(1.0).sent
        with pytest.raises(DriverTimeout, match="waiting for ok"):
            await d.wait_state(LinkState.OK, timeout=0.05)
    finally:
        await d.stop()


async def test_odrive_backend_spins_the_fake_odrive(sim_config: Config) -> None:
    r, transport = _make(sim_config, "virtual", protocol="odrive")
    await r.driver.start()
    try:
        await r.driver.wait_state(LinkState.OK, timeout=3.0)
        r.driver.enable()
        await _hold(lambda: r.driver.command_speed(2.0), 1.0)
        assert r.plant.omega_w == pytest.approx(2.0, rel=0.03)
        tel = r.driver.telemetry
        assert tel.wheel_speed is not None and tel.wheel_speed.value == pytest.approx(2.0,
                                                                                     rel=0.03)
        cmds = {odrive.split_id(c)[1] for _, c, _ in r.rec.frames}
        assert {odrive.CMD_SET_AXIS_STATE, odrive.CMD_SET_INPUT_VEL,
                odrive.CMD_SET_CONTROLLER_MODE} <= cmds
    finally:
        await r.driver.stop()
        transport.stop()


# ---- the driver base (drivers/base.py) on an in-memory transport ------------------------------
class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class MemoryDriver(Driver):
    """A transport that fails ``fail`` times, then serves until told to break."""

    def __init__(self, clock: FakeClock, fail: int, **kw: object) -> None:
        super().__init__("mem", clock, timeout=0.5, **kw)  # type: ignore[arg-type]
        self.fail = fail
        self.attempts = 0
        self.broken = asyncio.Event()
        self.closed = 0

    async def _connect(self) -> None:
        self.attempts += 1
        if self.attempts <= self.fail:
            raise ConnectionRefusedError("nobody there")

    async def _serve(self) -> None:
        self._mark_good()
        await self.broken.wait()
        self.broken.clear()
        raise OSError("cable pulled")

    async def _close(self) -> None:
        self.closed += 1


def test_backoff_and_measurement() -> None:
    b = Backoff(0.1, 2.0, 0.5)
    assert [b.delay(n) for n in range(5)] == [0.0, 0.1, 0.2, 0.4, 0.5]
    m = Measurement(3.0, 10.0)
    assert m.age(10.25) == pytest.approx(0.25) and m.age(9.0) == 0.0


async def test_deadline_names_what_timed_out() -> None:
    with pytest.raises(DriverTimeout, match=r"reading the moon: no result within 0.01 s") as e:
        await deadline(asyncio.sleep(1.0), 0.01, "reading the moon")
    assert e.value.what == "reading the moon" and isinstance(e.value, TimeoutError)
    assert await deadline(asyncio.sleep(0, result=5), 1.0, "x") == 5


async def test_state_follows_the_clock_and_counters() -> None:
    clk = FakeClock()
    d = MemoryDriver(clk, fail=2, backoff=Backoff(0.001, 1.0, 0.001), lockout_after=5)
    assert d.state_at(clk.t) is LinkState.CONNECTING
    await d.start()
    try:
        await d.wait_state(LinkState.DEGRADED, timeout=2.0)  # up, but errors just now
        h = d.health()
        assert (h.reconnects, h.errors, h.consecutive_failures) == (2, 2, 0)
        assert "nobody there" in (h.last_error or "")
        clk.t += 0.6
        assert d.state_at(clk.t) is LinkState.LOST  # silent longer than the timeout
        d._mark_good()
        assert d.state_at(clk.t) is LinkState.OK  # errors older than the timeout, fresh message
        clk.t += 0.3
        assert d.state_at(clk.t) is LinkState.DEGRADED  # older than half the timeout
        clk.t += 0.21
        assert d.state_at(clk.t) is LinkState.LOST
        g = d.generation
        d.broken.set()
        while d.generation == g:
            await asyncio.sleep(0.001)
        assert d.health().reconnects == 3
        assert "cable pulled" in (d.health().last_error or "")
    finally:
        await d.stop()
    assert d.closed >= 1


async def test_lockout_and_reset() -> None:
    clk = FakeClock()
    d = MemoryDriver(clk, fail=3, backoff=Backoff(0.001, 1.0, 0.001), lockout_after=3)
    await d.start()
    try:
        await d.wait_state(LinkState.LOCKED_OUT, timeout=2.0)
        assert d.attempts == 3
        await asyncio.sleep(0.05)
        assert d.attempts == 3  # no retry while locked out
        d.reset_lockout()
        await d.wait_state(LinkState.OK, LinkState.DEGRADED, timeout=2.0)
        assert d.attempts == 4
    finally:
        await d.stop()


async def test_never_answering_device_is_lost_after_timeout() -> None:
    clk = FakeClock()
    d = MemoryDriver(clk, fail=1000, backoff=Backoff(0.001, 1.0, 0.001), lockout_after=0)
    await d.start()
    try:
        assert d.state_at(clk.t) is LinkState.CONNECTING
        clk.t += 0.51
        assert d.state_at(clk.t) is LinkState.LOST
    finally:
        await d.stop()


class _SpinningBus:
    """What the socketcand client does after the server went away: recv returns at once."""

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        pass

    def shutdown(self) -> None:
        pass


async def test_spinning_recv_is_a_dead_connection() -> None:
    from rqd.drivers.servo import _Link

    link = _Link(_SpinningBus(), asyncio.get_running_loop(), 0.005,  # type: ignore[arg-type]
                 lambda _l, _m: None)
    link.start()
    try:
        why = await deadline(link.fatal, 2.0, "spin detection")
        assert "recv returns at once" in why
    finally:
        link.close()


async def test_bus_off_error_frame_drops_and_recovers(sim_config: Config) -> None:
    r, transport = _make(sim_config, "virtual")
    await r.driver.start()
    inject = can.Bus(interface="virtual", channel=r.link.channel)
    try:
        await r.driver.wait_state(LinkState.OK, timeout=3.0)
        g = r.driver.generation
        inject.send(can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8)))

        async def recovered() -> None:
            while r.driver.generation == g or not r.driver.connected:
                await asyncio.sleep(0.005)
        await deadline(recovered(), 3.0, "recovery after bus off")
        assert r.driver.bus_errors == 1 and r.driver.health().reconnects >= 1
        assert "bus off" in (r.driver.health().last_error or "")
        await r.driver.wait_state(LinkState.OK, timeout=3.0)
    finally:
        inject.shutdown()
        await r.driver.stop()
        transport.stop()


def test_no_thread_left_behind() -> None:
    """Runs last in this module: every rig above cleaned up its threads."""
    time.sleep(0.3)
    names = [t.name for t in threading.enumerate()]
    assert not [n for n in names if n.startswith(("servo-rx", "servo-tx", "fake-"))], names
