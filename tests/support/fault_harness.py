"""The whole stack in one process, in virtual time, with plugs to pull: the fast path of
``rqd sim --fast`` (Plant + FakeFC + FakeRmdx behind the in-process adapters, the very same
Tick) stepped by the test, with fault hooks between rqd's adapters and the fakes.

Faults on the servo link (:class:`ServoFaults`): drop, delay, garbage, silent; on the FC link
(:class:`FcFaults`): silent, drop some message types (pose dropout), hold the pose still
(stale measurements). A request goes through the same parser and core as a Zenoh command.
"""

from __future__ import annotations

import math
import random
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from rqd.config import Config
from rqd.drivers.fake.fc import FakeFC
from rqd.drivers.fake.plant import Plant
from rqd.drivers.fake.servo import FakeRmdx
from rqd.drivers.fake.world import World
from rqd.pipeline.tick import TickResult
from rqd.runtime.shell import ScriptedRequest, Shell
from rqd.sim.rig import place
from rqd.sim.scenario import Start
from rqd.sim.virtual import VirtualRig, uses_mocap, virtual_time

Frame = tuple[int, bytes]


@dataclass
class ServoFaults:
    """What happens to the servo's frames between the motor and rqd's adapter."""

    drop: float = 0.0
    """Probability a frame is lost, each way (rqd's commands and the motor's replies) [-]."""
    delay: float = 0.0
    """Extra latency of every reply [s]."""
    garbage: float = 0.0
    """Probability a reply's payload is replaced by random bytes of random length [-]."""
    silent: bool = False
    """Nothing gets through, either way."""
    seed: int = 7
    rng: random.Random = field(init=False)
    dropped: int = 0
    garbled: int = 0

    def __post_init__(self) -> None:
        self.rng = random.Random(self.seed)


class FaultyServo:
    """A CAN device (:class:`FakeRmdx`) behind a faulty wire."""

    def __init__(self, device: FakeRmdx, faults: ServoFaults) -> None:
        self.device = device
        self.faults = faults
        self._late: deque[tuple[float, Frame]] = deque()
        self.requests: list[tuple[float, int, bytes]] = []
        """Every frame that reached the motor: (t, id, data)."""

    def _out(self, frames: list[Frame], now: float) -> list[Frame]:
        f = self.faults
        got: list[Frame] = []
        for cid, data in frames:
            if f.drop and f.rng.random() < f.drop:
                f.dropped += 1
                continue
            if f.garbage and f.rng.random() < f.garbage:
                f.garbled += 1
                data = bytes(f.rng.randrange(256) for _ in range(f.rng.randrange(0, 9)))
            got.append((cid, bytes(data)))
        if f.delay > 0:
            self._late.extend((now + f.delay, fr) for fr in got)
            return []
        return got

    def _due(self, now: float) -> list[Frame]:
        out = []
        while self._late and self._late[0][0] <= now + 1e-9:
            out.append(self._late.popleft()[1])
        return out

    def handle(self, can_id: int, data: bytes, now: float) -> list[Frame]:
        f = self.faults
        if f.silent:
            return []
        if f.drop and f.rng.random() < f.drop:
            f.dropped += 1
            return []
        self.requests.append((now, can_id, bytes(data)))
        return self._out(self.device.handle(can_id, data, now), now)

    def tick(self, now: float) -> list[Frame]:
        out = self.device.tick(now)
        if self.faults.silent:
            return []
        return self._due(now) + self._out(out, now)


@dataclass
class FcFaults:
    """What happens between the flight controller and rqd's adapter."""

    silent: bool = False
    """The link is cut both ways (heartbeats too: the FC's GCS failsafe may fire)."""
    drop_types: set[str] = field(default_factory=set)
    """Message types from the FC that never arrive (e.g. LOCAL_POSITION_NED: pose dropout)."""
    rqd_heartbeats: bool = True
    """False: rqd's own heartbeats to the FC are lost (only those)."""


