"""Soak (issue 9, item 11): ``rqd run`` against ``rqd fakes`` on free loopback ports for 30
minutes (``quick``: 60 s) of real-time rolling and mode changes, a command every 50 ms over
Zenoh, while watching what a long run wears out:

- resident memory of the daemon, sampled every 2 s; the growth after warm-up (the first 20 %,
  at least 10 s) is the median of the last five samples minus the median of the first five
  after warm-up (target <= 5 MiB);
- missed control-loop deadlines (the daemon's own count, from its state messages) outside
  detected host stalls: a bare ``time.sleep`` loop at 200 Hz in a process of its own (the
  sentinel) reports every wake-up more than 4 ms late; a miss counts as a host stall when the
  sentinel saw one within 0.3 s before to 0.1 s after the state message that carried it
  (target: none outside stalls);
- the state rate: messages per 1 s window at the client after warm-up, against
  ``zenoh.state_rate`` (steady: every window within 10 %), and the longest gap;
- the commands: sent, accepted, refused (by code), round trip median and p99.

The vehicle runs on a bench supply (:func:`bench_supply`: the sim pack's capacity times the
number of 10-minute spans, so battery_low never stops the stand-ups). The script: arm, stand
up (``transition rolling``), roll 0.4 m forward and back, lie down
(``transition flying``), stand up again, ... with ``status`` filling every other 50 ms slot;
a step that does not finish within its timeout is counted, ``stop`` sent, and the script
resumes from whatever mode the vehicle is in. Nothing here asserts: it prints and returns the
figures. Not in ``rqd bench``'s default set (it takes 30 minutes): ``rqd bench soak``.

``python -m rqd.bench.soak [--quick]`` prints the table; :func:`run` returns the figures.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from rqd.bench.stats import table
from rqd.config import Config, bundled_config_dir, load_config
from rqd.net.client import Client
from rqd.net.session import cmd_key
from rqd.runtime.procs import exit_on_terminated, first_line, rss_mib, spawn, stop
from rqd.sim.fast import links_ready
from rqd.sim.realtime import choose_ports, write_run_config

COMMAND_PERIOD = 0.05  # s: one command every 50 ms (the issue's)
RSS_PERIOD = 2.0  # s between memory samples
WARMUP_FRACTION = 0.2
WARMUP_MIN = 10.0  # s
RSS_TARGET_MIB = 5.0
TRACE_EVERY = 30.0  # s between tracemalloc snapshots with --trace
REALTIME = ("chrt", "-f", "50")  # the scheduling of systemd/rqd.service
PACK_SECONDS = 600.0  # s of the script one sim pack carries, with margin (low after ~15 min)
SENTINEL_HZ = 200.0
SENTINEL_LATE = 0.004  # s: a bare loop this late is a host stall
STALL_BEFORE, STALL_AFTER = 0.3, 0.1  # s: window around a state message that carries a miss
STATE_STEADY = 0.10  # a 1 s window within 10 % of the configured rate is steady
READY_TIMEOUT = 60.0  # s
COMMAND_TIMEOUT = 1.0  # s per round trip
STEP_TIMEOUT = 30.0  # s for a scripted step to finish
ROLL_DISTANCE = 0.4  # m
ROLL_SPEED = 0.18  # m/s
SCENARIO = "exp3"  # its world and flat start pose


@dataclass
class _States:
    """State messages as they arrive: receive time, loop counters, mode."""

    latest: dict[str, Any] | None = None
    recv: list[float] = field(default_factory=list)
    period: list[float] = field(default_factory=list)
    """The loop period each message reported [s]: the state comes once a tick, at most at
    ``zenoh.state_rate``."""
    failsafes: dict[str, int] = field(default_factory=dict)
    misses: list[tuple[float, float, int]] = field(default_factory=list)
    """(previous receive time, this receive time, misses carried) per increment."""
    stalls_daemon: int = 0
    latest_failsafes: tuple[str, ...] | None = None
    _last_missed: int | None = None
    _last_t: float = 0.0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __call__(self, s: dict[str, Any]) -> None:
        now = time.monotonic()
        with self.lock:
            self.latest = s
            self.recv.append(now)
            loop = s.get("loop") or {}
            self.period.append(float(loop.get("period_s") or 0.0))
            for f in s.get("failsafes") or []:
                if f not in (self.latest_failsafes or ()):
                    self.failsafes[str(f)] = self.failsafes.get(str(f), 0) + 1
            self.latest_failsafes = tuple(s.get("failsafes") or ())
            missed = loop.get("missed")
            if isinstance(missed, int):
                if self._last_missed is not None and missed > self._last_missed:
                    self.misses.append((self._last_t, now, missed - self._last_missed))
                self._last_missed = missed
            if isinstance(loop.get("stalls"), int):
                self.stalls_daemon = loop["stalls"]
            self._last_t = now


class _Sentinel:
    """The bare-loop helper process and the stalls it reports."""

    def __init__(self, seconds: float) -> None:
        self.proc = spawn(["sentinel", str(SENTINEL_HZ), str(seconds)], None,
                          module="rqd.bench.soak")
        self.stalls: list[tuple[float, float]] = []
        self.ticks = 0
        self._th = threading.Thread(target=self._read, daemon=True)
        self._th.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with contextlib.suppress(ValueError):
                d = json.loads(line)
                if "late" in d:
                    self.stalls.append((float(d["t"]), float(d["late"])))
                elif "ticks" in d:
                    self.ticks = int(d["ticks"])

    def explains(self, t0: float, t1: float) -> bool:
        """A host stall seen between ``t0 - STALL_BEFORE`` and ``t1 + STALL_AFTER``."""
        return any(t0 - STALL_BEFORE <= t <= t1 + STALL_AFTER for t, _ in self.stalls)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
        self._th.join(2)


class _Script:
    """Which command the next 50 ms slot carries: a scripted step when one is due, else
    ``status``."""

    def __init__(self) -> None:
        self.phase = "arm"
        self.waiting: str | None = None
        self.since = 0.0
        self.forward = True
        self.counts: dict[str, int] = {"transitions": 0, "rolls": 0, "step_timeouts": 0,
                                       "cycles": 0}

    def _go(self, phase: str, now: float) -> None:
        self.phase, self.waiting, self.since = phase, None, now

    def next(self, s: dict[str, Any] | None, now: float) -> tuple[str, dict[str, Any]]:
        if s is None:
            return "status", {}
        mode, sub = s.get("mode"), s.get("substate")
        if self.waiting is not None:
            done = {"landed": mode == "landed",
                    "rolling": mode == "rolling" and sub == "holding"
                    and now - self.since > 0.5}.get(self.waiting, False)
            if done:
                if self.phase == "lie":
                    self.counts["cycles"] += 1
                self._go(self._after(self.phase), now)
            elif now - self.since > STEP_TIMEOUT:
                self.counts["step_timeouts"] += 1
                self._resume(mode, now)
                return "stop", {}
            return "status", {}
        phase = self.phase
        if phase == "arm":
            if mode == "landed":
                self._go("stand", now)
                return "status", {}
            return self._send("arm", {}, "landed", now)
        if phase == "stand":
            return self._send("transition", {"to": "rolling"}, "rolling", now)
        if phase in ("roll1", "roll2"):
            pos = s.get("position") or [0.0, 0.0, 0.0]
            x, y = float(pos[0]), float(pos[1])
            dx = ROLL_DISTANCE if self.forward else -ROLL_DISTANCE
            self.forward = not self.forward
            return self._send("roll", {"path": {"kind": "line", "from": [x, y],
                                                "to": [x + dx, y], "speed": ROLL_SPEED}},
                              "rolling", now)
        if phase == "lie":
            return self._send("transition", {"to": "flying"}, "landed", now)
        return "status", {}

    def _send(self, verb: str, args: dict[str, Any], wait: str,
              now: float) -> tuple[str, dict[str, Any]]:
        self.waiting, self.since = wait, now
        return verb, args

    def on_reply(self, verb: str, reply: dict[str, Any], now: float) -> None:
        if verb in ("status", "stop"):
            return
        if reply.get("ok") is not True:  # refused: the step is tried again next slot
            self.waiting = None
            self.counts["refused_steps"] = self.counts.get("refused_steps", 0) + 1
            return
        if verb == "transition":
            self.counts["transitions"] += 1
        elif verb == "roll":
            self.counts["rolls"] += 1

    @staticmethod
    def _after(phase: str) -> str:
        return {"arm": "stand", "stand": "roll1", "roll1": "roll2", "roll2": "lie",
                "lie": "stand"}[phase]

    def _resume(self, mode: Any, now: float) -> None:
        self._go({"disarmed": "arm", "landed": "stand", "rolling": "roll1"}.get(
            str(mode), "arm"), now)


def _pct(xs: list[float], q: float) -> float:
    if not xs:
        return float("nan")
    s = sorted(xs)
    return s[min(len(s) - 1, int(len(s) * q))]


def bench_supply(cfg: Config, seconds: float) -> Config:
    """``cfg`` with a pack big enough for ``seconds`` of the script (a bench supply): one
    2000 mAh pack reaches battery_low after about 15 minutes of stand-ups and rolls, and
    from then on standing up is refused, so a longer soak would stop changing modes."""
    b = cfg.vehicle.battery
    packs = max(1.0, math.ceil(seconds / PACK_SECONDS))
    v = cfg.vehicle.model_copy(update={"battery": b.model_copy(
        update={"capacity_mah": b.capacity_mah * packs})})
    return cfg.model_copy(update={"vehicle": v})


def run(quick: bool = False, seconds: float | None = None,
        keep: Path | None = None, trace: bool = False,
        realtime: bool = False) -> dict[str, Any]:
    """Soak for ``seconds`` (default 1800, quick 60) and return the figures; the run's
    config, daemon and fakes logs and flight log go to ``keep`` if given (else a temporary
    folder that is removed). ``trace``: the daemon runs under :mod:`rqd.bench.memtrace`
    (``memtrace.json`` in the folder: which lines' allocations grew; its timing figures then
    mean nothing). ``realtime``: the daemon runs SCHED_FIFO 50 as systemd/rqd.service starts
    it on the vehicle (``chrt``; needs CAP_SYS_NICE)."""
    duration = seconds if seconds is not None else (60.0 if quick else 1800.0)
    warmup = max(WARMUP_MIN, WARMUP_FRACTION * duration)
    cfg = bench_supply(load_config(bundled_config_dir() / "sim.toml"), duration)
    rate = cfg.zenoh.state_rate
    res: dict[str, Any] = {"duration_s": duration, "warmup_s": warmup,
                           "command_period_s": COMMAND_PERIOD, "state_rate_hz": rate,
                           "rss_target_mib": RSS_TARGET_MIB}
    with (contextlib.nullcontext(str(keep)) if keep is not None
          else tempfile.TemporaryDirectory(prefix="rqd-soak-")) as tmp:
        out = Path(tmp)
        out.mkdir(parents=True, exist_ok=True)
        res["out"] = str(keep) if keep is not None else None
        fc_port, servo_port, z_port = choose_ports(cfg, free=True)
        conf = write_run_config(cfg, out, fc_port, servo_port, z_port)
        fakes = daemon = None
        client: Client | None = None
        sentinel: _Sentinel | None = None
        try:
            fakes = spawn(["fakes", "--config", str(conf), "--scenario", SCENARIO],
                           out / "fakes.log")
            line = first_line(fakes, 30.0)
            if not line.startswith("{"):
                raise RuntimeError(f"rqd fakes did not start: {line!r}: "
                                   + (out / "fakes.log").read_text()[-2000:])
            run_args = ["run", "--config", str(conf), "--log", str(out / "log.mcap")]
            rt = REALTIME if realtime else ()
            daemon = (spawn([str(out / "memtrace.json"), str(TRACE_EVERY), "--", *run_args],
                            out / "daemon.log", module="rqd.bench.memtrace", wrapper=rt)
                      if trace else spawn(run_args, out / "daemon.log", wrapper=rt))
            res["daemon_scheduling"] = " ".join(rt) or "default"

            z = cfg.zenoh.model_copy(update={"listen": (), "connect": ()})
            client = Client(z, connect=(f"tcp/127.0.0.1:{z_port}",))
            states = _States()
            client.on_state(states)
            t_ready0 = time.monotonic()
            while not links_ready(states.latest):
                if time.monotonic() - t_ready0 > READY_TIMEOUT or daemon.poll() is not None:
                    raise RuntimeError("the daemon did not come up: "
                                       + (out / "daemon.log").read_text()[-2000:])
                time.sleep(0.1)
            res["ready_after_s"] = time.monotonic() - t_ready0
            sentinel = _Sentinel(duration + 30.0)
            _first_sentinel = time.monotonic()
            while sentinel.ticks == 0 and not sentinel.stalls and \
                    time.monotonic() - _first_sentinel < 0.5:
                time.sleep(0.05)
            res.update(_soak(client, states, sentinel, daemon.pid, fakes, daemon, duration,
                             warmup, rate))
        finally:
            if client is not None:
                client.close()
            if sentinel is not None:
                sentinel.stop()
            res["daemon_exit"] = stop(daemon)
            res["fakes_exit"] = stop(fakes)
    return res


class _Replies:
    """Round trips and outcomes of the commands (replies arrive on Zenoh's threads)."""

    def __init__(self) -> None:
        self.rtt: list[float] = []
        self.codes: dict[str, int] = {}
        self.lock = threading.Lock()

    def add(self, sent_at: float, body: dict[str, Any] | None) -> None:
        now = time.monotonic()
        code = "no_reply" if body is None else ("ok" if body.get("ok") is True else str(
            (body.get("error") or {}).get("code", "refused")))
        with self.lock:
            if body is not None:
                self.rtt.append(now - sent_at)
            self.codes[code] = self.codes.get(code, 0) + 1

    def status_query(self, client: Client, vid: str) -> None:
        """``status`` without waiting: the reply (or its absence) is counted when it comes."""
        sent_at = time.monotonic()
        got: list[bool] = []

        def on_reply(r: Any) -> None:
            body: dict[str, Any] | None = None
            if r.ok is not None:
                with contextlib.suppress(ValueError):
                    body = json.loads(r.ok.payload.to_bytes())
            got.append(True)
            self.add(sent_at, body if body is not None else {"ok": False, "error": {
                "code": "zenoh_error"}})

        def on_done() -> None:
            if not got:
                self.add(sent_at, None)

        client.session.get(cmd_key(vid, "status"), zenoh.handlers.Callback(on_reply, on_done),
                           payload="{}", timeout=COMMAND_TIMEOUT)


class _CommandLoop:
    """The soak's 50 ms command slots and what they gather: memory samples, commands sent,
    modes entered, late slots, when the script first completed a cycle."""

    def __init__(self, pid: int, duration: float) -> None:
        self.pid = pid
        self.t0 = time.monotonic()
        self.end = self.t0 + duration
        self.rss: list[tuple[float, float]] = [(0.0, rss_mib(pid))]
        self.blocks: list[tuple[float, int]] = []
        """(t, blocks Python's allocator has out in the daemon, from its state's ``process``)"""
        self.next_rss = self.t0 + RSS_PERIOD
        self.sent: dict[str, int] = {}
        self.late_slots = 0
        self.slot = self.t0
        self.modes_seen: dict[str, int] = {}
        self.last_mode: str | None = None
        self.first_cycle: float | None = None

    def see(self, s: dict[str, Any] | None) -> None:
        """Count a mode entered."""
        if s is not None and s.get("mode") != self.last_mode:
            self.last_mode = str(s.get("mode"))
            self.modes_seen[self.last_mode] = self.modes_seen.get(self.last_mode, 0) + 1

    def count(self, verb: str, script: _Script, now: float) -> None:
        """A command about to be sent (and the first full cycle, once the script has one)."""
        if self.first_cycle is None and script.counts["cycles"] >= 1:
            self.first_cycle = now - self.t0
        self.sent[verb] = self.sent.get(verb, 0) + 1

    def sample(self, latest: dict[str, Any] | None) -> None:
        """The daemon's memory, when a sample is due."""
        b = time.monotonic()
        if b < self.next_rss:
            return
        self.rss.append((b - self.t0, rss_mib(self.pid)))
        proc = (latest or {}).get("process") or {}
        if isinstance(proc.get("py_blocks"), int):
            self.blocks.append((b - self.t0, proc["py_blocks"]))
        self.next_rss += RSS_PERIOD

    def pace(self) -> None:
        """Sleep to the next slot; a slot missed is counted, more than one skipped."""
        self.slot += COMMAND_PERIOD
        d = self.slot - time.monotonic()
        if d > 0:
            time.sleep(d)
        else:
            self.late_slots += 1
            if -d > COMMAND_PERIOD:
                self.slot = time.monotonic()


def _send(client: Client, replies: _Replies, script: _Script, verb: str,
          args: dict[str, Any]) -> None:
    """``status`` without waiting; a scripted step waited for, its reply deciding the
    script's next move."""
    if verb == "status":
        replies.status_query(client, client.z.vehicle_id)
        return
    a = time.monotonic()
    reply = client.command(verb, args, timeout=COMMAND_TIMEOUT)
    replies.add(a, reply if reply.get("error", {}).get("code") != "no_reply" else None)
    script.on_reply(verb, reply, time.monotonic())


def _deadline_misses(states: _States, sentinel: _Sentinel, t_warm: float) -> tuple[int, int]:
    """Missed deadlines after ``t_warm``: (in host stalls, outside them)."""
    unexplained = explained = 0
    for ta, tb, n in states.misses:
        if tb < t_warm:
            continue
        if sentinel.explains(ta, tb):
            explained += n
        else:
            unexplained += n
    return explained, unexplained


def _state_windows(pairs: list[tuple[float, float]]) -> list[tuple[int, float, bool]]:
    """Per whole 1 s window from the first (receive time, expected interval) pair: (count,
    expected rate, whether the expected interval changed within it)."""
    windows: list[tuple[int, float, bool]] = []
    if not pairs:
        return windows
    w0 = pairs[0][0]
    n_win = int((pairs[-1][0] - w0) // 1.0)
    buckets: list[list[float]] = [[] for _ in range(max(n_win, 0))]
    for t, iv in pairs:
        k = int((t - w0) // 1.0)
        if k < n_win:
            buckets[k].append(iv)
    for b_ in buckets:
        if b_:
            windows.append((len(b_), 1.0 / statistics.median(b_), max(b_) - min(b_) > 1e-6))
        else:
            windows.append((0, float("nan"), True))
    return windows


def _state_rate(states: _States, recv0: int, rate: float, t_warm: float) -> dict[str, Any]:
    """The state rate after ``t_warm``, per 1 s window against what the mode's loop rate
    allows, and the longest gap."""
    with states.lock:
        pairs = [(t, max(1.0 / rate, p)) for t, p in zip(states.recv[recv0:],
                                                          states.period[recv0:], strict=False)
                 if t >= t_warm]
    windows = _state_windows(pairs)
    plain = [(c, e) for c, e, mixed in windows if not mixed]
    steady = sum(1 for c, e in plain if abs(c - e) <= STATE_STEADY * e)
    gaps = [(b - a) / iv for (a, _), (b, iv) in itertools.pairwise(pairs)]
    return {"windows": len(windows), "windows_with_a_rate_change": len(windows) - len(plain),
            "median_ratio": statistics.median([c / e for c, e in plain])
            if plain else float("nan"),
            "min_ratio": min((c / e for c, e in plain), default=float("nan")),
            "steady_fraction": steady / len(plain) if plain else float("nan"),
            "max_gap_intervals": max(gaps, default=float("nan"))}


def _memory(lp: _CommandLoop, warmup: float) -> dict[str, Any]:
    """The daemon's resident memory and Python allocator blocks: figures and traces."""
    rss, blocks = lp.rss, lp.blocks
    after = [m for t, m in rss if t >= warmup]
    return {
        "rss_mib": {"start": rss[0][1], "at_warmup": after[0] if after else float("nan"),
                    "end": rss[-1][1], "max": max(m for _, m in rss),
                    "growth_after_warmup": _growth(after), "samples": len(rss)},
        "rss_trace": [[round(t, 1), round(m, 2)] for t, m in rss],
        "py_blocks": {"at_warmup": next((n for t, n in blocks if t >= warmup), None),
                      "end": blocks[-1][1] if blocks else None,
                      "growth_after_warmup": _growth([float(n) for t, n in blocks
                                                      if t >= warmup])},
        "py_blocks_trace": [[round(t, 1), n] for t, n in blocks]}


def _deadlines(states: _States, sentinel: _Sentinel, t_warm: float) -> dict[str, Any]:
    """The daemon's loop figures from its last state, and its misses after ``t_warm`` in
    and outside host stalls."""
    explained, unexplained = _deadline_misses(states, sentinel, t_warm)
    loop = (states.latest or {}).get("loop", {})
    return {"missed_total": loop.get("missed"), "daemon_stalls": loop.get("stalls"),
            "ticks": loop.get("ticks"), "missed_after_warmup_in_host_stalls": explained,
            "missed_after_warmup_outside_host_stalls": unexplained,
            "late_median_us": 1e6 * float(loop.get("late_median_s") or 0.0),
            "late_p99_us": 1e6 * float(loop.get("late_p99_s") or 0.0),
            "tick_errors": loop.get("tick_errors")}


def _host_stalls(sentinel: _Sentinel, t_warm: float) -> dict[str, Any]:
    """The sentinel's stalls after ``t_warm``."""
    host_stalls = [x for x in sentinel.stalls if x[0] >= t_warm]
    return {"count": len(host_stalls),
            "max_ms": 1e3 * max((x[1] for x in host_stalls), default=0.0),
            "sentinel_hz": SENTINEL_HZ, "threshold_ms": 1e3 * SENTINEL_LATE}


def _commands(lp: _CommandLoop, replies: _Replies) -> dict[str, Any]:
    """Commands sent, their outcomes and round trips."""
    with replies.lock:
        rtt = list(replies.rtt)
        codes = dict(replies.codes)
    return {"sent": sum(lp.sent.values()), "by_verb": lp.sent, "replies": codes,
            "rtt_median_ms": 1e3 * _pct(rtt, 0.5), "rtt_p99_ms": 1e3 * _pct(rtt, 0.99),
            "late_slots": lp.late_slots}


def _check_alive(daemon: subprocess.Popen[str], fakes: subprocess.Popen[str]) -> None:
    """RuntimeError when the daemon or the fakes have exited."""
    for name, p in (("daemon", daemon), ("fakes", fakes)):
        if p.poll() is not None:
            raise RuntimeError(f"the {name} exited with {p.returncode} during the soak")


def _soak(client: Client, states: _States, sentinel: _Sentinel, pid: int,
          fakes: subprocess.Popen[str], daemon: subprocess.Popen[str], duration: float,
          warmup_min: float, rate: float) -> dict[str, Any]:
    script = _Script()
    replies = _Replies()
    lp = _CommandLoop(pid, duration)
    states.misses.clear()
    with states.lock:
        recv0 = len(states.recv)
    while (now := time.monotonic()) < lp.end:
        _check_alive(daemon, fakes)
        s = states.latest
        lp.see(s)
        verb, args = script.next(s, now)
        lp.count(verb, script, now)
        _send(client, replies, script, verb, args)
        lp.sample(states.latest)
        lp.pace()
    time.sleep(COMMAND_TIMEOUT + 0.2)  # the last replies
    # warm-up: the first full cycle (every code path once), and at least warmup_min
    first_cycle = lp.first_cycle
    warmup = max(warmup_min, first_cycle if first_cycle is not None else duration / 2)
    t_warm = lp.t0 + warmup
    return {"warmup_s": warmup, "first_cycle_s": first_cycle, **_memory(lp, warmup),
            "deadlines": _deadlines(states, sentinel, t_warm),
            "host_stalls": _host_stalls(sentinel, t_warm),
            "state_rate": _state_rate(states, recv0, rate, t_warm),
            "commands": _commands(lp, replies),
            "script": {**script.counts, "modes_entered": lp.modes_seen,
                       "failsafes_seen": dict(states.failsafes)}}

def _growth(xs: list[float]) -> float:
    """Median of the last five samples minus median of the first five (nan under ten)."""
    return (statistics.median(xs[-5:]) - statistics.median(xs[:5]) if len(xs) >= 10
            else float("nan"))


def render(res: dict[str, Any]) -> str:
    """The figures as a table."""
    m, d, st, c, h = (res["rss_mib"], res["deadlines"], res["state_rate"], res["commands"],
                      res["host_stalls"])
    sc = res["script"]
    rows = [["what", "value", "target"],
            ["duration (warm-up)", f"{res['duration_s']:.0f} s ({res['warmup_s']:.0f} s)", ""],
            ["daemon RSS start / at warm-up / end",
             f"{m['start']:.1f} / {m['at_warmup']:.1f} / {m['end']:.1f} MiB", ""],
            ["RSS growth after warm-up", f"{m['growth_after_warmup']:+.2f} MiB",
             f"<= {res['rss_target_mib']:.0f} MiB"],
            ["Python allocator blocks growth after warm-up (of those at warm-up)",
             f"{res['py_blocks']['growth_after_warmup']:+.0f} "
             f"(of {res['py_blocks']['at_warmup']})",
             "flat: growth is native"],
            ["missed deadlines after warm-up, outside host stalls",
             str(d["missed_after_warmup_outside_host_stalls"]), "0"],
            ["missed deadlines after warm-up, in host stalls",
             str(d["missed_after_warmup_in_host_stalls"]), ""],
            ["daemon: missed / stalls / ticks (whole run)",
             f"{d['missed_total']} / {d['daemon_stalls']} / {d['ticks']}", ""],
            ["daemon lateness median / p99", f"{d['late_median_us']:.0f} / "
             f"{d['late_p99_us']:.0f} us", ""],
            ["host stalls (sentinel, after warm-up)",
             f"{h['count']} (max {h['max_ms']:.1f} ms)", ""],
            ["state messages per 1 s / what the loop rate allows, median (min)",
             f"{st['median_ratio']:.2f} ({st['min_ratio']:.2f})", "1.00"],
            ["state windows within 10 % (windows with a rate change apart)",
             f"{100 * st['steady_fraction']:.1f} % of {st['windows'] - st['windows_with_a_rate_change']}"
             f" ({st['windows_with_a_rate_change']})", "100 %"],
            ["longest state gap / expected interval", f"{st['max_gap_intervals']:.1f}x", ""],
            ["commands sent (replies)", f"{c['sent']} ({c['replies']})", ""],
            ["command round trip median / p99", f"{c['rtt_median_ms']:.1f} / "
             f"{c['rtt_p99_ms']:.1f} ms", ""],
            ["cycles / transitions / rolls / step timeouts",
             f"{sc['cycles']} / {sc['transitions']} / {sc['rolls']} / {sc['step_timeouts']}",
             ""],
            ["failsafes seen", ", ".join(f"{k} x{v}" for k, v in sc["failsafes_seen"].items())
             or "none", ""],
            ["daemon scheduling", str(res.get("daemon_scheduling", "default")), ""],
            ["daemon / fakes exit", f"{res.get('daemon_exit')} / {res.get('fakes_exit')}", "0"]]
    return (f"Soak: {res['duration_s'] / 60:.0f} min of rolling and mode changes, a command "
            f"every {1e3 * res['command_period_s']:.0f} ms over Zenoh\n" + table(rows))


def _sentinel_main(hz: float, seconds: float) -> None:
    """Helper process: a bare time.sleep loop; prints each wake-up later than SENTINEL_LATE
    as ``{"t": monotonic, "late": s}``, then ``{"ticks": n}``."""
    import signal

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    period = 1.0 / hz
    t = time.monotonic()
    end = t + seconds
    n = 0
    print(json.dumps({"ticks": 0}), flush=True)
    while not stop.is_set() and t < end:
        t += period
        dl = t - time.monotonic()
        if dl > 0:
            time.sleep(dl)
        now = time.monotonic()
        n += 1
        if now - t >= SENTINEL_LATE:
            print(json.dumps({"t": t, "late": now - t}), flush=True)
            t = now  # skip, never burst
    print(json.dumps({"ticks": n}), flush=True)


def main(argv: list[str] | None = None) -> None:
    """``python -m rqd.bench.soak [--quick | --seconds S] [--keep DIR] [--trace] [--realtime]
    [--json]`` or the
    ``sentinel HZ SECONDS`` helper."""
    a = sys.argv[1:] if argv is None else argv
    if a and a[0] == "sentinel":
        _sentinel_main(float(a[1]), float(a[2]))
        return
    seconds = float(a[a.index("--seconds") + 1]) if "--seconds" in a else None
    keep = Path(a[a.index("--keep") + 1]) if "--keep" in a else None
    with exit_on_terminated("rqd.bench.soak"):
        res = run(quick="--quick" in a, seconds=seconds, keep=keep, trace="--trace" in a,
                  realtime="--realtime" in a)
    print(render(res))
    if "--json" in a:
        print(json.dumps(res, default=str))


if __name__ == "__main__":
    main()
