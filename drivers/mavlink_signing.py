"""MAVLink 2 message signing (https://mavlink.io/en/guide/message_signing.html) for the FC link.

MAVSDK (the native binding, v4) has no signing: its C++ core neither signs nor checks
signatures, and its connection API has no key. So the FC driver, when ``links.fc.signing`` is
set, gives MAVSDK a ``raw://`` connection and puts this module's :class:`SigningHop` between
MAVSDK and the FC's transport, in process: every frame MAVSDK sends is signed on its way out;
every frame from the FC is checked on its way in, and only accepted ones reach MAVSDK (with
the signature block taken off, as plain MAVLink 2, which is all MAVSDK understands). Nothing
listens on a local port, so no other process can inject a frame that would get signed.

The rules (the spec's):

- signature = the first 6 bytes of SHA-256(secret key + header + payload + CRC + link id +
  timestamp); the frame's incompat flag 0x01 says a 13-byte block (link id, 48-bit timestamp,
  signature) follows the CRC.
- timestamp: 10 microsecond units since 2015-01-01 00:00 UTC, from the wall clock, and
  strictly increasing on a link; we never send one lower than the highest one accepted.
- an incoming frame is accepted when its signature matches and its timestamp is newer than
  the last one accepted on its stream (link id, system, component); a new stream's first
  timestamp may be at most one minute behind ours (:data:`NEW_STREAM_WINDOW`). A frame with a
  bad signature does not move any timestamp.
- unsigned frames (MAVLink 1 ones included) are dropped, except the messages of
  :data:`UNSIGNED_ALLOWED` (RADIO_STATUS: a telemetry radio cannot sign).

Protocol constants are here, nowhere else. :class:`Signing` is pure (the wall clock is
injected); :class:`SigningHop` does the I/O in one reader thread and in MAVSDK's send callback.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import os
import select
import socket
import termios
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from rqd.config.links import MavlinkSigning

# ---- protocol constants ----------------------------------------------------------------------
STX_V1 = 0xFE
STX_V2 = 0xFD
HEADER_V1 = 6
HEADER_V2 = 10
CRC_LEN = 2
IFLAG_SIGNED = 0x01
SIGNATURE_BLOCK = 13
"""link id (1) + timestamp (6) + signature (6)."""
KEY_LEN = 32
EPOCH_2015 = 1420070400.0
"""2015-01-01T00:00:00Z as a Unix time [s]: the signing timestamp's zero."""
TICKS_PER_S = 100_000
"""The timestamp counts 10 microsecond ticks."""
NEW_STREAM_WINDOW = 60 * TICKS_PER_S
"""A new stream's first timestamp may be this far behind ours (one minute) [ticks]."""
UNSIGNED_ALLOWED = frozenset({mavlink.MAVLINK_MSG_ID_RADIO_STATUS})
"""Messages accepted unsigned on a signed link."""
MAX_STREAMS = 256
"""Streams remembered; beyond that the oldest is forgotten (a flood of fake senders)."""
MAX_READ = 4096
WRITE_WAIT = 0.005
"""Longest wait [s] for room in a full serial output buffer, per try (three tries)."""


def _crc_extra(msgid: int) -> int | None:
    cls = mavlink.mavlink_map.get(msgid)
    return None if cls is None else int(cls.crc_extra)


def _crc(data: bytes, extra: int) -> int:
    c = mavlink.x25crc(data)
    c.accumulate(bytes((extra,)))
    return int(c.crc)


def timestamp_at(wall: float) -> int:
    """The signing timestamp [10 us ticks since 2015] of a Unix time [s] (0 before 2015)."""
    return max(0, int((wall - EPOCH_2015) * TICKS_PER_S))


def parse_key(raw: bytes, source: str) -> bytes:
    """The 32-byte secret key in a key file's bytes (``source`` names it in errors).

    The file holds either the key as 64 hexadecimal digits, or a passphrase whose SHA-256 is
    the key (how MAVProxy's and Mission Planner's ``signing setup`` make one from a phrase),
    or the raw 32 bytes. Reading the file (its mode and owner) is the runtime's
    (:func:`rqd.runtime.secrets.read_signing_key`): this driver never opens a secret file.
    """
    try:
        text = raw.decode("utf-8").strip()
    except UnicodeDecodeError:
        if len(raw) == KEY_LEN:
            return raw
        raise ValueError(f"{source} is neither 64 hex digits, a passphrase nor a raw "
                         f"{KEY_LEN}-byte key") from None
    if not text:
        raise ValueError(f"{source} is empty")
    if len(text) == 2 * KEY_LEN:
        with contextlib.suppress(ValueError):
            return bytes.fromhex(text)
    return hashlib.sha256(text.encode("utf-8")).digest()


