"""Rolling MPC (Eqs. 10-16): a linearised unicycle tracked with one OSQP problem.

State x = [p_x, p_y, v, yaw], input u = [a, w] (Eq. 14). The QP is over the tracking error
relative to the reference horizon of :mod:`rqd.controllers.paths` and the input deviation from
its feed-forward, du = u - u_ref (so a circle pays R only for corrections, not for its own yaw
rate, and the steady offset of a naive ``||u||_R`` cost is gone):

    min  sum_{k=1}^{N-1} ||e_k||_Q^2 + ||e_N||_S^2 + sum_{k=0}^{N-1} ||du_k||_R^2
         + sum_k (rho s_k + rho s_k^2)                        (soft corridor, slack s_k >= 0)
    s.t. e_0 = e(measurement),  e_{k+1} = A_k e_k + B_k du_k,
         u_min <= u_ref,k + du_k <= u_max,  |v_ref,k + e_v,k| <= v_max,
         corridor rows G (x_ref,k + T_k e_k) - s_k <= h    (always present; +-inf when inactive)

``formulation = "path"`` (default): e = [along-track, cross-track, v - v_ref, yaw - yaw_ref]
in the frame of the reference point. Linearised, e' = [e_v + w_r e_d, -w_r e_s + v_r e_psi,
da, dw], whose matrix depends only on (v_r, w_r): constant on a line or arc at constant speed,
so A's values are not touched (no KKT refactorisation) on such segments. ``"world"``:
e = x - x_ref in the world frame, Jacobian of Eq. 14 at the reference; its values rotate with
the reference yaw, so every step updates Ax and OSQP refactorises. Both are discretised
exactly for piecewise-constant (v_r, w_r) (matrix exponential, batched Taylor series).

Chosen by measurement (``python -m rqd.bench.mpc``: closed-loop 0.25 m circle at 0.18 m/s,
50 Hz loop, mocap-like noise, 10 s, this 2-core machine, per-step median / closed-loop RMS):
N = 20: path frame 214 us / 0.652 mm, world frame 420 us / 0.647 mm; N = 50: 374 us /
0.581 mm vs 675 us / 0.578 mm. Same tracking, the path frame about 1.9x faster (no
refactorisation on arcs), so it is the default. CasADi Opti + IPOPT on the nonlinear model
took 3495 us (N = 20) and 5314 us (N = 50), RMS 0.619 / 0.564 mm.

Solver settings (by the same measurement): eps 1e-3 with polishing (polish refines onto the
active set, so answers match a 1e-10 reference solve to < 1e-4, and warm starts from the
polished point need ~15-20 iterations), rho = 1 with adaptive rho, check_termination = 5.
A corridor's rows are soft (slack s_k >= 0, cost rho s + rho s^2 with rho =
``corridor_weight``, an exact penalty), and the reference is pulled into the corridor
(:func:`rqd.controllers.corridor.project_reference`) so the QP does not fight its own rows.

Yaw errors are wrapped to [-pi, pi). The problem is built once (fixed sparsity); each step
calls only ``update(l=, u=)`` (plus ``Ax=`` when A's values changed) and warm-starts from the
previous primal and dual solution shifted by the elapsed time. ``compute`` never raises: on
bad input it brakes (a = -v/dt within the bound, w = 0); when the solver fails (iteration or
time limit, infeasible, non-finite) it holds the last good plan while that is younger than
half the horizon, else brakes; Status.ok is False and Status.reason names the cause.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from rqd.config.controllers import Mpc as MpcConfig
from rqd.config.vehicle import Vehicle
from rqd.controllers.base import Status
from rqd.controllers.corridor import ROWS, CorridorSpec, halfplanes, project_reference
from rqd.controllers.paths import Horizon

F64 = NDArray[np.float64]
_Maps = tuple[NDArray[np.intp], NDArray[np.intp], F64]  # gather indices and weights
NX, NU = 4, 2
_GOOD = ("solved", "solved inaccurate")
SOLVER_RHO = 1.0  # OSQP initial step size: fewest iterations in the closed-loop benchmark

# structural non-zeros of A_k (rows 0-1 full, rows 2-3 diagonal) and B_k
_A_PAT = [(0, 0), (0, 1), (0, 2), (0, 3), (1, 0), (1, 1), (1, 2), (1, 3), (2, 2), (3, 3)]
_B_PAT = [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0), (3, 1)]


@dataclass(frozen=True)
class MpcCommand:
    """What the MPC asks of the vehicle for the next loop period.

    accel [m/s^2] and yaw_rate [rad/s] are u_0; speed [m/s] the speed the plan reaches one
    horizon step ahead (for a speed-mode wheel servo); error the measured tracking error
    [along, cross, v, yaw] in the path frame [m, m, m/s, rad]; plan (N, 2) the planned inputs.
    """

    accel: float
    yaw_rate: float
    speed: float
    error: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    yaw_accel: float = 0.0
    """Planned rate of change of the yaw rate over the first step [rad/s^2] (feed-forward for
    the yaw-rate loop)."""
    plan: F64 = field(default_factory=lambda: np.zeros((0, NU)))


def _expm_batch(m: F64) -> F64:
    """exp of a batch of small square matrices (..., n, n): scaling, Taylor order 10, squaring."""
    norm = float(np.max(np.abs(m).sum(axis=-1))) if m.size else 0.0
    s = max(0, math.ceil(math.log2(norm / 0.25))) if norm > 0.25 else 0
    a = m / (2.0**s)
    eye = np.broadcast_to(np.eye(m.shape[-1]), m.shape)
    out = eye.copy()
    term = eye.copy()
    for i in range(1, 11):
        term = term @ a / i
        out = out + term
    for _ in range(s):
        out = out @ out
    return out


def error_dynamics(v_r: F64, w_r: F64, yaw_r: F64, dt: float,
                   formulation: str) -> tuple[F64, F64]:
    """Discrete (A_k, B_k), shapes (n, 4, 4) and (n, 4, 2), for the chosen error state."""
    n = v_r.shape[0]
    c = np.zeros((n, NX + NU, NX + NU))
    if formulation == "path":
        c[:, 0, 1] = w_r
        c[:, 0, 2] = 1.0
        c[:, 1, 0] = -w_r
        c[:, 1, 3] = v_r
    else:
        c[:, 0, 2] = np.cos(yaw_r)
        c[:, 0, 3] = -v_r * np.sin(yaw_r)
        c[:, 1, 2] = np.sin(yaw_r)
        c[:, 1, 3] = v_r * np.cos(yaw_r)
    c[:, 2, 4] = 1.0
    c[:, 3, 5] = 1.0
    e = _expm_batch(c * dt)
    return e[:, :NX, :NX], e[:, :NX, NX:]


class _Csc:
    """A sparse matrix assembled from slots, so values can be updated in CSC order."""

    def __init__(self, shape: tuple[int, int]) -> None:
        self.shape = shape
        self.rows: list[int] = []
        self.cols: list[int] = []

    def add(self, r: int, c: int) -> int:
        self.rows.append(r)
        self.cols.append(c)
        return len(self.rows) - 1

    def freeze(self) -> None:
        r = np.asarray(self.rows)
        c = np.asarray(self.cols)
        self.order = np.lexsort((r, c))  # CSC: by column, then row
        self.indices = r[self.order].astype(np.int64)
        self.indptr = np.searchsorted(c[self.order], np.arange(self.shape[1] + 1)).astype(
            np.int64)
        self.values = np.zeros(len(self.rows))

    def csc_data(self) -> F64:
        return self.values[self.order]

    def matrix(self) -> sp.csc_matrix:
        return sp.csc_matrix((self.csc_data(), self.indices, self.indptr), shape=self.shape)


class RollingMpc:
    """The rolling MPC controller: ``reset(state)``, ``compute(measurement, horizon, t)``.

    measurement: [p_x, p_y, v, yaw] [m, m, m/s, rad]; reference: a :class:`Horizon` with
    N + 1 states at the configured dt. Returns (:class:`MpcCommand`, :class:`Status`).
    """

    def __init__(self, cfg: MpcConfig, vehicle: Vehicle, corridor_margin: float = 0.005,
                 corridor_lead_in: float = 0.4, **solver_settings: float | int | bool) -> None:
        """Corridor margin and lead-in [m] from ``controllers.corridor``; ``solver_settings``
        override OSQP settings (e.g. eps_abs for a reference solve)."""
        self.corridor_lead_in = corridor_lead_in
        self.cfg = cfg
        self._extra = dict(solver_settings)
        self._umax = np.array([cfg.accel_max, cfg.yaw_rate_max])
        self.vehicle = vehicle
        self.corridor_margin = corridor_margin
        self.corridor: CorridorSpec | None = None
        n = cfg.horizon
        self.n = n
        self.nz = NX * (n + 1) + NU * n + n
        self.ie = 0
        self.iu = NX * (n + 1)
        self.isl = self.iu + NU * n
        # rows
        self.r_dyn = 0
        self.r_u = NX * (n + 1)
        self.r_v = self.r_u + NU * n
        self.r_c = self.r_v + n
        self.r_s = self.r_c + ROWS * n
        self.m = self.r_s + n
        self._build()
        self.reset(None)

    # --- construction ---------------------------------------------------------------------
    def _build(self) -> None:
        cfg, n = self.cfg, self.n
        a = _Csc((self.m, self.nz))
        for i in range(NX):
            a.add(self.r_dyn + i, self.ie + i)
        self._sa: list[list[int]] = []  # slots of -A_k
        self._sb: list[list[int]] = []  # slots of -B_k
        for k in range(n):
            r0 = self.r_dyn + NX * (k + 1)
            self._sa.append([a.add(r0 + i, self.ie + NX * k + j) for i, j in _A_PAT])
            for i in range(NX):
                a.add(r0 + i, self.ie + NX * (k + 1) + i)
            self._sb.append([a.add(r0 + i, self.iu + NU * k + j) for i, j in _B_PAT])
        for k in range(n):
            for j in range(NU):
                a.add(self.r_u + NU * k + j, self.iu + NU * k + j)
            a.add(self.r_v + k, self.ie + NX * (k + 1) + 2)
        self._sc: list[list[int]] = []  # corridor coefficients on e_{k+1}: (px, py, psi) per row
        for k in range(n):
            slots = []
            for r in range(ROWS):
                row = self.r_c + ROWS * k + r
                slots += [a.add(row, self.ie + NX * (k + 1) + j) for j in (0, 1, 3)]
                a.add(row, self.isl + k)
            self._sc.append(slots)
            a.add(self.r_s + k, self.isl + k)
        a.freeze()
        self._a = a
        # constant entries
        vals = a.values
        ident = [i for i in range(len(a.rows)) if not self._is_var_slot(i)]
        for i in ident:
            r, c = a.rows[i], a.cols[i]
            if self.r_c <= r < self.r_s and c >= self.isl:
                vals[i] = -1.0  # - s_k in corridor rows
            else:
                vals[i] = 1.0
        self._sa_arr = np.asarray(self._sa)
        self._sb_arr = np.asarray(self._sb)
        self._sc_arr = np.asarray(self._sc)
        # placeholders: set nominal (v, w) = 0 dynamics
        a_d, b_d = error_dynamics(np.zeros(n), np.zeros(n), np.zeros(n), cfg.dt,
                                  cfg.formulation)
        self._set_dynamics(a_d, b_d)
        self._set_corridor_coeffs(np.zeros((n, ROWS, 3)))
        # cost
        pdiag = np.zeros(self.nz)
        for k in range(1, n):
            pdiag[self.ie + NX * k: self.ie + NX * (k + 1)] = cfg.q
        pdiag[self.ie + NX * n: self.ie + NX * (n + 1)] = cfg.s
        pdiag[self.iu: self.isl] = np.tile(cfg.r, n)
        pdiag[self.isl:] = cfg.corridor_weight
        self._p = sp.diags(2.0 * pdiag, format="csc")
        self._q = np.zeros(self.nz)
        self._q[self.isl:] = cfg.corridor_weight
        self._l = np.zeros(self.m)
        self._u = np.zeros(self.m)
        self._set_static_bounds()
        settings: dict[str, float | int | bool] = dict(
            verbose=False, eps_abs=cfg.eps_abs, eps_rel=cfg.eps_rel, max_iter=cfg.max_iter,
            time_limit=cfg.time_limit, polishing=cfg.polish, warm_starting=True,
            adaptive_rho_interval=25, check_termination=5, rho=SOLVER_RHO)
        settings.update(self._extra)
        self._solver = osqp.OSQP()
        self._solver.setup(self._p, self._q, a.matrix(), self._l, self._u, **settings)
        self._shift_cache: dict[float, tuple[_Maps, _Maps]] = {}

    def _is_var_slot(self, i: int) -> bool:
        if not hasattr(self, "_var_slots"):
            self._var_slots = set(np.concatenate(
                [np.ravel(self._sa), np.ravel(self._sb), np.ravel(self._sc)]).tolist())
        return i in self._var_slots

    def _set_dynamics(self, a_d: F64, b_d: F64) -> None:
        ai = np.array([p[0] for p in _A_PAT])
        aj = np.array([p[1] for p in _A_PAT])
        bi = np.array([p[0] for p in _B_PAT])
        bj = np.array([p[1] for p in _B_PAT])
        self._a.values[self._sa_arr] = -a_d[:, ai, aj]
        self._a.values[self._sb_arr] = -b_d[:, bi, bj]
        self._dyn = (a_d, b_d)
        self._a_dirty = True

    def _set_corridor_coeffs(self, coeff: F64) -> None:
        self._a.values[self._sc_arr] = coeff.reshape(self.n, -1)
        self._a_dirty = True

    def _set_static_bounds(self) -> None:
        self._l[self.r_c:self.r_s] = -np.inf
        self._u[self.r_c:self.r_s] = np.inf
        self._l[self.r_s:] = 0.0
        self._u[self.r_s:] = np.inf

    # --- interface ------------------------------------------------------------------------
    def set_corridor(self, corridor: CorridorSpec | None) -> None:
        """Hold the vehicle inside ``corridor`` (None: no corridor)."""
        self.corridor = corridor

    def reset(self, state: ArrayLike | None) -> None:
        """Forget the previous solution (next solve starts cold)."""
        self._prev_x: F64 | None = None
        self._prev_y: F64 | None = None
        self._prev_t: float | None = None
        self._prev_ax: F64 | None = None
        self._dyn_key: tuple[F64, F64] | None = None
        self._a_dirty = True
        self._prev_plan: F64 | None = None
        self._prev_speed = 0.0
        self.last_qp: tuple[sp.csc_matrix, F64, sp.csc_matrix, F64, F64] | None = None

    def qp(self) -> tuple[sp.csc_matrix, F64, sp.csc_matrix, F64, F64]:
        """(P, q, A, l, u) of the last step's QP (for independent checks)."""
        a = self._a.matrix()
        return self._p, self._q.copy(), a, self._l.copy(), self._u.copy()

    def _brake(self, v: float, reason: str, t0: float) -> tuple[MpcCommand, Status]:
        cfg = self.cfg
        a = 0.0 if not math.isfinite(v) else float(np.clip(-v / cfg.dt, -cfg.accel_max,
                                                            cfg.accel_max))
        self._prev_x = None
        self._prev_y = None
        self._prev_plan = None
        return (MpcCommand(accel=a, yaw_rate=0.0,
                           speed=0.0 if not math.isfinite(v) else v + a * cfg.dt),
                Status(ok=False, reason=reason, solve_time_s=time.perf_counter() - t0))

    def compute(self, measurement: ArrayLike, reference: Horizon,
                t: float) -> tuple[MpcCommand, Status]:
        """One MPC step at time t [s]; never raises (bad input or a failed solve: brake)."""
        t0 = time.perf_counter()
        try:
            x = np.asarray(measurement, dtype=float).reshape(NX)
        except (ValueError, TypeError):
            return self._brake(0.0, "bad input: measurement is not [p_x, p_y, v, yaw]", t0)
        try:
            return self._compute(x, reference, t, t0)
        except Exception as exc:  # the loop must never see an exception
            return self._brake(float(x[2]), f"internal error: {type(exc).__name__}: {exc}", t0)

    def _compute(self, x: F64, ref: Horizon, t: float,
                 t0: float) -> tuple[MpcCommand, Status]:
        cfg, n = self.cfg, self.n
        if not (np.isfinite(x).all() and math.isfinite(t)):
            return self._brake(float(x[2]) if math.isfinite(x[2]) else 0.0,
                               "bad input: measurement or time not finite", t0)
        if (ref.x.shape != (n + 1, NX) or ref.u.shape != (n, NU)
                or not (np.isfinite(ref.x).all() and np.isfinite(ref.u).all())):
            return self._brake(float(x[2]), f"bad input: reference must be {n + 1} finite "
                                            f"states and {n} inputs", t0)
        xr, ur = ref.x, ref.u
        if self.corridor is not None:
            xr = project_reference(self.corridor, self.vehicle, self.corridor_margin, xr,
                                   self.corridor_lead_in)
        # error at k = 0
        dp = x[:2] - xr[0, :2]
        dpsi = (float(x[3] - xr[0, 3]) + math.pi) % (2 * math.pi) - math.pi
        if cfg.formulation == "path":
            c0, s0 = math.cos(xr[0, 3]), math.sin(xr[0, 3])
            e0 = np.array([c0 * dp[0] + s0 * dp[1], -s0 * dp[0] + c0 * dp[1],
                           x[2] - xr[0, 2], dpsi])
        else:
            e0 = np.array([dp[0], dp[1], x[2] - xr[0, 2], dpsi])
        # dynamics
        k1 = xr[:n, 2]
        k2 = ur[:, 1] if cfg.formulation == "path" else xr[:n, 3]
        if (self._dyn_key is None or not np.array_equal(k1, self._dyn_key[0])
                or not np.array_equal(k2, self._dyn_key[1])):
            a_d, b_d = error_dynamics(xr[:n, 2], ur[:, 1], xr[:n, 3], cfg.dt, cfg.formulation)
            self._set_dynamics(a_d, b_d)
            self._dyn_key = (k1.copy(), k2.copy())
        # bounds
        lo, hi = self._l, self._u
        lo[0:NX] = e0
        hi[0:NX] = e0
        umax = self._umax
        lo[self.r_u:self.r_v] = (-umax - ur).ravel()
        hi[self.r_u:self.r_v] = (umax - ur).ravel()
        lo[self.r_v:self.r_c] = -cfg.speed_max - xr[1:, 2]
        hi[self.r_v:self.r_c] = cfg.speed_max - xr[1:, 2]
        self._corridor_rows(xr)
        s = self._solver
        if self._a_dirty:
            ax = self._a.csc_data()
            if self._prev_ax is None or not np.array_equal(ax, self._prev_ax):
                s.update(l=lo, u=hi, Ax=ax)
                self._prev_ax = ax
            else:
                s.update(l=lo, u=hi)
            self._a_dirty = False
        else:
            s.update(l=lo, u=hi)
        if self._prev_x is not None and self._prev_t is not None and self._prev_y is not None:
            shift = max(0.0, (t - self._prev_t) / cfg.dt)
            s.warm_start(x=self._shift_x(self._prev_x, shift),
                         y=self._shift_y(self._prev_y, shift))
        res = s.solve(raise_error=False)
        status = str(res.info.status)
        z = np.array(res.x, dtype=float)
        iters = int(res.info.iter)
        stime = float(res.info.solve_time) + float(res.info.update_time)
        if status not in _GOOD or z.shape != (self.nz,) or not np.all(np.isfinite(z)):
            held = self._previous_plan(t)
            if held is not None:
                return held, Status(ok=False, reason=f"solver: {status}; holding previous plan",
                                    solve_time_s=stime, iterations=iters)
            cmd, st = self._brake(float(x[2]), f"solver: {status}; braking", t0)
            return cmd, Status(ok=False, reason=st.reason, solve_time_s=stime, iterations=iters)
        self._prev_x = z
        self._prev_y = np.array(res.y, dtype=float)
        self._prev_t = t
        du = z[self.iu:self.isl].reshape(n, NU)
        plan = ur + du
        plan = np.clip(plan, -umax, umax)
        a_cmd, w_cmd = float(plan[0, 0]), float(plan[0, 1])
        self._prev_plan = plan
        sat: list[str] = []
        if abs(a_cmd) >= cfg.accel_max * (1 - 1e-3):
            sat.append("accel")
        if abs(w_cmd) >= cfg.yaw_rate_max * (1 - 1e-3):
            sat.append("yaw_rate")
        v1 = float(np.clip(xr[1, 2] + z[self.ie + NX + 2], -cfg.speed_max, cfg.speed_max))
        if abs(v1) >= cfg.speed_max * (1 - 1e-3):
            sat.append("speed")
        if self.corridor is not None and float(np.max(z[self.isl:])) > 1e-4:
            sat.append("corridor")
        self._prev_speed = v1
        reason = "ok" if status == "solved" else f"solver: {status}"
        yaw_acc = float((plan[1, 1] - plan[0, 1]) / cfg.dt) if n > 1 else 0.0
        return (MpcCommand(accel=a_cmd, yaw_rate=w_cmd, speed=v1, yaw_accel=yaw_acc,
                           error=(float(e0[0]), float(e0[1]), float(e0[2]), float(e0[3])),
                           plan=plan),
                Status(ok=True, reason=reason, solve_time_s=stime, iterations=iters,
                       saturated=tuple(sat)))

    def _previous_plan(self, t: float) -> MpcCommand | None:
        """The last good plan's input at time t, if it is younger than half the horizon."""
        if self._prev_x is None or self._prev_t is None or self._prev_plan is None:
            return None
        k = int((t - self._prev_t) / self.cfg.dt)
        if not 0 <= k < self.n // 2:
            return None
        u = self._prev_plan[k]
        return MpcCommand(accel=float(u[0]), yaw_rate=float(u[1]), speed=self._prev_speed,
                          plan=self._prev_plan[k:])

    def _corridor_rows(self, xr: F64) -> None:
        n = self.n
        lo, hi = self._l, self._u
        if self.corridor is None:
            lo[self.r_c:self.r_s] = -np.inf
            hi[self.r_c:self.r_s] = np.inf
            return
        hp = halfplanes(self.corridor, self.vehicle, self.corridor_margin, xr[1:])
        g = hp.g  # (n, ROWS, 4) on the world state
        if self.cfg.formulation == "path":
            c, s = np.cos(xr[1:, 3]), np.sin(xr[1:, 3])
            # world dp = R(yaw_r) [e_s, e_d]
            ge_s = g[:, :, 0] * c[:, None] + g[:, :, 1] * s[:, None]
            ge_d = -g[:, :, 0] * s[:, None] + g[:, :, 1] * c[:, None]
            coeff = np.stack([ge_s, ge_d, g[:, :, 3]], axis=-1)
        else:
            coeff = np.stack([g[:, :, 0], g[:, :, 1], g[:, :, 3]], axis=-1)
        # keep the previous coefficients where inactive (no needless refactorisation)
        old = self._a.values[self._sc_arr].reshape(n, ROWS, 3)
        coeff = np.where(hp.active[:, None, None], coeff, old)
        self._set_corridor_coeffs(coeff)
        rhs = hp.h - np.einsum("krj,kj->kr", g, xr[1:])
        hi[self.r_c:self.r_s] = np.where(hp.active[:, None], rhs, np.inf).ravel()
        lo[self.r_c:self.r_s] = -np.inf

    # --- warm start -----------------------------------------------------------------------
    @staticmethod
    def _gather(blocks: list[tuple[int, int, int]], size: int, shift: float) -> _Maps:
        """Index arrays (i0, i1, f) that shift each (start, width, count) block by ``shift``."""
        i0 = np.arange(size)
        i1 = np.arange(size)
        f = np.zeros(size)
        for start, width, count in blocks:
            k = np.arange(count) + shift
            k0 = np.clip(np.floor(k).astype(int), 0, count - 1)
            k1 = np.clip(k0 + 1, 0, count - 1)
            fr = k - np.floor(k)
            sl = slice(start, start + width * count)
            i0[sl] = (start + width * k0[:, None] + np.arange(width)).ravel()
            i1[sl] = (start + width * k1[:, None] + np.arange(width)).ravel()
            f[sl] = np.repeat(fr, width)
        return i0.astype(np.intp), i1.astype(np.intp), f

    def _shift_maps(self, shift: float) -> tuple[_Maps, _Maps]:
        key = round(shift, 3)
        hit = self._shift_cache.get(key)
        if hit is None:
            n = self.n
            xm = self._gather([(self.ie, NX, n + 1), (self.iu, NU, n), (self.isl, 1, n)],
                              self.nz, key)
            ym = self._gather([(self.r_dyn, NX, n + 1), (self.r_u, NU, n), (self.r_v, 1, n),
                               (self.r_c, ROWS, n), (self.r_s, 1, n)], self.m, key)
            if len(self._shift_cache) > 64:
                self._shift_cache.clear()
            hit = (xm, ym)
            self._shift_cache[key] = hit
        return hit

    @staticmethod
    def _apply(v: F64, maps: _Maps) -> F64:
        i0, i1, f = maps
        return np.asarray((1.0 - f) * v[i0] + f * v[i1], dtype=np.float64)

    def _shift_x(self, z: F64, shift: float) -> F64:
        return self._apply(z, self._shift_maps(shift)[0])

    def _shift_y(self, y: F64, shift: float) -> F64:
        return self._apply(y, self._shift_maps(shift)[1])
