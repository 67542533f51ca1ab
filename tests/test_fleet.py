"""Fleets: vehicles and operators through one `rqd router`, over mutual TLS (certificates made
at test time by rqd.net.pki), with usrpwd and access control.

(a) on loopback: three stand-in vehicles (the daemon with test_daemon's StandInIO, each its own
Zenoh client session) and two operators through a router subprocess: `rqd fleet` lists them,
a command reaches only its vehicle, a policy lets alice command rq1 only while bob commands
rq2, nobody's state appears under another vehicle's key, a stopped vehicle is reported gone.
(b) across Linux network namespaces (root only): the router, three vehicles and an operator,
each in its own namespace, joined only by veth links in 10.254.0.0/16.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import shutil
import socket
import statistics
import subprocess
import sys
import threading
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from support.pki_support import FleetPki, make_pki
from support.zenoh_util import ROOT, free_port, read_json_line, start_router, start_vehicle, stop_process
from test_daemon import StandInIO

from rqd.cli import fleet as cli_fleet
from rqd.cli.fleet import FleetView, fleet_row, follow, format_table
from rqd.config import Config, ConfigError, load_config
from rqd.config.zenoh import Access, Tls, UserPassword, Zenoh
from rqd.net.client import Client, StateWaiter
from rqd.net.router import zenohd_config
from rqd.net.session import access_control, open_session, state_key
from rqd.runtime.daemon import Daemon

USERS = {"router": "r-pw", "rq1": "v1-pw", "rq2": "v2-pw", "rq3": "v3-pw",
         "alice": "a-pw", "bob": "b-pw"}

LEASE_MS = 2000
"""The fleet tests' Zenoh lease: a cut link drops a vehicle (and its view of the operators)
this fast."""

ROUTER_TOML = """include = ["router.toml"]
[zenoh]
lease_ms = 2000
{tls}
[zenoh.usrpwd]
user = "router"
password = "r-pw"
dictionary_file = "{dictionary}"

[zenoh.access]
[[zenoh.access.vehicles]]
name = "rq1"
vehicle_id = "rq1"
[[zenoh.access.vehicles]]
name = "rq2"
vehicle_id = "rq2"
[[zenoh.access.vehicles]]
name = "rq3"
vehicle_id = "rq3"
[[zenoh.access.operators]]
name = "alice"
command = ["rq1"]
observe = ["*"]
[[zenoh.access.operators]]
name = "bob"
usernames = ["bob"]
command = ["rq2", "rq3"]
"""


_PKI: list[FleetPki] = []


@pytest.fixture(scope="module", autouse=True)
def fleet_pki(tmp_path_factory: pytest.TempPathFactory) -> FleetPki:
    """The fleet's CA and the router's certificate (for loopback and the namespaces' router
    addresses); every node's certificate is made on first use."""
    pki = make_pki(tmp_path_factory.mktemp("fleet-pki"))
    pki.node("router", "router", sans=("127.0.0.1", "localhost",
                                       *(f"10.254.{n}.1" for n in range(1, 6))))
    _PKI[:] = [pki]
    return pki


def _tls(name: str, role: Any = "operator") -> Tls:
    pki = _PKI[0]
    if name == "router":
        return pki.listener("router", "router")
    return pki.connector(name, role)


def _tls_toml(name: str, role: Any = "operator") -> str:
    t = _tls(name, role)
    files = {k: v for k, v in t.model_dump().items() if isinstance(v, Path)}
    return "[zenoh.tls]\n" + "".join(f'{k} = "{v}"\n' for k, v in files.items()) + \
        "enable_mtls = true\n"


def _operator_toml(path: Path, user: str, endpoint: str) -> Path:
    path.write_text(f'include = ["sim.toml"]\n[zenoh]\nlisten = []\nconnect = ["{endpoint}"]\n'
                    f'lease_ms = {LEASE_MS}\n'
                    f'[zenoh.usrpwd]\nuser = "{user}"\npassword = "{USERS[user]}"\n'
                    + _tls_toml(user))
    return path


def _router_config(tmp: Path) -> Path:
    dic = tmp / "users.txt"
    dic.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    dic.chmod(0o600)  # a secret: rqd refuses one that group or others can read
    cfg = tmp / "fleet-router.toml"
    cfg.write_text(ROUTER_TOML.format(dictionary=dic, tls=_tls_toml("router", "router")))
    return cfg


