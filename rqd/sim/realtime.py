"""``rqd sim --realtime``: the daemon against the fakes over the real protocols on loopback.

Three processes, as on the vehicle plus a ground station: ``rqd fakes`` (plant, fake flight
controller on UDP, fake servo behind socketcand), ``rqd run`` (the daemon: MAVSDK to the fake
FC, python-can to the fake servo, Zenoh for commands), and this one, which plays the
scenario's script over Zenoh exactly as ``rqd cmd`` would and measures. Free ports are picked
for every link; both children are stopped (SIGTERM, then SIGKILL) whatever happens, SIGTERM
or SIGHUP to this process included, and they die with it when it is killed
(:func:`rqd.runtime.procs.spawn`).
"""

from __future__ import annotations

import json
import re
import socket
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rqd.config import Config
from rqd.net.client import Client, StateWaiter
from rqd.runtime.procs import first_line, free_port, port_free, spawn, stop
from rqd.sim.fast import SimResult, links_ready
from rqd.sim.metrics import Metrics
from rqd.sim.pilot import MavlinkPilot, angle_max_of
from rqd.sim.rig import truth_key
from rqd.sim.scenario import Scenario, ScriptRunner, Step

READY_TIMEOUT = 45.0  # s for fakes + daemon to come up and the links to be ok
READY_TIMEOUT_SITL = 120.0
"""[s] the same with ArduCopter SITL as the FC: its EKF3 has a position only after about 38 s
of simulated time from a cold start (shared/sitl/README.md), and SITL runs slower than real
time on a loaded host."""
COMMAND_TIMEOUT = 5.0  # s per command round trip


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def write_run_config(cfg: Config, out: Path, fc_port: int, servo_port: int,
                     zenoh_port: int, router: str | None = None,
                     foxglove_port: int | None = None) -> Path:
    """A config for this run: the given config with fresh loopback ports and logs in ``out``;
    the daemon a Zenoh peer listening on ``zenoh_port``, or a client of ``router``; its live
    Foxglove view on ``foxglove_port`` (None: a free one)."""
    data = cfg.model_dump(mode="json", exclude_none=True)
    data["foxglove"]["listen"] = (f"{cfg.foxglove.host}:"
                                  f"{free_port() if foxglove_port is None else foxglove_port}")
    # SITL serves MAVLink on TCP (fakes.fc_port is its SERIAL0), the fake FC on UDP
    scheme = "tcpout" if cfg.fakes.fc == "sitl" else "udpout"
    data["links"]["fc"]["url"] = f"{scheme}://127.0.0.1:{fc_port}"
    data["links"]["servo"].update(interface="socketcand", host="127.0.0.1", port=servo_port)
    data["fakes"].update(fc_port=fc_port, servo_port=servo_port)
    if router is None:
        data["zenoh"].update(listen=[f"tcp/127.0.0.1:{zenoh_port}"], connect=[], mode="peer")
    else:
        data["zenoh"].update(listen=[], connect=[router], mode="client")
    data["logging"]["directory"] = str(out)
    lines: list[str] = []

    def emit(prefix: str, d: dict[str, Any]) -> None:
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
        tables = {k: v for k, v in d.items() if isinstance(v, dict)}
        if scalars:
            lines.append(f"[{prefix}]")
            lines.extend(f"{k} = {_toml_value(v)}" for k, v in scalars.items())
            lines.append("")
        for k, v in tables.items():
            emit(f"{prefix}.{k}" if prefix else k, v)

    for section, body in data.items():
        emit(section, body)
    p = out / "run-config.toml"
    p.write_text("# written by rqd sim --realtime for one run\n" + "\n".join(lines))
    return p


class TruthSamples:
    """The fakes' ground truth as it arrives on ``rqd/<vid>/sim/truth`` (a Zenoh callback):
    the latest sample and the plant events since the last :meth:`take`."""

    def __init__(self) -> None:
        self.latest: dict[str, Any] | None = None
        self.events: list[dict[str, Any]] = []
        self.lock = threading.Lock()

    def __call__(self, sample: Any) -> None:
        msg = json.loads(sample.payload.to_bytes())
        with self.lock:
            self.events += msg.get("events", [])
            self.latest = msg

    def take(self) -> dict[str, Any] | None:
        with self.lock:
            if self.latest is None:
                return None
            out = dict(self.latest, events=self.events)
            self.events = []
            return out


