"""Mutual TLS as the vehicle's default (issue 17): configs/jetson.toml's Zenoh section, with
certificates made at test time by rqd.net.pki, admits an operator holding a certificate from the
fleet CA and its password; an operator without a certificate, with one from another CA or with
an expired one is refused by rqd's own check with the reason, and, when that check is bypassed,
by Zenoh's handshake (no state, no reply, no command reaches the daemon). A TCP relay between an
operator and the vehicle finds no plaintext command or state in what it forwards.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import json
import logging
import os
import re
import socket
import threading
import time
from collections.abc import AsyncIterator, Iterator
from pathlib import Path
from typing import Any

import pydantic
import pytest
from support.pki_support import FleetPki, make_pki
from support.zenoh_util import free_port
from test_daemon import StandInIO

from rqd.config import Config, bundled_config_dir, load_config
from rqd.config.zenoh import Tls, UserPassword, Zenoh
from rqd.net.api import ZenohApi
from rqd.net.client import Client
from rqd.net.pki import PkiError, issue
from rqd.runtime.daemon import Daemon

OPERATOR_PW = "op-tls-Pa55-long-enough"
OBSERVER_PW = "obs-tls-Pa55-long"
COMMAND_MARKER = "CMD-MARKER-7f3a9"
STATE_MARKER = "STATE-MARKER-51c2e"


def _secret(path: Path, text: str) -> Path:
    path.write_text(text)
    os.chmod(path, 0o600)
    return path


def _jetson_zenoh(tmp: Path, pki: FleetPki, port: int) -> Zenoh:
    """jetson.toml's zenoh section as shipped (tls listener, mTLS, usrpwd, access), its files
    the test's and its endpoint on loopback."""
    z = load_config(bundled_config_dir() / "jetson.toml").zenoh
    assert z.tls is not None and z.tls.enable_mtls and z.usrpwd is not None
    assert [e.split("/")[0] for e in z.listen] == ["tls"]
    dic = _secret(tmp / "zenoh-users.txt", f"operator:{OPERATOR_PW}\nobserver:{OBSERVER_PW}\n")
    cert, key = pki.node("rq1", "vehicle")
    return z.model_copy(update={
        "listen": (f"tls/127.0.0.1:{port}",),
        "usrpwd": z.usrpwd.model_copy(update={"dictionary_file": dic}),
        "tls": z.tls.model_copy(update={"root_ca_certificate": pki.ca, "listen_certificate": cert,
                                        "listen_private_key": key, "connect_certificate": cert,
                                        "connect_private_key": key})})


@contextlib.asynccontextmanager
async def _vehicle(z: Zenoh) -> AsyncIterator[list[dict[str, Any]]]:
    """A daemon-side API on ``z`` publishing state (with a marker) and answering commands;
    yields the list of commands it was given."""
    api = ZenohApi(z, ("status",), time.monotonic)
    await api.start()
    stop = asyncio.Event()
    seen: list[dict[str, Any]] = []

    async def serve() -> None:
        n = 0
        while not stop.is_set():
            for r in api.take_commands():
                seen.append({"verb": r.verb})
                r.reply({"ok": True, "mode": "disarmed"})
            api.publish_state({"seq": n, "mode": "disarmed", "note": STATE_MARKER})
            n += 1
            await asyncio.sleep(0.01)

    task = asyncio.create_task(serve())
    try:
        yield seen
    finally:
        stop.set()
        await task
        await api.close()


def _peer(z: Zenoh, *, wait: float = 2.0) -> dict[str, Any]:
    """Connect, follow state for up to ``wait`` s, send one command; what came back."""
    states: list[dict[str, Any]] = []
    got = threading.Event()

    def on_state(s: dict[str, Any]) -> None:
        states.append(s)
        if len(states) >= 5:
            got.set()

    with Client(z) as c:
        c.on_state(on_state)
        got.wait(wait)
        reply = c.command("status", {"marker": COMMAND_MARKER}, timeout=1.0)
    return {"reply": reply, "states": len(states)}


def _operator(port: int, tls: Tls, pw_file: Path, user: str = "operator") -> Zenoh:
    return Zenoh(mode="peer", vehicle_id="rq1", connect=(f"tls/127.0.0.1:{port}",), tls=tls,
                 usrpwd=UserPassword(user=user, password_file=pw_file))