def _vehicle_cfg(sim: Config, vid: str, endpoint: str) -> Config:
    z = Zenoh(mode="client", vehicle_id=vid, connect=(endpoint,),
              usrpwd=UserPassword(user=vid, password=USERS[vid]), tls=_tls(vid, "vehicle"))
    return sim.model_copy(update={"zenoh": z, "logging": sim.logging.model_copy(
        update={"enabled": False})})


def _op(user: str, endpoint: str) -> Client:
    z = Zenoh(mode="peer", connect=(endpoint,), usrpwd=UserPassword(user=user,
                                                                     password=USERS[user]),
              tls=_tls(user))
    return Client(z, connect=(endpoint,))


def _fleet_args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    cli_fleet.register(p.add_subparsers())
    return p.parse_args(["fleet", *argv])


# -- pure parts ----------------------------------------------------------------------------

def test_access_translates_to_zenoh_rules() -> None:
    a = Access.model_validate({
        "vehicles": [{"name": "rq1", "vehicle_id": "rq1"}],
        "operators": [{"name": "alice", "command": ["rq1"], "observe": []},
                      {"name": "lab", "cert_common_names": ["lab.rqd"], "command": ["*"]}]})
    ac = access_control(a)
    assert ac["enabled"] is True and ac["default_permission"] == "deny"
    rules = {r["id"]: r for r in ac["rules"]}
    assert rules["vehicle:rq1:own"]["key_exprs"] == ["rqd/rq1/**"]
    cmd_in = rules["operator:alice:command-in"]
    assert cmd_in["flows"] == ["ingress"] and "query" in cmd_in["messages"]
    assert cmd_in["key_exprs"] == ["rqd/rq1/cmd/**", "rqd/rq1/mocap"]
    # alice observes only what she commands; no rule lets her data out for rq2
    out = rules["operator:alice:observe-out"]["key_exprs"]
    assert out == ["rqd/rq1/state", "rqd/rq1/event", "rqd/rq1/alive"]
    subjects = {s["id"]: s for s in ac["subjects"]}
    assert subjects["operator:alice:user"]["usernames"] == ["alice"]
    assert subjects["operator:lab:cn"] == {"id": "operator:lab:cn",
                                           "cert_common_names": ["lab.rqd"]}
    assert "operator:lab:user" not in subjects  # a CN-only identity matches no user name
    ids = {r["id"] for r in ac["rules"]}
    for pol in ac["policies"]:
        assert set(pol["rules"]) <= ids and set(pol["subjects"]) <= set(subjects)


