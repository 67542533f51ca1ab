"""Rolling MPC (Eqs. 10-16): a linearised unicycle tracked with one OSQP problem.

State x = [p_x, p_y, v, yaw], input u = [a, w] (Eq. 14). The QP is over the tracking error
relative to the reference horizon of :mod:`rqd.controllers.paths` and the input deviation from
its feed-forward, du = u - u_ref (so a circle pays R only for corrections, not for its own yaw
rate, and the steady offset of a naive ``||u||_R`` cost is gone):

    min  sum_{k=1}^{N-1} ||e_k||_Q^2 + ||e_N||_S^2 + sum_{k=0}^{N-1} ||du_k||_R^2
         + sum_k (rho s_k + rho s_k^2)                        (soft corridor, slack s_k >= 0)
    s.t. e_0 = e(measurement),  e_{k+1} = A_k e_k + B_k du_k,
         u_min <= u_ref,k + du_k <= u_max,  |v_ref,k + e_v,k| <= v_max,
         corridor rows G (x_ref,k + T_k e_k) - s_k <= h    (only while a corridor applies)

``formulation = "path"`` (default): e = [along-track, cross-track, v - v_ref, yaw - yaw_ref]
in the frame of the reference point. Linearised, e' = [e_v + w_r e_d, -w_r e_s + v_r e_psi,
da, dw], whose matrix depends only on (v_r, w_r): constant on a line or arc at constant speed,
so A's values are not touched (no KKT refactorisation) on such segments. ``"world"``:
e = x - x_ref in the world frame, Jacobian of Eq. 14 at the reference; its values rotate with
the reference yaw, so every step updates Ax and OSQP refactorises. Both are discretised
exactly for piecewise-constant (v_r, w_r) (matrix exponential, batched Taylor series).

Chosen by measurement of the OSQP step (``python -m rqd.bench.mpc``: closed-loop 0.25 m
circle at 0.18 m/s, 50 Hz loop, mocap-like noise, 10 s, this 2-core machine, per-step median /
closed-loop RMS, before the explicit step below existed):
N = 20: path frame 162 us / 0.652 mm (109 us / 0.649 mm unpolished), world frame 289 us /
0.647 mm; N = 50: 310 us / 0.581 mm (206 us / 0.579 mm) vs 545 us / 0.578 mm. Same tracking,
the path frame about 1.8x faster (no refactorisation on arcs), so it is the default. In the
same run CasADi Opti + IPOPT on the nonlinear model took 2917 us (N = 20) and 5312 us
(N = 50), RMS 0.619 / 0.564 mm; TinyMPC (one time-invariant model) 38 / 62 us, RMS 0.70 mm.

Solver settings (by the same measurement): eps 1e-3 with polishing (polish refines onto the
active set, so answers match a 1e-10 reference solve to < 1e-4, and warm starts from the
polished point need ~15-20 iterations), rho = 1 with adaptive rho, check_termination = 5.
A corridor's rows are soft (slack s_k >= 0, cost rho s + rho s^2 with rho =
``corridor_weight``, an exact penalty), and the reference is pulled into the corridor
(:func:`rqd.controllers.corridor.project_reference`) so the QP does not fight its own rows.

Explicit step: while no input or speed bound is active the QP is an equality-constrained
least-squares problem (the plain QP has q = 0 and the dynamics' right-hand side is
[e_0, 0, ..., 0]), so its exact minimiser and the dynamics' multipliers are linear maps of the
measured error, z = Z e_0, y = Y e_0. (Z, Y) come from one banded LU of the KKT system (its
stage-wise ordering has bandwidth ~14), made once the dynamics have stayed the same for two
steps and kept while they do: on a line or arc at constant speed in the path frame, never in
the world frame on an arc. Each step then computes z, checks every bound row (they are unit
rows on du_k and e_v,k), and answers at once if all hold: that z minimises over a larger set,
so it is the QP's exact answer, closer to the optimum than an eps-terminated OSQP solve (the
test of independent solves uses the Riccati LQ answer for exactly this case). Otherwise, or
with corridor rows in the problem, OSQP solves as below, warm-started from the last answer of
either kind. Status.iterations is 0 for an explicit step (``explicit_steps`` counts them).
Measured (``python -m rqd.bench.mpc``, 10 s, the same loaded 2-core machine, peers side by
side): 94 % of the circle's steps explicit, median 54 us at N = 20 and 59 us at N = 50 (was
~210 / ~390 us in a run of the OSQP-only code beside the same peers), RMS 0.652 / 0.580 mm
against IPOPT's 0.619 / 0.564 mm.

``cost = "paper"`` solves Eq. 16 as printed instead: Q and S on the position errors only and
R on the input itself, ||u_ref + du||_R (a linear term 2 R u_ref on du, set every step, so
OSQP always solves). On a circle the yaw rate the path needs then costs R, and the optimum
trades a steady cross-track offset for it: the figure exp5 reports beside ours.

Yaw errors are wrapped to [-pi, pi). Two problems are built once, each of fixed sparsity: the
plain one, and the same plus the corridor rows and slacks, solved only while some corridor row
applies over the horizon (a far-away or absent corridor costs nothing: the rows used to be
always present, set to +-inf). Each step sends only the bounds (plus A's values when they
changed) through the OSQP extension's own handle, and warm-starts from the previous primal and
dual solution shifted by the elapsed time (the plain problem is a prefix of the other, so a
solution carries over either way). Polishing off (``controllers.mpc.polish = false``) takes
the N = 20 step from ~150 to ~100 us here with the same closed-loop RMS; the command then
matches a tight solve to ~1e-3 instead of 1e-4 (tests/test_mpc.py). ``compute`` never raises: on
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
import scipy.linalg as sla
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from rqd.config.controllers import Mpc as MpcConfig
from rqd.config.vehicle import Vehicle
from rqd.controllers.base import Status
from rqd.controllers.corridor import ROWS, CorridorSpec, halfplanes, project_reference
from rqd.controllers.paths import Horizon

F64 = NDArray[np.float64]
_Maps = tuple[NDArray[np.intp], NDArray[np.intp], F64, F64]  # gather indices, weights
NX, NU = 4, 2
_GOOD = ("solved", "solved inaccurate")
OSQP_INF = 1e30  # OSQP_INFTY: OSQP treats bounds at or beyond it as absent
SOLVER_RHO = 1.0  # OSQP initial step size: fewest iterations in the closed-loop benchmark

# structural non-zeros of A_k (rows 0-1 full, rows 2-3 diagonal) and B_k
_A_PAT = [(0, 0), (0, 1), (0, 2), (0, 3), (1, 0), (1, 1), (1, 2), (1, 3), (2, 2), (3, 3)]
_B_PAT = [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0), (3, 1)]
_AI, _AJ = np.array([p[0] for p in _A_PAT]), np.array([p[1] for p in _A_PAT])
_BI, _BJ = np.array([p[0] for p in _B_PAT]), np.array([p[1] for p in _B_PAT])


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


def tracking_error(x: F64, x_ref: F64, formulation: str) -> F64:
    """Error state of measurement x against reference state x_ref (both [p_x, p_y, v, yaw]):
    [along, cross, v, yaw] in the reference's frame ("path") or x - x_ref ("world"), with the
    yaw error wrapped to [-pi, pi)."""
    px, py, v, yaw = x.tolist()
    rx, ry, rv, ryaw = x_ref.tolist()
    dx, dy = px - rx, py - ry
    dpsi = (yaw - ryaw + math.pi) % (2 * math.pi) - math.pi
    if formulation == "path":
        c0, s0 = math.cos(ryaw), math.sin(ryaw)
        return np.array([c0 * dx + s0 * dy, -s0 * dx + c0 * dy, v - rv, dpsi])
    return np.array([dx, dy, v - rv, dpsi])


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


class _Layout:
    """Where each block sits in the decision vector z and the constraint rows, horizon n.

    z = [e_0..e_N (NX each), du_0..du_{N-1} (NU each), s_1..s_N (corridor variant only)];
    rows = [dynamics (NX (N+1)), input bounds (NU N), speed bounds (N),
            corridor half-planes (ROWS N) and s_k >= 0 (N) (corridor variant only)].
    The plain variant is a prefix of the corridor one in both z and rows, so a solution moves
    between them by truncating or zero-padding.
    """

    def __init__(self, n: int) -> None:
        self.n = n
        self.ie = 0  # first e_k in z
        self.iu = NX * (n + 1)  # first du_k
        self.isl = self.iu + NU * n  # first slack
        self.r_u = NX * (n + 1)  # first input-bound row
        self.r_v = self.r_u + NU * n  # first speed-bound row
        self.r_c = self.r_v + n  # first corridor row
        self.r_s = self.r_c + ROWS * n  # first slack row

    def nz(self, corridor: bool) -> int:
        return self.isl + (self.n if corridor else 0)

    def m(self, corridor: bool) -> int:
        return self.r_s + self.n if corridor else self.r_c


class _Qp:
    """One OSQP problem of fixed sparsity: the tracking QP, plus (``corridor``) the soft
    corridor rows and their slacks. Values of A, l and u change; the structure never does."""

    def __init__(self, cfg: MpcConfig, lay: _Layout, corridor: bool,
                 settings: dict[str, float | int | bool]) -> None:
        n = lay.n
        self.lay = lay
        self.corridor = corridor
        self.nz, self.m = lay.nz(corridor), lay.m(corridor)
        a = _Csc((self.m, self.nz))
        ones: list[int] = []  # slots of +1 (identity on e_{k+1}, bounds rows)
        for i in range(NX):
            ones.append(a.add(i, lay.ie + i))
        sa: list[list[int]] = []  # slots of -A_k
        sb: list[list[int]] = []  # slots of -B_k
        for k in range(n):
            r0 = NX * (k + 1)
            sa.append([a.add(r0 + i, lay.ie + NX * k + j) for i, j in _A_PAT])
            ones += [a.add(r0 + i, lay.ie + NX * (k + 1) + i) for i in range(NX)]
            sb.append([a.add(r0 + i, lay.iu + NU * k + j) for i, j in _B_PAT])
        for k in range(n):
            ones += [a.add(lay.r_u + NU * k + j, lay.iu + NU * k + j) for j in range(NU)]
            ones.append(a.add(lay.r_v + k, lay.ie + NX * (k + 1) + 2))
        sc: list[list[int]] = []  # corridor coefficients on e_{k+1}: (px, py, psi) per row
        minus: list[int] = []  # slots of -s_k in the corridor rows
        if corridor:
            for k in range(n):
                slots = []
                for r in range(ROWS):
                    row = lay.r_c + ROWS * k + r
                    slots += [a.add(row, lay.ie + NX * (k + 1) + j) for j in (0, 1, 3)]
                    minus.append(a.add(row, lay.isl + k))
                sc.append(slots)
                ones.append(a.add(lay.r_s + k, lay.isl + k))
        a.freeze()
        a.values[ones] = 1.0
        a.values[minus] = -1.0
        self.a = a
        self.sa, self.sb = np.asarray(sa), np.asarray(sb)
        self.sc = np.asarray(sc, dtype=np.intp).reshape(n if corridor else 0, ROWS * 3)
        # cost (the paper's Eq. 16: position-only Q and S, R on u itself: see set_input_cost)
        self.paper = cfg.cost == "paper"
        qw = (cfg.q[0], cfg.q[1], 0.0, 0.0) if self.paper else cfg.q
        sw = (cfg.s[0], cfg.s[1], 0.0, 0.0) if self.paper else cfg.s
        self.r2 = 2.0 * np.asarray(cfg.r, dtype=float)
        pdiag = np.zeros(self.nz)
        for k in range(1, n):
            pdiag[lay.ie + NX * k: lay.ie + NX * (k + 1)] = qw
        pdiag[lay.ie + NX * n: lay.ie + NX * (n + 1)] = sw
        pdiag[lay.iu: lay.isl] = np.tile(cfg.r, n)
        q = np.zeros(self.nz)
        if corridor:
            pdiag[lay.isl:] = cfg.corridor_weight
            q[lay.isl:] = cfg.corridor_weight
        self.p = sp.diags(2.0 * pdiag, format="csc")
        self.q = q
        self.l = np.zeros(self.m)
        self.u = np.zeros(self.m)
        if corridor:
            self.l[lay.r_c:lay.r_s] = -OSQP_INF
            self.u[lay.r_c:] = OSQP_INF
        self.dyn_version = -1  # which dynamics A's values hold (-1: placeholders)
        self.a_dirty = True
        self.prev_ax: F64 | None = None
        wrapper = osqp.OSQP()
        wrapper.setup(self.p, self.q, a.matrix(), self.l, self.u, **settings)
        # osqp.OSQP's update() and solve() add ~30 us of Python per step (a namespace of every
        # info field, constant look-ups, clipping to OSQP_INFTY): the bounds here are kept
        # within +-OSQP_INF and the extension's solver handle is called directly
        self._wrapper = wrapper
        self._h = wrapper._solver
        self._shift_cache: dict[float, tuple[_Maps, _Maps]] = {}
        # the bound rows as views (filled in place every step)
        self.lo_u = self.l[lay.r_u:lay.r_v].reshape(n, NU)
        self.hi_u = self.u[lay.r_u:lay.r_v].reshape(n, NU)
        self.lo_v = self.l[lay.r_v:lay.r_c]
        self.hi_v = self.u[lay.r_v:lay.r_c]
        self.lo_b = self.l[lay.r_u:lay.r_c]
        self.hi_b = self.u[lay.r_u:lay.r_c]
        # z's entries the input and speed rows select (those rows are unit rows): du_k, e_v,k+1
        self.bound_z = np.concatenate([np.arange(lay.iu, lay.isl),
                                       lay.ie + NX * np.arange(1, n + 1) + 2]).astype(np.intp)
        self.n_eq = NX * (n + 1)  # the dynamics rows (l == u)

    def explicit_maps(self) -> tuple[F64, F64]:
        """(Z (nz, NX), Y (n_eq, NX)): the minimiser of the QP without its inequality rows
        and the dynamics rows' multipliers (OSQP's sign: P z + A'y = 0), as linear maps of
        e_0. Only for the plain QP, whose q is 0 and whose equality right-hand side is
        [e_0, 0, ..., 0]. The equality-constrained KKT system [[P, A_eq'], [A_eq, 0]] ordered
        stage by stage (y_k, e_k, du_k) is banded (bandwidth ~14), so one banded LU solves it
        in O(N) (~0.1-0.3 ms, once per stretch of constant dynamics)."""
        lay, n, n_eq, nz = self.lay, self.lay.n, self.n_eq, self.nz
        stage = 2 * NX + NU
        pos_z = np.empty(nz, dtype=np.intp)
        k = np.arange(n + 1)
        pos_z[lay.ie:lay.iu] = (stage * k[:, None] + NX + np.arange(NX)).ravel()
        pos_z[lay.iu:lay.isl] = (stage * k[:n, None] + 2 * NX + np.arange(NU)).ravel()
        pos_y = (stage * k[:, None] + np.arange(NX)).ravel().astype(np.intp)
        rows = np.asarray(self.a.rows)
        cols = np.asarray(self.a.cols)
        eq = rows < n_eq
        pi = pos_y[rows[eq]]
        pj = pos_z[cols[eq]]
        vals = self.a.values[eq]
        dim = nz + n_eq
        pd = self.p.diagonal()
        ii = np.concatenate([pos_z, pi, pj])
        jj = np.concatenate([pos_z, pj, pi])
        vv = np.concatenate([pd, vals, vals])
        bw = int(np.max(np.abs(ii - jj)))
        ab = np.zeros((2 * bw + 1, dim))
        np.add.at(ab, (bw + ii - jj, jj), vv)
        rhs = np.zeros((dim, NX))
        rhs[pos_y[:NX], np.arange(NX)] = 1.0
        sol = sla.solve_banded((bw, bw), ab, rhs, check_finite=False)
        return np.ascontiguousarray(sol[pos_z]), np.ascontiguousarray(sol[pos_y])

    def set_dynamics(self, a_d: F64, b_d: F64, version: int) -> None:
        """Load (A_k, B_k) into the equality rows (as -A_k, -B_k)."""
        self.a.values[self.sa] = -a_d[:, _AI, _AJ]
        self.a.values[self.sb] = -b_d[:, _BI, _BJ]
        self.dyn_version = version
        self.a_dirty = True

    def set_corridor_coeffs(self, coeff: F64) -> None:
        """Load the corridor rows' coefficients on (e_s, e_d, e_psi), shape (n, ROWS, 3)."""
        self.a.values[self.sc] = coeff.reshape(self.lay.n, -1)
        self.a_dirty = True

    def corridor_coeffs(self) -> F64:
        """The corridor rows' current coefficients, shape (n, ROWS, 3)."""
        return self.a.values[self.sc].reshape(self.lay.n, ROWS, 3)

    def set_input_cost(self, ur: F64) -> None:
        """The paper's ||u_ref + du||_R: its linear term 2 R u_ref on du (the rest is
        du' R du, already in P, and a constant)."""
        self.q[self.lay.iu:self.lay.isl] = (self.r2 * ur).ravel()

    def push(self) -> None:
        """Send this step's bounds (and A's values, when they changed) to OSQP."""
        self._h.update_data_vec(q=self.q if self.paper else None, l=self.l, u=self.u)
        if self.a_dirty:
            self.a_dirty = False
            ax = self.a.csc_data()
            if self.prev_ax is None or not np.array_equal(ax, self.prev_ax):
                self._h.update_data_mat(P_x=None, P_i=None, A_x=ax, A_i=None)
                self.prev_ax = ax

    def solve(self) -> tuple[str, int, float, F64, F64]:
        """(status, iterations, solver time [s], x, y) of one OSQP solve."""
        h = self._h
        h.solve()
        info, sol = h.info, h.solution
        return (str(info.status), int(info.iter), float(info.solve_time + info.update_time),
                sol.x, sol.y)

    def matrix(self) -> sp.csc_matrix:
        return self.a.matrix()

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
        return i0.astype(np.intp), i1.astype(np.intp), 1.0 - f, f

    def _shift_maps(self, shift: float) -> tuple[_Maps, _Maps]:
        key = round(shift, 3)
        hit = self._shift_cache.get(key)
        if hit is None:
            lay, n = self.lay, self.lay.n
            xb = [(lay.ie, NX, n + 1), (lay.iu, NU, n)]
            yb = [(0, NX, n + 1), (lay.r_u, NU, n), (lay.r_v, 1, n)]
            if self.corridor:
                xb.append((lay.isl, 1, n))
                yb += [(lay.r_c, ROWS, n), (lay.r_s, 1, n)]
            hit = (self._gather(xb, self.nz, key), self._gather(yb, self.m, key))
            if len(self._shift_cache) > 64:
                self._shift_cache.clear()
            self._shift_cache[key] = hit
        return hit

    def warm_start(self, x: F64, y: F64, shift: float) -> None:
        """Warm-start from a previous (x, y) of either variant, moved ``shift`` steps on."""
        xm, ym = self._shift_maps(shift)
        self._h.warm_start(_apply(_fit(x, self.nz), xm), _apply(_fit(y, self.m), ym))


def _fit(v: F64, size: int) -> F64:
    """v truncated or zero-padded to ``size`` (the variants share their leading blocks)."""
    if v.shape[0] >= size:
        return v[:size]
    return np.concatenate([v, np.zeros(size - v.shape[0])])


def _apply(v: F64, maps: _Maps) -> F64:
    i0, i1, g, f = maps  # g = 1 - f
    return np.asarray(g * v[i0] + f * v[i1], dtype=np.float64)


class RollingMpc:
    """The rolling MPC controller: ``reset(state)``, ``compute(measurement, horizon, t)``.

    measurement: [p_x, p_y, v, yaw] [m, m, m/s, rad]; reference: a :class:`Horizon` with
    N + 1 states at the configured dt. Returns (:class:`MpcCommand`, :class:`Status`).
    Two QPs of fixed sparsity: without corridor rows (no corridor set, or none of its rows
    applies over this horizon) and with them; warm starts carry over between the two.
    """

    def __init__(self, cfg: MpcConfig, vehicle: Vehicle, corridor_margin: float = 0.005,
                 corridor_lead_in: float = 0.4, **solver_settings: float | int | bool) -> None:
        """Corridor margin and lead-in [m] from ``controllers.corridor``; ``solver_settings``
        override OSQP settings (e.g. eps_abs for a reference solve)."""
        self.corridor_lead_in = corridor_lead_in
        self.cfg = cfg
        self._umax = np.array([cfg.accel_max, cfg.yaw_rate_max])
        self.vehicle = vehicle
        self.corridor_margin = corridor_margin
        self.corridor: CorridorSpec | None = None
        self.n = n = cfg.horizon
        lay = _Layout(n)
        self.lay = lay
        self.ie, self.iu, self.isl = lay.ie, lay.iu, lay.isl
        settings: dict[str, float | int | bool] = dict(
            verbose=False, eps_abs=cfg.eps_abs, eps_rel=cfg.eps_rel, max_iter=cfg.max_iter,
            time_limit=cfg.time_limit, polishing=cfg.polish, warm_starting=True,
            adaptive_rho_interval=25, check_termination=5, rho=SOLVER_RHO)
        settings.update(solver_settings)
        self._plain = _Qp(cfg, lay, False, settings)
        self._with_corridor = _Qp(cfg, lay, True, settings)
        self._qp = self._plain
        # placeholders: nominal (v, w) = 0 dynamics
        a_d, b_d = error_dynamics(np.zeros(n), np.zeros(n), np.zeros(n), cfg.dt,
                                  cfg.formulation)
        self._dyn = (a_d, b_d)
        self._dyn_version = 0
        self._neg_umax = -self._umax
        # the plain QP's explicit solution (see _explicit), valid for the dynamics of _exp_key
        self._exp_key: bytes | None = None
        self._exp_maps: tuple[F64, F64] | None = None
        self.explicit_steps = 0
        """Steps answered by the explicit solution (no bound active), for benchmarks."""
        self.reset(None)

    # --- interface ------------------------------------------------------------------------
    def set_corridor(self, corridor: CorridorSpec | None) -> None:
        """Hold the vehicle inside ``corridor`` (None: no corridor)."""
        self.corridor = corridor

    def reset(self, state: ArrayLike | None) -> None:
        """Forget the previous solution (next solve starts cold)."""
        self._prev_x: F64 | None = None
        self._prev_y: F64 | None = None
        self._prev_t: float | None = None
        self._dyn_key = b""  # the reference values the dynamics were computed for
        self._prev_plan: F64 | None = None
        self._prev_speed = 0.0

    @property
    def _prev_ax(self) -> F64 | None:
        """A's values last sent to OSQP for the QP in use (for tests of refactorisation)."""
        return self._qp.prev_ax

    def qp(self) -> tuple[sp.csc_matrix, F64, sp.csc_matrix, F64, F64]:
        """(P, q, A, l, u) of the last step's QP (for independent checks)."""
        qp = self._qp
        return qp.p, qp.q.copy(), qp.matrix(), qp.l.copy(), qp.u.copy()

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
        bad = self._check_input(x, ref, t, t0)
        if bad is not None:
            return bad
        xr, ur = ref.x, ref.u
        if self.corridor is not None:
            xr = project_reference(self.corridor, self.vehicle, self.corridor_margin, xr,
                                   self.corridor_lead_in)
        e0 = tracking_error(x, xr[0], self.cfg.formulation)
        key, steady = self._update_dynamics(xr, ur)
        qp = self._select_qp(xr)
        if qp.dyn_version != self._dyn_version:
            qp.set_dynamics(*self._dyn, self._dyn_version)
        self._set_bounds(qp, e0, xr, ur)
        sol = None if qp.corridor or qp.paper else self._explicit(qp, key, steady, e0)
        if sol is not None:
            z, y = sol
            status, iters, stime = "solved", 0, time.perf_counter() - t0
        else:
            status, iters, stime, z, y = self._iterate(qp, t)
            if status not in _GOOD or z.shape != (qp.nz,) or not np.isfinite(z).all():
                return self._failed(float(x[2]), status, stime, iters, t, t0)
        self._prev_x = z
        self._prev_y = y
        self._prev_t = t
        return self._command(qp, z, e0, xr, ur, status, stime, iters)

    def _check_input(self, x: F64, ref: Horizon, t: float,
                     t0: float) -> tuple[MpcCommand, Status] | None:
        """The braking answer to a non-finite measurement or time [s] or a malformed
        reference, else None."""
        n = self.n
        if not (all(map(math.isfinite, x.tolist())) and math.isfinite(t)):
            return self._brake(float(x[2]) if math.isfinite(x[2]) else 0.0,
                               "bad input: measurement or time not finite", t0)
        if (ref.x.shape != (n + 1, NX) or ref.u.shape != (n, NU)
                or not (np.isfinite(ref.x).all() and np.isfinite(ref.u).all())):
            return self._brake(float(x[2]), f"bad input: reference must be {n + 1} finite "
                                            f"states and {n} inputs", t0)
        return None

    def _update_dynamics(self, xr: F64, ur: F64) -> tuple[bytes, bool]:
        """Rebuild the error dynamics when the reference changed them; (their key, whether
        they are the previous step's)."""
        cfg, n = self.cfg, self.n
        # dynamics: they depend on (v_r, w_r) in the path frame, (v_r, yaw_r) in the world one
        key = xr[:n, 2].tobytes() + (ur[:, 1] if cfg.formulation == "path"
                                     else xr[:n, 3]).tobytes()
        steady = key == self._dyn_key  # same dynamics as the previous step
        if not steady:
            self._dyn = error_dynamics(xr[:n, 2], ur[:, 1], xr[:n, 3], cfg.dt, cfg.formulation)
            self._dyn_version += 1
            self._dyn_key = key
        return key, steady

    def _set_bounds(self, qp: _Qp, e0: F64, xr: F64, ur: F64) -> None:
        """The QP's bounds for this step: the initial error e0, the inputs and the speeds
        around the reference (and the paper formulation's linear input cost)."""
        cfg = self.cfg
        lo, hi = qp.l, qp.u
        lo[0:NX] = e0
        hi[0:NX] = e0
        np.subtract(self._neg_umax, ur, out=qp.lo_u)
        np.subtract(self._umax, ur, out=qp.hi_u)
        np.subtract(-cfg.speed_max, xr[1:, 2], out=qp.lo_v)
        np.subtract(cfg.speed_max, xr[1:, 2], out=qp.hi_v)
        if qp.paper:
            qp.set_input_cost(ur)  # a linear cost term: the explicit step assumes none

    def _iterate(self, qp: _Qp, t: float) -> tuple[str, int, float, F64, F64]:
        """OSQP on the pushed QP, warm-started from the previous step's solution shifted to
        time t [s]: (status, iterations, solve time [s], z, y)."""
        qp.push()
        if (self._prev_x is not None and self._prev_t is not None
                and self._prev_y is not None):
            qp.warm_start(self._prev_x, self._prev_y,
                          max(0.0, (t - self._prev_t) / self.cfg.dt))
        return qp.solve()

    def _failed(self, speed: float, status: str, stime: float, iters: int, t: float,
                t0: float) -> tuple[MpcCommand, Status]:
        """A failed solve's answer: the previous plan while it is young, else brake from
        speed [m/s]."""
        held = self._previous_plan(t)
        if held is not None:
            return held, Status(ok=False, reason=f"solver: {status}; holding previous plan",
                                solve_time_s=stime, iterations=iters)
        cmd, st = self._brake(speed, f"solver: {status}; braking", t0)
        return cmd, Status(ok=False, reason=st.reason, solve_time_s=stime, iterations=iters)

    def _command(self, qp: _Qp, z: F64, e0: F64, xr: F64, ur: F64, status: str,
                 stime: float, iters: int) -> tuple[MpcCommand, Status]:
        """The command and status from the solution z: the plan's first input, the predicted
        speed and the bounds that bind."""
        cfg, n, lay = self.cfg, self.n, self.lay
        du = z[lay.iu:lay.isl].reshape(n, NU)
        plan = np.minimum(np.maximum(ur + du, self._neg_umax), self._umax)
        pl = plan[:2].tolist() if n > 1 else [plan[0].tolist()]
        a_cmd, w_cmd = pl[0]
        self._prev_plan = plan
        v1 = min(max(float(xr[1, 2] + z[lay.ie + NX + 2]), -cfg.speed_max), cfg.speed_max)
        self._prev_speed = v1
        e0l = e0.tolist()
        reason = "ok" if status == "solved" else f"solver: {status}"
        yaw_acc = (pl[1][1] - w_cmd) / cfg.dt if n > 1 else 0.0
        return (MpcCommand(accel=a_cmd, yaw_rate=w_cmd, speed=v1, yaw_accel=yaw_acc,
                           error=(e0l[0], e0l[1], e0l[2], e0l[3]),
                           plan=plan),
                Status(ok=True, reason=reason, solve_time_s=stime, iterations=iters,
                       saturated=self._saturated(qp, z, a_cmd, w_cmd, v1)))

    def _saturated(self, qp: _Qp, z: F64, a_cmd: float, w_cmd: float,
                   v1: float) -> tuple[str, ...]:
        """The limits the command binds: acceleration a_cmd [m/s^2], yaw rate w_cmd [rad/s],
        speed v1 [m/s], the corridor (a slack of z above zero)."""
        cfg = self.cfg
        sat: list[str] = []
        if abs(a_cmd) >= cfg.accel_max * (1 - 1e-3):
            sat.append("accel")
        if abs(w_cmd) >= cfg.yaw_rate_max * (1 - 1e-3):
            sat.append("yaw_rate")
        if abs(v1) >= cfg.speed_max * (1 - 1e-3):
            sat.append("speed")
        if qp.corridor and float(np.max(z[self.lay.isl:])) > 1e-4:
            sat.append("corridor")
        return tuple(sat)

    def _explicit(self, qp: _Qp, key: bytes, steady: bool,
                  e0: F64) -> tuple[F64, F64] | None:
        """The plain QP's exact answer when none of its bounds is active, else None.

        Without the inequality rows the QP is an equality-constrained least-squares problem
        whose minimiser (and multipliers) are linear in e_0: z = Z e_0, y = Y e_0. If that z
        satisfies every input and speed bound it is also the minimiser with them (it
        minimises over a larger set), so no iteration is needed: this is the common case
        while tracking. (Z, Y) cost one banded LU (:meth:`_Qp.explicit_maps`), made once the
        dynamics have stayed the same for two steps (a line or arc at constant speed in the
        path frame; in the world frame only on a line, its dynamics turn with the reference on
        an arc) and kept while they stay so."""
        if key != self._exp_key:
            if not steady:
                return None
            self._exp_maps = qp.explicit_maps()
            self._exp_key = key
        maps = self._exp_maps
        if maps is None:
            return None
        z = maps[0] @ e0
        zb = z[qp.bound_z]
        if not ((qp.lo_b <= zb).all() and (zb <= qp.hi_b).all()):
            return None
        y = np.zeros(qp.m)
        y[:qp.n_eq] = maps[1] @ e0
        self.explicit_steps += 1
        return z, y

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

    def _select_qp(self, xr: F64) -> _Qp:
        """The QP for this step, its corridor rows filled in when it has them."""
        if self.corridor is None:
            self._qp = self._plain
            return self._qp
        hp = halfplanes(self.corridor, self.vehicle, self.corridor_margin, xr[1:])
        if not hp.active.any():
            # no row applies over this horizon: the rows would all be +-inf, so leave them out
            self._qp = self._plain
            return self._qp
        qp = self._qp = self._with_corridor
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
        coeff = np.where(hp.active[:, None, None], coeff, qp.corridor_coeffs())
        qp.set_corridor_coeffs(coeff)
        rhs = hp.h - np.einsum("krj,kj->kr", g, xr[1:])
        lay = self.lay
        qp.u[lay.r_c:lay.r_s] = np.where(hp.active[:, None], rhs, OSQP_INF).ravel()
        return qp


def rollout(start: ArrayLike, plan: ArrayLike, dt: float) -> F64:
    """(N+1, 2) positions [m] the unicycle reaches from ``start`` [x, y, v, yaw] under the
    planned inputs ``plan`` (N, 2) [a, w], step ``dt`` [s], by forward Euler steps: the MPC's
    predicted horizon, to draw."""
    x, y, v, yaw = (float(q) for q in np.asarray(start, dtype=float).reshape(NX))
    u = np.asarray(plan, dtype=float).reshape(-1, NU)
    out = np.empty((u.shape[0] + 1, 2))
    out[0] = x, y
    for k, (a, w) in enumerate(u.tolist()):
        x += v * math.cos(yaw) * dt
        y += v * math.sin(yaw) * dt
        v += a * dt
        yaw += w * dt
        out[k + 1] = x, y
    return out
