"""``rqd sim --vehicles N``: N vehicles in one world, each its own daemon (or tick) and fakes.

Vehicle i is ``rq<i+1>``. It flies its scenario in its own frame (its start is that frame's
origin, as a real flight controller's position origin is where it boots); the scenario's
``[fleet]`` table (:class:`rqd.sim.scenario.Fleet`) places the frames in one shared world. Each
vehicle's plant sees the whole world: every vehicle's boxes, and every other vehicle as a
moving obstacle, the box around its wheel (:func:`rqd.drivers.fake.world.wheel_box`) put where
that vehicle is now, :data:`OBSTACLE_RATE` times a second. Touching one is a contact event of
the plant (``collision`` with ``vehicle rqK``); the closest distance and gap between vehicles
are measured from the ground truth.

``--fast``: the N cores and plants stepped together in one process and one virtual time.
Real time: one ``rqd router`` on loopback, N fake-hardware processes (``python -m
rqd.sim.fleet fakes SPEC``: :class:`rqd.sim.rig.FakeHardware` plus the truth exchange over the
router) and N daemons, all Zenoh clients of the router; ``rqd fleet --connect`` the router
sees them. Every process is stopped whatever happens.
"""

from __future__ import annotations

import contextlib
import json
import math
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from rqd.config import Config
from rqd.drivers.fake.plant import Plant
from rqd.drivers.fake.world import Box, Collider, World, body_axis, wheel_box, wheel_gap
from rqd.net.client import Client, StateWaiter
from rqd.runtime.channels import Other
from rqd.runtime.procs import first_line, free_port, spawn, stop_all
from rqd.sim.fast import FastVehicle, SimResult
from rqd.sim.realtime import Drive, TruthSamples, finish, write_run_config
from rqd.sim.rig import TRUTH_RATE, place, truth_key, truth_sample
from rqd.sim.scenario import Criterion, Scenario, load_scenario

OBSTACLE_RATE = TRUTH_RATE  # Hz: how often a vehicle's plant learns where the others are
ROUTER_TIMEOUT = 20.0  # s for the router and each fakes process to print its first line

Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]
Progress = Callable[[str, float, dict[str, Any]], None]


def vehicle_id(i: int) -> str:
    """The id of vehicle ``i`` (from 0): rq1, rq2, ..."""
    return f"rq{i + 1}"


def mover_name(vid: str) -> str:
    """The name of the obstacle that is vehicle ``vid`` (contact events carry it)."""
    return f"vehicle {vid}"


@dataclass
class Member:
    """One vehicle of the fleet as planned."""

    vid: str
    cfg: Config
    sc: Scenario
    offset: Vec2
    """Its frame's origin in the shared world [m]."""
    world: World = field(default_factory=World)
    """Its plant's world (its frame): all vehicles' boxes, then one box per other vehicle."""
    movers: dict[str, int] = field(default_factory=dict)
    """Other vehicle id -> index of its box in :attr:`world`."""


def _shift(b: Box, dx: float, dy: float, name: str) -> Box:
    return b.model_copy(update={"center": (b.center[0] + dx, b.center[1] + dy, b.center[2]),
                                "name": name})


def start_pose(cfg: Config, sc: Scenario) -> tuple[Vec3, Vec3]:
    """(centre, wheel axis) of a vehicle at its scenario's start, in its frame."""
    plant = Plant.from_config(cfg)
    place(plant, sc.start)
    p = plant.position()
    q = plant.attitude()
    return (float(p[0]), float(p[1]), float(p[2])), body_axis(
        (float(q[0]), float(q[1]), float(q[2]), float(q[3])))


