"""One vehicle's hardware in virtual time: the plant, the fake flight controller and servo,
the motion capture, behind the in-process adapters. The one place where virtual-time runs
(``rqd sim --fast``, fleets, the fault harness) step the fakes and the plant; the shell step
(:class:`rqd.runtime.shell.Shell`) drives :attr:`VirtualRig.io` as the daemon drives the
real drivers.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from rqd.config import Config
from rqd.drivers.fake.fc import FakeFC
from rqd.drivers.fake.mocap import MocapSensor
from rqd.drivers.fake.plant import Plant
from rqd.drivers.fake.servo import FakeRmdx
from rqd.pipeline.pose_source import MocapArrival
from rqd.sim.inproc import InProcessFc, InProcessIO, InProcessServo

VIRTUAL_SOLVE_LIMIT = 1.0
"""The MPC's per-solve wall-time limit in virtual time [s] (the schema's largest)."""


def virtual_time(cfg: Config) -> Config:
    """``cfg`` as a virtual-time run uses it: the MPC's per-solve wall-clock limit
    (``controllers.mpc.time_limit``, a real-time guard) lifted, so that a loaded host cannot
    cut a solve short and change the flight; OSQP's iteration cap still bounds every solve.
    Same config and seeds, same run, on any machine."""
    mpc = cfg.controllers.mpc.model_copy(update={"time_limit": VIRTUAL_SOLVE_LIMIT})
    return cfg.model_copy(update={"controllers": cfg.controllers.model_copy(update={"mpc": mpc})})


def uses_mocap(cfg: Config) -> bool:
    """The config's pose comes from motion capture, so the fakes must make it."""
    return cfg.estimator.pose_source == "mocap"


class VirtualRig:
    """The fakes of one vehicle, advanced one plant step at a time (:meth:`advance`).

    ``fc_device`` / ``servo_device`` wrap the fake FC and servo (a fault harness puts a
    faulty wire between them and rqd's adapters; ``fc_filter`` then filters what the FC
    sends unasked). ``mocap`` makes the plant's motion capture (when the pose comes from
    it); ``mocap_clock`` stamps its samples (default: the plant's clock).
    """

    def __init__(self, cfg: Config, plant: Plant, *, mocap: bool = False,
                 fc_device: Callable[[FakeFC], Any] | None = None,
                 servo_device: Callable[[FakeRmdx], Any] | None = None,
                 fc_filter: Callable[[list[Any]], list[Any]] | None = None,
                 mocap_clock: Callable[[], float] | None = None) -> None:
        self.cfg = cfg
        self.plant = plant
        self.fake_fc = FakeFC(cfg, plant, now=0.0)
        self.fake_servo = FakeRmdx(cfg.links.servo.motor_id, cfg.vehicle.wheel, plant)
        self.fc = InProcessFc(cfg, fc_device(self.fake_fc) if fc_device else self.fake_fc)
        self.servo = InProcessServo(cfg, servo_device(self.fake_servo) if servo_device
                                    else self.fake_servo)
        self.io = InProcessIO(self.fc, self.servo)
        self._filter = fc_filter
        self.mocap = (MocapSensor(cfg.fakes.sensors, seed=cfg.fakes.seed, stamp_clock=mocap_clock,
                                  truth=cfg.fakes.truth)
                      if mocap else None)
        """The motion capture of the plant (``mocap.faults`` for fault tests)."""
        self._arrived: list[MocapArrival] = []
        self._events: list[dict[str, Any]] = []

    def advance(self, t: float, h: float) -> None:
        """The fakes' loops at ``t`` [s], the motion capture, then one plant step of ``h``."""
        msgs = self.fake_fc.tick(t)
        self.fc.on_tick(self._filter(msgs) if self._filter else msgs, t)
        self.servo.tick(t)
        if self.mocap is not None:
            behind = t - self.plant.t  # a plant frozen by a fault falls behind the clock
            self._arrived.extend((at + behind, m) for at, m in self.mocap.poll(self.plant))
        self.plant.step(h)
        for ce in self.plant.drain_events():
            self._events.append({"kind": str(ce.kind), "t": ce.t, "detail": ce.detail})

    def take_mocap(self) -> list[MocapArrival]:
        """Motion-capture samples delivered since the last call (arrival time, sample)."""
        out, self._arrived = self._arrived, []
        return out

    def take_events(self) -> list[dict[str, Any]]:
        """The plant's events (contacts, collisions) since the last call."""
        out, self._events = self._events, []
        return out
