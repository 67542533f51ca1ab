"""Fleet capacity: how many vehicles publishing 50 Hz state one ``rqd router`` carries on this
machine with publish-to-receive latency p99 <= 10 ms outside host stalls.

One ``rqd router`` process on loopback; N simulated vehicles, each its own Zenoh client
session of the router, publishing a real state message (one taken from a fast run of the
whole stack, with the send time in front) on ``rqd/<vid>/state`` at the state rate, their
phases spread over the period; the sessions live in a few publisher processes. One operator,
a client session of the router too, subscribes to ``rqd/*/state`` (what ``rqd fleet watch``
does) and measures each message's latency (CLOCK_MONOTONIC is one clock for all processes).
N steps up 1, 2, 4, 8, ... (a failing step measured again, up to :data:`ATTEMPTS` times:
a host's stalls pass, a router's limit does not) until the p99 breaks, messages are lost, the latency stops
being an occasional stall (more than :data:`STALL_SHARE` of messages past the stall
threshold), the publishers cannot keep their rate (the machine saturates, not the router),
or the time budget is spent. The figure is the largest N that met the bar.

``python -m rqd.bench.fleet`` prints the table; :func:`run` returns the figures.
"""

from __future__ import annotations

import heapq
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from rqd.bench.stats import summarize, table
from rqd.runtime.procs import exit_on_terminated, free_port, json_line, spawn, stop

P99_BAR = 0.010  # s: the bar on publish-to-receive latency
STALL = 0.020  # s: a latency at or above this is a host stall, counted apart (as rqd.bench.zenoh)
STALL_SHARE = 0.02  # more stalls than this share of messages is the router, not the host
DELIVERED_MIN = 0.99  # share of the messages sent that must arrive
RATE_MIN = 0.95  # the publishers must keep this share of their rate, else the machine saturates
SESSIONS_PER_WORKER = 32  # vehicle sessions per publisher process
ATTEMPTS = 3  # measurements of a step before it counts as failed
STEPS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512)
START_TIMEOUT = 60.0  # s for the publishers to open their sessions
TIME_SIZE = 20  # characters of the send time at the front of the payload
HEAD = '{"sent": '


def state_message() -> dict[str, Any]:
    """A real state message: the daemon's tick's, from a short fast run (rolling upright)."""
    from rqd.bench.sim import rolling_scenario
    from rqd.config import bundled_config_dir, load_config
    from rqd.sim.fast import FastVehicle

    cfg = load_config(bundled_config_dir() / "sim.toml")
    cfg = cfg.model_copy(update={"logging": cfg.logging.model_copy(update={"enabled": False})})
    v = FastVehicle(cfg, rolling_scenario(5.0))
    try:
        while v.advance() and not (v.last_state and v.last_state.get("mode") == "rolling"
                                   and v.last_state.get("substate") == "tracking"):
            pass
    finally:
        v.close()
    if v.last_state is None:
        raise RuntimeError("the fast run produced no state message")
    return v.last_state


def payload_template(state: dict[str, Any]) -> str:
    """The message each vehicle sends: ``{"sent": <TIME_SIZE chars>, ...the state...}``."""
    body = json.dumps(state, separators=(",", ":"))
    return HEAD.replace("{", "{{") + "{}, " + body[1:].replace("{", "{{").replace("}", "}}")


def _sent_of(payload: bytes) -> float:
    return float(payload[len(HEAD):len(HEAD) + TIME_SIZE])


# -- publisher process ------------------------------------------------------------------------

