"""Corridor holding: experiment 4's 18 cm tunnel with the 12 cm wide vehicle."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_mpc import LOOP_DT, NOISE, Unicycle

from rqd.config import Config
from rqd.controllers.corridor import (
    CorridorSpec,
    clearance,
    footprint_half_width,
    halfplanes,
    inside,
)
from rqd.controllers.mpc import RollingMpc
from rqd.controllers.paths import build_path, parse_path

TUNNEL = CorridorSpec(start=(0.5, 0.0), end=(1.0, 0.0), width=0.18)


def test_linear_rows_imply_the_exact_footprint(sim_config: Config) -> None:
    v = sim_config.vehicle
    rng = np.random.default_rng(3)
    xs = np.column_stack([rng.uniform(0.4, 1.1, 4000), rng.uniform(-0.05, 0.05, 4000),
                          np.zeros(4000), rng.uniform(-0.4, 0.4, 4000)])
    hp = halfplanes(TUNNEL, v, 0.005, xs)
    ok = np.all(np.einsum("krj,kj->kr", hp.g, xs) <= hp.h, axis=1)
    for x, good in zip(xs, ok, strict=True):
        if good:
            assert clearance(TUNNEL, v, x[0], x[1], x[3]) >= 0.005 - 1e-12
    # centred, the rows allow about +-8 deg (the spec's ~9 deg less the margin)
    budget = TUNNEL.width / 2 - v.geometry.width_rolling / 2 - 0.005
    assert budget / v.geometry.wheel_radius == pytest.approx(math.radians(7.96), abs=1e-3)
    assert footprint_half_width(v, 0.0) == pytest.approx(0.06)
    # driving the other way through is the same constraint
    xs2 = xs.copy()
    xs2[:, 3] += math.pi
    hp2 = halfplanes(TUNNEL, v, 0.005, xs2)
    ok2 = np.all(np.einsum("krj,kj->kr", hp2.g, xs2) <= hp2.h, axis=1)
    assert np.array_equal(ok, ok2)


def run_tunnel(cfg: Config, with_corridor: bool, offset: float,
               seed: int = 1) -> tuple[float, float]:
    """Line aimed 6 cm off-centre through the tunnel; returns (min clearance, max |d|)."""
    mc = cfg.controllers.mpc.model_copy(update={"time_limit": 1.0})  # numbers, not the host
    v = cfg.vehicle
    spec = parse_path({"kind": "line", "from": [0.0, offset], "to": [1.6, offset],
                       "speed": 0.18})
    path = build_path(spec, cfg.controllers, (0.0, 0.0, 0.0), 0.0)
    mpc = RollingMpc(mc, v, corridor_margin=cfg.controllers.corridor.margin)
    mpc.set_corridor(TUNNEL if with_corridor else None)
    plant = Unicycle(np.zeros(4))
    rng = np.random.default_rng(seed)
    worst, dmax = math.inf, 0.0
    steps = round((path.profile.duration + 0.5) / LOOP_DT)
    fallbacks = 0
    for i in range(steps):
        t = i * LOOP_DT
        cmd, st = mpc.compute(plant.x + rng.normal(0, NOISE), path.horizon(t, mc.horizon,
                                                                            mc.dt), t)
        if not st.ok:  # a solve that ran out of iterations holds the previous plan
            assert "holding previous plan" in st.reason
            fallbacks += 1
        plant.step(cmd.accel, cmd.yaw_rate, LOOP_DT)
        if inside(TUNNEL, v, plant.x[0], plant.x[1]):
            worst = min(worst, clearance(TUNNEL, v, plant.x[0], plant.x[1], plant.x[3]))
            dmax = max(dmax, abs(plant.x[1]))
    assert fallbacks <= 0.02 * steps  # ADMM can be slow at the corridor vertex
    return worst, dmax


def test_corridor_holds_vehicle_inside_tunnel(sim_config: Config) -> None:
    free, _ = run_tunnel(sim_config, with_corridor=False, offset=0.06)
    assert free < 0  # without the corridor the off-centre path hits the wall
    held, dmax = run_tunnel(sim_config, with_corridor=True, offset=0.06)
    assert held > 0.0, held  # no collision
    assert dmax < 0.03


def test_corridor_centred_path_keeps_clearance(sim_config: Config) -> None:
    held, dmax = run_tunnel(sim_config, with_corridor=True, offset=0.0)
    assert held >= 0.025
    assert dmax < 0.005


def test_inactive_rows_leave_the_solution_unchanged(sim_config: Config) -> None:
    """A corridor far away gives exactly the same command as none."""
    mc = sim_config.controllers.mpc.model_copy(update={"time_limit": 1.0})  # numbers, not the host
    spec = parse_path({"kind": "circle", "radius": 0.25, "clockwise": True, "speed": 0.18})
    path = build_path(spec, sim_config.controllers, (0.0, 0.0, 0.0), 0.0, v0=0.18)
    h = path.horizon(1.0, mc.horizon, mc.dt)
    x = h.x[0] + np.array([0.01, 0.0, 0.0, 0.05])
    a = RollingMpc(mc, sim_config.vehicle)
    b = RollingMpc(mc, sim_config.vehicle)
    b.set_corridor(CorridorSpec(start=(10.0, 10.0), end=(11.0, 10.0), width=0.18))
    ca, _ = a.compute(x, h, 1.0)
    cb, _ = b.compute(x, h, 1.0)
    assert ca.accel == pytest.approx(cb.accel, abs=1e-9)
    assert ca.yaw_rate == pytest.approx(cb.yaw_rate, abs=1e-9)
