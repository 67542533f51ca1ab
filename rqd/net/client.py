"""A remote user's side of the Zenoh contract: send commands, follow state and events.

Used by ``rqd cmd`` and ``rqd watch``, by the tests, and by anyone scripting a vehicle.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import socket
import threading
from collections.abc import Callable
from typing import Any

import zenoh

from rqd.config.zenoh import Zenoh
from rqd.net.session import (
    alive_key,
    cmd_key,
    event_key,
    key,
    open_session,
    operator_key,
    state_key,
)


def operator_name(z: Zenoh) -> str:
    """This operator's name in ``rqd/op/<name>/alive``: the Zenoh user name when there is one,
    else ``<host>-<pid>`` (characters a key chunk cannot hold become ``_``)."""
    user = z.usrpwd.user if z.usrpwd is not None and z.usrpwd.user else None
    raw = user or f"{socket.gethostname()}-{os.getpid()}"
    return re.sub(r"[^A-Za-z0-9_.-]", "_", raw)[:64] or "operator"


def default_connect(z: Zenoh) -> tuple[str, ...]:
    """Where a client on this machine finds the daemon: its listen endpoints (0.0.0.0 as
    127.0.0.1), else its connect endpoints (a router)."""
    if z.listen:
        return tuple(e.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]") for e in z.listen)
    return z.connect


class Client:
    """A Zenoh peer that talks to one or more rqd daemons."""

    def __init__(self, z: Zenoh, connect: tuple[str, ...] | None = None, *,
                 operator: bool = True) -> None:
        self.z = z
        self.session: zenoh.Session = open_session(
            z, mode="peer", connect=connect if connect is not None else default_connect(z),
            listen=())
        self._subs: list[Any] = []
        self.operator = operator_name(z) if operator else None
        """The name this client holds an operator token under (rqd/op/<name>/alive), which
        vehicles with ``failsafe.operator_required`` watch; None: it holds none."""
        if self.operator is not None:
            self._subs.append(self.session.liveliness().declare_token(
                operator_key(self.operator)))

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Undeclare and close."""
        for s in self._subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        self._subs.clear()
        self.session.close()

    def command(self, verb: str, args: dict[str, Any] | None = None, *,
                vehicle: str | None = None, timeout: float = 3.0) -> dict[str, Any]:
        """Send one command and return the reply; a refusal when nobody answers."""
        vid = vehicle or self.z.vehicle_id
        replies = self.session.get(cmd_key(vid, verb), payload=json.dumps(args or {}),
                                   timeout=timeout)
        for r in replies:
            if r.ok is not None:
                try:
                    body: dict[str, Any] = json.loads(r.ok.payload.to_bytes())
                except ValueError as e:
                    return {"ok": False, "error": {"code": "bad_reply",
                                                   "message": f"reply is not JSON: {e}"}}
                return body
            err = r.err.payload.to_string() if r.err is not None else "empty reply"
            return {"ok": False, "error": {"code": "zenoh_error", "message": err}}
        return {"ok": False, "error": {"code": "no_reply",
                                       "message": f"no vehicle {vid!r} answered within "
                                                  f"{timeout:g} s"}}

    def alive(self, timeout: float = 1.0) -> list[str]:
        """Vehicle ids whose liveliness token is up."""
        out = []
        for r in self.session.liveliness().get(key("*", "alive"), timeout=timeout):
            if r.ok is not None:
                out.append(str(r.ok.key_expr).split("/")[1])
        return sorted(set(out))

    def is_alive(self, vehicle: str | None = None, timeout: float = 1.0) -> bool:
        """Whether the vehicle's token is up."""
        vid = vehicle or self.z.vehicle_id
        return any(r.ok is not None for r in
                   self.session.liveliness().get(alive_key(vid), timeout=timeout))

    def on_state(self, cb: Callable[[dict[str, Any]], None], vehicle: str | None = None) -> None:
        """Call ``cb`` (on a Zenoh thread) with each state message."""
        self._subscribe(state_key(vehicle or self.z.vehicle_id), cb)

    def on_event(self, cb: Callable[[dict[str, Any]], None], vehicle: str | None = None) -> None:
        """Call ``cb`` (on a Zenoh thread) with each event."""
        self._subscribe(event_key(vehicle or self.z.vehicle_id), cb)

    def _subscribe(self, k: str, cb: Callable[[dict[str, Any]], None]) -> None:
        def handler(sample: Any) -> None:
            with contextlib.suppress(ValueError):
                cb(json.loads(sample.payload.to_bytes()))

        self._subs.append(self.session.declare_subscriber(k, handler))


class StateWaiter:
    """Collects state messages and waits for one that satisfies a predicate."""

    def __init__(self) -> None:
        self.latest: dict[str, Any] | None = None
        self.count = 0
        self._cv = threading.Condition()

    def __call__(self, state: dict[str, Any]) -> None:
        with self._cv:
            self.latest = state
            self.count += 1
            self._cv.notify_all()

    def wait(self, pred: Callable[[dict[str, Any]], bool], timeout: float) -> dict[str, Any] | None:
        """The first state (latest first) for which ``pred`` holds, or None after timeout."""
        with self._cv:
            ok = self._cv.wait_for(lambda: self.latest is not None and pred(self.latest), timeout)
            return self.latest if ok else None