def plan(n: int, sc: Scenario, config_of: Callable[[Scenario, int], Config]) -> list[Member]:
    """The fleet of ``n`` vehicles for ``sc``: each one's scenario (``[fleet]``'s override or
    ``sc``), start heading, offset, config (``config_of(scenario, i)``, its vehicle id set)
    and world. ValueError when ``n`` is out of range or the plants' rates differ."""
    if not 1 <= n <= 256:
        raise ValueError(f"--vehicles must be 1..256, not {n}")
    members: list[Member] = []
    for i in range(n):
        vid = vehicle_id(i)
        over = sc.fleet.vehicles[i].scenario if i < len(sc.fleet.vehicles) else None
        sc_i = load_scenario(over) if over else sc
        offset, yaw = sc.fleet.placement(i, sc_i.start.yaw)
        sc_i = sc_i.model_copy(update={"start": sc_i.start.model_copy(update={"yaw": yaw})})
        cfg = config_of(sc_i, i)
        cfg = cfg.model_copy(update={"zenoh": cfg.zenoh.model_copy(update={"vehicle_id": vid})})
        members.append(Member(vid, cfg, sc_i, offset))
    rates = {m.cfg.fakes.plant_rate for m in members}
    if len(rates) > 1:
        raise ValueError(f"the vehicles' plant rates differ ({sorted(rates)}): one world "
                         "steps at one rate")
    poses = {m.vid: start_pose(m.cfg, m.sc) for m in members}
    g = members[0].cfg.vehicle.geometry
    for m in members:
        boxes = list(m.sc.world.boxes)
        for o in members:
            if o is not m:
                dx, dy = o.offset[0] - m.offset[0], o.offset[1] - m.offset[1]
                boxes += [_shift(b, dx, dy, f"{b.name} ({o.vid})") for b in o.sc.world.boxes]
        for o in members:
            if o is not m:
                (x, y, z), axis = poses[o.vid]
                dx, dy = o.offset[0] - m.offset[0], o.offset[1] - m.offset[1]
                m.movers[o.vid] = len(boxes)
                boxes.append(wheel_box((x + dx, y + dy, z), axis, g.wheel_radius,
                                       g.width_rolling / 2, mover_name(o.vid)))
        m.world = World(name=f"fleet of {n} ({m.vid})", boxes=tuple(boxes))
    return members


def collider_of(plant: Plant) -> Collider:
    """The plant's collider (its moving obstacles are moved through it)."""
    return plant.collider


class Proximity:
    """The closest distance and gap between each pair of vehicles, from their world poses
    (thread-safe: the real-time run feeds it from Zenoh threads)."""

    def __init__(self, vids: list[str], radius: float, half_width: float) -> None:
        self.vids = vids
        self.radius, self.half_width = radius, half_width
        self.latest: dict[str, tuple[Vec3, Vec3]] = {}
        self.pairs: dict[tuple[str, str], dict[str, float]] = {}
        self.contacts: dict[str, int] = dict.fromkeys(vids, 0)
        self._lock = threading.Lock()

    def update(self, vid: str, position: Vec3, axis: Vec3, t: float) -> None:
        """Vehicle ``vid`` is at ``position`` (world) with wheel axis ``axis`` at time ``t``."""
        with self._lock:
            self.latest[vid] = (position, axis)
            for other, (p, a) in self.latest.items():
                if other == vid:
                    continue
                dist, gap = wheel_gap(position, axis, p, a, self.radius, self.half_width)
                k = (min(vid, other), max(vid, other))
                rec = self.pairs.get(k)
                if rec is None or dist < rec["min_distance_m"]:
                    rec = {"min_distance_m": dist, "t_min_distance": t,
                           "min_gap_m": min(gap, rec["min_gap_m"]) if rec else gap}
                    self.pairs[k] = rec
                else:
                    rec["min_gap_m"] = min(rec["min_gap_m"], gap)

    def contact(self, vid: str, detail: str) -> None:
        """A collision event of ``vid``'s plant with the box named ``detail``."""
        if detail.startswith("vehicle "):
            with self._lock:
                self.contacts[vid] = self.contacts.get(vid, 0) + 1

    def figures(self, vid: str) -> dict[str, Any]:
        """``vid``'s fleet figures: vehicle_contacts, min_vehicle_distance_m,
        min_vehicle_gap_m, nearest_vehicle."""
        with self._lock:
            mine = [(k[1] if k[0] == vid else k[0], r) for k, r in self.pairs.items()
                    if vid in k]
            out: dict[str, Any] = {"vehicle_contacts": self.contacts.get(vid, 0),
                                   "min_vehicle_distance_m": None, "min_vehicle_gap_m": None,
                                   "nearest_vehicle": None}
            if mine:
                near, rec = min(mine, key=lambda x: x[1]["min_distance_m"])
                out.update(min_vehicle_distance_m=rec["min_distance_m"], nearest_vehicle=near,
                           min_vehicle_gap_m=min(r["min_gap_m"] for _, r in mine))
            return out

    def table(self) -> list[dict[str, Any]]:
        """Every pair's figures."""
        with self._lock:
            return [{"pair": list(k), **r} for k, r in sorted(self.pairs.items())]


