"""The shortcuts of the control tick give the answers of the general code.

- The MPC's explicit step (no bound active on constant dynamics: the QP's minimiser is a linear
  map of the error) equals an independent tight OSQP solve of the same QP, primal and dual;
  with a bound active it falls back to OSQP; in the world frame on an arc it is never used.
- A path's horizon (cruise and single-segment shortcuts) equals the general sampling of the
  same times, to the bit.
"""

from __future__ import annotations

import math

import numpy as np
import osqp
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rqd.config import Config
from rqd.controllers.mpc import RollingMpc
from rqd.controllers.paths import Path, build_path, parse_path

NO_LIMIT = 1.0


def _tight(mpc: RollingMpc) -> tuple[np.ndarray, np.ndarray]:
    p, q, a, lo, hi = mpc.qp()
    ref = osqp.OSQP()
    ref.setup(p, q, a, lo, hi, verbose=False, eps_abs=1e-12, eps_rel=1e-12, max_iter=400000,
              polishing=True)
    r = ref.solve(raise_error=False)
    return np.asarray(r.x), np.asarray(r.y)


def _circle_mpc(cfg: Config, formulation: str = "path") -> tuple[RollingMpc, Path]:
    mc = cfg.controllers.mpc.model_copy(update={"time_limit": NO_LIMIT,
                                                "formulation": formulation})
    spec = parse_path({"kind": "circle", "radius": 0.25, "clockwise": True, "speed": 0.18})
    path = build_path(spec, cfg.controllers, (0.0, 0.0, 0.0), 0.0, v0=0.18)
    return RollingMpc(mc, cfg.vehicle), path


@settings(max_examples=25, deadline=None)
@given(err=st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(-0.3, 0.3),
                     st.floats(-1.0, 1.0)))
def test_explicit_step_is_the_qp_answer(sim_config: Config,
                                        err: tuple[float, float, float, float]) -> None:
    mpc, path = _circle_mpc(sim_config)
    n, dt = mpc.n, mpc.cfg.dt
    t = 2.0
    h = path.horizon(t, n, dt)
    x = h.x[0] + np.array(err)
    mpc.compute(h.x[0], h, t - 0.02)  # the dynamics were the same a step before
    before = mpc.explicit_steps
    cmd, stat = mpc.compute(x, h, t)
    assert stat.ok, stat.reason
    z_ref, y_ref = _tight(mpc)
    u_ref = z_ref[mpc.iu:mpc.iu + 2] + h.u[0]
    if mpc.explicit_steps > before:  # no bound active: exact
        assert stat.iterations == 0
        assert mpc._prev_x is not None and mpc._prev_y is not None
        np.testing.assert_allclose(mpc._prev_x, z_ref, atol=1e-8)
        np.testing.assert_allclose(mpc._prev_y, y_ref, atol=1e-6 * max(1.0, np.abs(y_ref).max()))
        assert cmd.accel == pytest.approx(u_ref[0], abs=1e-8)
        assert cmd.yaw_rate == pytest.approx(u_ref[1], abs=1e-8)
    else:  # some bound active at the optimum: OSQP answered, to its tolerances (eps 1e-3)
        assert stat.iterations > 0
        assert mpc._prev_x is not None
        p, q, _, _, _ = mpc.qp()
        cost, best = (float(0.5 * z @ (p @ z) + q @ z) for z in (mpc._prev_x, z_ref))
        assert abs(cost - best) <= 0.01 * abs(best), (cost, best)
        m = mpc.cfg
        assert abs(cmd.accel) <= m.accel_max and abs(cmd.yaw_rate) <= m.yaw_rate_max
        assert cmd.accel == pytest.approx(u_ref[0], abs=0.02 * m.accel_max)
        assert cmd.yaw_rate == pytest.approx(u_ref[1], abs=0.02 * m.yaw_rate_max)


def test_small_errors_take_the_explicit_step_large_ones_osqp(sim_config: Config) -> None:
    mpc, path = _circle_mpc(sim_config)
    n, dt = mpc.n, mpc.cfg.dt
    h = path.horizon(2.0, n, dt)
    mpc.compute(h.x[0], h, 1.98)
    _, first = mpc.compute(h.x[0] + np.array([0.004, -0.003, 0.01, 0.02]), h, 2.0)
    assert first.iterations == 0 and mpc.explicit_steps == 1
    _, big = mpc.compute(h.x[0] + np.array([0.3, -0.2, -0.15, 0.5]), h, 2.02)
    assert big.ok and big.iterations > 0 and mpc.explicit_steps == 1
    assert "accel" in big.saturated or "yaw_rate" in big.saturated
    # back near the path: explicit again, warm starts carried over both ways
    _, again = mpc.compute(h.x[0] + np.array([0.001, 0.0, 0.0, 0.0]), h, 2.04)
    assert again.iterations == 0 and mpc.explicit_steps == 2


def test_world_frame_on_an_arc_never_takes_the_explicit_step(sim_config: Config) -> None:
    mpc, path = _circle_mpc(sim_config, "world")
    for i in range(10):
        t = 2.0 + 0.02 * i
        h = path.horizon(t, mpc.n, mpc.cfg.dt)
        _, stat = mpc.compute(h.x[0] + np.array([0.002, 0.0, 0.0, 0.0]), h, t)
        assert stat.ok and stat.iterations > 0
    assert mpc.explicit_steps == 0


PATHS = [
    {"kind": "circle", "radius": 0.25, "clockwise": False, "speed": 0.18},
    {"kind": "circle", "radius": 0.5, "clockwise": True, "speed": 0.3, "center": [0.1, 0.4]},
    {"kind": "line", "from": [0.0, 0.0], "to": [1.0, 0.5], "speed": 0.3},
    {"kind": "waypoints", "points": [[0, 0], [1, 0], [1, 1], [0, 1.5]], "speed": 0.25},
    {"kind": "waypoints", "points": [[0, 0], [0.2, 0], [0.2, 0.1], [0, 0.3]], "speed": 0.6},
]


@settings(max_examples=60, deadline=None)
@given(which=st.integers(0, len(PATHS) - 1), v0=st.floats(0.0, 0.6),
       t=st.floats(0.0, 30.0), n=st.sampled_from([1, 3, 20, 50]))
def test_horizon_equals_general_sampling(sim_config: Config, which: int, v0: float, t: float,
                                         n: int) -> None:
    path = build_path(parse_path(PATHS[which]), sim_config.controllers, (0.0, 0.01, 0.2),
                      1.0, v0)
    dt = 0.05
    h = path.horizon(t, n, dt)
    times = np.asarray(t + dt * np.arange(n + 1), dtype=np.float64)
    x, u, kap = path.sample(times)  # the general code (times not declared ordered)
    assert h.x.tobytes() == x.tobytes()
    assert h.u.tobytes() == u[:n].tobytes()
    assert h.curvature.tobytes() == kap.tobytes()
    assert h.finished == ((t - path.t0) >= path.profile.duration)
    assert math.isfinite(float(h.x.sum()))