def worker(spec: dict[str, Any]) -> int:
    """Open ``spec["vids"]`` client sessions of the router, print ready, wait for a line on
    stdin, publish each at ``rate`` for ``seconds``, print the counts and lateness."""
    from rqd.config.zenoh import Zenoh
    from rqd.net.session import open_session, state_key

    vids: list[str] = spec["vids"]
    rate, seconds, n_all, first = (float(spec["rate"]), float(spec["seconds"]),
                                   int(spec["n_all"]), int(spec["first"]))
    template = Path(spec["template"]).read_text()
    sessions, pubs = [], []
    for vid in vids:
        s = open_session(Zenoh(mode="client", vehicle_id=vid, connect=(spec["router"],),
                               listen=()))
        sessions.append(s)
        pubs.append(s.declare_publisher(state_key(vid)))
    print(json.dumps({"ready": len(pubs)}), flush=True)
    sys.stdin.readline()
    period = 1.0 / rate
    t0 = time.monotonic() + 0.05
    # vehicle k of the fleet publishes at t0 + (k / n_all + i) * period
    phase = [(first + k) / n_all * period for k in range(len(pubs))]
    sent = [0] * len(pubs)
    late: list[float] = []
    end = t0 + seconds
    due_heap = [(t0 + ph, k) for k, ph in enumerate(phase)]
    heapq.heapify(due_heap)
    while due_heap:
        due, k = heapq.heappop(due_heap)  # the next due publication
        if due >= end:
            continue
        now = time.monotonic()
        if due > now:
            time.sleep(due - now)
            now = time.monotonic()
        late.append(now - due)
        pubs[k].put(template.format(f"{time.monotonic():{TIME_SIZE}.9f}"))
        sent[k] += 1
        heapq.heappush(due_heap, (t0 + phase[k] + sent[k] * period, k))
    wall = time.monotonic() - t0
    late.sort()
    print(json.dumps({"sent": sum(sent), "wall_s": wall,
                      # behind schedule, the loop catches up late: the wall time grows
                      "rate_share": sum(sent) / max(1e-9, len(pubs) * rate * max(wall, seconds)),
                      "late_p99_s": late[int(len(late) * 0.99)] if late else 0.0}), flush=True)
    for p in pubs:
        p.undeclare()
    for s in sessions:
        s.close()
    return 0


# -- the bench --------------------------------------------------------------------------------

def _cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of ``pid`` so far (Linux /proc; None elsewhere)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


class _Receiver:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.lat: list[float] = []
        self.count = 0
        self.measure_from = float("inf")

    def __call__(self, sample: Any) -> None:
        now = time.monotonic()
        sent = _sent_of(sample.payload.to_bytes())
        with self.lock:
            self.count += 1
            if sent >= self.measure_from:
                self.lat.append(now - sent)


def _start_workers(workers: list[subprocess.Popen[str]], n: int, router: str, template: Path,
                   rate: float, seconds: float) -> None:
    """The publisher processes of ``n`` vehicles, :data:`SESSIONS_PER_WORKER` each, appended
    to ``workers`` as they start (their logs beside ``template``)."""
    vids = [f"bench{i + 1}" for i in range(n)]
    for first in range(0, n, SESSIONS_PER_WORKER):
        spec = {"vids": vids[first:first + SESSIONS_PER_WORKER], "first": first, "n_all": n,
                "rate": rate, "seconds": seconds, "router": router, "template": str(template)}
        workers.append(spawn(["worker", json.dumps(spec)],
                             template.parent / f"worker-{n}-{first}.log",
                             module="rqd.bench.fleet", stdin=True))


def _not_ready(workers: list[subprocess.Popen[str]], n: int, logs: Path) -> dict[str, Any] | None:
    """None once every publisher has opened its sessions, else the failed step's figures."""
    try:
        for w in workers:
            json_line(w, START_TIMEOUT)
    except RuntimeError as e:
        errs = [ln for f in sorted(logs.glob(f"worker-{n}-*.log"))
                for ln in f.read_text().splitlines() if ln.strip()]
        return {"vehicles": n, "publishers": len(workers), "ok": False, "saturated": True,
                "why": f"the publishers could not open {n} sessions ({e}; "
                       f"{errs[-1][:160] if errs else 'no error output'}): the machine "
                       "saturates"}
    return None