def test_access_config_errors_name_the_problem(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('include = ["router.toml"]\n[[zenoh.access.operators]]\nname = "x"\n'
                   'command = ["rq/1"]\n')
    with pytest.raises(ConfigError) as e:
        load_config(bad)
    assert "zenoh.access.operators.0.command" in str(e.value) and "rq/1" in str(e.value)
    dup = tmp_path / "dup.toml"
    dup.write_text('include = ["router.toml"]\n[[zenoh.access.operators]]\nname = "x"\n'
                   '[[zenoh.access.operators]]\nname = "x"\n')
    with pytest.raises(ConfigError, match="repeated: x"):
        load_config(dup)


def test_bundled_fleet_configs() -> None:
    r = load_config(ROOT / "configs" / "router.toml").zenoh
    v = load_config(ROOT / "configs" / "vehicle-client.toml").zenoh
    assert r.mode == "router" and v.mode == "client"
    assert v.connect == r.listen  # the sim vehicle finds the sim router
    # the commented LAN version is a valid config too
    lan = [ln[2:] for ln in (ROOT / "configs" / "router.toml").read_text().splitlines()
           if ln.startswith("# ") and "---" not in ln]
    start = next(i for i, ln in enumerate(lan) if ln.strip() == "[zenoh]")
    z = Zenoh.model_validate(tomllib.loads("\n".join(lan[start:]))["zenoh"])
    assert z.access is not None and z.tls is not None and z.tls.enable_mtls
    assert [o.name for o in z.access.operators] == ["alice", "lab-laptop"]
    assert access_control(z.access)["policies"]
    zd = zenohd_config(z)  # the same router for a user who runs zenohd
    assert zd["mode"] == "router" and zd["scouting"]["multicast"]["enabled"] is False
    assert zd["transport"]["link"]["tls"]["enable_mtls"] is True
    assert zd["access_control"]["default_permission"] == "deny"


def test_fleet_rows_and_table() -> None:
    st = {"mode": "rolling", "substate": "path", "armed": True,
          "battery": {"voltage": 15.2, "remaining": 0.5},
          "health": {"fc": {"ok": True}, "servo": {"ok": False}}, "failsafes": ["servo_link"]}
    r = fleet_row("rq2", st, 0.25)
    assert r["mode"] == "rolling/path" and r["battery_v"] == 15.2
    assert r["links"] == {"fc": True, "servo": False} and r["failsafes"] == ["servo_link"]
    table = format_table([r, fleet_row("rq3", None, None)])
    assert "servo:LOST" in table and "no state" in table and "50%" in table
    assert "(no vehicle alive)" in format_table([])
    t = [0.0]
    v = FleetView(clock=lambda: t[0])
    v.on_alive("rq1", True)
    v.on_state("rq1", st)
    v.on_alive("rq2", True)
    v.on_alive("rq2", False)
    t[0] = 2.0
    assert [x["vehicle"] for x in v.rows()] == ["rq1"] and v.rows()[0]["state_age_s"] == 2.0
    assert v.take_changes() == [("alive", "rq1"), ("alive", "rq2"), ("gone", "rq2")]


# -- (a) loopback --------------------------------------------------------------------------

async def _until(pred: Any, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.02)


@pytest.mark.realtime
async def test_fleet_through_router(sim_config: Config, tmp_path: Path,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    router, banner = await asyncio.to_thread(start_router, _router_config(tmp_path),
                                             "tls/127.0.0.1:0")
    clients: list[Client] = []
    daemons: dict[str, tuple[Daemon, StandInIO, asyncio.Task[str]]] = {}
    try:
        assert banner["access_control"] is True and banner["auth"] == ["usrpwd", "tls"]
        ep = str(banner["listen"][0])  # type: ignore[index]
        assert ep.startswith("tls/127.0.0.1:") and not ep.endswith(":0")
        for vid in ("rq1", "rq2", "rq3"):
            io = StandInIO()
            d = Daemon(_vehicle_cfg(sim_config, vid, ep), io)
            daemons[vid] = (d, io, asyncio.create_task(d.run()))
        await _until(lambda: all(d.api is not None and d.api.session is not None
                                 for d, _, _ in daemons.values()), 10, "the vehicles' sessions")
        alice = await asyncio.to_thread(_op, "alice", ep)
        bob = await asyncio.to_thread(_op, "bob", ep)
        clients += [alice, bob]

        # rqd fleet (as alice) lists every vehicle with its mode, battery and links
        op_cfg = _operator_toml(tmp_path / "alice.toml", "alice", ep)
        capsys.readouterr()
        rc = await asyncio.to_thread(cli_fleet.fleet, _fleet_args("--json", "--wait", "5",
                                                                  "--config", str(op_cfg)))
        rows = json.loads(capsys.readouterr().out)
        assert rc == 0 and [r["vehicle"] for r in rows] == ["rq1", "rq2", "rq3"]
        for r in rows:
            assert r["mode"] == "disarmed" and r["battery_v"] == pytest.approx(16.4)
            # (over TLS the vehicles report their certificates among their health items)
            assert r["links"] == {"fc": True, "servo": True, "rotors": True, "certificates": True}

        # alice observes rq2 (and never sees rq1's spoof under rq2's key)
        rq2_states = StateWaiter()
        seen_rq2: list[dict[str, Any]] = []
        alice.on_state(rq2_states, vehicle="rq2")
        alice.on_state(seen_rq2.append, vehicle="rq2")
        spoofer = await asyncio.to_thread(
            open_session, Zenoh(mode="client", connect=(ep,), tls=_tls("rq1", "vehicle"),
                                usrpwd=UserPassword(user="rq1", password=USERS["rq1"])))
        try:
            # rq1 may publish under its own key (control) but not under rq2's
            rq1_states: list[dict[str, Any]] = []
            alice.on_state(rq1_states.append, vehicle="rq1")
            await asyncio.sleep(0.3)
            for _ in range(5):
                spoofer.put(state_key("rq2"), json.dumps({"mode": "spoofed", "spoof": True}))
            spoofer.put(state_key("rq1"), json.dumps({"mode": "control", "spoof": True}))
            await _until(lambda: any(s.get("mode") == "control" for s in rq1_states), 5,
                         "rq1's own put")
            st = await asyncio.to_thread(rq2_states.wait, lambda s: s.get("mode") == "disarmed",
                                         5)
            assert st is not None
        finally:
            spoofer.close()

        def counts() -> dict[str, int]:
            return {v: d.api.stats.commands for v, (d, _, _) in daemons.items()
                    if d.api is not None}

        # a command to rq2 reaches rq2 only
        before = counts()
        r = await asyncio.to_thread(bob.command, "arm", None, vehicle="rq2", timeout=5)
        assert r["ok"] is True, r
        after = counts()
        assert after["rq2"] == before["rq2"] + 1
        assert after["rq1"] == before["rq1"] and after["rq3"] == before["rq3"]
        assert daemons["rq2"][1].armed and not daemons["rq1"][1].armed
        assert not daemons["rq3"][1].armed

        # alice may command rq1 but not rq2; bob may not command rq1
        ok = await asyncio.to_thread(alice.command, "status", None, vehicle="rq1", timeout=5)
        assert ok["ok"] is True and ok["mode"] == "disarmed"
        mid = counts()
        denied = await asyncio.to_thread(alice.command, "disarm", None, vehicle="rq2",
                                         timeout=1.5)
        assert denied["ok"] is False and denied["error"]["code"] == "no_reply"
        denied_b = await asyncio.to_thread(bob.command, "arm", None, vehicle="rq1", timeout=1.5)
        assert denied_b["ok"] is False
        assert counts() == mid and daemons["rq2"][1].armed and not daemons["rq1"][1].armed
        assert not any(s.get("spoof") for s in seen_rq2)

        # figure: command round trip operator -> router -> vehicle loop -> back
        rtt = []
        for _ in range(30):
            t0 = time.perf_counter()
            rr = await asyncio.to_thread(bob.command, "status", None, vehicle="rq3", timeout=5)
            rtt.append((time.perf_counter() - t0) * 1e3)
            assert rr["ok"] is True
        rtt.sort()
        print(f"\ncommand round trip through the router: median {statistics.median(rtt):.1f} ms,"
              f" max {rtt[-1]:.1f} ms (n={len(rtt)}, includes the vehicle's loop period)")

        # rqd fleet watch (as alice) reports rq3 gone when it stops
        out: list[str] = []

        def watch() -> None:
            with contextlib.redirect_stdout(_Lines(out)):
                cli_fleet.fleet(_fleet_args("watch", "--json", "--duration", "3", "--rate", "4",
                                            "--config", str(op_cfg)))

        th = threading.Thread(target=watch)
        th.start()
        view = FleetView()
        subs = follow(bob.session, view)
        await asyncio.to_thread(view.wait, lambda v: "rq3" in v.alive, 5)
        await asyncio.sleep(1.0)
        d3, _, task3 = daemons.pop("rq3")
        d3.supervisor.stop("test: rq3 stops")
        assert await asyncio.wait_for(task3, 10) == "test: rq3 stops"
        assert await asyncio.to_thread(view.wait, lambda v: "rq3" not in v.alive, 5)
        for s in subs:
            s.undeclare()
        await asyncio.to_thread(th.join, 10)
        events = [json.loads(x) for x in out if '"event"' in x]
        assert {"event": "alive", "vehicle": "rq3"} in events
        assert events[-1] == {"event": "gone", "vehicle": "rq3"}
        last = json.loads(out[-1])
        assert [r["vehicle"] for r in last["vehicles"]] == ["rq1", "rq2"]

        # figure: the same round trip without the vehicle loop (a bare queryable as rq3)
        bare = await asyncio.to_thread(
            open_session, Zenoh(mode="client", connect=(ep,), tls=_tls("rq3", "vehicle"),
                                usrpwd=UserPassword(user="rq3", password=USERS["rq3"])))
        try:
            q = bare.declare_queryable("rqd/rq3/cmd/status",
                                       lambda query: query.reply(query.key_expr, '{"ok": true}'))
            await asyncio.sleep(0.3)
            bare_rtt = []
            for _ in range(200):
                t0 = time.perf_counter()
                rr = await asyncio.to_thread(bob.command, "status", None, vehicle="rq3",
                                             timeout=5)
                bare_rtt.append((time.perf_counter() - t0) * 1e3)
                assert rr["ok"] is True
            q.undeclare()
        finally:
            bare.close()
        bare_rtt.sort()
        print(f"bare query round trip through the router: median "
              f"{statistics.median(bare_rtt):.2f} ms, p99 {bare_rtt[197]:.2f} ms (n=200)")
    finally:
        for c in clients:
            c.close()
        for d, _, _ in daemons.values():
            d.supervisor.stop("test over")
        for _, _, task in daemons.values():
            await asyncio.wait_for(task, 10)
        rc = await asyncio.to_thread(stop_process, router)
    assert rc == 0


@pytest.mark.realtime
def test_the_helpers_run_router_and_vehicle_as_tied_children(tmp_path: Path) -> None:
    # through rqd.runtime.procs.spawn: each leads a process group of its own and starts
    # through rqd.runtime.child (it dies with the test process however that dies)
    ep = f"tcp/127.0.0.1:{free_port()}"
    router, banner = start_router(ROOT / "configs" / "router.toml", ep)
    vehicle: subprocess.Popen[str] | None = None
    try:
        assert banner["listen"] == [ep]
        cfg = tmp_path / "rq1.toml"
        cfg.write_text(f'include = ["vehicle-client.toml"]\n[zenoh]\nconnect = ["{ep}"]\n'
                       '[logging]\nenabled = false\n[foxglove]\nenabled = false\n')
        vehicle = start_vehicle(cfg)
        for p in (router, vehicle):
            assert os.getpgid(p.pid) == p.pid
            argv = Path(f"/proc/{p.pid}/cmdline").read_bytes().split(b"\0")
            assert b"rqd.runtime.child" in argv, argv
    finally:
        rc_vehicle = stop_process(vehicle) if vehicle is not None else None
        rc_router = stop_process(router)
    assert (rc_vehicle, rc_router) == (0, 0)


class _Lines:
    """A write-only text stream collecting whole lines (thread-local stdout for a CLI)."""

    def __init__(self, sink: list[str]) -> None:
        self.sink, self.buf = sink, ""

    def write(self, s: str) -> int:
        self.buf += s
        *done, self.buf = self.buf.split("\n")
        self.sink.extend(x for x in done if x)
        return len(s)

    def flush(self) -> None:
        pass


# -- (b) network namespaces ----------------------------------------------------------------

def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)


NETNS_VEHICLES = ("rq1", "rq2", "rq3")


@pytest.fixture
def netns() -> Iterator[dict[str, str]]:
    """A router namespace linked by one veth pair each (10.254.N.0/24, router .1) to a
    namespace per vehicle and one for the operator. Removed after the test, whatever happens."""
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root (ip netns add)")
    if shutil.which("ip") is None:
        pytest.skip("the ip command (iproute2) is not installed")
    tag = f"rqdt{os.getpid() % 100000}"
    sides = (*NETNS_VEHICLES, "operator")
    names = {"router": f"{tag}r", **{side: f"{tag}{side[:3]}" for side in sides}}
    made: list[str] = []
    try:
        for ns in names.values():
            r = _ip("netns", "add", ns)
            if r.returncode != 0:
                pytest.skip(f"ip netns add is not permitted here: {r.stderr.strip()}")
            made.append(ns)
            _check(_ip("-n", ns, "link", "set", "lo", "up"))
        for n, side in enumerate(sides, start=1):
            a, b = f"{tag}a{n}", f"{tag}b{n}"
            r = _ip("link", "add", a, "netns", names["router"], "type", "veth", "peer", "name",
                    b, "netns", names[side])
            if r.returncode != 0:
                pytest.skip(f"cannot make a veth pair here: {r.stderr.strip()}")
            _check(_ip("-n", names["router"], "addr", "add", f"10.254.{n}.1/24", "dev", a))
            _check(_ip("-n", names[side], "addr", "add", f"10.254.{n}.2/24", "dev", b))
            _check(_ip("-n", names["router"], "link", "set", a, "up"))
            _check(_ip("-n", names[side], "link", "set", b, "up"))
            names[f"{side}:router"] = f"tls/10.254.{n}.1:7448"
            names[f"{side}:if"] = b
        yield names
    finally:
        for ns in made:
            _ip("netns", "del", ns)  # takes its veth ends with it


def _stop_and_read(p: subprocess.Popen[str]) -> tuple[int, str]:
    """SIGTERM (SIGKILL after 10 s); the exit code and everything it wrote to stderr."""
    if p.poll() is None:
        p.terminate()
    try:
        _, err = p.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        p.kill()
        _, err = p.communicate(timeout=5)
    return int(p.returncode), err or ""


def _check(r: subprocess.CompletedProcess[str]) -> None:
    assert r.returncode == 0, f"{r.args}: {r.stderr}"


def _exec(ns: str) -> tuple[str, ...]:
    return ("ip", "netns", "exec", ns)


@pytest.mark.realtime
def test_fleet_across_network_namespaces(netns: dict[str, str], tmp_path: Path) -> None:
    # the operator's namespace has no route to any vehicle's: only the router joins them
    ping = subprocess.run([*_exec(netns["operator"]), "ping", "-c1", "-W1", "10.254.2.2"],
                          capture_output=True, timeout=10)
    assert ping.returncode != 0
    router, banner = start_router(_router_config(tmp_path), listen="tls/0.0.0.0:7448",
                                  prefix=_exec(netns["router"]))
    vehicles: dict[str, subprocess.Popen[str]] = {}
    rcs: dict[str, int] = {}
    logs: dict[str, str] = {}
    gone_after = watching_since = float("inf")
    try:
        for vid in NETNS_VEHICLES:
            cfg = tmp_path / f"{vid}.toml"
            cfg.write_text(
                f'include = ["vehicle-client.toml"]\n[zenoh]\nvehicle_id = "{vid}"\n'
                f'connect = ["{netns[vid + ":router"]}"]\nlease_ms = {LEASE_MS}\n'
                f'[zenoh.usrpwd]\nuser = "{vid}"\npassword = "{USERS[vid]}"\n'
                + _tls_toml(vid, "vehicle") +
                '[logging]\nenabled = false\n'
                '[failsafe]\noperator_required = true\noperator_timeout = 0.5\n')
            vehicles[vid] = start_vehicle(cfg, prefix=_exec(netns[vid]), wait=False)
        for p in vehicles.values():
            read_json_line(p, 15.0)
        ep = netns["operator:router"]

        def rqd(*argv: str) -> subprocess.CompletedProcess[str]:
            # `rqd fleet` is rqd.cli.fleet until the lead adds it to rqd/cli/__init__.py
            cmd = ["-m", "rqd.cli.fleet", *argv[1:]] if argv[0] == "fleet" else ["-m", "rqd",
                                                                                 *argv]
            return subprocess.run([*_exec(netns["operator"]), sys.executable, *cmd],
                                  capture_output=True, text=True, timeout=20, cwd=ROOT)

        alice = _operator_toml(tmp_path / "alice.toml", "alice", ep)
        bob = _operator_toml(tmp_path / "bob.toml", "bob", ep)
        listed = rqd("fleet", "--json", "--wait", "5", "--config", str(alice))
        assert listed.returncode == 0, listed.stderr
        rows = json.loads(listed.stdout)
        assert [r["vehicle"] for r in rows] == list(NETNS_VEHICLES)
        assert all(r["mode"] == "disarmed" and r["armed"] is False for r in rows)
        denied = rqd("cmd", "arm", "--vehicle", "rq2", "--timeout", "1.5", "--config", str(alice))
        assert denied.returncode == 1 and json.loads(denied.stdout)["ok"] is False
        ok = rqd("cmd", "arm", "--vehicle", "rq2", "--config", str(bob))
        assert ok.returncode == 0, ok.stdout + ok.stderr
        assert json.loads(ok.stdout)["ok"] is True
        # the arm reached rq2 and no other vehicle
        after = {r["vehicle"]: r for r in json.loads(
            rqd("fleet", "--json", "--wait", "5", "--config", str(alice)).stdout)}
        assert after["rq2"]["armed"] is True and after["rq2"]["mode"] == "landed"
        assert after["rq1"]["armed"] is False and after["rq3"]["armed"] is False

        # an operator station holds its token (rqd/op/alice/alive) while it watches
        watch_out = (tmp_path / "watch.out").open("w")
        watcher = subprocess.Popen([*_exec(netns["operator"]), sys.executable, "-m",
                                    "rqd.cli.fleet", "watch", "--config", str(alice)],
                                   stdout=watch_out, stderr=subprocess.STDOUT, text=True,
                                   cwd=ROOT)
        time.sleep(3.0)  # the vehicles see alice
        watching_since = time.time()

        def listed_ids() -> list[str]:
            out = rqd("fleet", "--json", "--wait", "1", "--config", str(alice))
            assert out.returncode == 0, out.stderr
            return [r["vehicle"] for r in json.loads(out.stdout)]

        def until(pred: Any, limit: float) -> float:
            t0 = time.monotonic()
            while not pred():
                assert time.monotonic() - t0 < limit, f"not within {limit} s"
                time.sleep(0.2)
            return time.monotonic() - t0

        # cut rq3's link: it leaves the fleet within the lease, and (cut off from every
        # operator) its operator-loss failsafe fires; restored, it comes back and clears
        _check(_ip("-n", netns["rq3"], "link", "set", netns["rq3:if"], "down"))
        gone_after = until(lambda: "rq3" not in listed_ids(), LEASE_MS / 1000 + 4.0)
        assert set(listed_ids()) == {"rq1", "rq2"}
        time.sleep(1.0)
        _check(_ip("-n", netns["rq3"], "link", "set", netns["rq3:if"], "up"))
        until(lambda: "rq3" in listed_ids(), 20.0)
        time.sleep(2.0)  # rq3 sees alice's token again
        st = rqd("cmd", "status", "--vehicle", "rq3", "--config", str(bob))
        assert st.returncode == 0, st.stdout + st.stderr
        stop_process(watcher)
        watch_out.close()
    finally:
        for vid, p in vehicles.items():
            rcs[vid], logs[vid] = _stop_and_read(p)
        assert stop_process(router) == 0
    assert rcs == dict.fromkeys(NETNS_VEHICLES, 0)
    assert banner["access_control"] is True
    assert gone_after <= LEASE_MS / 1000 + 4.0
    assert "operator_lost triggered: operator link lost" in logs["rq3"], logs["rq3"][-2000:]
    assert "operator_lost cleared" in logs["rq3"], logs["rq3"][-2000:]
    for vid in ("rq1", "rq2"):  # their links stayed up: alice never left them (one-shot
        # `rqd fleet` and `rqd cmd` before the watcher came and went: that loss is real)
        late = [ln for ln in logs[vid].splitlines()
                if "operator link lost" in ln and float(ln.split()[0]) > watching_since]
        assert not late, late


def test_router_reports_bad_endpoints(tmp_path: Path) -> None:
    cfg = tmp_path / "r.toml"
    cfg.write_text('include = ["router.toml"]\n')

    def router(listen: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "rqd.cli.router", "--config", str(cfg),
                               "--listen", listen], capture_output=True, text=True,
                              timeout=20, cwd=ROOT)

    bad = router("http://127.0.0.1:1")
    assert bad.returncode == 2 and "http://127.0.0.1:1" in bad.stderr
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        taken = router(f"tcp/127.0.0.1:{s.getsockname()[1]}")
    assert taken.returncode == 1 and "zenoh could not start" in taken.stderr


