"""Transports for the fake CAN devices: a socketcand-protocol TCP server and a virtual-bus bridge.

:class:`SocketcandServer` is what python-can's unmodified ``socketcand`` client talks to across
processes; :class:`VirtualBridge` puts a device on python-can's in-process ``virtual`` bus.
Both own a thread that ticks the device (and, through ``plant_step``, the plant) at
``tick_period`` in real time, and apply :class:`TransportFaults` to what the device sends.

socketcand facts this follows (``../shared/spec/protocols.md``): exact handshake strings with
nothing appended (``< hi >``; ``< open CH >`` -> ``< ok >`` or ``< error could not open bus >``
and close; ``< rawmode >`` -> ``< ok >``); frames out as ``< frame ID SEC.USEC HEX >`` with one
run of hex (empty data: two spaces before ``>``), 3-character id standard, 8 extended; error
frames as ``< error 004 SEC.USEC >``; frames in as ``< send ID LEN B0 .. >`` in hex. Frames
nobody asked for are held until the client has spoken after raw mode or 50 ms passed, so
they never share a read with the ``< ok >``. No ``< error text >`` is ever sent after raw
mode: what cannot be parsed is counted and dropped.
"""

from __future__ import annotations

import asyncio
import contextlib
import random
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import can

from rqd.drivers.base import Clock
from rqd.drivers.fake.servo import CanDevice, Frame

__all__ = ["HOLD_UNPROMPTED", "DeviceHost", "SocketcandServer", "TransportFaults",
           "VirtualBridge", "format_frame", "parse_send"]

HOLD_UNPROMPTED = 0.05
"""Seconds after the rawmode ``< ok >`` before unprompted frames go out (unless the client spoke)."""


@dataclass
class TransportFaults:
    """Faults applied to the frames a device sends (set from tests, any time)."""

    drop: float = 0.0
    """Probability a frame is lost."""
    duplicate: float = 0.0
    """Probability a frame is sent twice."""
    corrupt: float = 0.0
    """Probability one data byte of a frame is flipped."""
    delay: float = 0.0
    """Extra latency of every frame [s]."""
    silent: bool = False
    """The device neither hears nor answers."""
    seed: int = 0
    rng: random.Random = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.rng = random.Random(self.seed)

    def apply(self, frames: list[Frame]) -> list[Frame]:
        """What of ``frames`` goes on the wire (the delay is applied by the transport)."""
        if self.silent:
            return []
        out: list[Frame] = []
        for cid, data in frames:
            if self.drop and self.rng.random() < self.drop:
                continue
            if self.corrupt and data and self.rng.random() < self.corrupt:
                b = bytearray(data)
                i = self.rng.randrange(len(b))
                b[i] ^= 1 << self.rng.randrange(8) or 1
                data = bytes(b)
            out.append((cid, data))
            if self.duplicate and self.rng.random() < self.duplicate:
                out.append((cid, data))
        return out


class DeviceHost:
    """A device, its plant stepping and its faults, behind a lock (thread-safe entry points)."""

    def __init__(self, device: CanDevice, clock: Clock = time.monotonic,
                 plant_step: Callable[[float], None] | None = None,
                 faults: TransportFaults | None = None) -> None:
        self.device = device
        self.clock = clock
        self.plant_step = plant_step
        self.faults = faults or TransportFaults()
        self.lock = threading.RLock()
        self.frames_in = 0
        self._last: float | None = None

    def receive(self, can_id: int, data: bytes) -> list[Frame]:
        """A frame from the bus: the device's answer, after faults."""
        with self.lock:
            if self.faults.silent:
                return []
            self.frames_in += 1
            return self.faults.apply(self.device.handle(can_id, data, self.clock()))

    def tick(self) -> list[Frame]:
        """Step the device and the plant to now; the device's unprompted frames, after faults."""
        with self.lock:
            now = self.clock()
            out = self.device.tick(now)
            if self.plant_step is not None and self._last is not None and now > self._last:
                self.plant_step(now - self._last)
            self._last = now
            return self.faults.apply(out)


def format_frame(can_id: int, data: bytes, stamp: float, extended: bool = False) -> bytes:
    """``< frame ID SEC.USEC HEX >`` as socketcand sends it."""
    cid = f"{can_id & 0x1FFFFFFF:08X}" if extended else f"{can_id & 0x7FF:03X}"
    sec = int(stamp)
    usec = int((stamp - sec) * 1e6)
    return f"< frame {cid} {sec}.{usec:06d} {bytes(data).hex().upper()} >".encode("ascii")