def _measure(workers: list[subprocess.Popen[str]], receiver: _Receiver, router_pid: int,
             warmup: float, seconds: float) -> tuple[list[dict[str, Any]], float | None]:
    """Start the publishers together and wait for their reports; (reports, the router's
    CPU share meanwhile, None without /proc). The receiver measures from after the warm-up."""
    time.sleep(0.3)  # the router has the subscriptions of every session by now
    with receiver.lock:
        receiver.lat, receiver.count = [], 0
        receiver.measure_from = time.monotonic() + 0.05 + warmup
    cpu0, t0 = _cpu_s(router_pid), time.monotonic()
    for w in workers:
        assert w.stdin is not None
        w.stdin.write("go\n")
        w.stdin.flush()
    reports = [json_line(w, warmup + seconds + 60.0) for w in workers]
    time.sleep(0.2)  # the last messages in flight
    cpu1, t1 = _cpu_s(router_pid), time.monotonic()
    return reports, ((cpu1 - cpu0) / (t1 - t0) if cpu0 is not None and cpu1 is not None
                     else None)


def _judged(out: dict[str, Any], p99: float, rate: float) -> dict[str, Any]:
    """``out`` with ``ok``, ``saturated`` and ``why`` (the bars it broke)."""
    reasons = []
    if not p99 <= P99_BAR:
        reasons.append(f"p99 {p99 * 1e3:.1f} ms > {P99_BAR * 1e3:g} ms")
    if out["stall_share"] > STALL_SHARE:
        reasons.append(f"{out['stall_share']:.1%} of messages >= {STALL * 1e3:g} ms")
    if out["delivered"] < DELIVERED_MIN:
        reasons.append(f"only {out['delivered']:.1%} delivered")
    saturated = out["rate_share"] < RATE_MIN
    if saturated:
        reasons.append(f"publishers kept {out['rate_share']:.0%} of {rate:g} Hz: the machine "
                       "saturates")
    out["ok"] = not reasons
    out["saturated"] = saturated
    out["why"] = "; ".join(reasons)
    return out


def _step(n: int, router: str, template: Path, rate: float, seconds: float, warmup: float,
          router_pid: int, receiver: _Receiver) -> dict[str, Any]:
    workers: list[subprocess.Popen[str]] = []
    try:
        _start_workers(workers, n, router, template, rate, warmup + seconds)
        failed = _not_ready(workers, n, template.parent)
        if failed is not None:
            return failed
        reports, router_cpu = _measure(workers, receiver, router_pid, warmup, seconds)
    finally:
        for w in workers:
            stop(w)
    with receiver.lock:
        lat, received = list(receiver.lat), receiver.count
    sent = sum(int(r["sent"]) for r in reports)
    s = summarize(lat, STALL)
    return _judged({
        "vehicles": n, "publishers": len(workers), "sent": sent, "received": received,
        "delivered": received / sent if sent else 0.0,
        "rate_share": min(float(r["rate_share"]) for r in reports),
        "latency_us": s.as_dict(1e6), "stall_share": s.stalls / s.n if s.n else 0.0,
        "router_cpu": router_cpu,
        "publisher_late_p99_ms": max(float(r["late_p99_s"]) for r in reports) * 1e3},
        s.p99, rate)


