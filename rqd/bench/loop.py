"""Loop timing: lateness of rqd's deadline clock vs a bare ``time.sleep`` loop vs a bare
``asyncio.sleep`` loop, side by side in one run, at 50, 100 and 200 Hz; then the whole
daemon's control loop (a :class:`rqd.runtime.daemon.Daemon` with its Zenoh API on loopback and a
stand-in vehicle IO lying flat, disarmed) idle and under a flood of 1000 ``status`` commands/s
from a Zenoh client process, with a bare ``time.sleep`` loop in a third process running over
the very same window for the ratio; and the daemon at 50 Hz with the live Foxglove view off,
on, and on with a Foxglove client process subscribed to every channel (windows interleaved).

``python -m rqd.bench.loop`` prints the table; :func:`run` returns the figures.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import sys
import time
from typing import Any

from rqd.bench.stats import summarize, table
from rqd.runtime.clock import LoopTiming, MonotonicClock
from rqd.runtime.procs import (
    child_command,
    child_env,
    exit_on_terminated,
    free_port,
    stop_children_on_sigterm,
)

STALL = 0.005  # s: lateness counted as a host stall, not in the percentiles
FLOOD_RATE = 1000.0  # commands/s (issue 10, item 3)
FLOOD_VERB = "status"
START_TIMEOUT = 20.0  # s: a helper process must be up by then


def _bare_sleep(period: float, n: int) -> list[float]:
    out = []
    t = time.monotonic()
    for _ in range(n):
        t += period
        d = t - time.monotonic()
        if d > 0:
            time.sleep(d)
        out.append(time.monotonic() - t)
    return out


async def _asyncio_sleep(period: float, n: int) -> list[float]:
    out = []
    t = time.monotonic()
    for _ in range(n):
        t += period
        await asyncio.sleep(max(0.0, t - time.monotonic()))
        out.append(time.monotonic() - t)
    return out


async def _rqd_clock(period: float, n: int) -> list[float]:
    c = MonotonicClock()
    out = []
    try:
        t = c.now()
        for _ in range(n):
            t += period
            await c.sleep_until(t)
            out.append(c.now() - t)
    finally:
        c.close()
    return out


class _StandInIO:
    """A vehicle that lies flat with every link up and never arms (the loop's load is rqd's)."""

    async def start(self) -> None:
        return None

    async def stop(self) -> None:
        return None

    def ready(self) -> bool:
        return True

    def snapshot(self, now: float) -> Any:
        from rqd.pipeline.ports import (
            AttitudeSample,
            BatterySample,
            LinkHealth,
            PoseSample,
            Snapshot,
            WheelSample,
        )
        ok = LinkHealth("ok", 0.01)
        return Snapshot(t=now, fc=ok, servo=ok, rotors=ok, armed=False, fc_mode="STABILIZE",
                        landed="on_ground",
                        pose=PoseSample(now, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
                        attitude=AttitudeSample(now, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
                        wheel=WheelSample(now, 0.0, 0.0),
                        battery=BatterySample(now, 16.4, 1.0, 10.0, 0.95))

    def apply(self, act: Any, heading: float, now: float) -> None:
        return None

    def take_errors(self) -> list[str]:
        return []

    def external_pose(self, sample: Any, now: float) -> None:
        return None


async def _helper(*args: str) -> asyncio.subprocess.Process:
    """``python -m rqd.bench.loop ARGS`` with its stdout piped, a child of this process as
    :func:`rqd.runtime.procs.spawn` makes one (its own process group, ended on SIGTERM as on
    SIGINT, dies with this process)."""
    stop_children_on_sigterm()
    return await asyncio.create_subprocess_exec(*child_command(list(args), "rqd.bench.loop"),
                                                stdout=asyncio.subprocess.PIPE,
                                                stdin=asyncio.subprocess.DEVNULL,
                                                env=child_env(), process_group=0)


async def _line(proc: asyncio.subprocess.Process, timeout: float) -> str:
    assert proc.stdout is not None
    raw = await asyncio.wait_for(proc.stdout.readline(), timeout)
    if not raw:
        raise RuntimeError(f"helper process ended early (exit {await proc.wait()})")
    return raw.decode().strip()


async def _daemon_vs_bare(hz: int, seconds: float, flood: bool) -> dict[str, Any]:
    """The daemon's lateness [us] and a bare time.sleep loop's over the same window."""
    from rqd.config import bundled_config_dir, load_config
    from rqd.config.zenoh import Zenoh
    from rqd.runtime.daemon import Daemon

    base = load_config(bundled_config_dir() / "sim.toml")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = base.model_copy(update={
        "zenoh": Zenoh(mode="peer", vehicle_id="bench", listen=(endpoint,)),
        "logging": base.logging.model_copy(update={"enabled": False}),
        "loop": base.loop.model_copy(update={"flight_rate": float(hz)})})  # disarmed: this rate
    d = Daemon(cfg, _StandInIO())
    await d.start()
    task = asyncio.create_task(d.control_loop())
    procs: list[asyncio.subprocess.Process] = []
    out: dict[str, Any] = {}
    try:
        if flood:
            procs.append(await _helper("flood", endpoint, "bench", str(FLOOD_RATE),
                                       str(seconds + 1.0)))
            await _line(procs[-1], START_TIMEOUT)  # "connected": the flood starts now
        procs.append(await _helper("bare", str(hz), str(seconds)))
        bare_proc = procs[-1]
        await _line(bare_proc, START_TIMEOUT)  # "go"
        d.shell.timing = LoopTiming(1.0 / hz, STALL)
        stats0 = dict(d.api.stats.__dict__) if d.api is not None else {}
        bare = json.loads(await _line(bare_proc, seconds + START_TIMEOUT))
        rep = d.timing.report()
        api = dict(d.api.stats.__dict__) if d.api is not None else {}
        out["rqd"] = {"n": rep.ticks, "median": rep.late_median_s * 1e6,
                      "p99": rep.late_p99_s * 1e6, "max": rep.late_max_s * 1e6,
                      "stalls": rep.stalls, "missed": rep.missed}
        out["time.sleep"] = bare
        out["commands"] = {k: api.get(k, 0) - stats0.get(k, 0)
                           for k in ("commands", "refused_rate", "refused_busy")}
        out["rqd_over_bare_median"] = (out["rqd"]["median"] / bare["median"]
                                       if bare["median"] > 0 else None)
        if flood:
            out["flood"] = json.loads(await _line(procs[0], seconds + START_TIMEOUT))
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        for p in procs:
            if p.returncode is None:
                with contextlib.suppress(ProcessLookupError):
                    p.kill()
            await p.wait()
        await d.stop()
    return out


async def _daemon_foxglove(hz: int, seconds: float, live: bool,
                           client: bool) -> dict[str, Any]:
    """The daemon's lateness [us] at ``hz`` with the live Foxglove view off, on, or on with a
    client process subscribed to every channel and reading (state at every tick)."""
    from rqd.config import bundled_config_dir, load_config
    from rqd.config.runtime import Foxglove
    from rqd.config.zenoh import Zenoh
    from rqd.runtime.daemon import Daemon

    base = load_config(bundled_config_dir() / "sim.toml")
    cfg = base.model_copy(update={
        "zenoh": Zenoh(mode="peer", vehicle_id="bench",
                       listen=(f"tcp/127.0.0.1:{free_port()}",), state_rate=float(hz)),
        "logging": base.logging.model_copy(update={"enabled": False}),
        "foxglove": Foxglove(enabled=live, listen="127.0.0.1:0"),
        "loop": base.loop.model_copy(update={"flight_rate": float(hz)})})
    d = Daemon(cfg, _StandInIO())
    await d.start()
    task = asyncio.create_task(d.control_loop())
    proc: asyncio.subprocess.Process | None = None
    out: dict[str, Any] = {}
    try:
        if client:
            assert d.foxglove_port is not None, "the live view did not start"
            proc = await _helper("fxclient", str(d.foxglove_port), str(seconds + 1.0))
            await _line(proc, START_TIMEOUT)  # "subscribed"
        d.shell.timing = LoopTiming(1.0 / hz, STALL)
        await asyncio.sleep(seconds)
        rep = d.timing.report()
        out = {"n": rep.ticks, "median": rep.late_median_s * 1e6, "p99": rep.late_p99_s * 1e6,
               "max": rep.late_max_s * 1e6, "stalls": rep.stalls, "missed": rep.missed}
        if proc is not None:
            out["client"] = json.loads(await _line(proc, seconds + START_TIMEOUT))
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        if proc is not None:
            if proc.returncode is None:
                with contextlib.suppress(ProcessLookupError):
                    proc.kill()
            await proc.wait()
        await d.stop()
    return out


async def _foxglove_windows(seconds: float, hz: int = 50, rounds: int = 3) -> dict[str, Any]:
    """Off / on / on with a client, interleaved in ``rounds`` (each starting with another
    case) so they see the same load; the medians and p99s are the medians over rounds."""
    import statistics

    cases = {"off": (False, False), "on": (True, False), "client": (True, True)}
    per: dict[str, list[dict[str, Any]]] = {k: [] for k in cases}
    order = list(cases)
    for i in range(rounds):  # each round starts with another case (no order bias)
        for k in order[i % 3:] + order[:i % 3]:
            live, client = cases[k]
            per[k].append(await _daemon_foxglove(hz, seconds / rounds, live, client))
    out: dict[str, Any] = {"hz": hz}
    for k, runs in per.items():
        out[k] = {"median": statistics.median(r["median"] for r in runs),
                  "p99": statistics.median(r["p99"] for r in runs),
                  "missed": sum(r["missed"] for r in runs), "n": sum(r["n"] for r in runs),
                  "stalls": sum(r["stalls"] for r in runs)}
    out["client"]["messages"] = sum(r["client"]["messages"] for r in per["client"])
    out["client"]["topics"] = sorted({t for r in per["client"] for t in r["client"]["topics"]})
    off = out["off"]["median"]
    out["client_over_off_median"] = out["client"]["median"] / off if off > 0 else None
    on = out["on"]["median"]
    out["client_over_on_median"] = out["client"]["median"] / on if on > 0 else None
    return out


def _fxclient_main(port: int, seconds: float) -> None:
    """Helper process: a Foxglove WebSocket client subscribed to every channel, reading;
    prints "subscribed", then ``{messages, topics}``."""
    import websockets
    from websockets.typing import Subprotocol

    async def go() -> dict[str, Any]:
        async with websockets.connect(f"ws://127.0.0.1:{port}",
                                      subprotocols=[Subprotocol("foxglove.websocket.v1"),
                                                    Subprotocol("foxglove.sdk.v1")],
                                      max_size=None) as ws:
            chans: dict[int, str] = {}
            end = time.monotonic() + 2.0
            while time.monotonic() < end:
                try:
                    m = json.loads(await asyncio.wait_for(ws.recv(), 0.3))
                except TimeoutError:
                    break
                chans.update({c["id"]: c["topic"] for c in m.get("channels", [])})
            subs = {i: cid for i, cid in enumerate(chans, start=1)}
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": i, "channelId": cid} for i, cid in subs.items()]}))
            print("subscribed", flush=True)
            n, seen, t_end = 0, set(), time.monotonic() + seconds
            while time.monotonic() < t_end:
                try:
                    raw = await asyncio.wait_for(ws.recv(), 0.2)
                except TimeoutError:
                    continue
                if isinstance(raw, bytes) and raw[:1] == b"\x01":
                    n += 1
                    seen.add(chans[subs[int.from_bytes(raw[1:5], "little")]])
            return {"messages": n, "topics": sorted(seen)}

    print(json.dumps(asyncio.run(go())), flush=True)


async def _daemon_rates(seconds: float, rates: tuple[int, ...]) -> dict[str, Any]:
    return {str(hz): {"idle": await _daemon_vs_bare(hz, seconds, False),
                      "flood": await _daemon_vs_bare(hz, seconds, True)}
            for hz in rates}


def _bare_main(hz: float, seconds: float) -> None:
    """Helper process: a bare time.sleep loop; prints "go", then its lateness summary [us]."""
    period = 1.0 / hz
    print("go", flush=True)
    lat = _bare_sleep(period, round(seconds * hz))
    s = summarize(lat, STALL).as_dict(1e6)
    s["missed"] = sum(1 for x in lat if x >= period)
    print(json.dumps(s), flush=True)


def _flood_main(endpoint: str, vid: str, rate: float, seconds: float) -> None:
    """Helper process: a Zenoh client sending ``rate`` commands/s (not waiting for replies,
    counting them by outcome); prints "connected", then a JSON summary: ``sent``, ``rate``,
    ``replies`` by code ("ok", or the refusal's error code), ``unanswered``, and the flood's
    window ``t0``/``t1`` on CLOCK_MONOTONIC (the same clock in every process here)."""
    import threading

    from rqd.config.zenoh import Zenoh
    from rqd.net.client import Client
    from rqd.net.session import cmd_key

    client = Client(Zenoh(mode="peer", vehicle_id=vid), connect=(endpoint,))
    try:
        for _ in range(50):
            if client.command(FLOOD_VERB, timeout=1.0).get("ok") is True:
                break
        print("connected", flush=True)
        replies: dict[str, int] = {}
        lock = threading.Lock()

        def on_reply(r: Any) -> None:
            code = "zenoh_error"
            if r.ok is not None:
                try:
                    body = json.loads(r.ok.payload.to_bytes())
                    code = "ok" if body.get("ok") is True else str(body["error"]["code"])
                except (ValueError, KeyError, TypeError):
                    code = "unreadable"
            with lock:
                replies[code] = replies.get(code, 0) + 1

        sel, batch = cmd_key(vid, FLOOD_VERB), 10
        sent, t0 = 0, time.monotonic()
        t, end = t0, t0 + seconds
        while t < end:
            for _ in range(batch):
                client.session.get(sel, on_reply, payload="{}", timeout=2.0)
            sent += batch
            t += batch / rate
            d = t - time.monotonic()
            if d > 0:
                time.sleep(d)
        t1 = time.monotonic()
        wait_end = t1 + 3.0
        while sum(replies.values()) < sent and time.monotonic() < wait_end:
            time.sleep(0.05)
        with lock:
            got = dict(replies)
        print(json.dumps({"sent": sent, "rate": sent / (t1 - t0), "replies": got,
                          "unanswered": sent - sum(got.values()), "t0": t0, "t1": t1}),
              flush=True)
    finally:
        client.close()


def run(quick: bool = False, seconds: float | None = None,
        daemon_seconds: float | None = None,
        rates: tuple[int, ...] = (50, 100, 200)) -> dict[str, Any]:
    """Lateness figures (microseconds) per rate and mechanism, plus rqd / bare ratios.
    ``seconds`` (clock loops), ``daemon_seconds`` (daemon windows) and ``rates`` override the
    defaults for a smoke run."""
    if seconds is None:
        seconds = 1.0 if quick else 4.0
    res: dict[str, Any] = {"stall_threshold_s": STALL, "mechanism": MonotonicClock().mechanism,
                           "rates": {}}
    for hz in rates:
        n = int(hz * seconds)
        period = 1.0 / hz
        # interleave the three in short rounds so they see the same machine load
        lat: dict[str, list[float]] = {"time.sleep": [], "asyncio.sleep": [], "rqd": []}
        for _ in range(4):
            lat["time.sleep"] += _bare_sleep(period, n // 4)
            lat["asyncio.sleep"] += asyncio.run(_asyncio_sleep(period, n // 4))
            lat["rqd"] += asyncio.run(_rqd_clock(period, n // 4))
        entry: dict[str, Any] = {k: summarize(v, STALL).as_dict(1e6) for k, v in lat.items()}
        for k, v in lat.items():
            entry[k]["missed"] = sum(1 for x in v if x >= period)
        bare = entry["time.sleep"]["median"]
        entry["rqd_over_bare_median"] = entry["rqd"]["median"] / bare if bare > 0 else None
        res["rates"][str(hz)] = entry
    if daemon_seconds is None:
        daemon_seconds = 2.0 if quick else 6.0
    res["daemon"] = asyncio.run(_daemon_rates(daemon_seconds, rates))
    res["foxglove"] = asyncio.run(_foxglove_windows(daemon_seconds * 3))
    res["target_rqd_over_bare"] = 2.0
    res["target_missed_fraction"] = 0.001
    return res


def render(res: dict[str, Any]) -> str:
    """The figures as a table."""
    rows = [["rate", "mechanism", "median us", "p99 us", "stalls", "missed"]]
    for hz, e in res["rates"].items():
        for k in ("time.sleep", "asyncio.sleep", "rqd"):
            s = e[k]
            rows.append([f"{hz} Hz", k, f"{s['median']:.1f}", f"{s['p99']:.1f}",
                         str(s["stalls"]), str(s["missed"])])
        rows.append([f"{hz} Hz", "rqd/bare", f"{e['rqd_over_bare_median']:.2f}x", "", "", ""])
    out = f"Loop lateness (rqd mechanism: {res['mechanism']})\n" + table(rows)
    drows = [["rate", "load", "loop", "median us", "p99 us", "stalls", "missed", "rqd/bare",
              "commands (refused by rate limit)"]]
    for hz, e in res.get("daemon", {}).items():
        for load in ("idle", "flood"):
            x = e[load]
            cmds = x["commands"]
            for k in ("rqd", "time.sleep"):
                s = x[k]
                drows.append([f"{hz} Hz", load, "daemon" if k == "rqd" else k,
                              f"{s['median']:.1f}", f"{s['p99']:.1f}", str(s["stalls"]),
                              f"{s['missed']}/{s['n']}",
                              f"{x['rqd_over_bare_median']:.2f}x" if k == "rqd" else "",
                              f"{cmds['commands']} ({cmds['refused_rate']})" if k == "rqd"
                              else ""])
    if len(drows) > 1:
        out += ("\nDaemon control loop (stand-in IO), idle and under "
                f"{FLOOD_RATE:.0f} commands/s over Zenoh; bare loop in a process of its own, "
                f"same window (targets: rqd/bare <= {res['target_rqd_over_bare']:.0f}x, missed "
                f"<= {100 * res['target_missed_fraction']:.1f} %)\n" + table(drows))
    fx = res.get("foxglove")
    if fx:
        frows = [["live view", "median us", "p99 us", "stalls", "missed"]]
        for k, label in (("off", "off"), ("on", "on, no client"),
                         ("client", "on, a client on every channel")):
            x = fx[k]
            frows.append([label, f"{x['median']:.1f}", f"{x['p99']:.1f}", str(x["stalls"]),
                          f"{x['missed']}/{x['n']}"])
        out += (f"\nDaemon at {fx['hz']} Hz (state every tick) with the live Foxglove view: "
                f"client/off median {fx['client_over_off_median']:.2f}x, client/on "
                f"{fx['client_over_on_median']:.2f}x (target <= 1.1x); the "
                f"client got {fx['client']['messages']} messages on "
                f"{len(fx['client']['topics'])} topics\n" + table(frows))
    return out


def main(argv: list[str] | None = None) -> None:
    """``python -m rqd.bench.loop`` (the table), or a helper: ``bare HZ SECONDS``,
    ``flood ENDPOINT VID RATE SECONDS``, ``fxclient PORT SECONDS``."""
    a = sys.argv[1:] if argv is None else argv
    if a and a[0] == "bare":
        _bare_main(float(a[1]), float(a[2]))
    elif a and a[0] == "flood":
        _flood_main(a[1], a[2], float(a[3]), float(a[4]))
    elif a and a[0] == "fxclient":
        _fxclient_main(int(a[1]), float(a[2]))
    else:
        with exit_on_terminated("rqd.bench.loop"):
            print(render(run(quick="--quick" in a)))


if __name__ == "__main__":
    main()
