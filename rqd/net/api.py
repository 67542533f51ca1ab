"""The daemon's Zenoh API: state and events out, commands and mocap in, a liveliness token.

Zenoh calls the handlers on its own threads; they never block. A command first meets the
token bucket there, on the Zenoh thread: past ``command_rate_limit`` it is refused
(``rate_limited``) on that thread and never reaches the loop, so a flood costs the control loop
nothing. What the bucket admits, and every sample, is handed to the asyncio loop
(``call_soon_threadsafe``), where a bounded queue holds accepted commands until the control loop
takes them: a flooding client is refused, never queued without bound, and cannot stall the loop.
Replies are JSON ``{"ok": true, ...}`` or ``{"ok": false, "error": {"code", "message"}}``.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import threading
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from rqd.config.zenoh import Zenoh
from rqd.net.session import (
    alive_key,
    build_config,
    cmd_key,
    event_key,
    mocap_key,
    operator_key,
    state_key,
)

log = logging.getLogger(__name__)

OPEN_TIMEOUT = 5.0  # s, deadline on opening the session


def error_reply(code: str, message: str, **extra: Any) -> dict[str, Any]:
    """A refusal in the contract's shape."""
    return {"ok": False, "error": {"code": code, "message": message}, **extra}


@dataclass
class CommandRequest:
    """One command from a remote user, waiting for the core's answer."""

    verb: str
    payload: Any
    received: float
    query: Any = field(repr=False)
    replied: bool = False

    def reply(self, body: dict[str, Any]) -> None:
        """Send the reply (once) and release the query so the caller's get() returns."""
        if self.replied:
            return
        self.replied = True
        try:
            self.query.reply(self.query.key_expr, json.dumps(body, default=str))
        except Exception as e:  # a caller that went away must not hurt the loop
            log.debug("reply to %s failed: %s", self.verb, e)
        finally:
            try:
                self.query.drop()
            except Exception:
                pass


class TokenBucket:
    """Rate limiter: ``rate`` tokens per second, at most ``burst`` stored."""

    def __init__(self, rate: float, burst: float, now: float) -> None:
        self.rate, self.burst = rate, burst
        self.tokens, self.t = burst, now

    def take(self, now: float) -> bool:
        """Spend a token if there is one."""
        self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
        self.t = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


@dataclass
class ApiStats:
    """Counters the state publishes under ``api``."""

    commands: int = 0
    refused_rate: int = 0
    refused_busy: int = 0
    malformed: int = 0
    mocap: int = 0
    publish_errors: int = 0


