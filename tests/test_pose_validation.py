"""Only validated poses reach the flight controller: a second source on the mocap key (a
mislabelled rigid body 0.5 m from the vehicle) never moves the FC's pose, and the estimators
restart only on a consistent run of samples, never on a lone outlier."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from rqd.config import Config
from rqd.config.estimator import Estimator
from rqd.controllers.estimator import ConsistentRun, MocapGate, MocapSample, RollingEstimator
from rqd.drivers.fake.mocap import MocapSensor
from rqd.sim.fast import FastVehicle
from rqd.sim.scenario import load_scenario

Q0 = (1.0, 0.0, 0.0, 0.0)


def _s(t: float, x: float, y: float = 0.0) -> MocapSample:
    return MocapSample(t, (x, y, 0.0), Q0)


def test_gate_refuses_an_interleaved_offset_source() -> None:
    """Tracking the vehicle, a second body appears 0.5 m off and stays: none of its poses
    pass, every one of the vehicle's does."""
    g = MocapGate(Estimator())
    passed = []
    for i in range(400):
        t = i * 0.005
        src = i % 2 if i >= 100 else 0  # the second source from 0.5 s on, interleaved
        if i < 100 and i % 2:
            continue
        x = 0.1 * t + (0.5 if src else 0.0)
        passed.append((i, src, g.offer(_s(t, x))))
    assert not any(ok for _, src, ok in passed if src == 1)
    assert all(ok for i, src, ok in passed if src == 0 and i >= 20)
    assert g.restarts == 1  # the start only


def test_gate_never_restarts_on_a_lone_outlier_nor_on_two_sources() -> None:
    cfg = Estimator()
    g = MocapGate(cfg)
    for i in range(20):
        assert g.offer(_s(i * 0.01, 0.0)) == (i >= cfg.restart_samples - 1)
    assert not g.offer(_s(0.2, 0.5))           # a lone outlier
    assert g.offer(_s(0.21, 0.0))              # the vehicle again
    # tracking lost (a gap past the timeout): two consistent sources -> no restart at all
    g2 = MocapGate(cfg)
    oks = [g2.offer(_s(1.0 + i * 0.005, 0.5 * (i % 2))) for i in range(100)]
    assert not any(oks)


def test_consistent_run_needs_n_in_a_row() -> None:
    r = ConsistentRun(5, 0.3, 5.0, 0.05)
    assert [r.offer(i * 0.01, 0.0, 0.0) for i in range(5)] == [False] * 4 + [True]
    r.clear()
    assert not any(r.offer(i * 0.2, 0.0, 0.0) for i in range(5))  # too spread in time


def test_ekf_reseats_on_a_consistent_run_only(sim_config: Config) -> None:
    """The vehicle's pose jumps 0.3 m (re-labelled markers) with lone outliers among the
    samples (every third, each somewhere else): the filter reinitialises once, on the new
    pose, never at an outlier. A second source that is itself consistent blocks the reseat:
    the filter stays diverged rather than pick one."""
    def run(outlier: Any) -> tuple[list[float], RollingEstimator, float]:
        ekf = RollingEstimator(sim_config.estimator, sim_config.vehicle)
        t = 0.0
        for _ in range(100):
            t += 0.01
            ekf.odometry(t, 0.0)
            ekf.gyro(t, 0.0)
            ekf.mocap_at(t, 0.0, 0.0, 0.0)
        resets = []
        for i in range(300):
            t += 0.01
            ekf.odometry(t, 0.0)
            ekf.gyro(t, 0.0)
            x = 0.3 if i % 3 else outlier(i)
            if ekf.mocap_at(t, x, 0.0, 0.0).reason == "reinitialised":
                resets.append(x)
        return resets, ekf, t
    resets, ekf, t = run(lambda i: 0.8 + 0.2 * (i % 7))
    assert resets == [0.3]
    st = ekf.state(t)
    assert st is not None and st.x == pytest.approx(0.3, abs=0.01)
    resets, ekf, t = run(lambda i: 0.8)
    assert resets == [] and ekf.health(t).verdict == "diverged"


class _TwoSources:
    """The plant's mocap plus, from ``start`` [s] on, a second rigid body 0.5 m east of it
    on the same key."""

    def __init__(self, real: MocapSensor, other: MocapSensor, offset: float,
                 start: float) -> None:
        self.real, self.other, self.offset, self.start = real, other, offset, start
        self.faults = real.faults

    def poll(self, plant: Any) -> list[tuple[float, MocapSample]]:
        out = list(self.real.poll(plant))
        second = self.other.poll(plant)
        if plant.t < self.start:
            return out
        for at, s in second:
            p = s.position
            out.append((at, replace(s, position=(p[0] + self.offset, p[1], p[2]))))
        out.sort(key=lambda a: a[0])
        return out


def test_offset_source_never_reaches_the_fc(sim_config: Config) -> None:
    """exp3 (stand up, roll, lie down, take off, fly, land) with a second source 0.5 m off
    on the mocap key from 2 s on (before standing up) to the end: every pose forwarded to the
    flight controller is the vehicle's (within 3 cm of the truth at its capture), the FC's
    position never jumps, and the run passes."""
    sc = load_scenario("exp3")
    from rqd.cli.sim import scenario_config
    cfg, _ = scenario_config(None, sc.config_overrides, 2)
    cfg = cfg.model_copy(update={"logging": cfg.logging.model_copy(update={"enabled": False})})
    v = FastVehicle(cfg, sc)
    assert v.rig.mocap is not None
    other = MocapSensor(cfg.fakes.sensors, seed=99)
    other._next = 0.5 * other.period
    v.rig.mocap = _TwoSources(v.rig.mocap, other, 0.5, 2.0)  # type: ignore[assignment]
    truth: list[tuple[float, np.ndarray]] = []
    sent: list[MocapSample] = []
    real_pose = v.rig.io.external_pose

    def spy(sample: MocapSample, now: float) -> None:
        sent.append(sample)
        real_pose(sample, now)
    v.rig.io.external_pose = spy  # type: ignore[method-assign]
    fc_pos = []
    while v.advance():
        truth.append((v.plant.t, v.plant.position().copy()))
        if v.fake_fc.position_ok(v.t):
            fc_pos.append(v.fake_fc.sense().pos)
    res = v.result()
    ts = np.array([t for t, _ in truth])
    ps = np.array([p for _, p in truth])
    worst = 0.0
    for s in sent:
        i = min(int(np.searchsorted(ts, s.t)), len(ts) - 1)
        worst = max(worst, float(np.linalg.norm(np.asarray(s.position) - ps[i])))
    assert len(sent) > 200
    assert worst < 0.03, f"a forwarded pose {worst:.3f} m from the vehicle"
    steps = [math.dist(a, b) for a, b in itertools.pairwise(fc_pos)]
    assert max(steps) < 0.05  # the FC's position never jumps to the outliers
    assert res.passed, res.failure
