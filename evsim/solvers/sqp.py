"""Sequential quadratic programming with PIQP: the exact method for every welfare problem.

Variables: every EV's power in the slots of its window, its unmet energy ``u``, the station
load ``P_l`` and (with storage) the storage power ``P_s``. The objective is the rate form of
`evsim.formulation` (welfare / dt, so that the balance multipliers are prices in c/kWh)::

    min  - sum f_i,tau w_i log(1 + p_i,tau) + sum_tau (a g_tau^2 + b_tau g_tau)
         + rho sum_tau (x_tau - x_ref)^2 + (pi / dt) sum_i u_i,        g = P_l - P_s
    s.t. eta_i dt sum_tau f_i,tau p_i,tau + u_i = e_i            (energy, one row per EV)
         sum_i p_i,tau - P_l,tau = 0                             (balance; multiplier = price)
         g_tau >= g_min,  0 <= x_0 - delta dt sum_{j<=tau} P_s,j <= capacity
         p_min <= p <= p_max, u >= 0, P_l_min <= P_l <= P_l_max, P_s_min <= P_s <= P_s_max
         sum_i c_k,i p_i,tau <= limit_k,tau                      (node limits, `evsim.network`;
                                                                  multiplier: congestion price)

The log utility is handled exactly by sequential quadratic programming: at the current point
``p`` the utility is replaced by its second-order expansion (curvature ``w / (1 + p)^2``), the
QP is solved with PIQP's sparse solver (`evsim.solvers.piqp_qp.ParametricQP`: pattern fixed,
only values updated, the one retry policy), and a line
search on the true objective takes the step. Every iterate after the first is feasible, and at
the fixed point the QP's multipliers are the true problem's: the balance multipliers are the
prices ``lambda_tau = 2 a g_tau + b_tau`` (+ storage terms).

The windows are general (``start_i <= tau < end_i``), so the same code solves one MPC slot
problem (``start = 0``) and the whole day with perfect foresight.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp

from evsim.errors import ProblemError, SolverError
from evsim.formulation import storage_qp_blocks
from evsim.network import NodeLimits
from evsim.solvers.piqp_qp import QP, ParametricQP, QPResult, SolverStatus
from evsim.solvers.problem import SolveOptions, WelfareProblem, WelfareSolution

__all__ = ["solve_welfare_sqp"]


class _Structure:
    """Index maps and constant matrices of the QP; only the utility's curvature changes."""

    def __init__(self, wp: WelfareProblem):
        n, H = wp.n_ev, wp.horizon
        self.wp = wp
        rows, cols = np.nonzero(wp.mask)
        self.ev_of, self.tau_of = rows, cols
        self.f_m = wp.weights[rows, cols]  # share of the slot each entry is planned for
        m = rows.size
        self.m = m
        st = wp.storage
        self.ns = H if st is not None else 0
        self.i_u = m
        self.i_l = m + n
        self.i_s = m + n + H
        self.nz = m + n + H + self.ns
        self.A, self.beq = self._equalities()
        blocks, c, g_rows, lower, upper = self._objective_and_storage_rows()
        h_l, h_u = np.concatenate(lower), np.concatenate(upper)
        keep = np.isfinite(h_l) | np.isfinite(h_u)  # export allowed: no row g >= -inf (PIQP warns of it)
        G = sp.vstack(g_rows, format="csc")[np.flatnonzero(keep)].tocsc()
        h_l, h_u = h_l[keep], h_u[keep]
        self.i_nodes = G.shape[0]  # the node rows come last
        if wp.nodes is not None:
            G, h_l, h_u = self._node_rows(wp.nodes, H, G, h_l, h_u)
        self.G, self.h_l, self.h_u = G, h_l, h_u
        # utility curvature on the diagonal of the p block comes first, so its values are a prefix
        self.P_r = np.concatenate([np.arange(m), *blocks[0]])
        self.P_c = np.concatenate([np.arange(m), *blocks[1]])
        self.P_const = np.concatenate(blocks[2]) if blocks[2] else np.zeros(0)
        self.c_const = c
        lo = np.concatenate([wp.p_min_kw[rows], np.zeros(n), wp.p_l_min_kw,
                             np.full(self.ns, st.p_min_kw if st is not None else 0.0)])
        hi = np.concatenate([wp.p_max_kw[rows], np.full(n, np.inf), wp.p_l_max_kw,
                             np.full(self.ns, st.p_max_kw if st is not None else 0.0)])
        self.x_l, self.x_u = lo, hi
        self.w_m = wp.w[rows] * self.f_m  # utility weight of each entry
        early = wp.early_rate()
        self.early_m = early[rows, cols] if early is not None else 0.0

    def _equalities(self) -> tuple[sp.csc_matrix, np.ndarray]:
        """The equality rows: n energy rows (``sum eta dt f p + u = e``), then H balance rows
        (``sum p - P_l = 0``)."""
        wp, m = self.wp, self.m
        n, H = wp.n_ev, wp.horizon
        rows, cols = self.ev_of, self.tau_of
        e_rows = np.concatenate([rows, np.arange(n)])
        e_cols = np.concatenate([np.arange(m), self.i_u + np.arange(n)])
        e_vals = np.concatenate([wp.eta[rows] * wp.dt_h * self.f_m, np.ones(n)])
        b_rows = n + np.concatenate([cols, np.arange(H)])
        b_cols = np.concatenate([np.arange(m), self.i_l + np.arange(H)])
        b_vals = np.concatenate([np.ones(m), -np.ones(H)])
        A = sp.csc_matrix((np.concatenate([e_vals, b_vals]),
                           (np.concatenate([e_rows, b_rows]), np.concatenate([e_cols, b_cols]))),
                          shape=(n + H, self.nz))
        return A, np.concatenate([wp.e_kwh, np.zeros(H)])

    def _objective_and_storage_rows(self):
        """The Hessian's constant part (upper triangle, as (rows, cols, values) blocks), the
        constant linear term, and the inequality rows of ``g = P_l - P_s`` and of the storage's
        state of charge with their bounds."""
        wp = self.wp
        n, H, st = wp.n_ev, wp.horizon, wp.storage
        I = sp.identity(H, format="coo")
        blocks: tuple[list, list, list] = ([], [], [])

        def add(mat, r0, c0):
            mat = sp.coo_matrix(mat)
            blocks[0].append(mat.row + r0)
            blocks[1].append(mat.col + c0)
            blocks[2].append(mat.data)

        add(2 * wp.a_c_per_kw2h * I, self.i_l, self.i_l)
        c = np.zeros(self.nz)
        c[self.i_u:self.i_u + n] = wp.pi_rate * (1.0 if wp.unmet_weight is None else np.asarray(wp.unmet_weight))
        c[self.i_l:self.i_l + H] = wp.b_c_per_kwh
        g_rows = [sp.hstack([sp.csc_matrix((H, self.i_l)), sp.identity(H), sp.csc_matrix((H, self.ns))])]
        lower = [np.full(H, wp.g_min_kw)]
        upper = [np.full(H, np.inf)]
        if st is not None:
            sb = storage_qp_blocks(st, wp.a_c_per_kw2h, wp.b_c_per_kwh, wp.dt_h)
            add(sb.P[:H, H:], self.i_l, self.i_s)
            add(np.triu(sb.P[H:, H:]), self.i_s, self.i_s)
            c[self.i_s:] = sb.c_s
            g_rows = [sp.hstack([sp.csc_matrix((H, self.i_l)), sp.identity(H), -sp.identity(H)]),
                      sp.hstack([sp.csc_matrix((H, self.i_s)), sp.csc_matrix(sb.K)])]
            lower.append(np.full(H, st.x_kwh - st.capacity_kwh))
            upper.append(np.full(H, st.x_kwh))
        return blocks, c, g_rows, lower, upper

    def _node_rows(self, nodes: NodeLimits, H: int, G, h_l, h_u):
        """Append one row per node and slot that carries some entry (``node_rows``, flat
        ``k H + tau``): ``sum_m c_k,ev(m) p_m [tau(m) = tau] <= limit_k,tau``. A node without EVs
        in a slot has no row (an empty row stalls PIQP) and no price."""
        rc = nodes.row_coeff[:, self.ev_of]  # (K, m) each entry's coefficient on each node
        k_idx, m_idx = np.nonzero(rc)
        flat = k_idx * H + self.tau_of[m_idx]
        self.node_rows, rows = np.unique(flat, return_inverse=True)
        N = sp.csc_matrix((rc[k_idx, m_idx], (rows.reshape(-1), m_idx)), shape=(self.node_rows.size, self.nz))
        return (sp.vstack([G, N], format="csc"), np.concatenate([h_l, np.full(self.node_rows.size, -np.inf)]),
                np.concatenate([h_u, nodes.limit_kw.ravel()[self.node_rows]]))

    def P(self, p: np.ndarray) -> sp.csc_matrix:
        h = self.w_m / (1.0 + p) ** 2
        data = np.concatenate([h, self.P_const])
        mat = sp.csc_matrix((data, (self.P_r, self.P_c)), shape=(self.nz, self.nz))
        return mat

    def c(self, p: np.ndarray) -> np.ndarray:
        h = self.w_m / (1.0 + p) ** 2
        c = self.c_const.copy()
        c[:self.m] = -self.w_m / (1.0 + p) - h * p - self.early_m
        return c

    def objective(self, z: np.ndarray) -> float:
        """Welfare of a full variable vector [c] (the line search compares these)."""
        wp = self.wp
        P = np.zeros((wp.n_ev, wp.horizon))
        P[self.ev_of, self.tau_of] = np.maximum(z[:self.m], -1 + 1e-300)
        p_s = z[self.i_s:] if self.ns else np.zeros(wp.horizon)
        return wp.welfare_c(P, z[self.i_u:self.i_u + wp.n_ev], z[self.i_l:self.i_l + wp.horizon], p_s)


