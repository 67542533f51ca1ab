"""The wheel servomotor driver: RMD-X V3 (primary) or ODrive CANSimple over python-can.

One interface whatever ``cfg.links.servo.protocol`` says:

- :meth:`ServoDriver.enable` / :meth:`ServoDriver.disable`;
- :meth:`ServoDriver.command_torque`: torque [N m] at the WHEEL, converted through the gear
  model (``rqd.controllers.wheel``) to servo torque and, for RMD-X, through k_t to iq;
- :meth:`ServoDriver.command_speed`: wheel speed [rad/s];
- :attr:`ServoDriver.telemetry`: wheel and servo speed, current, wheel torque estimate,
  temperature, error bits, voltage and shaft angle, each a timestamped
  :class:`~rqd.drivers.base.Measurement`, polled at ``telemetry_rate`` (RMD-X: 0x9C every
  poll, 0x9A every ``status1_every``-th; ODrive: its cyclic messages).

Commands never block: they are encoded and queued to the current connection's sender thread
and return a :class:`CommandResult` (saturation reported, never hidden). A command given while
the link is down is refused, and a connection's queue dies with it, so nothing queued before a
recovery is ever sent after it.

Transport (the bus from ``interface``: ``socketcan``, ``virtual``, ``socketcand``). The driver
owns its receive loop instead of python-can's Notifier, because of what the socketcand client
does (``../shared/spec/protocols.md``):

- ``Bus()`` blocks forever if the server accepts but never greets, and retries a refused
  connect in a tight loop for 10 s: the driver first checks for the ``< hi >`` greeting itself
  (asyncio, under the connect deadline), then creates the bus in a daemon thread under the
  same deadline (not the default executor, whose shutdown would wait for a hung thread);
- after the server goes away ``recv(timeout)`` returns None at once while burning a core: the
  receive thread uses short timeouts and declares the connection dead when ``recv`` keeps
  returning nothing much faster than its timeout;
- the first ``send`` after a disconnect succeeds silently, later ones raise BrokenPipeError
  (an OSError): the sender thread treats any OSError or CanError as a dead connection;
- error frames are counted and surfaced; a bus-off error frame drops the connection.

Frames reach the asyncio loop through ``call_soon_threadsafe``. Recovery is the base class's
(exponential backoff, lock-out after repeated failures). At every connection the driver sets
the motor's comm-loss protection (RMD-X 0xB3, ``comm_loss_timeout_ms``) so that the wheel stops
by itself if rqd dies; ODrive CANSimple 0.5.x has no CAN command for its watchdog (set
``axis.config.watchdog_timeout`` on the ODrive itself).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, TypeVar

import can

from rqd.config.links import ServoLink
from rqd.config.vehicle import Wheel
from rqd.controllers import wheel as gear
from rqd.drivers import odrive, rmdx
from rqd.drivers.base import (
    Backoff,
    Clock,
    Driver,
    DriverError,
    DriverTimeout,
    Measurement,
    deadline,
)

__all__ = ["CommandResult", "OdriveBackend", "RmdxBackend", "ServoBackend", "ServoDriver",
           "ServoSample", "ServoTelemetry", "make_backend", "make_bus"]

Frame = tuple[int, bytes]
T = TypeVar("T")

CAN_ERR_BUSOFF = 0x00000040
"""Linux SocketCAN error class: bus off (in an error frame's id)."""


# ---- protocol backends (pure: frames in, frames out) ----------------------------------------
@dataclass(frozen=True, slots=True)
class ServoSample:
    """What one received frame told (servo side, SI units); None where it said nothing."""

    servo_speed: float | None = None
    """rad/s at the servo output shaft"""
    current: float | None = None
    """A (iq)"""
    temperature: float | None = None
    """degC"""
    errors: int | None = None
    voltage: float | None = None
    """V"""
    angle: float | None = None
    """rad at the servo output shaft"""
    comm_loss_ms: int | None = None
    """comm-loss timeout the motor acknowledged [ms]"""


class ServoBackend(Protocol):
    """A servo CAN protocol: turns intents into frames and frames into samples."""

    name: str

    def reset(self) -> None:
        """Forget per-connection state (a new connection starts from scratch)."""

    def setup(self, comm_loss_ms: int) -> list[Frame]:
        """Frames sent on every (re)connection (comm-loss protection)."""

    def enable(self) -> list[Frame]:
        """Frames that put the motor in closed loop, holding still."""

    def disable(self) -> list[Frame]:
        """Frames that turn the output off."""

    def torque(self, servo_torque: float) -> list[Frame]:
        """Frames commanding servo shaft torque [N m] (already limited)."""

    def speed(self, servo_speed: float) -> list[Frame]:
        """Frames commanding servo shaft speed [rad/s] (already limited)."""

    def poll(self, n: int) -> list[Frame]:
        """Telemetry requests for the n-th poll tick."""

    def decode(self, can_id: int, data: bytes) -> ServoSample | None:
        """Sample from a frame; None if the frame is not from this motor; raises the codec's
        error (a ValueError) if it is from this motor and malformed."""


class RmdxBackend:
    """RMD-X V3: requests 0x140+id, replies 0x240+id (``rqd.drivers.rmdx``)."""

    name = "rmdx"

    def __init__(self, motor_id: int, wheel: Wheel, status1_every: int = 10) -> None:
        self.motor_id = motor_id
        self.wheel = wheel
        self.status1_every = max(1, status1_every)
        self._reply_id = rmdx.reply_id(motor_id)

    def reset(self) -> None:
        """Nothing per connection."""

    def _req(self, r: rmdx.Request) -> list[Frame]:
        return [rmdx.encode_request(self.motor_id, r)]

    def setup(self, comm_loss_ms: int) -> list[Frame]:
        """0xB3 comm-loss protection, then a status-1 read."""
        return self._req(rmdx.CommLoss(comm_loss_ms)) + self._req(rmdx.ReadStatus1())

    def enable(self) -> list[Frame]:
        """0x81 stop: closed loop, holding still."""
        return self._req(rmdx.MotorStop())

    def disable(self) -> list[Frame]:
        """0x80 motor off."""
        return self._req(rmdx.MotorOff())

    def torque(self, servo_torque: float) -> list[Frame]:
        """0xA1 with iq = tau_s / k_t."""
        return self._req(rmdx.TorqueCommand(gear.current_for_torque(self.wheel, servo_torque)))

    def speed(self, servo_speed: float) -> list[Frame]:
        """0xA2 in 0.01 deg/s."""
        return self._req(rmdx.SpeedCommand(math.degrees(servo_speed)))

    def poll(self, n: int) -> list[Frame]:
        """0x9C every tick, 0x9A every ``status1_every``-th."""
        out = self._req(rmdx.ReadStatus2())
        if n % self.status1_every == 0:
            out += self._req(rmdx.ReadStatus1())
        return out

    def decode(self, can_id: int, data: bytes) -> ServoSample | None:
        """Status 1/2 and acks into a sample."""
        if can_id != self._reply_id:
            return None
        rep = rmdx.decode_reply(self.motor_id, can_id, data)
        if isinstance(rep, rmdx.Status2):
            return ServoSample(servo_speed=math.radians(rep.speed_dps), current=rep.iq,
                               temperature=float(rep.temperature),
                               angle=math.radians(rep.angle_deg))
        if isinstance(rep, rmdx.Status1):
            return ServoSample(temperature=float(rep.temperature), errors=int(rep.errors),
                               voltage=rep.voltage)
        if rep.command == rmdx.CMD_COMM_LOSS:
            return ServoSample(comm_loss_ms=rep.value)
        return ServoSample()


class OdriveBackend:
    """ODrive CANSimple: node ``motor_id``; telemetry from its cyclic messages."""

    name = "odrive"

    def __init__(self, node_id: int, wheel: Wheel) -> None:
        odrive.arbitration_id(node_id, 0)
        self.node_id = node_id
        self.wheel = wheel
        self._mode: int | None = None

    def reset(self) -> None:
        """The controller mode is re-sent on the next command."""
        self._mode = None

    def setup(self, comm_loss_ms: int) -> list[Frame]:
        """Clear errors (the watchdog is not settable over CANSimple 0.5.x)."""
        return [odrive.clear_errors(self.node_id)]

    def enable(self) -> list[Frame]:
        """Closed loop, velocity mode at zero."""
        self._mode = odrive.ControlMode.VELOCITY
        return [odrive.set_controller_mode(self.node_id, odrive.ControlMode.VELOCITY,
                                           odrive.InputMode.PASSTHROUGH),
                odrive.set_input_vel(self.node_id, 0.0),
                odrive.set_axis_state(self.node_id, odrive.AxisState.CLOSED_LOOP_CONTROL)]

    def disable(self) -> list[Frame]:
        """Axis idle."""
        return [odrive.set_axis_state(self.node_id, odrive.AxisState.IDLE)]

    def _mode_frames(self, mode: int) -> list[Frame]:
        if self._mode == mode:
            return []
        self._mode = mode
        return [odrive.set_controller_mode(self.node_id, mode, odrive.InputMode.PASSTHROUGH)]

    def torque(self, servo_torque: float) -> list[Frame]:
        """Set_Input_Torque [N m] (after a controller-mode switch if needed)."""
        return [*self._mode_frames(odrive.ControlMode.TORQUE),
                odrive.set_input_torque(self.node_id, servo_torque)]

    def speed(self, servo_speed: float) -> list[Frame]:
        """Set_Input_Vel [rev/s]."""
        return [*self._mode_frames(odrive.ControlMode.VELOCITY),
                odrive.set_input_vel(self.node_id, servo_speed / (2 * math.pi))]

    def poll(self, n: int) -> list[Frame]:
        """Nothing: the ODrive sends its estimates cyclically (RTR is lost over socketcand)."""
        return []

    def decode(self, can_id: int, data: bytes) -> ServoSample | None:
        """Heartbeat, encoder estimates, iq, bus voltage into a sample."""
        node, cmd = odrive.split_id(can_id)
        if node != self.node_id or cmd not in (
                odrive.CMD_HEARTBEAT, odrive.CMD_GET_ENCODER_ESTIMATES, odrive.CMD_GET_IQ,
                odrive.CMD_GET_BUS_VOLTAGE_CURRENT):
            return None
        m = odrive.decode(self.node_id, can_id, data)
        if isinstance(m, odrive.Heartbeat):
            return ServoSample(errors=m.axis_error)
        if isinstance(m, odrive.EncoderEstimates):
            return ServoSample(servo_speed=m.vel * 2 * math.pi, angle=m.pos * 2 * math.pi)
        if isinstance(m, odrive.Iq):
            return ServoSample(current=m.measured)
        return ServoSample(voltage=m.voltage)


def fault_names(protocol: str, errors: int) -> tuple[str, ...]:
    """The servo's error bits as names the core can act on, whatever the protocol: RMD-X
    status-1 bits by their flag names (``stall``, ``over_temperature``, ...); an ODrive axis
    error as ``axis_error_0x...``. Empty when there is none."""
    if errors <= 0:
        return ()
    if protocol == "rmdx":
        return tuple(str(b.name).lower() for b in rmdx.ErrorBits
                     if b and b.name and errors & int(b))
    return (f"axis_error_0x{errors:x}",)


def make_backend(link: ServoLink, wheel: Wheel) -> RmdxBackend | OdriveBackend:
    """The backend ``link.protocol`` names."""
    if link.protocol == "rmdx":
        return RmdxBackend(link.motor_id, wheel)
    if link.protocol == "odrive":
        return OdriveBackend(link.motor_id, wheel)
    raise DriverError(f"unknown servo protocol {link.protocol!r}")  # pragma: no cover


def make_bus(link: ServoLink) -> can.BusABC:
    """Open the python-can bus ``link.interface`` names (blocking: call from a thread)."""
    if link.interface == "socketcand":
        return can.Bus(interface="socketcand", channel=link.channel, host=link.host,
                       port=link.port, tcp_tune=True)
    if link.interface == "virtual":
        return can.Bus(interface="virtual", channel=link.channel)
    return can.Bus(interface="socketcan", channel=link.channel)


# ---- what the driver reports ----------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class CommandResult:
    """Outcome of a command: whether it was queued, and what was actually commanded."""

    sent: bool
    value: float
    """Commanded value at the wheel after limits (N m or rad/s), 0 if not sent."""
    saturated: bool = False
    reason: str | None = None


@dataclass(frozen=True, slots=True)
class ServoTelemetry:
    """Latest measurements (None until first received). Wheel quantities include direction."""

    wheel_speed: Measurement[float] | None = None
    """rad/s at the wheel"""
    servo_speed: Measurement[float] | None = None
    """rad/s at the servo shaft (motor sign)"""
    current: Measurement[float] | None = None
    """A (iq, motor sign)"""
    wheel_torque: Measurement[float] | None = None
    """N m at the wheel, estimated from iq: eta_g i k_t iq"""
    temperature: Measurement[float] | None = None
    """degC"""
    errors: Measurement[int] | None = None
    """protocol error bits (RMD-X :class:`~rqd.drivers.rmdx.ErrorBits`, ODrive axis error)"""
    voltage: Measurement[float] | None = None
    """V"""
    servo_angle: Measurement[float] | None = None
    """rad at the servo shaft (RMD-X: folded into +-32767 deg)"""


class _Link:
    """One connection: its bus, threads, queue. Dies whole; never reused."""

    def __init__(self, bus: can.BusABC, loop: asyncio.AbstractEventLoop, rx_timeout: float,
                 on_msg: Callable[[_Link, can.Message], None]) -> None:
        self.bus = bus
        self.loop = loop
        self.rx_timeout = rx_timeout
        self.on_msg = on_msg
        self.txq: queue.Queue[can.Message | None] = queue.Queue()
        self.running = threading.Event()
        self.running.set()
        self.fatal: asyncio.Future[str] = loop.create_future()
        self.sent = 0
        self.rx = threading.Thread(target=self._rx, name="servo-rx", daemon=True)
        self.tx = threading.Thread(target=self._tx, name="servo-tx", daemon=True)

    def start(self) -> None:
        self.rx.start()
        self.tx.start()

    def _fail(self, why: str) -> None:
        def set_() -> None:
            if not self.fatal.done():
                self.fatal.set_result(why)
        self.running.clear()
        with contextlib.suppress(RuntimeError):  # loop closed: nobody to tell
            self.loop.call_soon_threadsafe(set_)

    def _rx(self) -> None:
        spins = 0
        while self.running.is_set():
            t0 = time.monotonic()
            try:
                msg = self.bus.recv(timeout=self.rx_timeout)
            except (can.CanError, OSError, ValueError) as e:
                self._fail(f"receive failed: {type(e).__name__}: {e}")
                return
            if msg is None:
                if time.monotonic() - t0 < 0.2 * self.rx_timeout:
                    spins += 1
                    if spins >= 50:
                        self._fail("connection closed (recv returns at once with nothing)")
                        return
                else:
                    spins = 0
                continue
            spins = 0
            try:
                self.loop.call_soon_threadsafe(self.on_msg, self, msg)
            except RuntimeError:
                return

    def _tx(self) -> None:
        while self.running.is_set():
            try:
                msg = self.txq.get(timeout=0.05)
            except queue.Empty:
                continue
            if msg is None or not self.running.is_set():
                return
            try:
                self.bus.send(msg, timeout=0.05)
                self.sent += 1
            except (can.CanError, OSError, ValueError) as e:
                self._fail(f"send failed: {type(e).__name__}: {e}")
                return

    def send(self, frames: list[Frame]) -> None:
        for cid, data in frames:
            self.txq.put(can.Message(arbitration_id=cid, data=data, is_extended_id=False))

    def close(self) -> None:
        self.running.clear()
        self.txq.put(None)
        for t in (self.rx, self.tx):
            if t.is_alive() and t is not threading.current_thread():
                t.join(max(0.2, 4 * self.rx_timeout))
        with contextlib.suppress(Exception):
            self.bus.shutdown()


async def _in_thread(fn: Callable[[], T], seconds: float, what: str,
                     discard: Callable[[T], None]) -> T:
    """Run blocking ``fn`` in a daemon thread under a deadline; a late result is discarded."""
    loop = asyncio.get_running_loop()
    fut: asyncio.Future[T] = loop.create_future()

    def deliver(ok: bool, val: object) -> None:
        if fut.done():
            if ok:
                discard(val)  # type: ignore[arg-type]
            return
        if ok:
            fut.set_result(val)  # type: ignore[arg-type]
        else:
            fut.set_exception(val)  # type: ignore[arg-type]

    def run() -> None:
        try:
            r: object = fn()
            ok = True
        except BaseException as e:
            r, ok = e, False
        try:
            loop.call_soon_threadsafe(deliver, ok, r)
        except RuntimeError:
            if ok:
                discard(r)  # type: ignore[arg-type]

    threading.Thread(target=run, name=f"servo-{what}", daemon=True).start()
    return await deadline(fut, seconds, what)


async def _probe_socketcand(host: str, port: int, seconds: float) -> None:
    """Connect, expect ``< hi >``, close: so ``Bus()`` is only called on a greeting server."""
    async def probe() -> None:
        reader, writer = await asyncio.open_connection(host, port)
        try:
            got = b""
            while b">" not in got:
                chunk = await reader.read(64)
                if not chunk:
                    raise DriverError(f"socketcand {host}:{port} closed before greeting")
                got += chunk
            if got.strip() != b"< hi >":
                raise DriverError(f"socketcand {host}:{port} greeted {got!r}, not '< hi >'")
        finally:
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()
    await deadline(probe(), seconds, f"socketcand greeting from {host}:{port}")


class ServoDriver(Driver):
    """The wheel servo over CAN (see the module docstring).

    Args:
        link: ``cfg.links.servo``.
        wheel: ``cfg.vehicle.wheel`` (gear ratio, efficiency, k_t, limits).
        clock: injected monotonic clock [s] for stamps and ages.
        bus_factory: opens the bus (blocking; default :func:`make_bus`).
        rx_timeout: receive thread's recv timeout [s].
        silence_reconnect: drop and reopen the connection after this much silence [s]
            (default max(1 s, 5 timeouts)).
        connect_timeout, backoff, lockout_after: see :class:`~rqd.drivers.base.Driver`.
    """

    def __init__(self, link: ServoLink, wheel: Wheel, clock: Clock = time.monotonic, *,
                 bus_factory: Callable[[ServoLink], can.BusABC] | None = None,
                 rx_timeout: float = 0.005, silence_reconnect: float | None = None,
                 connect_timeout: float = 2.0, backoff: Backoff | None = None,
                 lockout_after: int = 10) -> None:
        super().__init__(f"servo-{link.protocol}", clock, timeout=link.timeout,
                         connect_timeout=connect_timeout, backoff=backoff,
                         lockout_after=lockout_after)
        self.link_cfg = link
        self.wheel = wheel
        self.backend = make_backend(link, wheel)
        self.bus_factory = bus_factory or make_bus
        self.rx_timeout = rx_timeout
        self.silence_reconnect = silence_reconnect or max(1.0, 5 * link.timeout)
        self._link: _Link | None = None
        self._values: dict[str, Measurement[float] | Measurement[int]] = {}
        self.bus_errors = 0
        """Error frames seen on the bus."""
        self.bad_frames = 0
        """Frames from the motor that did not decode."""
        self.comm_loss_acked: int | None = None
        """Comm-loss timeout [ms] the motor acknowledged on this connection (RMD-X)."""

    # ---- telemetry ------------------------------------------------------------------------
    @property
    def telemetry(self) -> ServoTelemetry:
        """Snapshot of the latest measurements."""
        return ServoTelemetry(**self._values)  # type: ignore[arg-type]

    def _on_msg(self, link: _Link, msg: can.Message) -> None:
        if link is not self._link:
            return  # a frame from a dead connection
        now = self.clock()
        if msg.is_error_frame:
            self.bus_errors += 1
            self._count_error(f"CAN error frame, class 0x{msg.arbitration_id:X}", now)
            if msg.arbitration_id & CAN_ERR_BUSOFF:
                link._fail("bus off")
            return
        if msg.is_extended_id or msg.is_remote_frame:
            return
        try:
            s = self.backend.decode(msg.arbitration_id, bytes(msg.data))
        except ValueError as e:  # RmdxError, OdriveError
            self.bad_frames += 1
            self._count_error(f"bad frame 0x{msg.arbitration_id:03X} "
                              f"{bytes(msg.data).hex()}: {e}", now)
            return
        if s is None:
            return
        self._mark_good(now)
        d = self.link_cfg.direction
        v = self._values
        if s.servo_speed is not None:
            v["servo_speed"] = Measurement(s.servo_speed, now)
            v["wheel_speed"] = Measurement(d * gear.wheel_speed(self.wheel, s.servo_speed), now)
        if s.current is not None:
            v["current"] = Measurement(s.current, now)
            v["wheel_torque"] = Measurement(
                d * gear.wheel_torque(self.wheel, gear.torque_for_current(self.wheel, s.current)),
                now)
        if s.temperature is not None:
            v["temperature"] = Measurement(s.temperature, now)
        if s.errors is not None:
            v["errors"] = Measurement(s.errors, now)
        if s.voltage is not None:
            v["voltage"] = Measurement(s.voltage, now)
        if s.angle is not None:
            v["servo_angle"] = Measurement(s.angle, now)
        if s.comm_loss_ms is not None:
            self.comm_loss_acked = s.comm_loss_ms

    # ---- commands ---------------------------------------------------------------------------
    def _queue(self, frames: list[Frame]) -> str | None:
        link = self._link
        if link is None or not self.connected or not link.running.is_set():
            return "servo link is down"
        link.send(frames)
        return None

    def enable(self) -> CommandResult:
        """Closed loop, holding still."""
        why = self._queue(self.backend.enable())
        return CommandResult(why is None, 0.0, reason=why)

    def disable(self) -> CommandResult:
        """Output off."""
        why = self._queue(self.backend.disable())
        return CommandResult(why is None, 0.0, reason=why)

    def command_torque(self, wheel_torque: float) -> CommandResult:
        """Torque at the wheel [N m] -> servo torque (gears) -> iq (k_t), within the limit."""
        if not math.isfinite(wheel_torque):
            return CommandResult(False, 0.0, reason=f"torque {wheel_torque} is not finite")
        d = self.link_cfg.direction
        tau_s = gear.servo_torque(self.wheel, d * wheel_torque)
        lim = gear.servo_torque_limit(self.wheel)
        sat = abs(tau_s) > lim
        tau_s = max(-lim, min(lim, tau_s))
        why = self._queue(self.backend.torque(tau_s))
        got = d * gear.wheel_torque(self.wheel, tau_s)
        return CommandResult(why is None, got if why is None else 0.0, sat, why)

    def command_speed(self, wheel_speed: float) -> CommandResult:
        """Wheel speed [rad/s] -> servo speed (gears), within the servo's speed limit."""
        if not math.isfinite(wheel_speed):
            return CommandResult(False, 0.0, reason=f"speed {wheel_speed} is not finite")
        d = self.link_cfg.direction
        w_s = gear.servo_speed(self.wheel, d * wheel_speed)
        lim = self.wheel.servo_speed_max
        sat = abs(w_s) > lim
        w_s = max(-lim, min(lim, w_s))
        why = self._queue(self.backend.speed(w_s))
        got = d * gear.wheel_speed(self.wheel, w_s)
        return CommandResult(why is None, got if why is None else 0.0, sat, why)

    async def stop(self) -> None:
        """Turn the output off (best effort, 50 ms), then stop the driver."""
        link = self._link
        if link is not None and self.connected and link.running.is_set():
            link.send(self.backend.disable())
            with contextlib.suppress(DriverTimeout):
                async def drained() -> None:
                    while not link.txq.empty():
                        await asyncio.sleep(0.002)
                await deadline(drained(), 0.05, "servo: flushing motor-off")
        await super().stop()

    # ---- transport ----------------------------------------------------------------------------
    async def _connect(self) -> None:
        lc = self.link_cfg
        budget = 0.45 * self.connect_timeout  # two steps inside the base's connect deadline
        if lc.interface == "socketcand" and self.bus_factory is make_bus:
            await _probe_socketcand(lc.host, lc.port, budget)
        bus = await _in_thread(lambda: self.bus_factory(lc), budget, "opening CAN bus",
                               lambda b: b.shutdown())
        self.backend.reset()
        self.comm_loss_acked = None
        link = _Link(bus, asyncio.get_running_loop(), self.rx_timeout, self._on_msg)
        self._link = link
        link.start()
        link.send(self.backend.setup(lc.comm_loss_timeout_ms))

    async def _serve(self) -> None:
        link = self._link
        assert link is not None
        period = 1.0 / self.link_cfg.telemetry_rate
        n = 0
        started = self.clock()
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while True:
            link.send(self.backend.poll(n))
            n += 1
            next_t += period
            delay = next_t - loop.time()
            if delay < -period:  # fell behind: do not burst
                next_t, delay = loop.time(), 0.0
            done, _ = await asyncio.wait({link.fatal}, timeout=max(0.0, delay))
            if done:
                raise DriverError(link.fatal.result())
            now = self.clock()
            last = self._last_good if self._last_good is not None else started
            if now - max(last, started) > self.silence_reconnect:
                raise DriverError(f"motor silent for {now - max(last, started):.2f} s")

    async def _close(self) -> None:
        link, self._link = self._link, None
        if link is not None:
            await _in_thread(lambda: link.close(), 2.0, "closing CAN bus", lambda _: None)