# ---- framing ---------------------------------------------------------------------------------

@dataclass
class FramerStats:
    """What the framer threw away."""

    frames: int = 0
    bad_bytes: int = 0
    """Bytes skipped while looking for a frame start (noise, corrupted or unknown frames)."""


class Framer:
    """Whole MAVLink 1/2 frames, CRC checked, out of a byte stream (noise is skipped)."""

    def __init__(self, max_buffer: int = 1 << 16) -> None:
        self._buf = bytearray()
        self._max = max_buffer
        self.stats = FramerStats()

    def feed(self, data: bytes) -> list[bytes]:
        """The complete frames that ``data`` finishes (kept bytes wait for the rest)."""
        b = self._buf
        b += data
        out: list[bytes] = []
        while b:
            i = 0
            while i < len(b) and b[i] not in (STX_V1, STX_V2):
                i += 1
            if i:
                del b[:i]
                self.stats.bad_bytes += i
                continue
            v2 = b[0] == STX_V2
            head = HEADER_V2 if v2 else HEADER_V1
            if len(b) < 3:
                break
            if v2 and b[2] & ~IFLAG_SIGNED:
                self._skip()
                continue
            total = head + b[1] + CRC_LEN + (SIGNATURE_BLOCK if v2 and b[2] & IFLAG_SIGNED else 0)
            if len(b) < total:
                if len(b) > self._max:
                    self._skip()
                    continue
                break
            msgid = (b[7] | b[8] << 8 | b[9] << 16) if v2 else b[5]
            extra = _crc_extra(msgid)
            end = head + b[1]
            if extra is None or _crc(bytes(b[1:end]), extra) != (b[end] | b[end + 1] << 8):
                self._skip()
                continue
            out.append(bytes(b[:total]))
            del b[:total]
            self.stats.frames += 1
        return out

    def _skip(self) -> None:
        del self._buf[:1]
        self.stats.bad_bytes += 1


def frame_msgid(frame: bytes) -> int:
    """The message id of a whole frame."""
    return (frame[7] | frame[8] << 8 | frame[9] << 16) if frame[0] == STX_V2 else frame[5]


def frame_source(frame: bytes) -> tuple[int, int]:
    """(system id, component id) of a whole frame."""
    return (frame[5], frame[6]) if frame[0] == STX_V2 else (frame[3], frame[4])


def is_signed(frame: bytes) -> bool:
    """Whether a whole frame carries a signature block."""
    return frame[0] == STX_V2 and bool(frame[2] & IFLAG_SIGNED)


def strip_signature(frame: bytes) -> bytes:
    """The same MAVLink 2 frame unsigned (flag cleared, CRC recomputed, block removed)."""
    if not is_signed(frame):
        return frame
    end = HEADER_V2 + frame[1]
    extra = _crc_extra(frame_msgid(frame))
    if extra is None:
        raise ValueError(f"message id {frame_msgid(frame)} unknown: cannot re-checksum it")
    body = bytearray(frame[:end])
    body[2] &= ~IFLAG_SIGNED
    return bytes(body) + _crc(bytes(body[1:]), extra).to_bytes(2, "little")


# ---- signing state ---------------------------------------------------------------------------

@dataclass
class SigningStats:
    """Counters of one end of a signed link."""

    signed: int = 0
    """Frames we signed and sent."""
    unsignable: int = 0
    """Frames we could not sign (MAVLink 1, unknown message, malformed) and so did not send."""
    accepted: int = 0
    """Incoming frames with a good signature and a fresh timestamp."""
    accepted_unsigned: int = 0
    """Incoming unsigned frames the spec lets through (:data:`UNSIGNED_ALLOWED`)."""
    unsigned: int = 0
    """Incoming unsigned frames dropped."""
    bad_signature: int = 0
    """Incoming signed frames whose signature does not match our key."""
    replayed: int = 0
    """Incoming frames with a good signature but a stale timestamp (replay, or a clock more
    than a minute behind)."""

    @property
    def dropped(self) -> int:
        """Incoming frames dropped for any reason."""
        return self.unsigned + self.bad_signature + self.replayed

    def as_dict(self) -> dict[str, int]:
        """The counters by name."""
        return {f.name: int(getattr(self, f.name)) for f in fields(self)}