def judge(criteria: tuple[Criterion, ...], figures: dict[str, Any]) -> list[dict[str, Any]]:
    """The fleet criteria judged on ``figures`` (the shape of :meth:`Metrics.judge`)."""
    out = []
    for c in criteria:
        x = figures.get(c.metric)
        xv = float(x) if isinstance(x, int | float) else None
        ok = c.holds(xv)
        out.append({"metric": c.metric, "label": c.label or c.metric, "op": c.op,
                    "value": c.value, "paper": c.paper, "measured": x, "pass": ok or not c.gate,
                    "met": ok, "gate": c.gate, "aim": c.aim, "aim_met": c.aim_met(xv),
                    "note": c.note})
    return out


@dataclass
class FleetResult:
    """What a fleet run produced: one result per vehicle (fleet figures and criteria
    included) and the pairs' closest approaches."""

    mode: str
    members: list[Member]
    results: list[SimResult]
    pairs: list[dict[str, Any]]
    wall_time: float
    failure: str = ""

    @property
    def passed(self) -> bool:
        """Every vehicle passed."""
        return not self.failure and all(r.passed for r in self.results)


def _complete(lead: Scenario, members: list[Member], results: list[SimResult],
              prox: Proximity) -> None:
    n = len(members)
    for m, r in zip(members, results, strict=True):
        figs = prox.figures(m.vid)
        r.figures.update(figs, fleet_vehicle=m.vid, fleet_offset=list(m.offset),
                         fleet_start_yaw=m.sc.start.yaw, fleet_size=n)
        if n > 1:
            crit = judge(lead.fleet.criteria, r.figures)
            r.criteria.extend(crit)
            r.passed = r.passed and all(c["pass"] for c in crit)


def _quat4(q: Any) -> tuple[float, float, float, float]:
    return float(q[0]), float(q[1]), float(q[2]), float(q[3])


def _world_pose(plant: Plant, offset: Vec2) -> tuple[Vec3, Vec3]:
    p = plant.position()
    q = plant.attitude()
    return ((float(p[0]) + offset[0], float(p[1]) + offset[1], float(p[2])),
            body_axis((float(q[0]), float(q[1]), float(q[2]), float(q[3]))))


def _fast_vehicle(m: Member, out: Path | None, progress: Progress | None) -> FastVehicle:
    """Member ``m``'s fast vehicle on a plant in its world (its files in ``out/<vid>``)."""
    plant = Plant.from_config(m.cfg, world=m.world)
    place(plant, m.sc.start)
    vout = None
    if out is not None:
        vout = out / m.vid
        vout.mkdir(parents=True, exist_ok=True)
    cb = None if progress is None else (
        lambda t, s, vid=m.vid: progress(vid, t, s))
    return FastVehicle(m.cfg, m.sc, vout, cb, plant=plant)


