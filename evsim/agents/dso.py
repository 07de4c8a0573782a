"""The DSO's (and its storage's) best response to a price vector.

Given prices ``lambda`` the DSO solves (rate form, `evsim.formulation`; welfare / dt)::

    max  sum_tau lambda_tau P_l,tau - a g_tau^2 - b_tau g_tau - rho sum_tau (x_tau - x_ref)^2
    s.t. P_l_min <= P_l <= P_l_max,  g = P_l - P_s >= g_min,  P_s_min <= P_s <= P_s_max,
         x_tau = x_tau-1 - delta dt P_s,tau,  0 <= x_tau <= capacity

Without storage the problem separates per slot: ``P_l = clip((lambda - b) / 2a, lo, P_l_max)``.
With storage it is a strictly convex QP, kept in ``[P_l; P_s; x]`` with the state of charge as
variables (`evsim.formulation.storage_qp`: every matrix banded), set up once per slot with PIQP's
sparse solver; between price rounds only its linear term changes. Its Jacobian ``dP_l/dlambda``
comes from the same banded KKT system with the active constraints held (a sparse LU).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from evsim.errors import SolverError
from evsim.formulation import dso_cost_rate, storage_penalty_rate, storage_qp
from evsim.market import SlotProblem, storage_trajectory
from evsim.solvers.piqp_qp import QP, ParametricQP, SolverStatus

__all__ = ["DsoResponse", "DsoAgent"]

_MODEL_ITER = 30  # projected Newton steps of `DsoAgent.clearing_prices` without storage
_MODEL_QP_EPS = (1e-9, 1e-10)  # PIQP's absolute and relative tolerances of its QP with storage


@dataclass(frozen=True, slots=True, eq=False)
class DsoResponse:
    p_l_kw: np.ndarray  # (H,)
    p_s_kw: np.ndarray  # (H,)
    value: float  # the DSO's local objective at its optimum
    jacobian: np.ndarray | None = None  # dP_l/dlambda, (H,) diagonal or (H, H), when asked for


class DsoAgent:
    """Answers price vectors for one slot problem (the QP is built once, in the constructor)."""

    def __init__(self, problem: SlotProblem, *, eps_abs: float = 1e-11, eps_rel: float = 1e-12):
        self.problem = problem
        H = problem.horizon
        self.lo = np.maximum(problem.p_l_min_kw, problem.g_min_kw)
        self.qp: ParametricQP | None = None
        if problem.storage is None:
            return
        st = problem.storage
        q = storage_qp(st, problem.a_c_per_kw2h, problem.b_c_per_kwh, problem.dt_h)
        I = sp.identity(H, format="csc")
        # g = P_l - P_s >= g_min (no row when export is allowed: PIQP warns of rows >= -inf)
        G = sp.hstack([I, -I, sp.csc_matrix((H, H))], format="csc") if np.isfinite(problem.g_min_kw) else None
        h_l = np.full(H, problem.g_min_kw) if G is not None else None
        h_u = np.full(H, np.inf) if G is not None else None
        x_l = np.concatenate([problem.p_l_min_kw, np.full(H, st.p_min_kw), np.zeros(H)])
        x_u = np.concatenate([problem.p_l_max_kw, np.full(H, st.p_max_kw), np.full(H, st.capacity_kwh)])
        self._c_sx = np.concatenate([q.c_s, q.c_x])
        self._P_coo, self._A_coo, self._G, self._x_l, self._x_u = q.P.tocoo(), q.A.tocoo(), G, x_l, x_u
        self.qp = ParametricQP(QP(P=q.P, c=np.concatenate([q.c_l, self._c_sx]), A=q.A, b=q.b, G=G, h_l=h_l,
                                  h_u=h_u, x_l=x_l, x_u=x_u),
                               eps_abs=eps_abs, eps_rel=eps_rel, assume_feasible=True)

    def respond(self, lam: np.ndarray, jacobian: bool = False) -> DsoResponse:
        """The offer for prices ``lam``; with ``jacobian`` also ``dP_l/dlambda`` at that point
        (diagonal ``1/2a`` on unclipped slots without storage; from the QP's active set with it)."""
        pb = self.problem
        lam = np.asarray(lam, dtype=np.float64)
        jac = None
        if self.qp is None:
            raw = (lam - pb.b_c_per_kwh) / (2.0 * pb.a_c_per_kw2h)  # marginal cost = lambda
            p_l = np.clip(raw, self.lo, pb.p_l_max_kw)
            p_s = np.zeros_like(p_l)
            if jacobian:
                jac = np.where((raw > self.lo) & (raw < pb.p_l_max_kw), 1.0 / (2.0 * pb.a_c_per_kw2h), 0.0)
        else:
            res = self.qp.solve(np.concatenate([pb.b_c_per_kwh - lam, self._c_sx]))
            if res.status is not SolverStatus.SOLVED:
                raise SolverError("PIQP did not solve the DSO + storage best response",
                                  status=res.status.value, slot=pb.slot, n_ev=pb.n_ev)
            H = pb.horizon
            p_l, p_s = res.x[:H].copy(), res.x[H:2 * H].copy()
            if jacobian:
                jac = self._qp_jacobian(res.x)
        return DsoResponse(p_l_kw=p_l, p_s_kw=p_s, value=self.value(lam, p_l, p_s), jacobian=jac)

    def _qp_jacobian(self, z: np.ndarray, tol: float = 1e-7) -> np.ndarray:
        """``dP_l/dlambda`` of the QP solution with its active constraints held fixed: solve
        ``[P C'; C 0] [X; Y] = [E; 0]`` with ``E = d(-c)/dlambda = [I; 0; 0]`` and ``C`` the
        dynamics, the active ``g`` rows and the variables at a bound (banded: a sparse LU)."""
        H = self.problem.horizon

        def at(v, bound):
            return np.isfinite(bound) & (np.abs(v - bound) <= tol * (1.0 + np.abs(np.where(np.isfinite(bound),
                                                                                            bound, 0.0))))

        n = 3 * H
        # the constraint rows held, as (row, column, value) triplets: dynamics, g rows, bounds
        r_c, c_c, v_c = [self._A_coo.row], [self._A_coo.col], [self._A_coo.data]
        k = H
        if self._G is not None:
            tau = np.flatnonzero(at(z[:H] - z[H:2 * H], np.full(H, self.problem.g_min_kw)))
            rows = k + np.arange(tau.size)
            r_c += [rows, rows]
            c_c += [tau, H + tau]
            v_c += [np.ones(tau.size), -np.ones(tau.size)]
            k += tau.size
        var = np.flatnonzero(at(z, self._x_l) | at(z, self._x_u))
        r_c.append(k + np.arange(var.size))
        c_c.append(var)
        v_c.append(np.ones(var.size))
        k += var.size
        r_c, c_c, v_c = np.concatenate(r_c), np.concatenate(c_c), np.concatenate(v_c)
        P = self._P_coo
        K = sp.csc_matrix((np.concatenate([P.data, v_c, v_c]),
                           (np.concatenate([P.row, n + r_c, c_c]), np.concatenate([P.col, c_c, n + r_c]))),
                          shape=(n + k, n + k))
        rhs = np.zeros((n + k, H))
        rhs[:H] = np.eye(H)
        try:
            X = spla.splu(K).solve(rhs)
            if not np.all(np.isfinite(X)):
                raise RuntimeError("singular KKT system")
        except RuntimeError:  # degenerate active set (dependent rows): least squares
            X = np.linalg.lstsq(K.toarray(), rhs, rcond=None)[0]
        return X[:H]

    def clearing_prices(self, lam: np.ndarray, load_kw: np.ndarray, curvature: np.ndarray, lo: float,
                        hi: float) -> np.ndarray | None:
        """The prices in ``[lo, hi]`` at which the DSO's offer would meet the EVs' load as the
        aggregator models it: ``L(x) = load - curvature (x - lam)`` (their load at ``lam`` and the
        dual Hessian's EV part, positive definite). They minimise the convex model ``m(x) = V(x) -
        load.x + (x - lam)' curvature (x - lam) / 2`` over the box, ``V`` the DSO's value at
        prices ``x`` (gradient ``P_l(x)``): the dual with the DSO exact and the EVs linearised.
        None where the solve fails (the caller falls back to its plain Newton step).

        Without storage ``V`` is closed form (a clipped line per slot): projected Newton steps
        with backtracking on ``m``. With storage ``m``'s minimum is the QP (in ``z`` = the
        storage QP's variables, ``v = lam - x``, and slacks ``s_lo, s_hi >= 0`` for prices held at
        the box)::

            min  1/2 z'Pz + (c - E'lam)'z + 1/2 v' curvature v + (lam - lo).s_lo + (hi - lam).s_hi
            s.t. the storage QP's constraints on z,  curvature v - E z + s_lo - s_hi = -load

        (its dual in ``v`` is the box-constrained model: ``s_hi`` is load left unserved at the
        price ``hi``, ``s_lo`` supply dumped at ``lo``), solved by PIQP's sparse solver in ``w =
        L' v`` with ``curvature = L L'`` (one triangular block instead of two dense ones: 3x
        faster)."""
        lam = np.asarray(lam, dtype=np.float64)
        if self.qp is None:
            return self._clearing_closed_form(lam, load_kw, curvature, lo, hi)
        return self._clearing_qp(lam, load_kw, curvature, lo, hi)

    def _clearing_closed_form(self, lam, load, M, lo, hi) -> np.ndarray:
        pb = self.problem
        a, b = pb.a_c_per_kw2h, pb.b_c_per_kwh
        p_lo, p_hi = self.lo, pb.p_l_max_kw

        def model(x):
            p_l = np.clip((x - b) / (2.0 * a), p_lo, p_hi)
            dx = x - lam
            return float(x @ p_l - np.sum(dso_cost_rate(a, p_l, b)) - load @ x + 0.5 * dx @ M @ dx), p_l

        x = lam.copy()
        m_x, p_l = model(x)
        tol = 1e-9 * max(1.0, float(np.abs(load).max(initial=0.0)))
        tiny = 1e-12 * max(float(np.diag(M).max(initial=0.0)), 1.0 / (2.0 * a))
        for _ in range(_MODEL_ITER):
            grad = p_l - load + M @ (x - lam)
            free = ~(((x <= lo) & (grad > 0)) | ((x >= hi) & (grad < 0)))  # not pushed out of the box
            idx = np.flatnonzero(free)
            if not idx.size or float(np.abs(grad[idx]).max()) <= tol:
                break
            raw = (x[idx] - b[idx]) / (2.0 * a)
            J = M[np.ix_(idx, idx)]
            J[np.diag_indices_from(J)] += np.where((raw > p_lo[idx]) & (raw < p_hi[idx]), 1.0 / (2.0 * a), tiny)
            step = np.zeros_like(x)
            step[idx] = -np.linalg.solve(J, grad[idx])
            t, moved = 1.0, False
            for _ in range(40):
                trial = np.clip(x + t * step, lo, hi)
                m_t, p_t = model(trial)
                pred = float(grad @ (trial - x))
                if pred > -1e-12 * max(1.0, abs(m_x)):  # below the model's rounding: take the step
                    moved = pred < 0
                    break
                if m_t <= m_x + 1e-4 * pred:
                    moved = m_t < m_x
                    break
                t *= 0.5
            if not moved:
                break
            x, m_x, p_l = trial, m_t, p_t
        return x

    def _clearing_qp(self, lam, load, M, lo, hi) -> np.ndarray | None:
        pb, H, d = self.problem, self.problem.horizon, self.qp.data
        n = 3 * H
        try:
            L = np.linalg.cholesky(M)
        except np.linalg.LinAlgError:
            return None
        I = sp.identity(H, format="csc")
        zero = sp.csc_matrix((H, H))
        E = sp.hstack([I, sp.csc_matrix((H, 2 * H))])
        # variables [z (3H); w (H); s_lo (H); s_hi (H)], v = L^-T w: v' M v = w'w and M v = L w
        P = sp.block_diag([d["P"], I, zero, zero], format="csc")
        c = np.concatenate([pb.b_c_per_kwh - lam, self._c_sx, np.zeros(H), lam - lo, hi - lam])
        A = sp.bmat([[d["A"], None, None, None], [-E, sp.csc_matrix(L), I, -I]], format="csc")
        G = None if d["G"] is None else sp.hstack([d["G"], sp.csc_matrix((H, 3 * H))], format="csc")
        qp = QP(P=P, c=c, A=A, b=np.concatenate([d["b"], -np.asarray(load, dtype=np.float64)]), G=G,
                h_l=d["h_l"], h_u=d["h_u"], x_l=np.concatenate([d["x_l"], np.full(H, -np.inf), np.zeros(2 * H)]),
                x_u=np.concatenate([d["x_u"], np.full(3 * H, np.inf)]))
        res = ParametricQP(qp, eps_abs=_MODEL_QP_EPS[0], eps_rel=_MODEL_QP_EPS[1], assume_feasible=True).solve()
        if res.status is not SolverStatus.SOLVED:
            return None
        return np.clip(lam - sla.solve_triangular(L.T, res.x[n:n + H], lower=False), lo, hi)

    def value(self, lam: np.ndarray, p_l: np.ndarray, p_s: np.ndarray) -> float:
        pb = self.problem
        v = float(lam @ p_l - np.sum(dso_cost_rate(pb.a_c_per_kw2h, p_l - p_s, pb.b_c_per_kwh)))
        if pb.storage is not None:
            x = storage_trajectory(pb, p_s)
            v -= float(np.sum(storage_penalty_rate(pb.storage.rho, x, pb.storage.x_ref_kwh)))
        return v