class Signing:
    """Signs outgoing and verifies incoming MAVLink 2 frames with one secret key (pure apart
    from the injected wall clock; thread-safe)."""

    def __init__(self, key: bytes, link_id: int = 0,
                 wall: Callable[[], float] = time.time) -> None:
        if len(key) != KEY_LEN:
            raise ValueError(f"a MAVLink signing key is {KEY_LEN} bytes, got {len(key)}")
        if not 0 <= link_id <= 255:
            raise ValueError(f"link id {link_id} outside 0..255")
        self._key = bytes(key)
        self.link_id = link_id
        self._wall = wall
        self._ts = 0
        self._streams: dict[tuple[int, int, int], int] = {}
        self._lock = threading.Lock()
        self.stats = SigningStats()

    def __repr__(self) -> str:  # never the key
        return f"Signing(link_id={self.link_id}, key=<redacted>)"

    @property
    def timestamp(self) -> int:
        """The last timestamp sent or accepted [10 us ticks since 2015]."""
        return self._ts

    def _signature(self, signed_part: bytes) -> bytes:
        return hashlib.sha256(self._key + signed_part).digest()[:6]

    def sign(self, frame: bytes) -> bytes | None:
        """``frame`` (one whole unsigned MAVLink 2 frame) signed; None (counted) when it
        cannot be: MAVLink 1, an unknown message id, a malformed or already signed frame."""
        if (len(frame) < HEADER_V2 + CRC_LEN or frame[0] != STX_V2 or frame[2] != 0
                or len(frame) != HEADER_V2 + frame[1] + CRC_LEN):
            self.stats.unsignable += 1
            return None
        extra = _crc_extra(frame_msgid(frame))
        if extra is None:
            self.stats.unsignable += 1
            return None
        body = bytearray(frame[:-CRC_LEN])
        body[2] |= IFLAG_SIGNED
        crc = _crc(bytes(body[1:]), extra)
        with self._lock:
            self._ts = max(self._ts + 1, timestamp_at(self._wall()))
            ts = self._ts
            self.stats.signed += 1
        part = bytes(body) + crc.to_bytes(2, "little") + bytes((self.link_id,)) \
            + ts.to_bytes(6, "little")
        return part + self._signature(part)

    def verify(self, frame: bytes) -> bool:
        """Whether to accept ``frame`` (one whole, CRC-checked frame); counts the verdict."""
        if not is_signed(frame):
            with self._lock:
                if frame_msgid(frame) in UNSIGNED_ALLOWED:
                    self.stats.accepted_unsigned += 1
                    return True
                self.stats.unsigned += 1
            return False
        if not hmac.compare_digest(self._signature(frame[:-6]), frame[-6:]):
            with self._lock:
                self.stats.bad_signature += 1
            return False
        link = frame[-SIGNATURE_BLOCK]
        ts = int.from_bytes(frame[-12:-6], "little")
        sysid, compid = frame_source(frame)
        stream = (link, sysid, compid)
        with self._lock:
            last = self._streams.get(stream)
            if (ts <= last) if last is not None else (ts + NEW_STREAM_WINDOW < self._ts):
                self.stats.replayed += 1
                return False
            if last is None and len(self._streams) >= MAX_STREAMS:
                self._streams.pop(next(iter(self._streams)))
            self._streams[stream] = ts
            self._ts = max(self._ts, ts)
            self.stats.accepted += 1
        return True


def signing_of(s: MavlinkSigning, key: bytes, wall: Callable[[], float] = time.time) -> Signing:
    """The :class:`Signing` of a ``links.fc.signing`` section with its key (32 bytes)."""
    return Signing(key, s.link_id, wall)


# ---- the hop between MAVSDK and the FC -------------------------------------------------------