def parse_send(tokens: list[str]) -> tuple[int, bytes, bool]:
    """(id, data, extended) of the tokens of ``< send ID LEN B0 .. >``; ValueError if bad."""
    if len(tokens) < 3 or tokens[0] != "send":
        raise ValueError(f"not a send: {' '.join(tokens)!r}")
    ext = len(tokens[1]) == 8
    cid = int(tokens[1], 16)
    n = int(tokens[2], 16)
    if not 0 <= n <= 8 or len(tokens) != 3 + n:
        raise ValueError(f"send with length {n} and {len(tokens) - 3} bytes")
    data = bytes(int(t, 16) for t in tokens[3:])
    if cid > (0x1FFFFFFF if ext else 0x7FF):
        raise ValueError(f"id {tokens[1]} too large")
    return cid, data, ext


class _Client:
    def __init__(self, writer: asyncio.StreamWriter) -> None:
        self.writer = writer
        self.raw = False
        self.spoke = False
        self.ready_at = float("inf")
        self.held: list[bytes] = []

    def may_send(self, now: float) -> bool:
        return self.raw and (self.spoke or now >= self.ready_at)


class SocketcandServer:
    """A socketcand-protocol server on loopback serving one fake device on ``channel``.

    Runs its own asyncio loop in a daemon thread (start/stop or use as a context manager).
    ``port=0`` picks a free port; :attr:`port` tells which. Stopping and starting again
    reuses the same port (the "bus goes away and comes back" test). ``greet=False`` accepts
    connections but never says ``< hi >`` (a hung server).
    """

    def __init__(self, host_: DeviceHost, *, host: str = "127.0.0.1", port: int = 0,
                 channel: str = "can0", tick_period: float = 0.001, greet: bool = True) -> None:
        self.device_host = host_
        self.host = host
        self.port = port
        self.channel = channel
        self.tick_period = tick_period
        self.greet = greet
        self.bad_messages = 0
        """Client messages that could not be parsed (counted, never answered)."""
        self.frames_from_clients = 0
        self._clients: set[_Client] = set()
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._delayed: list[tuple[float, bytes]] = []

    @property
    def clients(self) -> int:
        """Connected clients."""
        return len(self._clients)

    def start(self) -> int:
        """Start serving; returns the port."""
        if self._thread is not None:
            return self.port
        self._ready.clear()
        self._error = None
        self._thread = threading.Thread(target=self._run, name="fake-socketcand", daemon=True)
        self._thread.start()
        if not self._ready.wait(5.0):
            raise RuntimeError("fake socketcand server did not start within 5 s")
        if self._error is not None:
            self._thread = None
            raise RuntimeError(f"fake socketcand server failed: {self._error}")
        return self.port

    def stop(self) -> None:
        """Close every connection and the listener; join the thread."""
        t, loop, ev = self._thread, self._loop, self._stop
        if t is None:
            return
        if loop is not None and ev is not None:
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(ev.set)
        t.join(5.0)
        self._thread = None

    def __enter__(self) -> SocketcandServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def send_error_frame(self, error_class: int = 0x004) -> None:
        """Send a CAN error frame (``< error 004 SEC.USEC >``) to every raw client."""
        loop = self._loop
        if loop is not None:
            t = time.time()
            msg = f"< error {error_class:03X} {int(t)}.{int((t % 1) * 1e6):06d} >".encode()
            loop.call_soon_threadsafe(self._broadcast, msg, None, True)

    # ---- the server's thread ----------------------------------------------------------------
    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as e:  # reported to start()
            self._error = e
            self._ready.set()

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        server = await asyncio.start_server(self._serve_client, self.host, self.port,
                                            reuse_address=True)
        self.port = server.sockets[0].getsockname()[1]
        self._ready.set()
        ticker = asyncio.create_task(self._ticker())
        try:
            await self._stop.wait()
        finally:
            ticker.cancel()
            server.close()
            for c in list(self._clients):
                c.writer.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(server.wait_closed(), 1.0)
            self._clients.clear()

    async def _ticker(self) -> None:
        while True:
            frames = self.device_host.tick()
            now = time.monotonic()
            self._emit(frames, unprompted=True)
            if self._delayed:
                due = [m for t, m in self._delayed if t <= now]
                self._delayed = [(t, m) for t, m in self._delayed if t > now]
                for m in due:
                    self._broadcast(m, None, True)
            for c in list(self._clients):
                if c.held and c.may_send(now):
                    c.writer.write(b"".join(c.held))
                    c.held.clear()
            await asyncio.sleep(self.tick_period)

    def _emit(self, frames: list[Frame], unprompted: bool) -> None:
        if not frames:
            return
        t = time.time()
        delay = self.device_host.faults.delay
        for cid, data in frames:
            msg = format_frame(cid, data, t)
            if delay > 0:
                self._delayed.append((time.monotonic() + delay, msg))
            else:
                self._broadcast(msg, None, unprompted)

    def _broadcast(self, msg: bytes, origin: _Client | None, unprompted: bool) -> None:
        now = time.monotonic()
        for c in list(self._clients):
            if c is origin or not c.raw:
                continue
            if c.may_send(now) and not c.held:
                c.writer.write(msg)
            else:
                c.held.append(msg)

    async def _serve_client(self, reader: asyncio.StreamReader,
                            writer: asyncio.StreamWriter) -> None:
        c = _Client(writer)
        self._clients.add(c)
        try:
            if not self.greet:
                await reader.read()  # hold the connection, say nothing
                return
            writer.write(b"< hi >")
            opened = False
            buf = b""
            while True:
                chunk = await reader.read(4096)
                if not chunk:
                    return
                buf += chunk
                while (end := buf.find(b">")) >= 0:
                    start = buf.find(b"<")
                    raw = buf[start + 1:end] if 0 <= start < end else b""
                    buf = buf[end + 1:]
                    try:
                        tokens = raw.decode("ascii").split()
                    except UnicodeDecodeError:
                        tokens = []
                    if c.raw:
                        c.spoke = True
                        self._on_raw(c, tokens)
                    elif tokens[:1] == ["open"] and not opened:
                        if len(tokens) == 2 and tokens[1] == self.channel:
                            opened = True
                            writer.write(b"< ok >")
                        else:
                            writer.write(b"< error could not open bus >")
                            await writer.drain()
                            return
                    elif tokens == ["rawmode"] and opened:
                        writer.write(b"< ok >")
                        c.raw = True
                        c.ready_at = time.monotonic() + HOLD_UNPROMPTED
                    else:
                        self.bad_messages += 1
                        writer.write(b"< error unknown command >")
                await writer.drain()
        except (ConnectionError, OSError):
            return
        finally:
            self._clients.discard(c)
            writer.close()

    def _on_raw(self, c: _Client, tokens: list[str]) -> None:
        try:
            cid, data, ext = parse_send(tokens)
        except ValueError:
            self.bad_messages += 1
            return
        self.frames_from_clients += 1
        self._broadcast(format_frame(cid, data, time.time(), ext), c, False)
        if not ext:
            self._emit(self.device_host.receive(cid, data), unprompted=False)
        # replies to a client that just spoke go out at once (it has spoken)
        if c.held and c.may_send(time.monotonic()):
            c.writer.write(b"".join(c.held))
            c.held.clear()