def _zenoh_port(cfg: Config) -> int:
    for e in cfg.zenoh.listen:
        if e.startswith("tcp/") and e.rsplit(":", 1)[-1].isdigit():
            return int(e.rsplit(":", 1)[-1])
    return 0


def choose_ports(cfg: Config, free: bool) -> tuple[int, int, int]:
    """(fc UDP, servo TCP, Zenoh TCP): the config's own, so that ``rqd cmd`` and ``rqd watch``
    find the run with their defaults, unless ``free`` or one is taken (then fresh ones)."""
    want = (cfg.fakes.fc_port, cfg.fakes.servo_port, _zenoh_port(cfg))
    fc_kind = socket.SOCK_STREAM if cfg.fakes.fc == "sitl" else socket.SOCK_DGRAM
    kinds = (fc_kind, socket.SOCK_STREAM, socket.SOCK_STREAM)
    out = []
    for port, kind in zip(want, kinds, strict=True):
        out.append(port if not free and port and port_free(port, kind) else free_port(kind))
    return out[0], out[1], out[2]


def pilot_link(cfg: Config, fc_port: int) -> tuple[str, int]:
    """(pymavlink connection string, system id) of the scripted RC pilot: the fake FC's UDP
    port and its ``MAV_GCS_SYSID`` (default 255), or SITL's second MAVLink port (SERIAL1, TCP
    ``fc_port + 2``) and the ``MAV_GCS_SYSID`` of the parameter files SITL boots with."""
    if cfg.fakes.fc == "sitl":
        from rqd.drivers.fake.sitl import SPARE_OFFSET, load_parms, vehicle_parm_files

        parms = load_parms(vehicle_parm_files(cfg.fakes.sitl.parameters))
        return (f"tcp:127.0.0.1:{fc_port + SPARE_OFFSET}",
                int(parms.get("MAV_GCS_SYSID", 255)))
    return (f"udpout:127.0.0.1:{fc_port}",
            int(cfg.fakes.fc_params.get("MAV_GCS_SYSID", 255)))


def _newer_than(states: StateWaiter, seen: int) -> Callable[[dict[str, Any]], bool]:
    """A wait predicate: a state message arrived after the ``seen``-th."""
    return lambda _s: states.count > seen


@dataclass
class Drive:
    """One vehicle's script played over Zenoh (the loop of a real-time run)."""

    cfg: Config
    sc: Scenario
    client: Client
    vid: str
    states: StateWaiter
    truth: TruthSamples
    fc_port: int
    procs: list[tuple[str, subprocess.Popen[str], Path]]
    """(name, process, log) that must keep running."""
    logs: str
    progress: Callable[[float, dict[str, Any]], None] | None = None
    ready: Callable[[], None] | None = None
    """Called once the vehicle is ready, before the first step (a fleet's start line)."""
    runner: ScriptRunner = field(init=False)
    metrics: Metrics = field(init=False)
    t_sim: float = 0.0
    loop_stats: dict[str, Any] = field(default_factory=dict)
    pilot: MavlinkPilot | None = field(default=None, init=False)
    """The RC pilot of the step under way, if it is one."""

    def __post_init__(self) -> None:
        self.runner = ScriptRunner(self.sc)
        self.metrics = Metrics(self.cfg, self.sc)

    def run(self) -> None:
        """Play the script to its end; RuntimeError names what broke."""
        states = self.states
        t_start = float(self._wait_ready()["t"])
        self.metrics.ready_at = t_start
        seen = states.count
        try:
            while not self.runner.finished:
                self._check_procs()
                s = states.wait(_newer_than(states, seen), 1.0)
                if s is None:
                    continue
                seen = states.count
                if not self._on_state(s, t_start):
                    break
            if states.latest is not None:
                self.loop_stats = states.latest.get("loop", {})
        finally:
            if self.pilot is not None:
                self.pilot.stop()
                self.pilot = None

    def _wait_ready(self) -> dict[str, Any]:
        """The first state with the links up (the latest one after the start line, if any)."""
        ready_timeout = READY_TIMEOUT_SITL if self.cfg.fakes.fc == "sitl" else READY_TIMEOUT
        first = self.states.wait(lambda s: links_ready(s), ready_timeout)
        if first is None:
            raise RuntimeError(f"{self.vid}: the daemon's links did not come up within "
                               f"{ready_timeout:g} s; see {self.logs}")
        if self.ready is not None:
            self.ready()
            first = self.states.latest or first
        return first

    def _check_procs(self) -> None:
        """RuntimeError when a process of the run has exited."""
        for name, proc, log in self.procs:
            if proc.poll() is not None:
                raise RuntimeError(f"{self.vid}: the {name} exited with "
                                   f"{proc.returncode}; see {log}")

    def _on_state(self, s: dict[str, Any], t_start: float) -> bool:
        """One new state message: measure it, finish a pilot step, send what is due; False
        when the scenario's time limit is reached."""
        runner, sc = self.runner, self.sc
        self.t_sim = t_sim = float(s["t"])
        if t_sim - t_start > sc.time_limit:
            runner.failed = (f"time limit {sc.time_limit:g} s reached at step "
                             f"{runner.index}")
            return False
        tr = self.truth.take()
        if tr is not None:
            self.metrics.on_sample(t_sim, s, tr)
        if self.progress is not None:
            self.progress(t_sim, s)
        self._pilot_done(t_sim)
        step = runner.poll(t_sim, s)
        if step is not None:
            self._send(step, t_sim)
        return True

    def _pilot_done(self, t_sim: float) -> None:
        """A finished RC pilot step: its outcome as the step's reply."""
        pilot = self.pilot
        if pilot is None or not pilot.finished:
            return
        p = pilot.pilot
        pilot.stop()
        self.runner.on_reply(t_sim, {"ok": True} if p.phase == "done" else
                             {"ok": False, "error": {"code": "pilot",
                                                     "message": p.failure or pilot.error}})
        self.pilot = None

    def _send(self, step: Step, t_sim: float) -> None:
        """Start a step: the RC pilot, or a command over Zenoh whose reply the runner takes."""
        if step.pilot is not None:
            # the RC pilot: a ground station on the fake FC's UDP port (SITL: its SERIAL1),
            # with the FC's MAV_GCS_SYSID (ArduCopter takes MANUAL_CONTROL from its GCS)
            url, sysid = pilot_link(self.cfg, self.fc_port)
            self.pilot = MavlinkPilot(step.pilot, self.fc_port, angle_max_of(self.cfg),
                                      sysid=sysid, url=url)
            self.metrics.pilot = self.pilot.pilot
            self.pilot.start()
            return
        reply = self.client.command(step.verb, step.args, vehicle=self.vid,
                                    timeout=COMMAND_TIMEOUT)
        latest = self.states.latest
        self.runner.on_reply(float(latest["t"]) if latest else t_sim, reply)


