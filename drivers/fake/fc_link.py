"""Transports of the fake flight controller: MAVLink 2 over UDP loopback, a pseudo-terminal,
and an in-process adapter without sockets, plus a wall-clock runner and fault hooks.

The behaviour is :class:`rqd.drivers.fake.fc.FakeFC`; everything here only moves messages.

- :class:`FcUdpServer` binds a UDP port on 127.0.0.1 and keeps the set of peers it heard
  from; every packet goes to all of them (clients connect with ``udpout://127.0.0.1:PORT``;
  MAVSDK sends its heartbeat first, which registers it).
- :class:`FcPtyServer` serves one pseudo-terminal (``serial:///dev/pts/N:921600``).
- :class:`InProcessLink` hands pymavlink message objects across in one process, in virtual
  time (``rqd sim --fast``); messages are packed (headers filled, sys 1 comp 1) but not parsed.
- :class:`RealTimeRunner` steps plant and FC on the wall clock in a thread and polls the
  transports; :class:`FastRunner` does the same as fast as the CPU allows.
- :class:`Faults` on every transport: drop, delay, duplicate or corrupt messages, go silent;
  the runners add reboot and battery drain.
- MAVLink 2 signing (``links.fc.signing`` of the fake's config, the key file rqd uses, or a
  :class:`rqd.drivers.mavlink_signing.Signing` given to the UDP or pty server): the fake
  signs what it sends and drops, counting them in ``codec.signing.stats``, unsigned and badly
  signed messages, as ArduPilot does once a key is set up (RADIO_STATUS may come unsigned).
  The in-process link moves message objects, not bytes, and so does not sign.
"""

from __future__ import annotations

import contextlib
import os
import random
import socket
import threading
import time
import tty
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

from pymavlink.dialects.v20 import ardupilotmega as mav

from rqd.config import Config
from rqd.drivers.fake.dataflash import DataFlashWriter, run_log_path
from rqd.drivers.fake.fc import COMPID, SYSID, FakeFC
from rqd.drivers.fake.ports import PlantPort
from rqd.drivers.mavlink_signing import Signing, parse_key, signing_of

Msg = Any
MAX_PEERS = 16
MAX_DATAGRAM = 65535


def build_fc(cfg: Config, plant: PlantPort) -> FakeFC:
    """The fake FC for a run, writing its DataFlash log when ``fakes.dataflash_log`` is set
    (a ``.bin`` path, or a folder that gets ``fc-<UTC time>.bin``)."""
    log = None
    if cfg.fakes.dataflash_log is not None:
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
        log = DataFlashWriter(run_log_path(cfg.fakes.dataflash_log, stamp))
    return FakeFC(cfg, plant, log=log)


@dataclass
class Faults:
    """Fault injection on one transport, both directions. Probabilities per message."""

    drop: float = 0.0
    delay: float = 0.0
    """Added latency [s]."""
    duplicate: float = 0.0
    corrupt: float = 0.0
    """Probability that a packet gets one random byte changed (on the wire)."""
    silent: bool = False
    """Send nothing and ignore everything received."""
    seed: int = 1
    rng: random.Random = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.rng = random.Random(self.seed)

    def fate(self) -> int:
        """How many copies of a message go out (0 dropped, 1, or 2 duplicated)."""
        if self.silent or (self.drop > 0 and self.rng.random() < self.drop):
            return 0
        return 2 if self.duplicate > 0 and self.rng.random() < self.duplicate else 1

    def mangle(self, data: bytes) -> bytes:
        """The bytes as they arrive (maybe one corrupted)."""
        if self.corrupt > 0 and data and self.rng.random() < self.corrupt:
            b = bytearray(data)
            i = self.rng.randrange(len(b))
            b[i] ^= self.rng.randrange(1, 256)
            return bytes(b)
        return data