def _share_poses(vehicles: list[FastVehicle], members: list[Member], prox: Proximity,
                 colliders: list[Collider], radius: float, hw: float) -> None:
    """Every vehicle's world pose to the proximity figures, and to every other vehicle (its
    ``others``, in that one's frame, and its wheel's box in that one's plant)."""
    poses = [_world_pose(v.plant, m.offset) for v, m in zip(vehicles, members, strict=True)]
    for i, m in enumerate(members):
        prox.update(m.vid, *poses[i], vehicles[i].t)
        vehicles[i].others = tuple(
            Other(o.vid, (poses[j][0][0] - m.offset[0], poses[j][0][1] - m.offset[1],
                          poses[j][0][2]), _quat4(vehicles[j].plant.attitude()))
            for j, o in enumerate(members) if j != i)
        for j, o in enumerate(members):
            if j != i:
                (x, y, z), axis = poses[j]
                colliders[i].move(m.movers[o.vid], wheel_box(
                    (x - m.offset[0], y - m.offset[1], z), axis, radius, hw,
                    mover_name(o.vid)))


def _count_contacts(vehicles: list[FastVehicle], members: list[Member], prox: Proximity,
                    seen: list[int]) -> None:
    """The collisions each plant reported since ``seen`` (advanced) to the proximity."""
    for i, v in enumerate(vehicles):
        for ev in v.contacts[seen[i]:]:
            if ev["kind"] == "collision":
                prox.contact(members[i].vid, str(ev["detail"]))
        seen[i] = len(v.contacts)


def run_fleet_fast(lead: Scenario, members: list[Member], out: Path | None = None,
                   progress: Progress | None = None) -> FleetResult:
    """All vehicles in one virtual time: each plant step of one is a plant step of all."""
    wall0 = time.perf_counter()
    g = members[0].cfg.vehicle.geometry
    radius, hw = g.wheel_radius, g.width_rolling / 2
    prox = Proximity([m.vid for m in members], radius, hw)
    vehicles: list[FastVehicle] = []
    try:
        for m in members:
            vehicles.append(_fast_vehicle(m, out, progress))
        every = max(1, round(members[0].cfg.fakes.plant_rate / OBSTACLE_RATE))
        colliders = [collider_of(v.plant) for v in vehicles]
        seen = [0] * len(vehicles)
        k = 0
        while True:
            if k % every == 0:
                _share_poses(vehicles, members, prox, colliders, radius, hw)
            going = [v.advance() for v in vehicles]
            _count_contacts(vehicles, members, prox, seen)
            if not any(going):
                break
            k += 1
    finally:
        for v in vehicles:
            v.close()
    results = [v.result() for v in vehicles]
    _complete(lead, members, results, prox)
    return FleetResult("fast", members, results, prox.table(), time.perf_counter() - wall0)


# -- real time -----------------------------------------------------------------------------

def _spec(m: Member, members: list[Member], config: Path, router: str) -> dict[str, Any]:
    return {"vehicle": m.vid, "config": str(config), "router": router,
            "world": m.world.model_dump(mode="json"), "start": m.sc.start.model_dump(mode="json"),
            "offset": list(m.offset), "offsets": {o.vid: list(o.offset) for o in members},
            "movers": m.movers}


class _FleetTruth(TruthSamples):
    """A vehicle's ground truth as the runner receives it: for its metrics (the latest sample,
    events gathered) and for the fleet's proximity (world pose, contacts)."""

    def __init__(self, vid: str, offset: Vec2, prox: Proximity) -> None:
        super().__init__()
        self.vid, self.offset, self.prox = vid, offset, prox

    def __call__(self, sample: Any) -> None:
        msg = json.loads(sample.payload.to_bytes())
        with self.lock:
            self.events += msg.get("events", [])
            self.latest = msg
        p, q = msg.get("position"), msg.get("attitude")
        if p and q:
            self.prox.update(self.vid, (p[0] + self.offset[0], p[1] + self.offset[1], p[2]),
                             body_axis((q[0], q[1], q[2], q[3])), float(msg.get("t", 0.0)))
        for ev in msg.get("events", []):
            if ev.get("kind") == "collision":
                self.prox.contact(self.vid, str(ev.get("detail", "")))