# -- TLS: identities by certificate common name --------------------------------------------

def test_tls_identities_by_common_name(tmp_path: Path) -> None:
    pki = make_pki(tmp_path)  # a throw-away CA; each node CN=name, names localhost
    ep = f"tls/localhost:{free_port()}"
    acc = Access.model_validate({
        "vehicles": [{"name": "rq1", "vehicle_id": "rq1", "cert_common_names": ["rq1.rqd"]}],
        "operators": [{"name": "lab", "cert_common_names": ["lab.rqd"], "command": ["rq1"]}]})

    def tls(name: str) -> Tls:
        return pki.connector(name)

    router = open_session(Zenoh(mode="router", listen=(ep,), access=acc,
                                tls=pki.listener("router.rqd", "router")))
    try:
        vehicle = open_session(Zenoh(mode="client", connect=(ep,), tls=tls("rq1.rqd")))
        try:
            q = vehicle.declare_queryable("rqd/rq1/cmd/*", lambda query: query.reply(
                query.key_expr, json.dumps({"ok": True, "by": "rq1"})))
            replies = {}
            for who in ("lab.rqd", "mallory.rqd"):
                with Client(Zenoh(mode="peer", connect=(ep,), tls=tls(who)),
                            connect=(ep,)) as c:
                    time.sleep(0.3)
                    replies[who] = c.command("status", vehicle="rq1", timeout=1.0)
            q.undeclare()
        finally:
            vehicle.close()
    finally:
        router.close()
    assert replies["lab.rqd"] == {"ok": True, "by": "rq1"}
    assert replies["mallory.rqd"]["ok"] is False  # a valid certificate, but no policy