class Codec:
    """MAVLink 2 packing as system 1 / component 1, and a parser per peer.

    With ``signing`` (MAVLink 2 message signing, as a real FC with a key set up): every packet
    is signed, and every received one is verified; unsigned or badly signed messages (but
    those the spec lets through unsigned, RADIO_STATUS) are dropped and counted in
    ``signing.stats`` (unsigned, bad_signature, replayed) and ``rx_dropped_unsigned_or_bad``.
    """

    def __init__(self, signing: Signing | None = None) -> None:
        self._mav = mav.MAVLink(None, srcSystem=SYSID, srcComponent=COMPID)
        self._parsers: dict[object, Any] = {}
        self.signing = signing
        self.rx_errors = 0
        self.rx_messages = 0
        self.rx_dropped_unsigned_or_bad = 0

    def encode(self, msg: Msg) -> bytes:
        """Pack (fills the header, advances the sequence number); signed when signing is on
        (b"" if the message cannot be signed: nothing unsigned goes out)."""
        buf: bytes = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        if self.signing is not None:
            return self.signing.sign(buf) or b""
        return buf

    def decode(self, peer: object, data: bytes) -> list[Msg]:
        """Messages in a chunk of bytes from ``peer``; bad bytes counted and skipped; with
        signing, unsigned or badly signed messages dropped and counted."""
        p = self._parsers.get(peer)
        if p is None:
            if len(self._parsers) >= 4 * MAX_PEERS:
                self._parsers.clear()
            p = mav.MAVLink(None)
            p.robust_parsing = True
            self._parsers[peer] = p
        out: list[Msg] = []
        try:
            msgs = p.parse_buffer(data) or []
        except Exception:  # pymavlink raises MAVError and assorted errors on garbage
            self.rx_errors += 1
            p.buf = bytearray()
            p.buf_index = 0
            return out
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.rx_errors += 1
            elif self.signing is not None and not self.signing.verify(bytes(m.get_msgbuf())):
                self.rx_dropped_unsigned_or_bad += 1
            else:
                self.rx_messages += 1
                out.append(m)
        return out

    def forget(self) -> None:
        """Drop every peer's parser state (after a reboot)."""
        self._parsers.clear()


def _signing(fc: FakeFC, signing: Signing | Literal["config"] | None) -> Signing | None:
    """The signing of a transport: given, or (``"config"``) the one ``links.fc.signing`` of
    the fake's config sets up, with the key file rqd uses (the FC holds the same key)."""
    if signing == "config":
        s = fc.cfg.links.fc.signing
        if s is None:
            return None
        path = Path(s.key_file)
        return signing_of(s, parse_key(path.read_bytes(), f"links.fc.signing.key_file: {path}"))
    return signing


class Transport(Protocol):
    """What the runners need of a transport."""

    def poll(self, now: float) -> None:
        """Receive what arrived, hand it to the FC, send the replies and what fell due."""
        ...

    def send(self, msgs: Iterable[Msg], now: float) -> None:
        """Send messages from the FC."""
        ...

    def forget_peers(self) -> None:
        """Forget who was connected (a reboot)."""
        ...

    def close(self) -> None:
        """Release the socket or terminal."""
        ...


class _Delayed:
    """Hold packets back by Faults.delay."""

    def __init__(self) -> None:
        self.out: list[tuple[float, bytes]] = []
        self.inc: list[tuple[float, object, bytes]] = []


def _to_wire(msgs: Iterable[Msg], now: float, faults: Faults, codec: Codec, delayed: _Delayed,
             emit: Callable[[bytes], object]) -> None:
    """Pack ``msgs``, apply the faults (drop, duplicate, corrupt), and emit the bytes now or
    queue them in ``delayed`` until ``now + faults.delay``."""
    for m in msgs:
        n = faults.fate()
        if n == 0:
            continue
        data = codec.encode(m)
        if not data:
            continue
        for _ in range(n):
            wire = faults.mangle(data)
            if faults.delay > 0:
                delayed.out.append((now + faults.delay, wire))
            else:
                emit(wire)