class FaultyFc:
    """The fake FC as rqd's adapter sees it, behind :class:`FcFaults`."""

    def __init__(self, fc: FakeFC, faults: FcFaults) -> None:
        self._fc = fc
        self.faults = faults

    def __getattr__(self, name: str) -> Any:
        return getattr(self._fc, name)

    def filter(self, msgs: list[Any]) -> list[Any]:
        if self.faults.silent:
            return []
        return [m for m in msgs if m.get_type() not in self.faults.drop_types]

    def handle(self, msg: Any, now: float, src: tuple[int, int] | None = None) -> list[Any]:
        if self.faults.silent:
            return []
        if not self.faults.rqd_heartbeats and msg.get_type() == "HEARTBEAT":
            return []
        return self.filter(self._fc.handle(msg, now, src=src))


class FaultSim:
    """Plant + fakes + Tick in virtual time, with fault hooks.

    ``run(seconds, until)`` steps the plant at its rate and the tick at the mode's rate;
    ``command(verb, args)`` submits a request at the next tick and returns its reply.
    ``states`` (at the state rate) and ``events`` (every one) record what a client would see.
    """

    def __init__(self, cfg: Config, start: Start | None = None, world: World | None = None,
                 seed: int = 7) -> None:
        self.cfg = cfg = virtual_time(cfg)
        self.plant = Plant(cfg.vehicle, rate=cfg.fakes.plant_rate, world=world or World(),
                           seed=cfg.fakes.seed)
        place(self.plant, start or Start(posture="flat"))
        self.servo_faults = ServoFaults(seed=seed)
        self.fc_faults = FcFaults()
        # mocap stamped and received on the harness clock, which a frozen plant falls behind
        # (as the real mocap's steady clock and the daemon's receipt times do in real time)
        self.rig = VirtualRig(
            cfg, self.plant, mocap=uses_mocap(cfg),
            fc_device=lambda fc: FaultyFc(fc, self.fc_faults),
            servo_device=lambda dev: FaultyServo(dev, self.servo_faults),
            fc_filter=lambda msgs: self.fcw.filter(msgs), mocap_clock=lambda: self.t)
        self.fake_fc, self.motor = self.rig.fake_fc, self.rig.fake_servo
        self.fc, self.servo = self.rig.fc, self.rig.servo
        self.fcw: FaultyFc = self.fc.fc  # type: ignore[assignment]
        self.wire: FaultyServo = self.servo.device
        self.mocap = self.rig.mocap
        """The motion capture (when the config's pose comes from it); ``mocap.faults``."""
        self.events: list[dict[str, Any]] = []
        self.states: list[dict[str, Any]] = []
        self.truth: list[tuple[float, float, float, float]] = []
        """(t, x, y, theta) of the plant at every state sample."""
        self.shell = Shell(cfg, self.rig.io, on_event=[self.events.append],
                           on_state=[self._on_state], log_events=False)
        self.tick = self.shell.tick
        self.h = 1.0 / cfg.fakes.plant_rate
        self.t = 0.0
        self.n = 0
        self._next_ctrl = 0.0
        self.plant_events: list[dict[str, Any]] = []
        self.results: list[TickResult] = []
        self.keep_results = False
        self._pending: list[ScriptedRequest] = []
        self._replies: dict[int, dict[str, Any]] = {}
        self._asked = 0
        self.hooks: list[Callable[[FaultSim], None]] = []
        """Called every plant step (after the tick, before the plant steps)."""
        self.frozen_until = -math.inf
        """Until this time [s] plant, fake FC, servo and mocap stand still and say nothing
        while the tick runs on (a stalled fakes process; its plant freezes with it)."""

    @property
    def state(self) -> dict[str, Any] | None:
        """The newest state message."""
        return self.shell.last_state

    def _on_state(self, t: float, msg: dict[str, Any], snap: Any, res: Any) -> None:
        self.states.append(msg)
        p = self.plant.position()
        self.truth.append((t, float(p[0]), float(p[1]), self.plant.theta()))

    # -- stepping --------------------------------------------------------------------------
    def _control(self) -> None:
        t = self.t
        self.shell.timing.record(self._next_ctrl, t)
        requests, self._pending = self._pending, []
        res = self.shell.step(t, requests, self.rig.take_mocap())
        if self.keep_results and res is not None:
            self.results.append(res)
        self._next_ctrl += self.tick.period()

    def step(self) -> None:
        """One plant step (and the tick when due)."""
        t = self.t
        if t + 1e-9 >= self._next_ctrl:
            self._control()
        for hook in self.hooks:
            hook(self)
        if t >= self.frozen_until:  # else the fakes' process stalled: nothing moves or reports
            self.rig.advance(t, self.h)
            self.plant_events.extend(self.rig.take_events())
        self.n += 1
        self.t = self.n * self.h

    def run(self, seconds: float,
            until: Callable[[dict[str, Any]], bool] | None = None) -> dict[str, Any] | None:
        """Step ``seconds`` of virtual time, or until ``until(state)`` holds (then that state;
        None when it never did)."""
        return self._run(seconds, until)

    def settle(self, seconds: float) -> dict[str, Any]:
        """Step ``seconds`` of virtual time; the latest state."""
        self._run(seconds, None)
        assert self.state is not None
        return self.state

    def _run(self, seconds: float,
             until: Callable[[dict[str, Any]], bool] | None) -> dict[str, Any] | None:
        """Step ``seconds`` of virtual time, or until ``until(state)`` holds (then that state;
        None when it never did)."""
        end = self.t + seconds
        seen = len(self.states)
        while self.t < end:
            self.step()
            if until is not None and len(self.states) > seen:
                seen = len(self.states)
                if self.state is not None and until(self.state):
                    return self.state
        return None if until is not None else self.state

    def wait(self, pred: Callable[[dict[str, Any]], bool], timeout: float) -> dict[str, Any]:
        """Run until ``pred(state)``; fail the test with the last state when it never holds."""
        s = self.run(timeout, pred)
        assert s is not None, _brief(self.state)
        return s

    def command(self, verb: str, args: dict[str, Any] | None = None,
                timeout: float = 5.0) -> dict[str, Any]:
        """Submit a request as a Zenoh command would be; run until its reply."""
        self._asked += 1
        key = self._asked
        self._pending = [*self._pending, ScriptedRequest(
            verb, args or {}, lambda body: self._replies.__setitem__(key, body))]
        end = self.t + timeout
        while self.t < end:
            self.step()
            if key in self._replies:
                return self._replies.pop(key)
        raise AssertionError(f"no reply to {verb} within {timeout} s: {_brief(self.state)}")

    # -- common sequences --------------------------------------------------------------------
    def ready(self) -> dict[str, Any]:
        """Links up, pose and battery known."""
        return self.wait(lambda s: s["health"]["fc"]["ok"] and s["health"]["servo"]["ok"]
                         and s.get("battery") is not None and s.get("theta") is not None, 10)

    def begin_standing_up(self) -> float:
        """Arm flat and ask to stand up; the time [s] the transition was asked for."""
        self.ready()
        r = self.command("arm")
        assert r["ok"], r
        self.wait(lambda s: s["mode"] == "landed", 10)
        t0 = self.t
        r = self.command("transition", {"to": "rolling"})
        assert r["ok"], r
        return t0

    def to_rolling(self) -> dict[str, Any]:
        """Arm flat and stand up: rolling/holding."""
        self.begin_standing_up()
        return self.wait(lambda s: s["mode"] == "rolling" and s["substate"] == "holding", 15)

    def roll_circle(self, radius: float = 0.25, speed: float = 0.15) -> dict[str, Any]:
        """From rolling/holding: track a circle."""
        r = self.command("roll", {"path": {"kind": "circle", "radius": radius,
                                           "clockwise": False, "speed": speed}})
        assert r["ok"], r
        return self.wait(lambda s: s["substate"] == "tracking", 5)

    def to_flying(self, altitude: float = 0.6) -> dict[str, Any]:
        """Arm flat and take off."""
        self.ready()
        assert self.command("arm")["ok"]
        self.wait(lambda s: s["mode"] == "landed", 10)
        r = self.command("takeoff", {"altitude": altitude})
        assert r["ok"], r
        return self.wait(lambda s: s["mode"] == "flying", 20)

    # -- what a client saw -------------------------------------------------------------------
    def failsafe_events(self, kind: str, since: float = 0.0) -> list[str]:
        """The ``what`` of every failsafe event of ``kind`` (triggered, cleared, escalated)
        at or after ``since`` [s] (at start-up the links are not up yet: those are noise)."""
        return [e.get("what", "") for e in self.events_since(since)
                if e["kind"] == "failsafe" and e.get("failsafe") == kind]

    def events_since(self, since: float) -> list[dict[str, Any]]:
        """Events at or after ``since`` [s]."""
        return [e for e in self.events if e["t"] >= since - 1e-9]

    def tracking_error(self, since: float) -> tuple[float, float]:
        """(rms, max) distance [m] between the plant and the reference after ``since``."""
        errs = []
        for s, (t, x, y, _) in zip(self.states, self.truth, strict=True):
            rp = (s.get("reference") or {}).get("position")
            if t < since or s["substate"] != "tracking" or not rp:
                continue
            errs.append(math.hypot(x - rp[0], y - rp[1]))
        assert errs, "never tracking"
        return math.sqrt(sum(e * e for e in errs) / len(errs)), max(errs)