# requests below this are set aside (p = 0, the request unmet, at most pi * 1e-6 c per EV): energy
# rows whose feasible powers are that small stall PIQP's interior point (the rounding left of
# requests that a slot nearly met is of that size)
_NEGLIGIBLE_KWH = 1e-6
# the backtracking on the welfare along a step: it stops once the welfare does not fall by more
# than _ROUNDING of it, or the step is below _LEAST_STEP; a whole step below _CLOSE times the
# tolerance is solved once more
_ROUNDING, _LEAST_STEP, _CLOSE = 1e-14, 1e-6, 1e3


def solve_welfare_sqp(wp: WelfareProblem, options: SolveOptions | None = None) -> WelfareSolution:
    """Maximise welfare exactly (SQP on the log utility); raise `SolverError` on a failed QP.
    EVs whose request is negligible (``<= 1e-6 kWh``) are set aside: nothing planned, the request
    reported unmet, no energy multiplier (nan)."""
    options = SolveOptions() if options is None else options
    aside = (wp.e_kwh > 0) & (wp.e_kwh <= _NEGLIGIBLE_KWH)
    if not np.any(aside):
        return _solve(wp, options)
    sol = _solve(wp.rows(~aside), options)
    n, H = wp.n_ev, wp.horizon
    P, U, NU = np.zeros((n, H)), wp.e_kwh.copy(), np.full(n, np.nan)
    P[~aside], U[~aside], NU[~aside] = sol.p_kw, sol.u_kwh, sol.nu
    return dataclasses.replace(sol, p_kw=P, u_kwh=U, nu=NU, objective=wp.welfare_c(P, U, sol.p_l_kw, sol.p_s_kw))