class FcUdpServer:
    """The fake FC on a UDP port of 127.0.0.1 (see the module docstring)."""

    def __init__(self, fc: FakeFC, host: str = "127.0.0.1", port: int = 0,
                 faults: Faults | None = None,
                 signing: Signing | Literal["config"] | None = "config") -> None:
        if host not in ("127.0.0.1", "localhost", "::1"):
            raise ValueError(f"the fake FC binds loopback only, not {host!r}")
        self.fc = fc
        self.faults = faults or Faults()
        self.codec = Codec(_signing(fc, signing))
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self._sock.bind(("127.0.0.1", port))
        self._sock.setblocking(False)
        self.port: int = self._sock.getsockname()[1]
        self.peers: list[tuple[str, int]] = []
        self._q = _Delayed()
        self.tx_packets = 0

    @property
    def url(self) -> str:
        """What a MAVSDK client connects to."""
        return f"udpout://127.0.0.1:{self.port}"

    def _send_bytes(self, data: bytes) -> None:
        for peer in self.peers:
            with contextlib.suppress(OSError):
                self._sock.sendto(data, peer)
                self.tx_packets += 1

    def send(self, msgs: Iterable[Msg], now: float) -> None:
        """Pack and send to every peer (through the faults)."""
        _to_wire(msgs, now, self.faults, self.codec, self._q, self._send_bytes)

    def poll(self, now: float) -> None:
        """Receive every waiting datagram, handle it, send replies and due delayed packets."""
        f = self.faults
        for _ in range(1000):
            try:
                data, addr = self._sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            if f.silent or self.fc.silent(now):
                continue
            if addr not in self.peers:
                if len(self.peers) >= MAX_PEERS:
                    self.peers.pop(0)
                self.peers.append(addr)
            if f.delay > 0:
                self._q.inc.append((now + f.delay, addr, data))
            else:
                self._deliver(addr, f.mangle(data), now)
        if self._q.inc:
            due = [x for x in self._q.inc if x[0] <= now]
            self._q.inc = [x for x in self._q.inc if x[0] > now]
            for _, addr, data in due:
                self._deliver(addr, f.mangle(data), now)
        if self._q.out:
            due_out = [x for x in self._q.out if x[0] <= now]
            self._q.out = [x for x in self._q.out if x[0] > now]
            for _, data in due_out:
                self._send_bytes(data)

    def _deliver(self, addr: object, data: bytes, now: float) -> None:
        for m in self.codec.decode(addr, data):
            if self.faults.fate() == 0:
                continue
            self.send(self.fc.handle(m, now), now)

    def forget_peers(self) -> None:
        """A reboot: the FC no longer knows who was connected."""
        self.peers.clear()
        self.codec.forget()

    def close(self) -> None:
        """Close the socket."""
        self._sock.close()


class FcPtyServer:
    """The fake FC on a pseudo-terminal: clients open :attr:`device` as a serial port."""

    def __init__(self, fc: FakeFC, faults: Faults | None = None,
                 signing: Signing | Literal["config"] | None = "config") -> None:
        self.fc = fc
        self.faults = faults or Faults()
        self.codec = Codec(_signing(fc, signing))
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.device = os.ttyname(self._slave)
        self._q = _Delayed()
        self._out = bytearray()

    @property
    def url(self) -> str:
        """What a MAVSDK client connects to."""
        return f"serial://{self.device}:921600"

    def send(self, msgs: Iterable[Msg], now: float) -> None:
        """Pack and write (through the faults)."""
        _to_wire(msgs, now, self.faults, self.codec, self._q, self._out.extend)
        self._flush()

    def _flush(self) -> None:
        while self._out:
            try:
                n = os.write(self._master, bytes(self._out[:4096]))
            except (BlockingIOError, InterruptedError):
                # nobody reading: a real UART drops what does not fit
                if len(self._out) > 1 << 16:
                    self._out.clear()
                return
            except OSError:
                self._out.clear()
                return
            del self._out[:n]

    def poll(self, now: float) -> None:
        """Read what the client wrote, handle it, write replies."""
        f = self.faults
        for _ in range(64):
            try:
                data = os.read(self._master, 4096)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            if not data:
                break
            if f.silent or self.fc.silent(now):
                continue
            if f.delay > 0:
                self._q.inc.append((now + f.delay, "pty", data))
            else:
                self._deliver(f.mangle(data), now)
        if self._q.inc:
            due = [x for x in self._q.inc if x[0] <= now]
            self._q.inc = [x for x in self._q.inc if x[0] > now]
            for _, _, data in due:
                self._deliver(f.mangle(data), now)
        if self._q.out:
            due_out = [x for x in self._q.out if x[0] <= now]
            self._q.out = [x for x in self._q.out if x[0] > now]
            for _, data in due_out:
                self._out += data
        self._flush()

    def _deliver(self, data: bytes, now: float) -> None:
        for m in self.codec.decode("pty", data):
            if self.faults.fate() == 0:
                continue
            self.send(self.fc.handle(m, now), now)

    def forget_peers(self) -> None:
        """A reboot: parser state is lost."""
        self.codec.forget()

    def close(self) -> None:
        """Close both ends."""
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)