def _brief(s: dict[str, Any] | None) -> str:
    if s is None:
        return "no state yet"
    return (f"mode={s['mode']}/{s['substate']} failsafes={s['failsafes']} "
            f"theta={s.get('theta')} health={ {k: v['state'] for k, v in s['health'].items()} }")


GPS_FC_PARAMS = {"VISO_TYPE": 0, "EK3_SRC1_POSXY": 3, "EK3_SRC1_POSZ": 1, "EK3_SRC1_YAW": 1}
"""Fake-FC parameters for tests that fly the fake FC without rqd's mocap path: its EKF then
takes the plant's position (as from GPS) instead of external navigation."""


def without_extnav(cfg: Config) -> Config:
    """``cfg`` with the fake FC's position from the plant (see :data:`GPS_FC_PARAMS`)."""
    d = cfg.model_dump(mode="json", exclude_none=True)
    d["fakes"]["fc_params"].update(GPS_FC_PARAMS)
    return Config.model_validate(d)


def with_config(cfg: Config, **sections: dict[str, Any]) -> Config:
    """``cfg`` with some fields of some sections replaced, re-validated (dotted sections:
    ``vehicle__battery={...}`` is cfg.vehicle.battery)."""
    d = cfg.model_dump(mode="json", exclude_none=True)
    for name, upd in sections.items():
        node = d
        for part in name.split("__"):
            node = node[part]
        node.update(upd)
    return Config.model_validate(d)