def _solve(wp: WelfareProblem, options: SolveOptions) -> WelfareSolution:
    tol, max_iter, qp_max_iter = options.tol, options.max_iter, options.qp_max_iter
    eps_abs, eps_rel = options.eps_abs, options.eps_rel
    H = wp.horizon
    if H < 1:
        raise ProblemError("horizon must be >= 1")
    s = _Structure(wp)
    # start: each EV spreads its request evenly over its window (curvature point only)
    win = np.maximum(wp.end - wp.start, 1)
    p = np.clip(wp.e_kwh / (wp.eta * wp.dt_h * win), wp.p_min_kw, wp.p_max_kw)[s.ev_of]
    # every welfare problem is feasible by construction (u absorbs any request) and bounded:
    # infeasibility detection is off (`evsim.solvers.piqp_qp.configure`)
    qp = ParametricQP(QP(P=s.P(p), c=s.c(p), A=s.A, b=s.beq, G=s.G, h_l=s.h_l, h_u=s.h_u, x_l=s.x_l, x_u=s.x_u),
                      eps_abs=eps_abs, eps_rel=eps_rel, max_iter=qp_max_iter, assume_feasible=True)
    result = _qp_step(qp, s, wp, 1)
    z, y = result.x, result.y
    f = s.objective(z)
    converged = False
    it = 1
    for it in range(2, max_iter + 1):
        qp.update(P=s.P(z[:s.m]), c=s.c(z[:s.m]))  # same sparsity pattern
        result = _qp_step(qp, s, wp, it)
        z_qp, y = result.x, result.y
        d = z_qp - z
        step = float(np.max(np.abs(d[:s.m]), initial=0.0))
        scale = 1.0 + float(np.max(np.abs(z), initial=0.0))
        if step <= tol * scale:
            z = z_qp
            converged = True
            break
        t = 1.0
        while True:  # backtracking on the true (concave) welfare along the feasible segment
            z_t = z + t * d
            f_t = s.objective(z_t)
            if f_t >= f - _ROUNDING * max(1.0, abs(f)) or t < _LEAST_STEP:
                break
            t *= 0.5
        z, f = z_t, f_t
        if t == 1.0 and step <= _CLOSE * tol * scale:
            # the QP's optimum was accepted whole and barely moved: one more solve makes it exact
            continue
    return _solution(s, z, y, result.z_u, it=it, qp=qp, converged=converged)