class InProcessLink:
    """The FC link without sockets, in virtual time: a client sends and receives message
    objects. Faults apply (corruption really packs, flips a byte and re-parses)."""

    def __init__(self, fc: FakeFC, *, sysid: int = 245, compid: int = 190,
                 faults: Faults | None = None, keep: int = 10000) -> None:
        self.fc = fc
        self.sysid = sysid
        self.compid = compid
        self.faults = faults or Faults()
        self.codec = Codec()
        self._client = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.inbox: list[Msg] = []
        """Messages from the FC not yet taken by :meth:`receive`."""
        self._keep = keep
        self._delayed_out: list[tuple[float, Msg]] = []
        self._delayed_in: list[tuple[float, Msg]] = []

    # client side
    def send_to_fc(self, msg: Msg, now: float) -> None:
        """A client message; handled at once (or after Faults.delay at the next poll)."""
        f = self.faults
        for _ in range(f.fate()):
            m = self._through_wire(msg, self._client, (self.sysid, self.compid))
            if m is None:
                continue
            if f.delay > 0:
                self._delayed_in.append((now + f.delay, m))
            else:
                self.send(self.fc.handle(m, now, src=(self.sysid, self.compid)), now)

    def receive(self) -> list[Msg]:
        """Take every message the FC sent so far."""
        out, self.inbox = self.inbox, []
        return out

    # FC side
    def _through_wire(self, msg: Msg, packer: Any, peer: object) -> Msg | None:
        buf = msg.pack(packer)
        packer.seq = (packer.seq + 1) % 256
        if self.faults.corrupt > 0:
            wire = self.faults.mangle(buf)
            if wire != buf:
                got = self.codec.decode(("corrupt", peer), wire)
                return got[0] if got else None
        return msg

    def send(self, msgs: Iterable[Msg], now: float) -> None:
        """FC messages to the client."""
        f = self.faults
        for m in msgs:
            for _ in range(f.fate()):
                mm = self._through_wire(m, self.codec._mav, "fc")
                if mm is None:
                    continue
                if f.delay > 0:
                    self._delayed_out.append((now + f.delay, mm))
                else:
                    self.inbox.append(mm)
        if len(self.inbox) > self._keep:
            del self.inbox[: len(self.inbox) - self._keep]

    def poll(self, now: float) -> None:
        """Release delayed messages that fell due."""
        if self._delayed_in:
            due = [m for t, m in self._delayed_in if t <= now]
            self._delayed_in = [x for x in self._delayed_in if x[0] > now]
            for m in due:
                self.send(self.fc.handle(m, now, src=(self.sysid, self.compid)), now)
        if self._delayed_out:
            self.inbox.extend(m for t, m in self._delayed_out if t <= now)
            self._delayed_out = [x for x in self._delayed_out if x[0] > now]

    def forget_peers(self) -> None:
        """Nothing to forget in one process."""

    def close(self) -> None:
        """Nothing to release."""