def run(quick: bool = False) -> dict[str, Any]:
    """Step N up until the bar breaks; the figure is ``vehicles_carried``."""
    from rqd.config import bundled_config_dir
    from rqd.config.zenoh import Zenoh
    from rqd.net.session import key, open_session

    budget = 25.0 if quick else 170.0
    seconds, warmup = (2.0, 0.5) if quick else (6.0, 1.0)
    steps = (1, 4, 16) if quick else STEPS
    t_start = time.monotonic()
    state = state_message()
    rate = 50.0
    template = payload_template(state)
    tmp = tempfile.TemporaryDirectory(prefix="rqd-bench-fleet-")
    template_file = Path(tmp.name) / "payload.txt"
    template_file.write_text(template)
    router_ep = f"tcp/127.0.0.1:{free_port()}"
    router = spawn(["router", "--config", str(bundled_config_dir() / "router.toml"),
                    "--listen", router_ep], Path(tmp.name) / "router.log")
    results: list[dict[str, Any]] = []
    stop_why = "all steps done"
    try:
        json_line(router, 20.0)
        op = open_session(Zenoh(mode="client", vehicle_id="operator", connect=(router_ep,),
                                listen=()))
        receiver = _Receiver()
        sub = op.declare_subscriber(key("*", "state"), receiver)
        try:
            step_s = 0.0
            for n in steps:
                # a step takes about twice the last one (twice the vehicles)
                if results and time.monotonic() - t_start + 2.0 * step_s > budget:
                    stop_why = f"time budget ({budget:g} s)"
                    break
                t0 = time.monotonic()
                # the host's own stalls (other loads on a shared machine) come and go, a
                # router's limit stays: a step that fails is measured again, best of ATTEMPTS
                tries: list[dict[str, Any]] = []
                while len(tries) < ATTEMPTS and not any(x["ok"] for x in tries):
                    tries.append(_step(n, router_ep, template_file, rate, seconds, warmup,
                                       router.pid, receiver))
                    if tries[-1].get("saturated"):
                        break
                r = min(tries, key=lambda x: (not x["ok"],
                                              x.get("latency_us", {}).get("p99", math.inf)))
                r["attempts"] = len(tries)
                step_s = (time.monotonic() - t0) / len(tries)
                r["wall_s"] = time.monotonic() - t0
                results.append(r)
                if not r["ok"]:
                    stop_why = f"{n} vehicles: {r['why']}"
                    break
        finally:
            sub.undeclare()
            op.close()
    finally:
        stop(router)
        tmp.cleanup()
    ok = [r["vehicles"] for r in results if r["ok"]]
    carried = 0
    for r in results:  # the largest N below the first failure
        if not r["ok"]:
            break
        carried = r["vehicles"]
    last = results[-1] if results else {}
    return {"rate_hz": rate, "state_bytes": len(json.dumps(state, separators=(",", ":"))),
            "payload_bytes": len(template.format(" " * TIME_SIZE)),
            "p99_bar_ms": P99_BAR * 1e3, "stall_ms": STALL * 1e3,
            "steps": results, "vehicles_carried": carried, "passed_steps": ok,
            "stopped": stop_why,
            "bounded_by": ("machine" if last.get("saturated") else
                           "router" if last and not last.get("ok") else "steps/budget"),
            "cpus": os.cpu_count(), "loadavg": list(os.getloadavg())}


def render(res: dict[str, Any]) -> str:
    """The steps as a table, then the figure."""
    rows = [["vehicles", "msg/s", "delivered", "median us", "p99 us", "stalls", "router CPU",
             "pub rate", "tries", "ok"]]
    for r in res["steps"]:
        if "latency_us" not in r:
            rows.append([str(r["vehicles"]), f"{r['vehicles'] * res['rate_hz']:.0f}", "-", "-",
                         "-", "-", "-", "-", str(r.get("attempts", 1)), f"no: {r['why']}"])
            continue
        lat = r["latency_us"]
        cpu = "-" if r["router_cpu"] is None else f"{r['router_cpu']:.0%}"
        rows.append([str(r["vehicles"]), f"{r['vehicles'] * res['rate_hz']:.0f}",
                     f"{r['delivered']:.1%}", f"{lat['median']:.0f}", f"{lat['p99']:.0f}",
                     str(lat["stalls"]), cpu, f"{r['rate_share']:.0%}", str(r["attempts"]),
                     "yes" if r["ok"] else f"no: {r['why']}"])
    return (f"Fleet through one rqd router on loopback: {res['rate_hz']:g} Hz state of "
            f"{res['state_bytes']} B per vehicle, each its own client session; bar p99 <= "
            f"{res['p99_bar_ms']:g} ms outside stalls (>= {res['stall_ms']:g} ms)\n"
            + table(rows)
            + f"\none router carries {'' if res['bounded_by'] == 'router' else 'at least '}"
              f"{res['vehicles_carried']} vehicles on this machine "
              f"({res['cpus']} CPUs, load {res['loadavg'][0]:.1f}); stopped: {res['stopped']}")


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "worker":
        sys.exit(worker(json.loads(sys.argv[2])))
    with exit_on_terminated("rqd.bench.fleet"):
        print(render(run(quick="--full" not in sys.argv)))
