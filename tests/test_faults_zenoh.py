"""Issue 9, items 7 and 11 (short): the Zenoh router the daemon and the operator talk through
goes away and comes back; a client that goes away and a new one that comes; a short soak of
the live daemon rolling circles with 5 % servo frame loss (RQD_SOAK_S for longer)."""

from __future__ import annotations

import os
import resource
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh
from support.fault_harness import LiveRig
from support.zenoh_util import free_port

from rqd.config import Config
from rqd.config.zenoh import Zenoh
from rqd.net.client import Client
from rqd.net.session import build_config
from rqd.sim.scenario import Start

pytestmark = [pytest.mark.slow, pytest.mark.realtime]


def _router(port: int) -> Any:
    z = Zenoh(mode="router", listen=(f"tcp/127.0.0.1:{port}",), connect=())
    return zenoh.open(build_config(z))


def _until_ok(rig: LiveRig, client: Client, timeout: float) -> dict[str, Any]:
    end = time.monotonic() + timeout
    r: dict[str, Any] = {}
    while time.monotonic() < end:
        r = client.command("status", timeout=1.0)
        if r.get("ok"):
            return r
        time.sleep(0.2)
    raise AssertionError(f"no working command within {timeout} s: {r}")


def test_router_goes_away_and_returns(sim_config: Config, tmp_path: Path) -> None:
    rport = free_port()
    router = _router(rport)
    rep = f"tcp/127.0.0.1:{rport}"
    # the vehicle as configs/vehicle-client.toml has it: a Zenoh client of the router
    rig = LiveRig(sim_config, tmp_path, zenoh={"mode": "client", "connect": [rep], "listen": []},
                  client_connect=(rep,))
    try:
        rig.ready()
        assert rig.cmd("status")["ok"]
        ticks0 = rig.daemon.stats.ticks
        router.close()
        router = None
        time.sleep(0.5)
        r = rig.client.command("status", timeout=1.0)
        assert r["ok"] is False and r["error"]["code"] == "no_reply", r
        time.sleep(1.5)
        assert rig.daemon.stats.ticks > ticks0 + 20  # the loop never waited on Zenoh
        router = _router(rport)
        _until_ok(rig, rig.client, 20)  # both reconnected by themselves
        t_back = (rig.states.latest or {}).get("t", 0.0)
        s = rig.until(lambda s: s["t"] > t_back + 0.5, 5)  # state flows again
        assert s["loop"]["tick_errors"] == 0
        assert rig.cmd("arm")["ok"]  # and a command that does something
        rig.until(lambda s: s["mode"] == "landed", 10)
    finally:
        rig.close()
        if router is not None:
            router.close()


def test_client_goes_away_and_a_new_one_commands(sim_config: Config, tmp_path: Path) -> None:
    rig = LiveRig(sim_config, tmp_path)
    try:
        rig.ready()
        assert rig.cmd("arm")["ok"]
        rig.until(lambda s: s["mode"] == "landed", 10)
        rig.client.close()  # the operator's laptop drops off
        time.sleep(1.0)
        assert rig.daemon.last_state is not None
        assert rig.daemon.last_state["mode"] == "landed"  # nothing happened meanwhile
        rig.client = Client(rig.cfg.zenoh, tuple(rig.cfg.zenoh.listen))
        rig.client.on_state(rig.states)
        assert _until_ok(rig, rig.client, 10)["ok"]
        assert rig.cmd("disarm")["ok"]
        rig.until(lambda s: s["mode"] == "disarmed", 10)
    finally:
        rig.close()


def _rss_kb() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


SOAK_S = float(os.environ.get("RQD_SOAK_S", "60"))
RSS_GROWTH_MB = 15.0
"""Resident growth allowed after warm-up over the soak (the whole test process: daemon,
MAVSDK client thread, fakes, Zenoh) [MB]. Issue 9's 5 MB target is for bench/soak's 30 min
daemon-only figure."""