# -- the daemon with its real drivers against the fakes, in this process ---------------------


class LiveRig:
    """FakeHardware (plant, fake FC on UDP, fake servo behind socketcand) and a Daemon with
    its real drivers (MAVSDK, python-can socketcand, Zenoh) on its own event loop in a
    thread, and a Zenoh client. ``close()`` stops everything it started."""

    def __init__(self, base: Config, tmp: Any, start: Start | None = None,
                 zenoh: dict[str, Any] | None = None, client_connect: tuple[str, ...] = (),
                 ) -> None:
        import asyncio
        import socket
        import threading

        from rqd.net.client import Client, StateWaiter
        from rqd.runtime.clock import MonotonicClock, RelativeClock
        from rqd.runtime.daemon import Daemon
        from rqd.runtime.hardware import DriverIO
        from rqd.sim.rig import FakeHardware
        from support.zenoh_util import free_port

        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            fc = int(s.getsockname()[1])
        servo, zp = free_port(), free_port()
        d = base.model_dump(mode="json", exclude_none=True)
        d["links"]["fc"]["url"] = f"udpout://127.0.0.1:{fc}"
        d["links"]["servo"].update(interface="socketcand", host="127.0.0.1", port=servo)
        d["fakes"].update(fc_port=fc, servo_port=servo)
        d["zenoh"].update(listen=[f"tcp/127.0.0.1:{zp}"], connect=[])
        d["zenoh"].update(zenoh or {})
        d["logging"].update(enabled=False, directory=str(tmp))
        self.cfg = cfg = Config.model_validate(d)
        self.hw = FakeHardware(cfg, start=start or Start(posture="flat"))
        self.hw.start_all()
        clock = RelativeClock(MonotonicClock())
        self.daemon = Daemon(cfg, DriverIO(cfg, clock.now), clock=clock)
        self.late: list[tuple[float, float]] = []
        """(wall time, lateness [s]) of every control tick."""
        rec = self.daemon.timing.record

        def record(deadline: float, woke: float) -> None:
            import time as _t
            self.late.append((_t.monotonic(), max(0.0, woke - deadline)))
            rec(deadline, woke)

        self.daemon.timing.record = record  # type: ignore[method-assign]
        self.published: list[dict[str, Any]] = []
        """Every event the daemon published (to check that all arrived)."""
        self.daemon.shell.on_event.append(self.published.append)
        self.loop = asyncio.new_event_loop()
        self._error: list[BaseException] = []

        def main() -> None:
            try:
                self.loop.run_until_complete(self.daemon.run())
            except BaseException as e:  # reported by close()
                self._error.append(e)

        self.thread = threading.Thread(target=main, name="rqd-daemon", daemon=True)
        self.thread.start()
        import time as _t
        end = _t.monotonic() + 15
        while _t.monotonic() < end:
            api = self.daemon.api
            if api is not None and api.session is not None:
                break
            _t.sleep(0.02)
        self.client = Client(cfg.zenoh, client_connect or tuple(cfg.zenoh.listen))
        self.states = StateWaiter()
        self.events: list[dict[str, Any]] = []
        self.client.on_state(self.states)
        self.client.on_event(self.events.append)

    def until(self, pred: Callable[[dict[str, Any]], bool], timeout: float) -> dict[str, Any]:
        """Wait for a state where ``pred`` holds."""
        s = self.states.wait(pred, timeout)
        assert s is not None, _brief(self.states.latest)
        return s

    def ready(self) -> dict[str, Any]:
        """Links up, battery and theta known (the FC streams once the driver asked, and
        its position with external navigation once it has the origin); events from here on
        must all reach the client."""
        s = self.until(lambda s: s["health"]["fc"]["ok"] and s["health"]["servo"]["ok"]
                       and s.get("battery") is not None and s.get("theta") is not None, 30)
        self.mark = len(self.published)
        return s

    mark = 0
    """Index into ``published`` from which the client was surely subscribed."""

    def cmd(self, verb: str, args: dict[str, Any] | None = None,
            timeout: float = 5.0) -> dict[str, Any]:
        """A command and its reply."""
        return self.client.command(verb, args, timeout=timeout)

    def missing_events(self, timeout: float = 2.0) -> list[dict[str, Any]]:
        """Events published since :meth:`ready` that never reached the client (after
        ``timeout`` s of grace)."""
        import time as _t
        end = _t.monotonic() + timeout
        while True:
            got = {(e["t"], e["kind"], e["message"]) for e in self.events}
            lost = [e for e in self.published[self.mark:]
                    if (e["t"], e["kind"], e["message"]) not in got]
            if not lost or _t.monotonic() > end:
                return lost
            _t.sleep(0.1)

    def close(self) -> None:
        """Stop the client, the daemon (as SIGTERM would) and the fakes."""
        try:
            self.client.close()
        finally:
            if self.thread.is_alive():
                self.loop.call_soon_threadsafe(self.daemon.supervisor.stop, "test over")
                self.thread.join(20)
            self.hw.stop_all()
            if not self.loop.is_closed() and not self.thread.is_alive():
                self.loop.close()
        assert not self.thread.is_alive(), "daemon did not stop"
        assert not self._error, self._error