def fleet_pki(out: Path, members: list[Member], router_ep: str
              ) -> tuple[Path, list[Member], Config]:
    """Mutual TLS for a real-time fleet, as on a LAN: a fresh CA in ``out/pki``, the router's
    config (``out/fleet-router.toml``), the members with their vehicle certificates, and the
    sim's own operator-side config (also ``out/operator.toml``, for ``rqd fleet watch``)."""
    from rqd.net.pki import init_ca, issue

    pki = out / "pki"
    init_ca(pki, name="rqd sim fleet CA", days=7)

    def tls(name: str, role: Any) -> dict[str, Any]:
        # a week's certificates, warned about a day before they expire
        n = issue(pki, name, role, sans=("127.0.0.1", "localhost"), days=7)
        side = "listen" if role == "router" else "connect"
        return {"root_ca_certificate": str(pki / "ca.pem"), f"{side}_certificate":
                str(n.certificate), f"{side}_private_key": str(n.private_key),
                "expiry_warning_days": 1}

    def section(t: dict[str, Any]) -> str:
        return "[zenoh.tls]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in t.items())

    def with_tls(cfg: Config, t: dict[str, Any]) -> Config:
        z = cfg.zenoh.model_validate({**cfg.zenoh.model_dump(), "tls": t})
        return cfg.model_copy(update={"zenoh": z})

    router = out / "fleet-router.toml"
    router.write_text('include = ["router.toml"]\n' + section(tls("router", "router")))
    vehicles = [replace(m, cfg=with_tls(m.cfg, tls(m.vid, "vehicle"))) for m in members]
    op = tls("sim-operator", "operator")
    (out / "operator.toml").write_text(
        f'include = ["sim.toml"]\n[zenoh]\nlisten = []\nconnect = ["{router_ep}"]\n'
        + section(op))
    return router, vehicles, with_tls(members[0].cfg, op)