def test_soak_rolling_circles_with_frame_loss(sim_config: Config, tmp_path: Path) -> None:
    rig = LiveRig(sim_config, tmp_path, start=Start(posture="flat"))
    try:
        rig.ready()
        assert rig.cmd("arm")["ok"]
        rig.until(lambda s: s["mode"] == "landed", 10)
        assert rig.cmd("transition", {"to": "rolling"})["ok"]
        rig.until(lambda s: s["mode"] == "rolling" and s["substate"] == "holding", 20)
        r = rig.cmd("roll", {"path": {"kind": "circle", "radius": 0.3, "clockwise": False,
                                      "speed": 0.15}})
        assert r["ok"], r
        rig.until(lambda s: s["substate"] == "tracking", 5)
        rig.hw.can_server.device_host.faults.drop = 0.05
        time.sleep(min(10.0, SOAK_S / 4))  # warm-up
        s0 = rig.states.latest
        assert s0 is not None
        rss0, ev0, t_start = _rss_kb(), len(rig.events), time.monotonic()
        stalls0 = rig.hw.stalls()
        missed, stalls = s0["loop"]["missed"], s0["loop"]["stalls"]
        recovered = 0
        seen_stalls = stalls + stalls0  # the loop's and the plant's, at the start
        while time.monotonic() - t_start < SOAK_S:
            time.sleep(1.0)
            s = rig.states.latest
            assert s is not None
            if s["mode"] == "rolling" and s["substate"] == "tracking":
                continue
            # a failsafe is right when this shared host froze the process (the plant thread
            # and the loop both count it); anything else fails the soak
            why = (f"{s['mode']}/{s['substate']}",
                   [(e["t"], e["kind"], e["message"][:100]) for e in rig.events[ev0:]],
                   s["loop"], rig.hw.stalls())
            # each failsafe needs a host stall of its own since the last one was handled
            now_stalls = s["loop"]["stalls"] + rig.hw.stalls()
            assert now_stalls > seen_stalls, why
            seen_stalls = now_stalls
            recovered += 1
            rig.until(lambda s: not s["failsafes"], 5)
            assert rig.cmd("stop")["ok"]
            rig.until(lambda s: s["mode"] == "rolling" and s["substate"] == "holding", 10)
            # as an operator would: roll again once the estimator says ok (after a pose_stale
            # hold it starts afresh and needs fresh odometry and mocap first)
            rig.until(lambda s: s["health"].get("estimator", {}).get("state") == "ok", 5)
            r = rig.cmd("roll", {"path": {"kind": "circle", "radius": 0.3,
                                          "clockwise": False, "speed": 0.15}})
            assert r["ok"], (r, why)
        s1 = rig.states.latest
        assert s1 is not None
        rss1 = _rss_kb()
        d_missed = s1["loop"]["missed"] - missed
        d_stalls = s1["loop"]["stalls"] - stalls
        hw_stalls = rig.hw.stalls()
        print(f"soak {SOAK_S:.0f} s: rss {rss0 / 1024:.1f} -> {rss1 / 1024:.1f} MB, missed "
              f"+{d_missed} (host stalls +{d_stalls}, plant stalls {hw_stalls}), tick errors "
              f"{s1['loop']['tick_errors']}, late median "
              f"{1e3 * s1['loop']['late_median_s']:.3f} ms p99 "
              f"{1e3 * s1['loop']['late_p99_s']:.3f} ms, events {len(rig.events) - ev0}, "
              f"api {s1.get('api')}, recovered after host stalls {recovered}")
        assert s1["loop"]["tick_errors"] == 0
        # no missed-deadline growth beyond the host's own stalls (this machine is shared)
        assert d_missed <= d_stalls + max(2, int(0.001 * SOAK_S * 50))
        assert (rss1 - rss0) / 1024 < RSS_GROWTH_MB
        assert s1["api"]["publish_errors"] == 0
        if not recovered:
            assert not [e for e in rig.events[ev0:] if e["kind"] == "failsafe"]
        # every event the daemon published reached the client
        assert not rig.missing_events()
    finally:
        rig.close()
