"""The hardware-in-the-loop fakes as one bundle on loopback: the plant, the fake flight
controller on UDP (MAVLink 2) and the fake RMD-X servo behind a socketcand server (TCP), one
plant stepped in real time by one thread, the servo's loops ticked under the same lock.

With ``fakes.fc = "sitl"`` the flight controller is ArduCopter SITL flying the same plant
over its JSON physics interface (:mod:`rqd.drivers.fake.sitl`), lock-stepped: SITL's frames
step the plant instead of the real-time runner, and the ``fc`` endpoint is SITL's MAVLink TCP
port.

``rqd fakes`` runs this for any client (MAVSDK, MAVProxy, python-can, ``rqd run``). For
simulation reports it also publishes the plant's ground truth on the Zenoh key
``rqd/<vid>/sim/truth`` (never used by the daemon: only by the scenario runner's metrics).
When the config's pose comes from motion capture (``estimator.pose_source = "mocap"``) it is
also the motion-capture system: poses with the sensor model of ``[fakes.sensors]``
(:mod:`rqd.drivers.fake.mocap`) on ``rqd/<vid>/mocap``, from a Zenoh peer that connects to
the daemon's endpoints (its ``zenoh.listen``, loopback for a wildcard address, and
``zenoh.connect``), stamped at capture with this process's monotonic clock (a steady sender
clock that is not the daemon's: ``mocap_clock = "unsynced"``).
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from rqd.config import Config
from rqd.drivers.fake.fc_link import FcUdpServer, RealTimeRunner, build_fc
from rqd.drivers.fake.mocap import MocapSensor, mocap_payload
from rqd.drivers.fake.plant import Plant
from rqd.drivers.fake.servo import FakeRmdx
from rqd.drivers.fake.sitl import JsonBridge, SitlFc
from rqd.drivers.fake.sitl import plant_rate as sitl_plant_rate
from rqd.drivers.fake.sitl import ready_text as sitl_endpoints
from rqd.drivers.fake.socketcand import DeviceHost, SocketcandServer
from rqd.drivers.fake.world import World
from rqd.sim.scenario import Start

TRUTH_RATE = 50.0  # Hz
MOCAP_POLL_RATE = 500.0
"""How often the mocap thread looks at the plant [Hz] (captures at the sensor's own rate; the
delivery time is quantised to this)."""


def truth_key(vid: str) -> str:
    """Where the fakes publish the plant's ground truth."""
    return f"rqd/{vid}/sim/truth"


def truth_sample(plant: Plant, events: list[dict[str, Any]]) -> dict[str, Any]:
    """The plant's state as the metrics read it (SI units, ENU)."""
    p = plant.position()
    return {"t": plant.t, "position": [float(p[0]), float(p[1]), float(p[2])],
            "theta": plant.theta(), "theta_rate": plant.theta_rate(), "yaw": plant.yaw(),
            "power": plant.electrical_power(), "contact": str(plant.contact.mode),
            "events": events}


def place(plant: Plant, start: Start) -> None:
    """Put the plant where a scenario starts."""
    x, y = start.position
    if start.posture == "upright":
        plant.place_upright(x, y, start.yaw)
    else:
        plant.place_flat(x, y, start.yaw)