@dataclass
class _FleetRun:
    """The processes, Zenoh subscriptions and drives of a real-time fleet run, as far as
    they have been started (:meth:`close` stops whatever is)."""

    members: list[Member]
    out: Path
    router_ep: str
    prox: Proximity
    router: subprocess.Popen[str] | None = None
    fakes: dict[str, subprocess.Popen[str]] = field(default_factory=dict)
    daemons: dict[str, subprocess.Popen[str]] = field(default_factory=dict)
    fc_ports: dict[str, int] = field(default_factory=dict)
    client: Client | None = None
    subs: list[Any] = field(default_factory=list)
    drives: dict[str, Drive] = field(default_factory=dict)
    events: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    failures: dict[str, str] = field(default_factory=dict)
    """Vehicle id -> why its drive failed."""
    barrier: threading.Barrier | None = None
    rcs: dict[str, tuple[int | None, int | None]] = field(default_factory=dict)
    """Vehicle id -> (daemon, fakes) exit codes, once closed."""
    router_rc: int | None = None

    def __post_init__(self) -> None:
        self.events = {m.vid: [] for m in self.members}

    def start_router(self, config: Path, announce: Callable[[str], None] | None) -> None:
        """``rqd router`` on :attr:`router_ep`; RuntimeError when it does not start."""
        out = self.out
        self.router = spawn(["router", "--config", str(config), "--listen", self.router_ep],
                            out / "router.log")
        line = first_line(self.router, ROUTER_TIMEOUT)
        if not line.startswith("{"):
            raise RuntimeError(f"rqd router did not start: {line!r}; see {out / 'router.log'}")
        if announce is not None:
            announce(f"rqd sim: {len(self.members)} vehicles "
                     f"({', '.join(m.vid for m in self.members)}) through the router "
                     f"{self.router_ep} over mutual TLS (rqd fleet watch "
                     f"--config {out / 'operator.toml'})")

    def start_fakes(self) -> None:
        """Each vehicle's run config, fakes spec and fakes process; RuntimeError when one
        does not start."""
        for m in self.members:
            vout = self.out / m.vid
            vout.mkdir(parents=True, exist_ok=True)
            self.fc_ports[m.vid] = fc = free_port(socket.SOCK_DGRAM)
            cfg_path = write_run_config(m.cfg, vout, fc, free_port(), 0, router=self.router_ep)
            spec = vout / "fleet-fakes.json"
            spec.write_text(json.dumps(_spec(m, self.members, cfg_path, self.router_ep)))
            self.fakes[m.vid] = spawn(["fakes", str(spec)], vout / "fakes.log",
                                      module="rqd.sim.fleet")
        for m in self.members:
            line = first_line(self.fakes[m.vid], ROUTER_TIMEOUT)
            if not line.startswith("{"):
                raise RuntimeError(f"{m.vid}: the fakes did not start: {line!r}; see "
                                   f"{self.out / m.vid / 'fakes.log'}")

    def start_daemons(self) -> None:
        """Each vehicle's ``rqd run`` on its run config."""
        for m in self.members:
            vout = self.out / m.vid
            self.daemons[m.vid] = spawn(["run", "--config", str(vout / "run-config.toml"),
                                         "--log", str(vout / "log.mcap")], vout / "daemon.log")

    def connect(self, operator: Config, progress: Progress | None) -> None:
        """The operator's client of the router, and one :class:`Drive` per vehicle on its
        states, events and ground truth, all held at one start line."""
        assert self.router is not None
        client = self.client = Client(operator.zenoh, connect=(self.router_ep,))
        barrier = self.barrier = threading.Barrier(len(self.members))

        def ready() -> None:
            # the fleet starts together (fast runs do too); a vehicle that never comes
            # up breaks the barrier and the others go on
            try:
                barrier.wait(timeout=READY_WAIT)
            except threading.BrokenBarrierError:
                pass

        for m in self.members:
            vout = self.out / m.vid
            states = StateWaiter()
            client.on_state(states, vehicle=m.vid)
            client.on_event(self.events[m.vid].append, vehicle=m.vid)
            truth = _FleetTruth(m.vid, m.offset, self.prox)
            self.subs.append(client.session.declare_subscriber(truth_key(m.vid), truth))
            cb = None if progress is None else (lambda t, s, vid=m.vid: progress(vid, t, s))
            self.drives[m.vid] = Drive(m.cfg, m.sc, client, m.vid, states, truth,
                                       self.fc_ports[m.vid],
                                       [("daemon", self.daemons[m.vid], vout / "daemon.log"),
                                        ("fakes", self.fakes[m.vid], vout / "fakes.log"),
                                        ("router", self.router, self.out / "router.log")],
                                       f"{vout / 'daemon.log'} and {vout / 'fakes.log'}", cb,
                                       ready)

    def _drive(self, vid: str) -> None:
        assert self.barrier is not None
        try:
            self.drives[vid].run()
        except RuntimeError as e:
            self.failures[vid] = str(e)
            self.barrier.abort()
        except Exception as e:  # a thread must report, not vanish
            self.failures[vid] = f"{vid}: {type(e).__name__}: {e}"
            self.barrier.abort()

    def drive_all(self) -> None:
        """Every vehicle's script, one thread each, to their ends."""
        threads = [threading.Thread(target=self._drive, args=(m.vid,), name=f"drive-{m.vid}")
                   for m in self.members]
        for th in threads:
            th.start()
        for th in threads:
            th.join()

    def close(self) -> None:
        """Stop everything started (daemons, then fakes, then the router) and keep the
        exit codes."""
        if self.barrier is not None:
            self.barrier.abort()  # a drive thread still at the start line stops waiting
        for sub in self.subs:
            with contextlib.suppress(Exception):
                sub.undeclare()
        if self.client is not None:
            self.client.close()
        vids = [m.vid for m in self.members]
        d_vids = [v for v in vids if v in self.daemons]
        f_vids = [v for v in vids if v in self.fakes]
        dmap = dict(zip(d_vids, stop_all([self.daemons[v] for v in d_vids]), strict=True))
        fmap = dict(zip(f_vids, stop_all([self.fakes[v] for v in f_vids]), strict=True))
        self.router_rc = stop_all([self.router])[0] if self.router is not None else None
        self.rcs = {v: (dmap.get(v), fmap.get(v)) for v in vids}

    def result(self, m: Member, failure: str, wall: float) -> SimResult:
        """Vehicle ``m``'s result (its drive's failure first, else the run's)."""
        why = self.failures.get(m.vid, "") or failure
        rc_daemon, rc_fakes = self.rcs[m.vid]
        r = finish(self.drives.get(m.vid), m.cfg, m.sc, why, rc_daemon, rc_fakes,
                   self.events[m.vid], self.out / m.vid, wall)
        r.figures["router_exit"] = self.router_rc
        return r


