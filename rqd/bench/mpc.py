"""MPC benchmark: this OSQP MPC against CasADi Opti + IPOPT and cvxpy, same closed loop.

The problem: the 0.25 m clockwise circle at 0.18 m/s (experiment 5.1), N = 20 and 50 at
dt = 0.05 s, a 50 Hz loop around a unicycle with 30 ms / 50 ms lags on acceleration and yaw
rate, mocap-like noise (1 mm, 0.5 deg; 5 mm/s on speed), one seed for all. Peers:

- ``ours``: :class:`rqd.controllers.mpc.RollingMpc` as configured (path-frame error QP);
- ``ours-polish-off`` (or ``-on``): the same with OSQP's polishing toggled;
- ``ours-world``: the same with ``formulation = "world"`` (the measurement behind the choice);
- ``casadi-ipopt``: CasADi Opti, nonlinear unicycle, multiple shooting (RK4 per step), SX
  expanded, IPOPT warm-started from the previous primal/dual solution shifted one step;
- ``cvxpy``: the linearised QP (world frame, about the reference) rebuilt as a cvxpy problem
  every step and solved by cvxpy's default QP solver;
- ``tinympc``: TinyMPC (``pip install tinympc``; ADMM with a cached Riccati factorisation, so
  one time-invariant model): the path-frame error model of the steady arc (v_r, w_r of the
  circle), the same Q and R (its terminal cost is its own infinite-horizon one), the same
  input and speed bounds, warm-started by the solver itself. Its C++ prints a line per solve;
  stdout is sent to /dev/null while it runs.
Per-step times cover the controller call only (the reference horizon is shared), in
microseconds; median, p99, p99 outside host stalls (steps over 20 ms), and ratios to ours.
Closed-loop RMS position error after the first 2 s, in mm. For ours, ``explicit`` is the share
of steps answered without an OSQP iteration (no bound active on a stretch of constant
dynamics: the QP's minimiser is then a precomputed linear map of the error, see
:mod:`rqd.controllers.mpc`).

``python -m rqd.bench.mpc [--quick] [--json FILE]``.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import math
import os
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rqd.config import Config, load_config
from rqd.config.controllers import Mpc as MpcConfig
from rqd.controllers.mpc import RollingMpc, error_dynamics, tracking_error
from rqd.controllers.paths import Horizon, Path, build_path, parse_path

F64 = NDArray[np.float64]
LOOP_DT = 0.02
NOISE = np.array([0.001, 0.001, 0.005, 0.0087])
STALL_S = 0.02
Step = Callable[[F64, Horizon, float], tuple[float, float]]


class _Plant:
    def __init__(self) -> None:
        self.x = np.zeros(4)
        self.a = 0.0
        self.w = 0.0

    def step(self, a_cmd: float, w_cmd: float, dt: float, sub: int = 10) -> None:
        h = dt / sub
        for _ in range(sub):
            self.a += (a_cmd - self.a) * h / 0.03
            self.w += (w_cmd - self.w) * h / 0.05
            x = self.x
            self.x = x + h * np.array([x[2] * math.cos(x[3]), x[2] * math.sin(x[3]), self.a,
                                       self.w])


class _Ours:
    """A :class:`RollingMpc` as a peer; counts the steps its explicit solution answered."""

    def __init__(self, mc: MpcConfig, cfg: Config) -> None:
        self.mpc = RollingMpc(mc, cfg.vehicle)

    def __call__(self, x: F64, h: Horizon, t: float) -> tuple[float, float]:
        cmd, _ = self.mpc.compute(x, h, t)
        return cmd.accel, cmd.yaw_rate

    def run(self, path: Path, mc: MpcConfig, seconds: float) -> dict[str, float]:
        """:func:`closed_loop`, plus the share of steps needing no solver iteration."""
        res = closed_loop(self, path, mc, seconds)
        res["explicit_share"] = self.mpc.explicit_steps / max(1, res["steps"])
        return res


def _casadi(mc: MpcConfig) -> Step:
    ca: Any = importlib.import_module("casadi")

    n, dt = mc.horizon, mc.dt
    opti = ca.Opti()
    x = opti.variable(4, n + 1)
    u = opti.variable(2, n)
    x0 = opti.parameter(4)
    xr = opti.parameter(4, n + 1)
    ur = opti.parameter(2, n)

    def f(s: Any, c: Any) -> Any:
        return ca.vertcat(s[2] * ca.cos(s[3]), s[2] * ca.sin(s[3]), c[0], c[1])

    q, r, sw = ca.diag(ca.DM(mc.q)), ca.diag(ca.DM(mc.r)), ca.diag(ca.DM(mc.s))
    cost: Any = 0
    opti.subject_to(x[:, 0] == x0)
    for k in range(n):
        k1 = f(x[:, k], u[:, k])
        k2 = f(x[:, k] + dt / 2 * k1, u[:, k])
        k3 = f(x[:, k] + dt / 2 * k2, u[:, k])
        k4 = f(x[:, k] + dt * k3, u[:, k])
        opti.subject_to(x[:, k + 1] == x[:, k] + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4))
        du = u[:, k] - ur[:, k]
        cost += ca.mtimes([du.T, r, du])
        if k > 0:
            e = x[:, k] - xr[:, k]
            cost += ca.mtimes([e.T, q, e])
    e = x[:, n] - xr[:, n]
    cost += ca.mtimes([e.T, sw, e])
    opti.minimize(cost)
    opti.subject_to(opti.bounded(-mc.accel_max, u[0, :], mc.accel_max))
    opti.subject_to(opti.bounded(-mc.yaw_rate_max, u[1, :], mc.yaw_rate_max))
    opti.subject_to(opti.bounded(-mc.speed_max, x[2, 1:], mc.speed_max))
    opti.solver("ipopt", {"expand": True, "print_time": False},
                {"print_level": 0, "sb": "yes", "warm_start_init_point": "yes",
                 "tol": 1e-8, "max_iter": 200})
    state: dict[str, Any] = {}

    def step(xm: F64, h: Horizon, t: float) -> tuple[float, float]:
        xm = xm.copy()
        xm[3] = h.x[0, 3] + ((xm[3] - h.x[0, 3] + math.pi) % (2 * math.pi) - math.pi)
        opti.set_value(x0, xm)
        opti.set_value(xr, h.x.T)
        opti.set_value(ur, h.u.T)
        if "x" in state:
            xs, us = state["x"], state["u"]
            opti.set_initial(x, np.hstack([xs[:, 1:], xs[:, -1:]]))
            opti.set_initial(u, np.hstack([us[:, 1:], us[:, -1:]]))
            opti.set_initial(opti.lam_g, state["lam"])
        else:
            opti.set_initial(x, h.x.T)
            opti.set_initial(u, h.u.T)
        try:
            sol = opti.solve()
            xs, us = sol.value(x), sol.value(u)
            state.update(x=xs, u=us, lam=sol.value(opti.lam_g))
        except RuntimeError:
            xs, us = opti.debug.value(x), opti.debug.value(u)
            state.clear()
        return float(us[0, 0]), float(us[1, 0])
    return step


def _cvxpy(mc: MpcConfig) -> tuple[Step, list[str]]:
    cp: Any = importlib.import_module("cvxpy")

    n = mc.horizon
    used: list[str] = []

    def step(xm: F64, h: Horizon, t: float) -> tuple[float, float]:
        a_d, b_d = error_dynamics(h.x[:n, 2], h.u[:, 1], h.x[:n, 3], mc.dt, "world")
        e0 = xm - h.x[0]
        e0[3] = (e0[3] + math.pi) % (2 * math.pi) - math.pi
        e = cp.Variable((n + 1, 4))
        du = cp.Variable((n, 2))
        cons = [e[0] == e0]
        cost: Any = 0
        for k in range(n):
            cons.append(e[k + 1] == a_d[k] @ e[k] + b_d[k] @ du[k])
            cost += cp.sum(cp.multiply(np.asarray(mc.r), cp.square(du[k])))
            if k > 0:
                cost += cp.sum(cp.multiply(np.asarray(mc.q), cp.square(e[k])))
        cost += cp.sum(cp.multiply(np.asarray(mc.s), cp.square(e[n])))
        umax = np.array([mc.accel_max, mc.yaw_rate_max])
        cons += [du <= umax - h.u, du >= -umax - h.u,
                 cp.abs(e[1:, 2] + h.x[1:, 2]) <= mc.speed_max]
        prob = cp.Problem(cp.Minimize(cost), cons)
        prob.solve()
        if not used and prob.solver_stats is not None:
            used.append(str(prob.solver_stats.solver_name))
        if du.value is None:
            return 0.0, 0.0
        return float(h.u[0, 0] + du.value[0, 0]), float(h.u[0, 1] + du.value[0, 1])
    return step, used


def _tinympc(mc: MpcConfig, path: Path) -> Step:
    tm: Any = importlib.import_module("tinympc")

    n = mc.horizon
    h0 = path.horizon(10.0, n, mc.dt)  # on the arc: the circle's steady (v_r, w_r)
    a_d, b_d = error_dynamics(h0.x[:1, 2], h0.u[:1, 1], h0.x[:1, 3], mc.dt, "path")
    solver = tm.TinyMPC()
    solver.setup(a_d[0], b_d[0], np.diag(mc.q), np.diag(mc.r), n + 1, rho=1.0,
                 abs_pri_tol=mc.eps_abs, abs_dua_tol=mc.eps_abs, max_iter=mc.max_iter)
    umax = np.array([mc.accel_max, mc.yaw_rate_max])
    inf = 1e17

    def step(xm: F64, h: Horizon, t: float) -> tuple[float, float]:
        x_lo = np.full((4, n + 1), -inf)
        x_hi = np.full((4, n + 1), inf)
        x_lo[2] = -mc.speed_max - h.x[:, 2]
        x_hi[2] = mc.speed_max - h.x[:, 2]
        solver.set_bound_constraints(x_lo, x_hi, (-umax - h.u).T, (umax - h.u).T)
        solver.set_x0(tracking_error(xm, h.x[0], "path"))
        du = solver.solve()["controls"]
        return float(h.u[0, 0] + du[0]), float(h.u[0, 1] + du[1])
    return step


@contextlib.contextmanager
def _quiet_stdout() -> Any:
    """Send file descriptor 1 to /dev/null (C++ output included) for the block."""
    sys.stdout.flush()
    saved = os.dup(1)
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(null)


def closed_loop(step: Step, path: Path, mc: MpcConfig, seconds: float,
                seed: int = 7) -> dict[str, float]:
    """Run one controller around the plant; per-step times [us] and RMS error [mm] after the
    first 2 s (half the run if shorter)."""
    rng = np.random.default_rng(seed)
    plant = _Plant()
    times, errs = [], []
    settle = min(2.0, seconds / 2)  # RMS after the start-up transient
    for i in range(round(seconds / LOOP_DT)):
        t = i * LOOP_DT
        h = path.horizon(t, mc.horizon, mc.dt)
        meas = plant.x + rng.normal(0.0, NOISE)
        t0 = time.perf_counter()
        a, w = step(meas, h, t)
        times.append(time.perf_counter() - t0)
        plant.step(a, w, LOOP_DT)
        ref, _, _ = path.sample(np.array([t + LOOP_DT]))
        if t + LOOP_DT > settle:
            errs.append(math.hypot(*(plant.x[:2] - ref[0, :2])))
    ts = np.array(times)
    calm = ts[ts < STALL_S]
    return {"median_us": float(np.median(ts) * 1e6), "p99_us": float(np.percentile(ts, 99) * 1e6),
            "p99_calm_us": float(np.percentile(calm, 99) * 1e6) if calm.size else math.nan,
            "stalls": int(np.sum(ts >= STALL_S)), "steps": len(times),
            "rms_mm": float(np.sqrt(np.mean(np.square(errs))) * 1e3),
            "max_mm": float(np.max(errs) * 1e3)}


def run(quick: bool = False, config: str | None = None,
        seconds: float | None = None) -> dict[str, Any]:
    """Benchmark every peer at N = 20 and 50; returns {"N=20": {peer: figures}, ...}.
    ``seconds`` overrides the closed-loop duration (and cvxpy's) for a smoke run."""
    cfg = load_config(config) if config else load_config(_default_config())
    spec = parse_path({"kind": "circle", "radius": 0.25, "clockwise": True, "speed": 0.18})
    path = build_path(spec, cfg.controllers, (0.0, 0.0, 0.0), 0.0)
    if seconds is None:
        seconds = 4.0 if quick else 10.0
        cvx_seconds = 4.0 if quick else 6.0
    else:
        cvx_seconds = seconds
    out: dict[str, Any] = {"seconds": seconds, "loop_hz": 1 / LOOP_DT}
    for n in (20, 50):
        mc = cfg.controllers.mpc.model_copy(update={"horizon": n})
        res: dict[str, Any] = {}
        res["ours"] = _Ours(mc, cfg).run(path, mc, seconds)
        mp = mc.model_copy(update={"polish": not mc.polish})
        res["ours-polish-" + ("on" if mp.polish else "off")] = _Ours(mp, cfg).run(path, mp,
                                                                                  seconds)
        mw = mc.model_copy(update={"formulation": "world"})
        res["ours-world"] = _Ours(mw, cfg).run(path, mw, seconds)
        try:
            res["casadi-ipopt"] = closed_loop(_casadi(mc), path, mc, seconds)
        except ImportError as exc:
            res["casadi-ipopt"] = {"error": f"not installed ({exc}); pip install .[bench]"}
        try:
            step, used = _cvxpy(mc)
            res["cvxpy"] = closed_loop(step, path, mc, min(seconds, cvx_seconds))
            res["cvxpy"]["solver"] = used[0] if used else "?"
        except ImportError as exc:
            res["cvxpy"] = {"error": f"not installed ({exc}); pip install .[bench]"}
        try:
            tiny = _tinympc(mc, path)
            with _quiet_stdout():
                res["tinympc"] = closed_loop(tiny, path, mc, seconds)
        except ImportError as exc:
            res["tinympc"] = {"error": f"not installed ({exc}); pip install tinympc"}
        base = res["ours"]["median_us"]
        for v in res.values():
            if "median_us" in v:
                v["ratio_to_ours"] = v["median_us"] / base
        ip = res["casadi-ipopt"]
        if "rms_mm" in ip:
            res["ours_vs_ipopt_rms_mm"] = res["ours"]["rms_mm"] - ip["rms_mm"]
            res["ipopt_over_ours"] = ip["median_us"] / base
        if "median_us" in res["cvxpy"]:
            res["cvxpy_over_ours"] = res["cvxpy"]["median_us"] / base
        tiny_res = res["tinympc"]
        if "median_us" in tiny_res:
            res["ours_over_tinympc"] = base / tiny_res["median_us"]
            res["rms_over_tinympc"] = res["ours"]["rms_mm"] / tiny_res["rms_mm"]
        out[f"N={n}"] = res
    return out


def _default_config() -> str:
    from rqd.config import bundled_config_dir
    return str(bundled_config_dir() / "sim.toml")


def table(result: dict[str, Any]) -> str:
    """The figures as a text table."""
    lines = [f"closed-loop circle r=0.25 m, 0.18 m/s, {result['loop_hz']:.0f} Hz, "
             f"{result['seconds']:.0f} s (cvxpy shorter)",
             f"{'N':>3} {'peer':<16} {'median us':>10} {'p99 us':>10} {'p99 calm':>10} "
             f"{'x ours':>8} {'RMS mm':>7} {'max mm':>7} {'explicit':>8}"]
    for key in ("N=20", "N=50"):
        for peer, v in result[key].items():
            if not isinstance(v, dict):
                continue
            if "error" in v:
                lines.append(f"{key[2:]:>3} {peer:<16} {v['error']}")
                continue
            share = f"{100 * v['explicit_share']:7.0f}%" if "explicit_share" in v else ""
            lines.append(f"{key[2:]:>3} {peer:<16} {v['median_us']:10.0f} {v['p99_us']:10.0f} "
                         f"{v['p99_calm_us']:10.0f} {v['ratio_to_ours']:8.1f} "
                         f"{v['rms_mm']:7.3f} {v['max_mm']:7.3f} {share:>8}")
        r = result[key]
        parts = []
        if "ipopt_over_ours" in r:
            parts.append(f"ipopt/ours {r['ipopt_over_ours']:.1f}x, RMS ours-ipopt "
                         f"{r['ours_vs_ipopt_rms_mm']:+.3f} mm")
        if "cvxpy_over_ours" in r:
            parts.append(f"cvxpy/ours {r['cvxpy_over_ours']:.0f}x")
        if "ours_over_tinympc" in r:
            parts.append(f"ours/tinympc {r['ours_over_tinympc']:.1f}x, RMS ours/tinympc "
                         f"{r['rms_over_tinympc']:.2f}")
        lines.append(f"{key[2:]:>3} " + "; ".join(parts))
    lines.append("targets: ipopt/ours >= 25x with |RMS ours-ipopt| <= 0.5 mm; cvxpy/ours >= 700x;"
                 " ours/tinympc <= 3x with RMS ours/tinympc <= 0.7")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Command line: print the table; --json FILE writes the figures."""
    ap = argparse.ArgumentParser(prog="python -m rqd.bench.mpc", description=__doc__)
    ap.add_argument("--quick", action="store_true", help="short runs")
    ap.add_argument("--config", help="config file (default: bundled sim.toml)")
    ap.add_argument("--json", help="write the figures to this file")
    a = ap.parse_args(argv)
    res = run(quick=a.quick, config=a.config)
    print(table(res))
    if a.json:
        with open(a.json, "w", encoding="utf-8") as fh:
            json.dump(res, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