async def test_only_fleet_certificates_get_in_and_the_rest_are_refused_with_a_reason(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pki = make_pki(tmp_path / "fleet")
    other = make_pki(tmp_path / "other", name="somebody else's CA")
    port = free_port()
    pw = _secret(tmp_path / "op.pw", OPERATOR_PW + "\n")
    good = pki.connector("operator")
    # the same name, but signed by another CA
    foreign_cert, foreign_key = other.node("operator")
    foreign = Tls(root_ca_certificate=pki.ca, connect_certificate=foreign_cert,
                  connect_private_key=foreign_key)
    # a fleet certificate that expired yesterday (issued three days ago for one day)
    long_ago = dt.datetime.now(dt.UTC) - dt.timedelta(days=3)
    exp = issue(pki.folder, "old-laptop", "operator", days=1, now=long_ago,
                out=tmp_path / "expired")
    expired = Tls(root_ca_certificate=pki.ca, connect_certificate=exp.certificate,
                  connect_private_key=exp.private_key)

    # rqd's own refusals, before Zenoh: each names the file and says why
    with pytest.raises(pydantic.ValidationError, match="needs connect_certificate and "
                                                       "connect_private_key"):
        _operator(port, Tls(root_ca_certificate=pki.ca), pw)
    with pytest.raises(PkiError, match=re.escape(f"{foreign_cert} (CN=operator,OU=operator,O=rqd) "
                                                 "is issued by CN=somebody else's CA,O=rqd, not "
                                                 "by the fleet CA")):
        Client(_operator(port, foreign, pw))
    with pytest.raises(PkiError, match=re.escape(f"{exp.certificate} (CN=old-laptop,OU=operator,"
                                                 "O=rqd) expired on")):
        Client(_operator(port, expired, pw))

    results: dict[str, dict[str, Any]] = {}
    async with _vehicle(_jetson_zenoh(tmp_path, pki, port)) as seen:
        results["operator"] = await asyncio.to_thread(_peer, _operator(port, good, pw))
        assert len(seen) == 1
        # the same peers with rqd's check bypassed (a hand-made client): Zenoh's handshake
        # on the vehicle refuses them
        monkeypatch.setattr("rqd.net.pki.check_tls", lambda tls, now=None: [])
        no_cert = Tls(root_ca_certificate=pki.ca, enable_mtls=False)
        for who, tls in (("no_certificate", no_cert), ("other_ca", foreign), ("expired", expired),
                         ("other_fleet", other.connector("operator"))):
            results[who] = await asyncio.to_thread(_peer, _operator(port, tls, pw), wait=1.0)
    op = results["operator"]
    assert op["reply"] == {"ok": True, "mode": "disarmed"}, op
    assert op["states"] >= 5, op
    for who in ("no_certificate", "other_ca", "expired", "other_fleet"):
        r = results[who]
        assert r["states"] == 0, (who, r)
        assert r["reply"]["ok"] is False and r["reply"]["error"]["code"] == "no_reply", (who, r)
    assert len(seen) == 1  # only the fleet operator's command reached the daemon


# -- a relay in the middle ------------------------------------------------------------------

class Relay:
    """A TCP forwarder on loopback: accepts on ``port`` and forwards each connection to
    ``target``, keeping every byte it forwards (both directions)."""

    def __init__(self, target: int) -> None:
        self.target = target
        self.srv = socket.socket()
        self.srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.srv.bind(("127.0.0.1", 0))
        self.srv.listen()
        self.srv.settimeout(0.2)
        self.port = int(self.srv.getsockname()[1])
        self.seen = bytearray()
        self.connections = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._socks: list[socket.socket] = []
        self._threads = [threading.Thread(target=self._accept, daemon=True)]
        self._threads[0].start()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                a, _ = self.srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            b = socket.create_connection(("127.0.0.1", self.target), timeout=2.0)
            with self._lock:
                self.connections += 1
                self._socks += [a, b]
            for src, dst in ((a, b), (b, a)):
                t = threading.Thread(target=self._pump, args=(src, dst), daemon=True)
                t.start()
                self._threads.append(t)

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        src.settimeout(0.2)
        while not self._stop.is_set():
            try:
                data = src.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                break
            if not data:
                break
            with self._lock:
                self.seen += data
            try:
                dst.sendall(data)
            except OSError:
                break
        with contextlib.suppress(OSError):
            dst.shutdown(socket.SHUT_WR)

    def close(self) -> None:
        """Stop forwarding and close every socket and thread."""
        self._stop.set()
        self.srv.close()
        with self._lock:
            for s in self._socks:
                s.close()
        for t in self._threads:
            t.join(2.0)


@contextlib.contextmanager
def _relay(target: int) -> Iterator[Relay]:
    r = Relay(target)
    try:
        yield r
    finally:
        r.close()


def _plaintext_found(data: bytes) -> list[str]:
    words = (COMMAND_MARKER, STATE_MARKER, "disarmed", "rqd/rq1", "cmd/status", "operator",
             OPERATOR_PW)
    return [w for w in words if w.encode() in data]


async def test_a_relay_in_the_middle_sees_no_plaintext(tmp_path: Path) -> None:
    pki = make_pki(tmp_path / "fleet")
    pw = _secret(tmp_path / "op.pw", OPERATOR_PW + "\n")
    port = free_port()
    async with _vehicle(_jetson_zenoh(tmp_path, pki, port)) as seen:
        with _relay(port) as relay:
            r = await asyncio.to_thread(_peer, _operator(relay.port, pki.connector("operator"),
                                                         pw))
        forwarded = bytes(relay.seen)
    assert r["reply"] == {"ok": True, "mode": "disarmed"} and r["states"] >= 5, r
    assert seen == [{"verb": "status"}]
    assert relay.connections >= 1 and len(forwarded) > 2000, len(forwarded)
    assert _plaintext_found(forwarded) == []

    # the control: the same exchange over plain TCP shows the relay can read it
    z = load_config(bundled_config_dir() / "sim.toml").zenoh
    port2 = free_port()
    async with _vehicle(z.model_copy(update={"listen": (f"tcp/127.0.0.1:{port2}",)})):
        with _relay(port2) as relay:
            plain = Zenoh(mode="peer", vehicle_id="rq1", connect=(f"tcp/127.0.0.1:{relay.port}",))
            r2 = await asyncio.to_thread(_peer, plain)
        assert r2["reply"]["ok"] is True
        found = _plaintext_found(bytes(relay.seen))
    assert {COMMAND_MARKER, STATE_MARKER, "disarmed"} <= set(found), found


def test_the_operator_config_matches_the_jetson_over_tls() -> None:
    op = load_config(bundled_config_dir() / "operator.toml").zenoh
    jet = load_config(bundled_config_dir() / "jetson.toml").zenoh
    assert op.tls is not None and jet.tls is not None
    assert op.tls.enable_mtls and jet.tls.enable_mtls
    assert op.tls.connect_certificate is not None and op.tls.connect_private_key is not None
    assert all(e.startswith("tls/") for e in (*op.connect, *jet.listen))
    assert op.tls.verify_name_on_connect and jet.tls.close_link_on_expiration
    host = op.connect[0].split("/")[1].rsplit(":", 1)[0]
    assert host in (jet.vehicle_id, f"{jet.vehicle_id}.local")  # names in the vehicle's cert
    assert json.dumps(jet.model_dump(mode="json")).count("allow_plaintext\": true") == 0


async def test_expiring_and_expired_certificates_are_health_and_events(
        sim_config: Config, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    pki = make_pki(tmp_path)
    pki.node("rq1", "vehicle", days=2)  # valid two days: inside the 30-day warning
    tls = pki.listener("rq1")
    z = Zenoh(mode="peer", listen=(f"tls/127.0.0.1:{free_port()}",), tls=tls)
    cfg = sim_config.model_copy(update={"zenoh": z, "logging": sim_config.logging.model_copy(
        update={"enabled": False})})
    now = [dt.datetime.now(dt.UTC)]
    d = Daemon(cfg, StandInIO(), wall=lambda: now[0])
    await d.start()
    try:
        caplog.set_level(logging.INFO, logger="rqd")
        d.step(0.0)
        assert d.last_state is not None
        h = d.last_state["health"]["certificates"]
        assert h["ok"] is False and h["state"] == "expiring", h
        assert 0 < h["expires_in_s"] < 2 * 86400
        assert "zenoh.tls.listen_certificate" in caplog.text and "expires in" in caplog.text
        now[0] += dt.timedelta(days=2, minutes=1)
        d.step(1.0)
        assert d.last_state["health"]["certificates"]["state"] == "expired"
        assert "has expired" in caplog.text
    finally:
        await d.stop()
