"""The rolling MPC closed around a unicycle written here, and its QP checked independently."""

from __future__ import annotations

import math

import numpy as np
import osqp
import pytest
import scipy.linalg

from rqd.config import Config
from rqd.controllers.mpc import RollingMpc, error_dynamics
from rqd.controllers.paths import Path, build_path, parse_path

LOOP_DT = 0.02  # 50 Hz, the daemon's rolling rate
NO_LIMIT = 1.0
"""OSQP wall-time limit for these numerics tests [s]: the vehicle's 10 ms limit is a safety
net against a stalled host, and a shared CI host under load can trip it (the solve itself
takes ~0.1 ms); the tests check the numbers, not the host."""
NOISE = np.array([0.001, 0.001, 0.005, 0.0087])  # mocap 1 mm / 0.5 deg, wheel-speed noise


class Unicycle:
    """Eq. 14 with first-order lags on the acceleration (wheel) and yaw rate (rotors)."""

    def __init__(self, x0: np.ndarray, lag_a: float = 0.03, lag_w: float = 0.05) -> None:
        self.x = np.asarray(x0, dtype=float).copy()
        self.a = 0.0
        self.w = 0.0
        self.lag_a, self.lag_w = lag_a, lag_w

    def step(self, a_cmd: float, w_cmd: float, dt: float, sub: int = 10) -> None:
        h = dt / sub
        for _ in range(sub):
            self.a += (a_cmd - self.a) * h / self.lag_a
            self.w += (w_cmd - self.w) * h / self.lag_w
            x = self.x
            self.x = x + h * np.array([x[2] * math.cos(x[3]), x[2] * math.sin(x[3]),
                                       self.a, self.w])