@dataclass
class FakeHardware:
    """Plant + fake FC (UDP) + fake servo (socketcand), running in real time."""

    cfg: Config
    world: World = field(default_factory=World)
    start: Start = field(default_factory=Start)
    truth_listen: str | None = None
    """Zenoh endpoint to publish the ground truth from (None: not published)."""
    plant: Plant = field(init=False)
    runner: RealTimeRunner | JsonBridge = field(init=False)
    """What steps the plant: the fake FC's real-time runner, or SITL's physics bridge."""
    udp: FcUdpServer = field(init=False)
    """The fake FC's MAVLink server (not with ``fakes.fc = "sitl"``)."""
    sitl: SitlFc | None = field(init=False, default=None)
    """ArduCopter SITL flying the plant (``fakes.fc = "sitl"``), else None."""
    can_server: SocketcandServer = field(init=False)
    servo: FakeRmdx = field(init=False)
    _session: Any = field(init=False, default=None)
    _truth_thread: threading.Thread | None = field(init=False, default=None)
    _mocap_thread: threading.Thread | None = field(init=False, default=None)
    mocap: MocapSensor | None = field(init=False, default=None)
    mocap_published: int = field(init=False, default=0)
    _stop: threading.Event = field(default_factory=threading.Event)

    def __post_init__(self) -> None:
        cfg = self.cfg
        use_sitl = cfg.fakes.fc == "sitl"
        rate = sitl_plant_rate(cfg) if use_sitl else cfg.fakes.plant_rate
        self.plant = Plant(cfg.vehicle, rate=rate, world=self.world, seed=cfg.fakes.seed,
                           truth=cfg.fakes.truth)
        place(self.plant, self.start)
        self.servo = FakeRmdx(cfg.links.servo.motor_id, cfg.vehicle.wheel, self.plant)
        if use_sitl:
            self.sitl = SitlFc.from_config(cfg, self.plant)
            self.runner = self.sitl.bridge
        else:
            self.fc = build_fc(cfg, self.plant)
            self.udp = FcUdpServer(self.fc, port=cfg.fakes.fc_port)
            self.runner = RealTimeRunner(self.plant, self.fc, [self.udp])
        host = DeviceHost(self.servo, clock=lambda: self.plant.t)
        host.lock = self.runner.lock  # one lock over the one plant
        self.can_server = SocketcandServer(host, port=cfg.fakes.servo_port,
                                           channel=cfg.links.servo.channel)
        if cfg.estimator.pose_source == "mocap":
            self.mocap = MocapSensor(cfg.fakes.sensors, seed=cfg.fakes.seed,
                                     stamp_clock=time.monotonic, truth=cfg.fakes.truth)

    def mocap_connect(self) -> tuple[str, ...]:
        """Where the mocap publisher connects: the daemon's endpoints."""
        z = self.cfg.zenoh
        eps = [e.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]") for e in z.listen]
        return tuple(dict.fromkeys([*eps, *z.connect]))

    def endpoints(self) -> dict[str, Any]:
        """Where clients connect (the first line of ``rqd fakes``)."""
        if self.sitl is not None:
            return {"fc": self.sitl.url, **self._devices(), **sitl_endpoints(self.sitl)}
        return {"fc": self.udp.url, **self._devices()}

    def _devices(self) -> dict[str, Any]:
        return {"servo": {"interface": "socketcand", "host": "127.0.0.1",
                          "port": self.can_server.port, "channel": self.can_server.channel},
                "truth": ({"key": truth_key(self.cfg.zenoh.vehicle_id),
                           "endpoint": self.truth_listen} if self.truth_listen else None)}

    def start_all(self) -> None:
        """Start the servo server and the real-time plant thread (with SITL: SITL and its
        physics bridge, returning once they exchange frames; SitlError if not)."""
        self.can_server.start()
        if self.sitl is not None:
            self.sitl.start()
        else:
            self.runner.start()
        if self.truth_listen or self.mocap is not None:
            from rqd.net.session import open_session
            self._session = open_session(
                self.cfg.zenoh, mode="peer",
                listen=(self.truth_listen,) if self.truth_listen else (),
                connect=self.mocap_connect() if self.mocap is not None else ())
        if self.truth_listen:
            self._truth_thread = threading.Thread(target=self._truth, name="fake-truth",
                                                  daemon=True)
            self._truth_thread.start()
        if self.mocap is not None:
            self._mocap_thread = threading.Thread(target=self._mocap, name="fake-mocap",
                                                  daemon=True)
            self._mocap_thread.start()

    def _mocap(self) -> None:
        from rqd.net.session import mocap_key

        assert self.mocap is not None
        pub = self._session.declare_publisher(mocap_key(self.cfg.zenoh.vehicle_id))
        period = 1.0 / MOCAP_POLL_RATE
        nxt = time.monotonic()
        while not self._stop.is_set():
            with self.runner.lock:
                got = self.mocap.poll(self.plant)
            for _, s in got:
                pub.put(json.dumps(mocap_payload(s)))
                self.mocap_published += 1
            nxt += period
            now = time.monotonic()
            if nxt < now:
                nxt = now
            time.sleep(max(0.0, nxt - now))

    def _truth(self) -> None:
        pub = self._session.declare_publisher(truth_key(self.cfg.zenoh.vehicle_id))
        period = 1.0 / TRUTH_RATE
        nxt = time.monotonic()
        while not self._stop.is_set():
            with self.runner.lock:
                evs = [{"kind": str(e.kind), "t": e.t, "detail": e.detail}
                       for e in self.plant.drain_events()]
                msg = truth_sample(self.plant, evs)
            pub.put(json.dumps(msg))
            nxt += period
            time.sleep(max(0.0, nxt - time.monotonic()))

    @property
    def error(self) -> BaseException | None:
        """A failure of the plant thread (or of SITL), if any."""
        return self.sitl.error if self.sitl is not None else self.runner.error

    def stop_all(self) -> None:
        """Stop everything and release the ports."""
        self._stop.set()
        for th in (self._truth_thread, self._mocap_thread):
            if th is not None:
                th.join(2.0)
        if self._session is not None:
            self._session.close()
        if self.sitl is not None:
            self.sitl.close()
            self.can_server.stop()
            return
        self.runner.stop()
        self.can_server.stop()
        self.udp.close()
        if self.fc.log is not None:
            self.fc.close()

    def stalls(self) -> int:
        """Times the plant thread fell behind real time and skipped ahead."""
        return self.runner.stalls