def run_realtime(cfg: Config, sc: Scenario, out: Path,
                 progress: Callable[[float, dict[str, Any]], None] | None = None,
                 free_ports: bool = False,
                 announce: Callable[[str], None] | None = None) -> SimResult:
    """Run ``sc`` in real time against the fakes; the flight log lands in ``out/log.mcap``."""
    wall0 = time.monotonic()
    out.mkdir(parents=True, exist_ok=True)
    fc_port, servo_port, z_port = choose_ports(cfg, free_ports)
    truth_port = free_port()
    fx = cfg.foxglove
    fx_port = fx.port if not free_ports and fx.port and port_free(fx.port) else free_port()
    if announce is not None:  # one line: scripts read the Zenoh endpoint from it
        live = (f", foxglove ws://{fx.host}:{fx_port} (layout configs/foxglove/rqd.json)"
                if fx.enabled else "")
        scheme = "tcpout" if cfg.fakes.fc == "sitl" else "udpout"
        announce(f"rqd sim: zenoh tcp/127.0.0.1:{z_port} (rqd cmd status --connect "
                 f"tcp/127.0.0.1:{z_port}), fc {scheme}://127.0.0.1:{fc_port}, servo "
                 f"socketcand 127.0.0.1:{servo_port}{live}")
    run_cfg = write_run_config(cfg, out, fc_port, servo_port, z_port, foxglove_port=fx_port)
    fakes = daemon = None
    client: Client | None = None
    drive: Drive | None = None
    events: list[dict[str, Any]] = []
    failure = ""
    try:
        fakes = spawn(["fakes", "--config", str(run_cfg), "--scenario", sc.name,
                        "--truth", f"tcp/127.0.0.1:{truth_port}"],
                       out / "fakes.log")
        line = first_line(fakes, 20.0)
        if not line.startswith("{"):
            raise RuntimeError(f"rqd fakes did not start: {line!r}; see {out / 'fakes.log'}")
        daemon = spawn(["run", "--config", str(run_cfg), "--log", str(out / "log.mcap")],
                        out / "daemon.log")
        z = cfg.zenoh.model_copy(update={"listen": (f"tcp/127.0.0.1:{z_port}",),
                                         "connect": ()})
        client = Client(z, connect=(f"tcp/127.0.0.1:{z_port}", f"tcp/127.0.0.1:{truth_port}"))
        states = StateWaiter()
        client.on_state(states)
        client.on_event(events.append)
        truth = TruthSamples()
        sub = client.session.declare_subscriber(truth_key(z.vehicle_id), truth)
        drive = Drive(cfg, sc, client, z.vehicle_id, states, truth, fc_port,
                      [("daemon", daemon, out / "daemon.log"),
                       ("fakes", fakes, out / "fakes.log")],
                      f"{out / 'daemon.log'} and {out / 'fakes.log'}", progress)
        drive.run()
        sub.undeclare()
    except RuntimeError as e:
        failure = str(e)
    finally:
        if client is not None:
            client.close()
        rc_daemon = stop(daemon)
        rc_fakes = stop(fakes)
    return finish(drive, cfg, sc, failure, rc_daemon, rc_fakes, events, out,
                  time.monotonic() - wall0)