class VirtualBridge:
    """Puts a device on python-can's in-process ``virtual`` bus ``channel`` (one thread)."""

    def __init__(self, host_: DeviceHost, channel: str, tick_period: float = 0.001) -> None:
        self.device_host = host_
        self.channel = channel
        self.tick_period = tick_period
        self._bus: can.BusABC | None = None
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._delayed: list[tuple[float, Frame]] = []

    def start(self) -> None:
        """Open the virtual bus and start the thread."""
        if self._thread is not None:
            return
        self._bus = can.Bus(interface="virtual", channel=self.channel)
        self._running.set()
        self._thread = threading.Thread(target=self._run, name="fake-virtual-can", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread and close the bus."""
        self._running.clear()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    def __enter__(self) -> VirtualBridge:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _send(self, frames: list[Frame]) -> None:
        assert self._bus is not None
        delay = self.device_host.faults.delay
        for cid, data in frames:
            if delay > 0:
                self._delayed.append((time.monotonic() + delay, (cid, data)))
            else:
                self._bus.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))

    def _run(self) -> None:
        bus = self._bus
        assert bus is not None
        next_tick = time.monotonic()
        while self._running.is_set():
            now = time.monotonic()
            if now >= next_tick:
                self._send(self.device_host.tick())
                next_tick = max(next_tick + self.tick_period, now)
                if self._delayed:
                    due = [f for t, f in self._delayed if t <= now]
                    self._delayed = [(t, f) for t, f in self._delayed if t > now]
                    self._send_now(due)
            msg = bus.recv(timeout=max(0.0, next_tick - time.monotonic()))
            if msg is not None and not msg.is_error_frame and not msg.is_extended_id:
                self._send(self.device_host.receive(msg.arbitration_id, bytes(msg.data)))

    def _send_now(self, frames: list[Frame]) -> None:
        assert self._bus is not None
        for cid, data in frames:
            self._bus.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))