class ZenohApi:
    """Daemon side of the contract's Zenoh keys for one vehicle."""

    def __init__(self, cfg: Zenoh, verbs: Iterable[str], clock: Callable[[], float],
                 max_pending: int = 64) -> None:
        self.cfg = cfg
        self.vid = cfg.vehicle_id
        self.verbs = frozenset(verbs)
        self.clock = clock
        self.stats = ApiStats()
        self._pending: deque[CommandRequest] = deque()
        self._max_pending = max_pending
        self._mocap: deque[tuple[float, Any]] = deque(maxlen=256)
        self._bucket = TokenBucket(cfg.command_rate_limit, max(5.0, cfg.command_rate_limit / 2),
                                   clock())
        self._admit_lock = threading.Lock()
        """Guards the bucket, the two counters the Zenoh threads update and ``_closing``: a
        Zenoh thread replies under it, so once close() has set ``_closing`` no thread but
        close's own touches the session."""
        self._closing = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._session: zenoh.Session | None = None
        self._entities: list[Any] = []
        self._state_pub: Any = None
        self._event_pub: Any = None
        self.operators: set[str] = set()
        """Operator names whose liveliness token is up (rqd/op/<name>/alive)."""
        self._operators_gone_at = math.inf
        """When the last operator's token went (inf: none was ever seen)."""

    @property
    def session(self) -> zenoh.Session | None:
        """The open session, if any."""
        return self._session

    async def start(self) -> None:
        """Open the session (off the loop, with a deadline) and declare every key."""
        self._loop = asyncio.get_running_loop()
        conf = build_config(self.cfg)
        try:
            self._session = await asyncio.wait_for(
                self._loop.run_in_executor(None, zenoh.open, conf), OPEN_TIMEOUT)
        except TimeoutError:
            raise RuntimeError(f"zenoh: opening the session took more than {OPEN_TIMEOUT} s "
                               f"(listen {list(self.cfg.listen)}, connect "
                               f"{list(self.cfg.connect)})") from None
        s = self._session
        self._state_pub = s.declare_publisher(state_key(self.vid))
        self._event_pub = s.declare_publisher(event_key(self.vid))
        self._entities = [
            s.declare_queryable(cmd_key(self.vid, "*"), self._on_query_thread),
            s.declare_subscriber(mocap_key(self.vid), self._on_mocap_thread),
            s.liveliness().declare_token(alive_key(self.vid)),
            s.liveliness().declare_subscriber(operator_key("*"), self._on_operator_thread,
                                              history=True),
            self._state_pub, self._event_pub,
        ]

    async def close(self) -> None:
        """Refuse what is pending, undeclare everything and close the session. From here on
        queries get ``shutting_down`` and publishing is a no-op, so nothing uses a publisher
        or the session while another thread undeclares and closes them."""
        with self._admit_lock:
            self._closing = True
        self._state_pub = self._event_pub = None
        for req in self.take_commands():
            req.reply(error_reply("shutting_down", "rqd is shutting down"))
        s, self._session = self._session, None
        if s is None:
            return
        ents, self._entities = self._entities, []

        def _close() -> None:
            for e in reversed(ents):
                try:
                    e.undeclare()
                except Exception:
                    pass
            s.close()

        loop = asyncio.get_running_loop()
        try:
            await asyncio.wait_for(loop.run_in_executor(None, _close), OPEN_TIMEOUT)
        except TimeoutError:
            log.warning("zenoh: closing the session timed out")

    # -- Zenoh threads: hand over only -------------------------------------------------
    def _on_query_thread(self, query: Any) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            query.drop()
            return
        with self._admit_lock:
            refusal: dict[str, Any] | None
            if self._closing:
                refusal = error_reply("shutting_down", "rqd is shutting down")
            else:
                self.stats.commands += 1
                refusal = None if self._bucket.take(self.clock()) else error_reply(
                    "rate_limited", f"more than {self.cfg.command_rate_limit:g} commands per "
                                    "second: refused")
                if refusal is not None:
                    self.stats.refused_rate += 1
            if refusal is not None:
                verb = str(query.key_expr).rsplit("/", 1)[-1]
                CommandRequest(verb=verb, payload=None, received=0.0, query=query).reply(
                    refusal)
                return
        try:
            loop.call_soon_threadsafe(self._accept, query)
        except RuntimeError:  # loop closing
            query.drop()

    def _on_mocap_thread(self, sample: Any) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        try:
            payload = sample.payload.to_bytes()
            loop.call_soon_threadsafe(self._accept_mocap, payload)
        except RuntimeError:
            pass

    def _on_operator_thread(self, sample: Any) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        try:
            parts = str(sample.key_expr).split("/")
            up = sample.kind == zenoh.SampleKind.PUT
            loop.call_soon_threadsafe(self._operator, parts[2] if len(parts) == 4 else "?", up)
        except RuntimeError:
            pass

    # -- on the loop --------------------------------------------------------------------
    def _operator(self, name: str, up: bool) -> None:
        if up:
            self.operators.add(name)
        else:
            self.operators.discard(name)
            if not self.operators:
                self._operators_gone_at = self.clock()

    def operator_link(self, now: float) -> tuple[bool, float]:
        """(an operator is there, seconds since the last one went: 0 while one is, inf when
        none was ever seen)."""
        if self.operators:
            return True, 0.0
        return False, max(0.0, now - self._operators_gone_at)

    def _accept(self, query: Any) -> None:
        now = self.clock()
        verb = str(query.key_expr).rsplit("/", 1)[-1]
        req = CommandRequest(verb=verb, payload=None, received=now, query=query)
        if self._closing:
            req.reply(error_reply("shutting_down", "rqd is shutting down"))
            return
        if verb not in self.verbs:
            self.stats.malformed += 1
            req.reply(error_reply("unknown_verb", f"unknown command {verb!r}; known: "
                                                  + ", ".join(sorted(self.verbs))))
            return
        raw = query.payload.to_bytes() if query.payload is not None else b""
        try:
            req.payload = json.loads(raw) if raw.strip() else {}
        except (ValueError, UnicodeDecodeError, RecursionError) as e:
            self.stats.malformed += 1
            what = "nested too deeply" if isinstance(e, RecursionError) else f"not JSON: {e}"
            req.reply(error_reply("malformed", f"{verb}: payload is {what}"))
            return
        if len(self._pending) >= self._max_pending:
            self.stats.refused_busy += 1
            req.reply(error_reply("busy", f"{self._max_pending} commands already waiting"))
            return
        self._pending.append(req)

    def _accept_mocap(self, payload: bytes) -> None:
        self.stats.mocap += 1
        self._mocap.append((self.clock(), payload))

    def take_commands(self) -> list[CommandRequest]:
        """The commands accepted since the last call, oldest first."""
        out = list(self._pending)
        self._pending.clear()
        return out

    def take_mocap(self) -> list[tuple[float, bytes]]:
        """Raw mocap payloads with their arrival time on the loop clock."""
        out = list(self._mocap)
        self._mocap.clear()
        return out

    def publish_state(self, state: dict[str, Any]) -> None:
        """Publish the state (non-blocking; congestion drops, never waits)."""
        self._put(self._state_pub, state)

    def publish_event(self, event: dict[str, Any]) -> None:
        """Publish an event."""
        self._put(self._event_pub, event)

    def _put(self, pub: Any, body: dict[str, Any]) -> None:
        if pub is None:
            return
        try:
            pub.put(json.dumps(body, default=str))
        except Exception as e:
            self.stats.publish_errors += 1
            log.debug("zenoh put failed: %s", e)