def closed_loop(cfg: Config, path: Path, x0: np.ndarray, seconds: float, seed: int = 0,
                mpc: RollingMpc | None = None) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Run; returns (times, position errors [m], failure reasons)."""
    rng = np.random.default_rng(seed)
    mc = cfg.controllers.mpc
    mpc = mpc or RollingMpc(mc, cfg.vehicle)
    plant = Unicycle(x0)
    ts, errs, bad = [], [], []
    for i in range(round(seconds / LOOP_DT)):
        t = i * LOOP_DT
        meas = plant.x + rng.normal(0.0, NOISE)
        cmd, st = mpc.compute(meas, path.horizon(t, mc.horizon, mc.dt), t)
        if not st.ok:
            bad.append(st.reason)
        plant.step(cmd.accel, cmd.yaw_rate, LOOP_DT)
        ref, _, _ = path.sample(np.array([t + LOOP_DT]))
        ts.append(t + LOOP_DT)
        errs.append(math.hypot(*(plant.x[:2] - ref[0, :2])))
    return np.array(ts), np.array(errs), bad


def test_circle_tracked_within_1cm_rms(sim_config: Config) -> None:
    spec = parse_path({"kind": "circle", "radius": 0.25, "clockwise": True, "speed": 0.18})
    path = build_path(spec, sim_config.controllers, (0.0, 0.0, 0.0), 0.0)
    t, e, bad = closed_loop(sim_config, path, np.zeros(4), 12.0)
    after = e[t > 2.0]
    rms = float(np.sqrt(np.mean(after**2)))
    assert not bad
    assert rms <= 0.01, rms
    assert float(after.max()) < 0.03
    assert path.segments[0].curvature == pytest.approx(-4.0)  # clockwise, 1 / 0.25 m


def test_circle_from_off_path_start_converges(sim_config: Config) -> None:
    spec = parse_path({"kind": "circle", "radius": 0.5, "clockwise": False, "speed": 0.18,
                       "center": [0.0, 0.5]})
    path = build_path(spec, sim_config.controllers, (0.05, -0.04, 0.3), 0.0)
    t, e, bad = closed_loop(sim_config, path, np.array([0.05, -0.04, 0.0, 0.3]), 10.0)
    assert not bad
    assert e[0] > 0.03
    assert float(np.sqrt(np.mean(e[t > 5.0] ** 2))) < 0.005


def test_line_tracked_and_stops_at_end(sim_config: Config) -> None:
    spec = parse_path({"kind": "line", "from": [0.0, 0.0], "to": [1.0, 0.5], "speed": 0.3})
    yaw = math.atan2(0.5, 1.0)
    path = build_path(spec, sim_config.controllers, (0.0, 0.02, yaw), 0.0)
    mc = sim_config.controllers.mpc.model_copy(update={"time_limit": NO_LIMIT})
    mpc = RollingMpc(mc, sim_config.vehicle)
    plant = Unicycle(np.array([0.0, 0.02, 0.0, yaw]))
    for i in range(round((path.profile.duration + 2.0) / LOOP_DT)):
        t = i * LOOP_DT
        cmd, st = mpc.compute(plant.x, path.horizon(t, mc.horizon, mc.dt), t)
        assert st.ok, st.reason
        plant.step(cmd.accel, cmd.yaw_rate, LOOP_DT)
        assert abs(plant.x[2]) <= mc.speed_max + 1e-6
    assert path.finished(t)
    assert plant.x[:2] == pytest.approx([1.0, 0.5], abs=0.01)
    assert abs(plant.x[2]) < 0.02


def test_yaw_wraparound_does_not_spin(sim_config: Config) -> None:
    """A measurement 2 pi away from the reference yaw is the same heading."""
    spec = parse_path({"kind": "line", "from": [0.0, 0.0], "to": [-1.0, 0.0], "speed": 0.2})
    path = build_path(spec, sim_config.controllers, (0.0, 0.0, math.pi), 0.0)
    mc = sim_config.controllers.mpc.model_copy(update={"time_limit": NO_LIMIT})
    mpc = RollingMpc(mc, sim_config.vehicle)
    for yaw in (-math.pi + 1e-3, math.pi - 1e-3, 3 * math.pi):
        mpc.reset(None)
        cmd, st = mpc.compute([0.0, 0.0, 0.1, yaw], path.horizon(1.0, mc.horizon, mc.dt), 1.0)
        assert st.ok
        assert abs(cmd.yaw_rate) < 0.2
        assert abs(cmd.error[3]) < 0.01


def test_feed_forward_removes_circle_offset(sim_config: Config) -> None:
    """On the reference, the MPC returns the feed-forward itself: no correction needed."""
    spec = parse_path({"kind": "circle", "radius": 0.25, "clockwise": False, "speed": 0.18})
    path = build_path(spec, sim_config.controllers, (0.0, 0.0, 0.0), 0.0, v0=0.18)
    mc = sim_config.controllers.mpc.model_copy(update={"time_limit": NO_LIMIT})
    h = path.horizon(3.0, mc.horizon, mc.dt)
    cmd, st = RollingMpc(mc, sim_config.vehicle).compute(h.x[0], h, 3.0)
    assert st.ok
    assert cmd.yaw_rate == pytest.approx(0.18 / 0.25, abs=1e-3)
    assert cmd.accel == pytest.approx(0.0, abs=1e-3)


@pytest.mark.parametrize("formulation", ["path", "world"])
def test_dynamics_match_scipy_expm(formulation: str) -> None:
    v, w, yaw, dt = np.array([0.18]), np.array([-0.72]), np.array([0.4]), 0.05
    a_d, b_d = error_dynamics(v, w, yaw, dt, formulation)
    c = np.zeros((6, 6))
    if formulation == "path":
        c[0, 1], c[0, 2], c[1, 0], c[1, 3] = w[0], 1.0, -w[0], v[0]
    else:
        c[0, 2], c[0, 3] = math.cos(yaw[0]), -v[0] * math.sin(yaw[0])
        c[1, 2], c[1, 3] = math.sin(yaw[0]), v[0] * math.cos(yaw[0])
    c[2, 4] = c[3, 5] = 1.0
    e = scipy.linalg.expm(c * dt)
    np.testing.assert_allclose(a_d[0], e[:4, :4], atol=1e-12)
    np.testing.assert_allclose(b_d[0], e[:4, 4:], atol=1e-12)


def _lq_reference(mpc: RollingMpc, e0: np.ndarray) -> np.ndarray:
    """Independent unconstrained solve (Riccati recursion) of the same horizon cost."""
    mc = mpc.cfg
    a_d, b_d = mpc._dyn  # the step's dynamics, checked against expm above
    q, s, r = np.diag(mc.q), np.diag(mc.s), np.diag(mc.r)
    p = s
    gains = []
    for k in reversed(range(mc.horizon)):
        a, b = a_d[k], b_d[k]
        k_gain = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        gains.append(k_gain)
        qk = q if k > 0 else np.zeros((4, 4))
        p = qk + a.T @ p @ (a - b @ k_gain)
    return np.asarray(-gains[-1] @ e0)


@pytest.mark.parametrize("polish", [True, False])
def test_solution_matches_independent_solves(sim_config: Config, polish: bool) -> None:
    """Polished answers match to 1e-4; unpolished ones to the solver tolerance (eps 1e-3 gives
    about 1e-3 on the command, far below what the closed loop notices)."""
    mc = sim_config.controllers.mpc.model_copy(update={"time_limit": NO_LIMIT, "polish": polish})
    tol = 1e-4 if polish else 5e-3
    spec = parse_path({"kind": "circle", "radius": 0.25, "clockwise": True, "speed": 0.18})
    path = build_path(spec, sim_config.controllers, (0.0, 0.0, 0.0), 0.0, v0=0.18)
    mpc = RollingMpc(mc, sim_config.vehicle)
    # small error: no bound active -> the unconstrained LQ answer (Riccati, numpy only)
    h = path.horizon(2.0, mc.horizon, mc.dt)
    x = h.x[0] + np.array([0.004, -0.003, 0.01, 0.02])
    for _ in range(3):  # warm-started repeats converge onto the same point
        cmd, st = mpc.compute(x, h, 2.0)
    assert st.ok
    c0, s0 = math.cos(h.x[0, 3]), math.sin(h.x[0, 3])
    e0 = np.array([c0 * 0.004 + s0 * -0.003, -s0 * 0.004 + c0 * -0.003, 0.01, 0.02])
    du = _lq_reference(mpc, e0)
    assert cmd.accel - h.u[0, 0] == pytest.approx(du[0], abs=tol)
    assert cmd.yaw_rate - h.u[0, 1] == pytest.approx(du[1], abs=tol)
    # large error: bounds active -> a second OSQP at tight tolerance on the same QP
    x = h.x[0] + np.array([0.3, -0.2, -0.15, 0.5])
    mpc.reset(None)
    cmd, st = mpc.compute(x, h, 2.0)
    assert st.ok
    assert "accel" in st.saturated or "yaw_rate" in st.saturated
    p, q, a, lo, hi = mpc.qp()
    ref = osqp.OSQP()
    ref.setup(p, q, a, lo, hi, verbose=False, eps_abs=1e-10, eps_rel=1e-10, max_iter=200000,
              polishing=True)
    z = ref.solve(raise_error=False).x
    u0 = z[mpc.iu:mpc.iu + 2] + h.u[0]
    assert cmd.accel == pytest.approx(u0[0], abs=tol)
    assert cmd.yaw_rate == pytest.approx(u0[1], abs=tol)


def test_bad_input_and_failed_solve_give_safe_command(sim_config: Config) -> None:
    mc = sim_config.controllers.mpc.model_copy(update={"time_limit": NO_LIMIT})
    spec = parse_path({"kind": "line", "from": [0.0, 0.0], "to": [1.0, 0.0], "speed": 0.2})
    path = build_path(spec, sim_config.controllers, (0.0, 0.0, 0.0), 0.0)
    mpc = RollingMpc(mc, sim_config.vehicle)
    h = path.horizon(0.0, mc.horizon, mc.dt)
    cmd, st = mpc.compute([0.0, float("nan"), 0.3, 0.0], h, 0.0)
    assert not st.ok and "not finite" in st.reason
    assert cmd.yaw_rate == 0.0 and cmd.accel <= 0.0
    cmd, st = mpc.compute([0.0, 0.0], h, 0.0)
    assert not st.ok and "measurement" in st.reason
    short = path.horizon(0.0, 3, mc.dt)
    cmd, st = mpc.compute([0.0, 0.0, 0.3, 0.0], short, 0.0)
    assert not st.ok and "reference" in st.reason
    # a solver that may not iterate enough: braking, with the reason
    tight = RollingMpc(mc.model_copy(update={"max_iter": 10}), sim_config.vehicle,
                       eps_abs=1e-12, eps_rel=1e-12)
    cmd, st = tight.compute([0.2, 0.1, 0.3, 0.5], h, 0.0)
    assert not st.ok and "maximum iterations" in st.reason
    assert cmd.accel < 0 and cmd.yaw_rate == 0.0


def test_constraint_matrix_constant_on_arc(sim_config: Config) -> None:
    """Path frame: on a constant-speed arc A's values never change (no refactorisation)."""
    mc = sim_config.controllers.mpc.model_copy(update={"time_limit": NO_LIMIT})
    spec = parse_path({"kind": "circle", "radius": 0.25, "clockwise": True, "speed": 0.18})
    path = build_path(spec, sim_config.controllers, (0.0, 0.0, 0.0), 0.0, v0=0.18)
    mpc = RollingMpc(mc, sim_config.vehicle)
    mpc.compute([0.0, 0.0, 0.18, 0.0], path.horizon(0.0, mc.horizon, mc.dt), 0.0)
    ax = mpc._prev_ax
    for i in range(1, 20):
        t = i * LOOP_DT
        h = path.horizon(t, mc.horizon, mc.dt)
        mpc.compute(h.x[0], h, t)
        assert mpc._prev_ax is ax  # the very same array: no Ax update was sent


