"""The DSO's (and its storage's) best response to a price vector.

Given prices ``lambda`` the DSO solves (rate form, `evsim.formulation`; welfare / dt)::

    max  sum_tau lambda_tau P_l,tau - a g_tau^2 - b_tau g_tau - rho sum_tau (x_tau - x_ref)^2
    s.t. P_l_min <= P_l <= P_l_max,  g = P_l - P_s >= g_min,  P_s_min <= P_s <= P_s_max,
         x_tau = x_0 - delta dt sum_{j<=tau} P_s,j,  0 <= x_tau <= capacity

Without storage the problem separates per slot: ``P_l = clip((lambda - b) / 2a, lo, P_l_max)``.
With storage it is a strictly convex QP in ``2H`` variables, set up once per slot with PIQP's
``DenseSolver``; between price iterations only its linear term changes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from evsim.errors import SolverError
from evsim.formulation import dso_cost_rate, storage_penalty_rate, storage_qp_blocks
from evsim.market import SlotProblem, storage_trajectory
from evsim.solvers.piqp_qp import QP, DenseQP, SolverStatus

__all__ = ["DsoResponse", "DsoAgent"]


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
        self.qp: DenseQP | None = None
        if problem.storage is None:
            return
        st = problem.storage
        blocks = storage_qp_blocks(st, problem.a_c_per_kw2h, problem.b_c_per_kwh, problem.dt_h)
        K, P, self._c_s = blocks.K, blocks.P, blocks.c_s
        I = np.eye(H)
        G = np.block([[I, -I], [np.zeros((H, H)), K]])
        h_l = np.concatenate([np.full(H, problem.g_min_kw), np.full(H, st.x_kwh - st.capacity_kwh)])
        h_u = np.concatenate([np.full(H, np.inf), np.full(H, st.x_kwh)])
        keep = np.isfinite(h_l) | np.isfinite(h_u)  # export allowed: no row g >= -inf (PIQP warns of it)
        G, h_l, h_u = G[keep], h_l[keep], h_u[keep]
        x_l = np.concatenate([problem.p_l_min_kw, np.full(H, st.p_min_kw)])
        x_u = np.concatenate([problem.p_l_max_kw, np.full(H, st.p_max_kw)])
        c = np.concatenate([blocks.c_l, self._c_s])
        self._P, self._G, self._h_l, self._h_u, self._x_l, self._x_u = P, G, h_l, h_u, x_l, x_u
        self.qp = DenseQP(QP(P=P, c=c, G=G, h_l=h_l, h_u=h_u, x_l=x_l, x_u=x_u),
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
            res = self.qp.solve(np.concatenate([pb.b_c_per_kwh - lam, self._c_s]))
            if res.status is not SolverStatus.SOLVED:
                raise SolverError("PIQP did not solve the DSO + storage best response",
                                  status=res.status.value, slot=pb.slot, n_ev=pb.n_ev)
            H = pb.horizon
            p_l, p_s = res.x[:H].copy(), res.x[H:].copy()
            if jacobian:
                jac = self._qp_jacobian(res.x)
        return DsoResponse(p_l_kw=p_l, p_s_kw=p_s, value=self.value(lam, p_l, p_s), jacobian=jac)

    def _qp_jacobian(self, z: np.ndarray, tol: float = 1e-7) -> np.ndarray:
        """``dP_l/dlambda`` of the QP solution with its active constraints held fixed:
        solve ``[P C'; C 0] [X; Y] = [E; 0]`` with ``E = d(-c)/dlambda = [I; 0]``."""
        H = self.problem.horizon
        P, G, h_l, h_u, x_l, x_u = self._P, self._G, self._h_l, self._h_u, self._x_l, self._x_u
        Gz = G @ z

        def scale(v):
            return tol * (1.0 + np.abs(np.where(np.isfinite(v), v, 0.0)))

        act_g = (np.abs(Gz - h_l) <= scale(h_l)) | (np.abs(Gz - h_u) <= scale(h_u))
        act_x = (np.abs(z - x_l) <= scale(x_l)) | (np.abs(z - x_u) <= scale(x_u))
        C = np.vstack([G[act_g], np.eye(2 * H)[act_x]])
        k = C.shape[0]
        K = np.block([[P, C.T], [C, np.zeros((k, k))]])
        rhs = np.zeros((2 * H + k, H))
        rhs[:H] = np.eye(H)
        try:
            X = np.linalg.solve(K, rhs)
        except np.linalg.LinAlgError:
            X = np.linalg.lstsq(K, rhs, rcond=None)[0]
        return X[:H]

    def value(self, lam: np.ndarray, p_l: np.ndarray, p_s: np.ndarray) -> float:
        pb = self.problem
        v = float(lam @ p_l - np.sum(dso_cost_rate(pb.a_c_per_kw2h, p_l - p_s, pb.b_c_per_kwh)))
        if pb.storage is not None:
            x = storage_trajectory(pb, p_s)
            v -= float(np.sum(storage_penalty_rate(pb.storage.rho, x, pb.storage.x_ref_kwh)))
        return v