def _qp_step(qp: ParametricQP, s: _Structure, wp: WelfareProblem, it: int) -> QPResult:
    """The QP of SQP step ``it``, solved; `SolverError` if PIQP did not solve it."""
    result = qp.solve()
    if result.status is not SolverStatus.SOLVED:
        raise SolverError(f"PIQP did not solve the centralised QP ({s.nz} variables, SQP step {it})",
                          status=result.status.value, slot=wp.slot, n_ev=wp.n_ev)
    return result


def _solution(s: _Structure, z: np.ndarray, y: np.ndarray, z_u: np.ndarray, *, it: int, qp: ParametricQP,
              converged: bool) -> WelfareSolution:
    """The welfare solution of the SQP's last iterate ``z`` with its QP's multipliers (``y`` of
    the equality rows, ``z_u`` of the upper bounds: the node limits' congestion prices)."""
    wp = s.wp
    n, H = wp.n_ev, wp.horizon
    P = np.zeros((n, H))
    P[s.ev_of, s.tau_of] = z[:s.m]
    p_l = z[s.i_l:s.i_l + H].copy()
    p_s = z[s.i_s:].copy() if s.ns else np.zeros(H)
    res = float(np.max(np.abs(P.sum(axis=0) - p_l), initial=0.0))
    node_price = None
    if wp.nodes is not None:
        flat = np.zeros(wp.nodes.n_nodes * H)
        flat[s.node_rows] = z_u[s.i_nodes:]
        node_price = flat.reshape(wp.nodes.n_nodes, H)
    return WelfareSolution(
        p_kw=P, u_kwh=z[s.i_u:s.i_u + n].copy(), p_l_kw=p_l, p_s_kw=p_s, price=y[n:].copy(),
        nu=y[:n].copy(), objective=s.objective(z), iterations=it, qp_iterations=qp.iterations,
        balance_residual_kw=res, converged=converged, retries=qp.retries, node_price=node_price,
    )