def run_fleet_realtime(lead: Scenario, members: list[Member], out: Path,
                       progress: Progress | None = None,
                       announce: Callable[[str], None] | None = None) -> FleetResult:
    """N daemons and N fakes processes, all Zenoh clients of one ``rqd router``."""
    wall0 = time.monotonic()
    out.mkdir(parents=True, exist_ok=True)
    g = members[0].cfg.vehicle.geometry
    prox = Proximity([m.vid for m in members], g.wheel_radius, g.width_rolling / 2)
    router_ep = f"tls/127.0.0.1:{free_port()}"
    router_cfg, members, operator = fleet_pki(out, members, router_ep)  # mTLS, as on a LAN
    run = _FleetRun(members, out, router_ep, prox)
    failure = ""
    try:
        run.start_router(router_cfg, announce)
        run.start_fakes()
        run.start_daemons()
        run.connect(operator, progress)
        run.drive_all()
    except RuntimeError as e:
        failure = str(e)
    finally:  # also on SIGTERM (procs.Terminated): nothing of the run may outlive it
        run.close()
    wall = time.monotonic() - wall0
    results = [run.result(m, failure, wall) for m in members]
    _complete(lead, members, results, prox)
    return FleetResult("realtime", members, results, prox.table(), wall, failure)


READY_WAIT = 60.0  # s a ready vehicle waits for the others before it starts its script


# -- the fake hardware of one fleet vehicle (a process of the real-time run) ----------------