class _Transport:
    """The FC side of the hop: UDP (udpout/udpin) or a serial device."""

    def __init__(self, url: str) -> None:
        self.url = url
        self._sock: socket.socket | None = None
        self._fd: int | None = None
        self._peer: tuple[str, int] | None = None
        self._fixed_peer = False
        self.last_from: tuple[str, int] | None = None
        """udpin: where the last datagram came from (the peer once a frame from it verified)."""
        scheme, _, rest = url.partition("://")
        if scheme in ("udpout", "udpin"):
            host, _, port = rest.rpartition(":")
            addr = (socket.gethostbyname(host), int(port))
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setblocking(False)
            if scheme == "udpout":
                s.bind(("127.0.0.1" if addr[0].startswith("127.") else "0.0.0.0", 0))
                self._peer, self._fixed_peer = addr, True
            else:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                s.bind(addr)
            self._sock = s
        elif scheme == "serial":
            dev, _, baud = rest.rpartition(":")
            if not dev:
                dev, baud = rest, "57600"
            speed = getattr(termios, f"B{int(baud)}", None)
            if speed is None:
                raise OSError(f"serial speed {baud} not supported by termios")
            fd = os.open(dev, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
            try:
                tty.setraw(fd)
                attrs = termios.tcgetattr(fd)
                attrs[4] = attrs[5] = speed
                termios.tcsetattr(fd, termios.TCSANOW, attrs)
            except termios.error:
                pass  # a pseudo-terminal (the fake FC) takes no speed
            self._fd = fd
        else:
            raise OSError(f"MAVLink signing supports udpout://, udpin:// and serial:// links, "
                          f"not {scheme}://")

    def fileno(self) -> int:
        if self._sock is not None:
            return self._sock.fileno()
        assert self._fd is not None
        return self._fd

    def read(self) -> bytes | None:
        """What is waiting (b"" if nothing), None when the transport is gone."""
        try:
            if self._sock is not None:
                data, addr = self._sock.recvfrom(65535)
                if self._fixed_peer and addr != self._peer:
                    return b""  # udpout: only the FC's address
                self.last_from = addr
                return data
            assert self._fd is not None
            data = os.read(self._fd, MAX_READ)
            return data if data else None
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            return None

    def confirm_peer(self) -> None:
        """udpin: answer the sender of the last datagram (called once a frame from it verified,
        so a stranger's datagram cannot divert our traffic)."""
        if not self._fixed_peer and self.last_from is not None:
            self._peer = self.last_from

    def write(self, data: bytes) -> bool:
        """Send one frame; False if it could not go out whole (nothing is retried later)."""
        try:
            if self._sock is not None:
                if self._peer is None:
                    return False  # udpin: nobody heard yet
                self._sock.sendto(data, self._peer)
                return True
            assert self._fd is not None
            view = memoryview(data)
            for _ in range(3):  # a full UART buffer: wait briefly for room, then give up
                try:
                    view = view[os.write(self._fd, view):]
                except BlockingIOError:
                    select.select([], [self._fd], [], WRITE_WAIT)
                    continue
                if not view:
                    return True
            return False
        except OSError:
            return False

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.close(self._fd)
        self._sock, self._fd = None, None


class SigningHop:
    """MAVSDK (a ``raw://`` connection) <-> :class:`Signing` <-> the FC's transport.

    ``open()`` opens the FC side (blocking: call it off the event loop); ``attach(mavsdk)``
    subscribes to MAVSDK's outgoing bytes and starts the reader thread; ``close()`` stops both
    (the thread is joined within ``join_timeout``). ``on_problem`` (any thread) hears each kind
    of rejected traffic, at most once a second, e.g. to count it as a link error.
    """

    def __init__(self, url: str, signing: Signing,
                 on_problem: Callable[[str], None] | None = None,
                 join_timeout: float = 1.0) -> None:
        self.url = url
        self.signing = signing
        self.framer = Framer()
        self._out_framer = Framer()
        self.on_problem = on_problem
        self.join_timeout = join_timeout
        self.tx_failed = 0
        self._tr: _Transport | None = None
        self._mavsdk: Any = None
        self._handle: Any = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._reported: dict[str, float] = {}
        self._seen = SigningStats()

    @property
    def stats(self) -> SigningStats:
        """The signing counters."""
        return self.signing.stats

    def open(self) -> None:
        """Open the FC's transport (OSError if it cannot be)."""
        self._tr = _Transport(self.url)

    def attach(self, mavsdk: Any) -> None:
        """Start moving frames between ``mavsdk`` (added with ``raw://``) and the FC."""
        if self._tr is None:
            raise RuntimeError("SigningHop.attach before open")
        self._mavsdk = mavsdk
        self._handle = mavsdk.subscribe_raw_bytes_to_be_sent(self._outgoing)
        self._stop.clear()
        self._thread = threading.Thread(target=self._reader, name="rqd-fc-signing",
                                        daemon=True)
        self._thread.start()

    def _outgoing(self, data: bytes) -> None:
        """MAVSDK's thread: sign each frame and send it."""
        tr = self._tr
        if tr is None:
            return
        for frame in self._out_framer.feed(data):
            signed = self.signing.sign(frame)
            if signed is not None and not tr.write(signed):
                self.tx_failed += 1

    def _reader(self) -> None:
        tr = self._tr
        while tr is not None and not self._stop.is_set():
            try:
                ready, _, _ = select.select([tr], [], [], 0.1)
            except (OSError, ValueError):
                return
            if not ready:
                continue
            for _ in range(64):
                data = tr.read()
                if data is None:
                    self._problem("transport", f"fc: {self.url} closed")
                    return
                if not data:
                    break
                if self.feed(data):
                    tr.confirm_peer()

    def feed(self, data: bytes) -> list[bytes]:
        """Bytes from the FC: frame, verify, hand the accepted ones to MAVSDK (unsigned);
        returns those frames (also used by the tests)."""
        passed: list[bytes] = []
        for frame in self.framer.feed(data):
            if not self.signing.verify(frame):
                continue
            plain = strip_signature(frame)
            passed.append(plain)
            m = self._mavsdk
            if m is not None:
                m.pass_received_raw_bytes(plain)
        self._report()
        return passed

    def _report(self) -> None:
        s, seen = self.signing.stats, self._seen
        for name, text in (("bad_signature", "bad MAVLink signature (wrong signing key?)"),
                           ("unsigned", "unsigned MAVLink from the FC refused (is signing set "
                                        "up on the FC?)"),
                           ("replayed", "stale MAVLink signature timestamp (replay, or a "
                                        "clock behind)")):
            n = getattr(s, name)
            if n > getattr(seen, name):
                setattr(seen, name, n)
                self._problem(name, f"fc: {n} message(s) dropped: {text}")

    def _problem(self, kind: str, text: str) -> None:
        now = time.monotonic()
        if self.on_problem is None or now - self._reported.get(kind, -1e9) < 1.0:
            return
        self._reported[kind] = now
        self.on_problem(text)

    def diagnosis(self) -> str:
        """Why nothing may have come through, from the counters ("" if nothing was dropped)."""
        s = self.signing.stats
        parts = []
        if s.bad_signature:
            parts.append(f"{s.bad_signature} message(s) from the FC had a bad signature "
                         "(wrong key in links.fc.signing.key_file?)")
        if s.unsigned:
            parts.append(f"{s.unsigned} unsigned message(s) from the FC were refused (is "
                         "signing set up on the FC?)")
        if s.replayed:
            parts.append(f"{s.replayed} message(s) had a stale signing timestamp")
        return "; ".join(parts)

    def close(self) -> None:
        """Stop the reader, unsubscribe from MAVSDK, close the transport (idempotent)."""
        self._stop.set()
        m, h = self._mavsdk, self._handle
        self._mavsdk = self._handle = None
        if m is not None and h is not None:
            with contextlib.suppress(Exception):
                m.unsubscribe_raw_bytes_to_be_sent(h)
        t = self._thread
        self._thread = None
        if t is not None and t is not threading.current_thread():
            t.join(self.join_timeout)
        tr, self._tr = self._tr, None
        if tr is not None:
            tr.close()



# ---- putting the key on the flight controller ------------------------------------------------

SETUP_SOURCE = (255, 190)
"""(system, component) SETUP_SIGNING is sent from: a ground station's ids."""


def setup_signing_on_fc(connect: str, key: bytes, *, baud: int = 115200, timeout: float = 15.0,
                        wall: Callable[[], float] = time.time) -> tuple[int, int]:
    """Put ``key`` on the flight controller at ``connect`` with SETUP_SIGNING, then wait until
    its heartbeats come signed with that key. Returns the FC's (system, component).

    ``connect`` is a pymavlink address: the FC's USB port (``/dev/ttyACM0``), or
    ``tcp:HOST:PORT`` / ``udpin:HOST:PORT`` (SITL). ArduPilot stores the key and its timestamp,
    and from then on signs on every port and refuses unsigned or badly signed messages on all
    but its first (USB) one. Raises TimeoutError (with what was seen) or OSError."""
    from pymavlink import mavutil

    signing = Signing(key, wall=wall)
    conn = mavutil.mavlink_connection(connect, baud=baud, source_system=SETUP_SOURCE[0],
                                      source_component=SETUP_SOURCE[1], autoreconnect=False)
    try:
        hb = conn.wait_heartbeat(timeout=timeout)
        if hb is None:
            raise TimeoutError(f"{connect}: no heartbeat from a flight controller within "
                               f"{timeout:g} s")
        target = (hb.get_srcSystem(), hb.get_srcComponent())
        conn.mav.setup_signing_send(target[0], target[1], list(key), timestamp_at(wall()))
        deadline = time.monotonic() + timeout
        seen = 0
        while time.monotonic() < deadline:
            m = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if m is None or (m.get_srcSystem(), m.get_srcComponent()) != target:
                continue
            seen += 1
            if signing.verify(bytes(m.get_msgbuf())):
                return target
        raise TimeoutError(f"{connect}: SETUP_SIGNING sent to system {target[0]}, but none of "
                           f"its {seen} heartbeats since came signed with the key")
    finally:
        conn.close()