def with_trail(failure: str, runner: ScriptRunner, events: list[dict[str, Any]],
               most: int = 4) -> str:
    """``failure`` followed by the vehicle's mode changes and failsafes since the failed step
    was sent (its last ``most``): a timed-out wait then says what the vehicle did instead."""
    if not failure or not runner.records or runner.records[-1].sent_at is None:
        return failure
    t0 = runner.records[-1].sent_at
    said = [f"{e['kind']}: {e.get('message', '')}" for e in events
            if e.get("kind") in ("mode", "failsafe") and float(e.get("t", t0)) >= t0]
    return f"{failure}; since it was sent: {' | '.join(said[-most:])}" if said else failure


def plant_stalls(log: Path) -> tuple[int, float]:
    """(how many times, the longest [s]) the host starved the fakes' plant so that it fell
    behind real time and skipped ahead, from the summary ``rqd fakes`` writes to its log as it
    stops; (0, 0.0) when it wrote none. While the plant stands still the daemon's reference runs
    on, so tracking figures of such a run measure the host as much as the vehicle."""
    try:
        text = log.read_text(errors="replace")
    except OSError:
        return 0, 0.0
    m = _STALL_SUMMARY.search(text)
    return (int(m.group(1)), float(m.group(2))) if m else (0, 0.0)


_STALL_SUMMARY = re.compile(r"rqd fakes: (\d+) stalls, the longest ([0-9.]+) s")
_SITL_SPEED = re.compile(r"rqd fakes: SITL ran at ([0-9.]+) of real time")


def sitl_speed(log: Path) -> float | None:
    """How fast SITL's (lock-stepped) time ran against the wall clock in a ``--fc sitl`` run,
    from the line ``rqd fakes`` writes to its log as it stops; None when it wrote none. Below
    1 the daemon, which runs on the wall clock, saw the vehicle in slow motion."""
    try:
        m = _SITL_SPEED.search(log.read_text(errors="replace"))
    except OSError:
        return None
    return float(m.group(1)) if m else None


def finish(drive: Drive | None, cfg: Config, sc: Scenario, failure: str,
           rc_daemon: int | None, rc_fakes: int | None, events: list[dict[str, Any]],
           out: Path, wall: float) -> SimResult:
    """The result of one vehicle's real-time run."""
    runner = drive.runner if drive is not None else ScriptRunner(sc)
    metrics = drive.metrics if drive is not None else Metrics(cfg, sc)
    if not failure and rc_daemon not in (0, None):
        failure = f"the daemon did not stop cleanly (exit {rc_daemon}); see {out / 'daemon.log'}"
    failure = failure or with_trail(runner.failed, runner, events)
    figures = metrics.figures(runner, events)
    figures["daemon_exit"] = rc_daemon
    figures["fakes_exit"] = rc_fakes
    figures["daemon_loop"] = drive.loop_stats if drive is not None else {}
    figures["plant_stalls"], figures["plant_longest_stall_s"] = plant_stalls(out / "fakes.log")
    if cfg.fakes.fc == "sitl":
        figures["sitl_speed"] = sitl_speed(out / "fakes.log")
    crit = metrics.judge(figures)
    passed = not failure and all(c["pass"] for c in crit)
    return SimResult(sc.name, passed, drive.t_sim if drive is not None else 0.0, wall,
                     figures, crit, runner.summary(), failure, events, metrics.trace,
                     metrics.modes, dict(sc.paper), list(sc.world.boxes))