def fakes_main(spec_path: str) -> int:
    """``python -m rqd.sim.fleet fakes SPEC``: :class:`rqd.sim.rig.FakeHardware` for one vehicle
    of a fleet, its ground truth published through the router (with the attitude, which the
    others need for its wheel's box), the others' truth moving their boxes in its world."""
    from rqd.config import ConfigError, load_config
    from rqd.net.session import open_session
    from rqd.sim.rig import FakeHardware
    from rqd.sim.scenario import Start

    try:
        spec = json.loads(Path(spec_path).read_text())
        cfg = load_config(spec["config"])
        world = World.model_validate(spec["world"])
        start = Start.model_validate(spec["start"])
    except (OSError, ValueError, KeyError, ConfigError) as e:
        print(f"rqd.sim.fleet fakes: bad spec {spec_path}: {e}", file=sys.stderr)
        return 2
    vid: str = spec["vehicle"]
    me = spec["offset"]
    offsets: dict[str, list[float]] = spec["offsets"]
    movers: dict[str, int] = spec["movers"]
    g = cfg.vehicle.geometry
    radius, hw_ = g.wheel_radius, g.width_rolling / 2
    try:
        hw = FakeHardware(cfg, world=world, start=start)
        hw.start_all()
    except OSError as e:
        print(f"rqd.sim.fleet fakes: cannot open the fakes' ports (fc udp {cfg.fakes.fc_port}, "
              f"servo tcp {cfg.fakes.servo_port}): {e}", file=sys.stderr)
        return 1
    collider = collider_of(hw.plant)
    stop = threading.Event()
    session = open_session(cfg.zenoh, mode="client", connect=(spec["router"],), listen=())

    def on_truth(sample: Any) -> None:
        other = str(sample.key_expr).split("/")[1]
        if other == vid or other not in movers:
            return
        try:
            msg = json.loads(sample.payload.to_bytes())
            p, q = msg["position"], msg["attitude"]
            off = offsets[other]
            box = wheel_box((p[0] + off[0] - me[0], p[1] + off[1] - me[1], p[2]),
                            body_axis((q[0], q[1], q[2], q[3])), radius, hw_,
                            mover_name(other))
        except (ValueError, KeyError, IndexError, TypeError):
            return
        with hw.runner.lock:
            collider.move(movers[other], box)

    sub = session.declare_subscriber(truth_key("*"), on_truth)

    def publish() -> None:
        pub = session.declare_publisher(truth_key(vid))
        period = 1.0 / TRUTH_RATE
        nxt = time.monotonic()
        while not stop.is_set():
            with hw.runner.lock:
                evs = [{"kind": str(e.kind), "t": e.t, "detail": e.detail}
                       for e in hw.plant.drain_events()]
                msg = truth_sample(hw.plant, evs)
                msg["attitude"] = [float(x) for x in hw.plant.attitude()]
            pub.put(json.dumps(msg))
            nxt += period
            time.sleep(max(0.0, nxt - time.monotonic()))

    th = threading.Thread(target=publish, name="fleet-truth", daemon=True)
    th.start()
    print(json.dumps({**hw.endpoints(), "vehicle": vid, "router": spec["router"]}), flush=True)
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    rc = 0
    try:
        while not stop.wait(0.2):
            if hw.error is not None:
                print(f"rqd.sim.fleet fakes: plant thread failed: {hw.error!r}",
                      file=sys.stderr)
                rc = 1
                break
    finally:
        stop.set()
        th.join(2.0)
        sub.undeclare()
        session.close()
        hw.stop_all()
    return rc


# -- reports ---------------------------------------------------------------------------------

def fleet_table(res: FleetResult) -> str:
    """One row per vehicle: scenario, start, verdict, closest approach, contacts, why."""
    from rqd.bench.stats import table

    def num(x: Any, fmt: str = ".3f") -> str:
        return format(x, fmt) if isinstance(x, int | float) and math.isfinite(x) else "-"

    rows = [["vehicle", "scenario", "start [m]", "yaw [deg]", "pass", "sim [s]", "nearest",
             "min dist [m]", "min gap [m]", "contacts", "why"]]
    for m, r in zip(res.members, res.results, strict=True):
        f = r.figures
        rows.append([m.vid, r.scenario, f"({m.offset[0]:+.2f}, {m.offset[1]:+.2f})",
                     f"{math.degrees(m.sc.start.yaw):.0f}", "PASS" if r.passed else "FAIL",
                     f"{r.sim_time:.1f}", str(f.get("nearest_vehicle") or "-"),
                     num(f.get("min_vehicle_distance_m")), num(f.get("min_vehicle_gap_m")),
                     str(f.get("vehicle_contacts", 0)), (r.failure or "")[:60]])
    n_ok = sum(1 for r in res.results if r.passed)
    head = (f"fleet of {len(res.results)} ({res.mode}): {'PASSED' if res.passed else 'FAILED'}"
            f"  {n_ok}/{len(res.results)} vehicles passed in {res.wall_time:.1f} s wall")
    lines = [head, table(rows)]
    if res.failure:
        lines.insert(1, f"  why: {res.failure}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``python -m rqd.sim.fleet fakes SPEC``."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) == 2 and args[0] == "fakes":
        return fakes_main(args[1])
    print("usage: python -m rqd.sim.fleet fakes SPEC.json", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