def test_corridor_rows_only_while_they_apply(sim_config: Config) -> None:
    """Without applicable corridor rows the smaller QP is solved; with them the larger one,
    whose answer matches an independent tight solve of the same QP; warm starts carry over."""
    from rqd.controllers.corridor import CorridorSpec

    mc = sim_config.controllers.mpc.model_copy(update={"time_limit": NO_LIMIT, "polish": True})
    spec = parse_path({"kind": "line", "from": [0.0, 0.0], "to": [2.0, 0.0], "speed": 0.2})
    path = build_path(spec, sim_config.controllers, (0.0, 0.0, 0.0), 0.0)
    mpc = RollingMpc(mc, sim_config.vehicle)
    mpc.set_corridor(CorridorSpec(start=(0.8, 0.0), end=(1.2, 0.0), width=0.18))
    plant = Unicycle(np.zeros(4))
    used, checked = [], 0
    for i in range(round(12.0 / LOOP_DT)):
        t = i * LOOP_DT
        h = path.horizon(t, mc.horizon, mc.dt)
        cmd, st = mpc.compute(plant.x + np.array([0.0, 0.004, 0.0, 0.0]), h, t)
        assert st.ok, st.reason
        big = mpc._qp is mpc._with_corridor
        used.append(big)
        if big and checked < 3:
            p, q, a, lo, hi = mpc.qp()
            assert a.shape[0] > mpc._plain.m
            ref = osqp.OSQP()
            ref.setup(p, q, a, lo, hi, verbose=False, eps_abs=1e-10, eps_rel=1e-10,
                      max_iter=200000, polishing=True)
            u0 = ref.solve(raise_error=False).x[mpc.iu:mpc.iu + 2] + h.u[0]
            assert cmd.accel == pytest.approx(u0[0], abs=1e-4)
            assert cmd.yaw_rate == pytest.approx(u0[1], abs=1e-4)
            checked += 1
        plant.step(cmd.accel, cmd.yaw_rate, LOOP_DT)
    # plain before the corridor comes within the horizon, corridor rows through it, plain after
    assert not used[0] and any(used) and not used[-1]
    assert checked == 3
    assert abs(plant.x[0] - 2.0) < 0.05 and abs(plant.x[1]) < 0.02