class _Runner:
    def __init__(self, plant: PlantPort, fc: FakeFC, transports: Iterable[Transport],
                 dt: float | None = None,
                 extra_ticks: Iterable[Callable[[float], None]] = ()) -> None:
        self.plant = plant
        self.fc = fc
        self.transports = list(transports)
        self.dt = dt if dt is not None else 1.0 / fc.cfg.fakes.plant_rate
        self.extra_ticks = list(extra_ticks)
        self.lock = threading.RLock()
        """Held while stepping; take it to touch plant or FC from another thread."""

    def step_once(self) -> None:
        """One plant step: FC tick, its messages out, extra ticks (e.g. the servo), physics."""
        now = self.plant.t
        out = self.fc.tick(now)
        if out:
            for tr in self.transports:
                tr.send(out, now)
        for f in self.extra_ticks:
            f(now)
        self.plant.step(self.dt)

    def poll(self) -> None:
        """Let every transport receive and answer."""
        now = self.plant.t
        for tr in self.transports:
            tr.poll(now)

    # fault hooks
    def reboot(self) -> None:
        """Reboot the FC: rotors stop, state resets, silence, peers forgotten."""
        with self.lock:
            self.fc.reboot(self.plant.t)
            for tr in self.transports:
                tr.forget_peers()

    def drain_battery(self, mah: float) -> None:
        """Take charge out of the plant's battery [mAh] (the plant must offer
        ``drain_battery``)."""
        drain = getattr(self.plant, "drain_battery", None)
        if drain is None:
            raise NotImplementedError(f"{type(self.plant).__name__} has no drain_battery(mah)")
        with self.lock:
            drain(mah)


class FastRunner(_Runner):
    """Steps as fast as the CPU allows (virtual time), polling transports every step."""

    def run_for(self, seconds: float, until: Callable[[], bool] | None = None) -> float:
        """Advance ``seconds`` of plant time (or until ``until()`` is true); returns plant t."""
        end = self.plant.t + seconds - 1e-9
        with self.lock:
            while self.plant.t < end:
                self.poll()
                self.step_once()
                if until is not None and until():
                    break
        return self.plant.t


class RealTimeRunner(_Runner):
    """Steps plant and FC on the wall clock in a daemon thread (``speed`` x real time)."""

    def __init__(self, plant: PlantPort, fc: FakeFC, transports: Iterable[Transport],
                 dt: float | None = None, speed: float = 1.0,
                 extra_ticks: Iterable[Callable[[float], None]] = (),
                 max_catch_up: float = 0.05) -> None:
        super().__init__(plant, fc, transports, dt, extra_ticks)
        self.speed = speed
        self.max_catch_up = max_catch_up
        self.stalls = 0
        """Times the runner fell more than max_catch_up behind and skipped ahead."""
        self.last_stall = (0.0, 0.0)
        """(plant time [s], how far behind real time it was [s]) of the latest stall."""
        self.longest_stall = 0.0
        """[s] the most the plant has been behind real time when it skipped ahead."""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    def start(self) -> RealTimeRunner:
        """Start the thread."""
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="fake-fc", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        try:
            t_wall0 = time.monotonic()
            t_plant0 = self.plant.t
            while not self._stop.is_set():
                target = t_plant0 + (time.monotonic() - t_wall0) * self.speed
                with self.lock:
                    self.poll()
                    if target - self.plant.t > self.max_catch_up:
                        behind = (target - self.plant.t) / self.speed
                        self.last_stall = (self.plant.t, behind)
                        self.longest_stall = max(self.longest_stall, behind)
                        self.stalls += 1
                        t_wall0 = time.monotonic()
                        t_plant0 = self.plant.t
                        target = t_plant0
                    while self.plant.t + 0.5 * self.dt <= target:
                        self.step_once()
                    self.poll()
                    due = t_wall0 + (self.plant.t + 0.5 * self.dt - t_plant0) / self.speed
                # until the next step is due (so one wake-up per step), polling at least at 1 kHz
                time.sleep(min(max(due - time.monotonic(), 0.0), 0.001))
        except BaseException as e:  # surfaced to the owner through .error
            self.error = e

    def stop(self) -> None:
        """Stop the thread (waits for it, at most 2 s)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def __enter__(self) -> RealTimeRunner:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
        for tr in self.transports:
            tr.close()
