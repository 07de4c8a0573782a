"""The DSO's response with storage: its QP in ``[P_l; P_s; x - x_ref]`` (`evsim.formulation.storage_qp`,
banded), answered on the last answer's active set (`evsim.agents.storage_kkt`) or by PIQP's
sparse solver, the response's Jacobian from the same banded KKT system, and the QP of
`evsim.agents.dso.DsoAgent.clearing_prices`. `DsoAgent` imports this module only for a problem
with storage (scipy.sparse costs 0.1 s to import)."""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from evsim.agents.storage_kkt import ActiveSet, StorageKKT
from evsim.errors import SolverError
from evsim.formulation import storage_qp
from evsim.market import SlotProblem
from evsim.solvers.piqp_qp import QP, ParametricQP, SolverStatus

__all__ = ["StorageResponse"]

_MODEL_QP_EPS = (1e-9, 1e-10)  # PIQP's absolute and relative tolerances of the clearing QP


class StorageResponse:
    """One slot's DSO + storage QP, set up once; answers prices (`solve`), the Jacobian at an
    answer (`jacobian`) and the clearing prices of a linearised load (`clearing_prices`)."""

    def __init__(self, problem: SlotProblem, *, eps_abs: float, eps_rel: float):
        st = problem.storage
        if st is None:
            raise ValueError(f"slot {problem.slot}: the DSO + storage QP needs a storage unit, the problem has none")
        H = problem.horizon
        self.problem = problem
        q = storage_qp(st, problem.a_c_per_kw2h, problem.b_c_per_kwh, problem.dt_h)
        i = np.arange(H)
        # g = P_l - P_s >= g_min (no row when export is allowed: PIQP warns of rows >= -inf)
        G = None
        if np.isfinite(problem.g_min_kw):
            G = sp.csc_matrix((np.concatenate([np.ones(H), -np.ones(H)]),
                               (np.concatenate([i, i]), np.concatenate([i, H + i]))), shape=(H, 3 * H))
        h_l = np.full(H, problem.g_min_kw) if G is not None else None
        h_u = np.full(H, np.inf) if G is not None else None
        x_l = np.concatenate([problem.p_l_min_kw, np.full(H, st.p_min_kw), np.full(H, q.y_lo_kwh)])
        x_u = np.concatenate([problem.p_l_max_kw, np.full(H, st.p_max_kw), np.full(H, q.y_hi_kwh)])
        self._c_sx = np.concatenate([q.c_s, np.zeros(H)])
        self.qp = ParametricQP(QP(P=q.P, c=np.concatenate([q.c_l, self._c_sx]), A=q.A, b=q.b, G=G, h_l=h_l,
                                  h_u=h_u, x_l=x_l, x_u=x_u),
                               eps_abs=eps_abs, eps_rel=eps_rel, assume_feasible=True)
        self._clearing: _ClearingQP | None = None  # `clearing_prices`'s QP, built on first use
        self.kkt = StorageKKT(q, problem.g_min_kw, x_l, x_u, st.x_ref_kwh)
        # where the active-set search starts: the last answer's set (before the first, PIQP answers:
        # a search from nothing held takes 4-6 sets, 1.6-2.4 ms, where PIQP takes 1)
        self._start: ActiveSet | None = None

    def _linear_term(self, lam: np.ndarray) -> np.ndarray:
        """The storage QP's linear term at prices ``lam`` (only its ``P_l`` part moves)."""
        return np.concatenate([self.problem.b_c_per_kwh - lam, self._c_sx])

    def solve(self, lam: np.ndarray) -> np.ndarray:
        """The QP's solution ``[P_l; P_s; x - x_ref]`` at prices ``lam``: by active sets from the last
        answer's (`evsim.agents.storage_kkt.StorageKKT.answer`, checked against the KKT
        conditions); by PIQP for the slot's first answer and where the search finds none."""
        z = self.kkt.answer(lam, self._start) if self._start is not None else None
        if z is not None:
            self._start = self.kkt.active
            return z
        pb = self.problem
        res = self.qp.solve(self._linear_term(lam))
        if res.status is not SolverStatus.SOLVED:
            raise SolverError("PIQP did not solve the DSO + storage best response",
                              status=res.status.value, slot=pb.slot, n_ev=pb.n_ev)
        self._start = self.kkt.active_set(res.x)
        return res.x

    def jacobian(self, z: np.ndarray) -> np.ndarray:
        """``dP_l/dlambda`` of the QP solution ``z`` with its active constraints held fixed (the
        bounds and ``g`` rows within 1e-7 of their scale): the banded KKT system's
        (`evsim.agents.storage_kkt.StorageKKT.jacobian`); least squares where it is singular (a
        degenerate active set: dependent rows)."""
        self.kkt.factor(self.kkt.active_set(z))
        return self.kkt.jacobian()

    def clearing_prices(self, lam, load, M, lo, hi) -> np.ndarray | None:
        """`DsoAgent.clearing_prices` with storage (the QP in its docstring)."""
        try:
            L = np.linalg.cholesky(M)
        except np.linalg.LinAlgError:
            return None
        if self._clearing is None:
            self._clearing = _ClearingQP(self.qp.data, self.problem.horizon)
        w = self._clearing.solve(self._linear_term(lam), lam, load, L, lo, hi)
        if w is None:
            return None
        return np.clip(lam - sla.solve_triangular(L.T, w, lower=False), lo, hi)


class _ClearingQP:
    """The QP of `DsoAgent.clearing_prices` with storage, in ``[z (3H); w (H); s_lo (H); s_hi
    (H)]``, built once per slot: between rounds only the prices, the load and the curvature's
    Cholesky factor ``L`` change, so PIQP is set up once and then updated in place (the factor's
    lower triangle is one fixed block of the constraint matrix; `ParametricQP.update`)."""

    def __init__(self, dso: dict, H: int):
        n = 3 * H
        self.H, self.n = H, n
        i = np.arange(H)
        Pd = dso["P"].tocoo()
        self.P = sp.csc_matrix((np.concatenate([Pd.data, np.ones(H)]), (np.concatenate([Pd.row, n + i]),
                                                                         np.concatenate([Pd.col, n + i]))),
                               shape=(n + 3 * H,) * 2)
        Ad = dso["A"].tocoo()
        lt, lj = np.tril_indices(H)  # the factor's entries, row-major
        rows = np.concatenate([Ad.row, H + i, H + lt, H + i, H + i])
        cols = np.concatenate([Ad.col, i, n + lj, n + H + i, n + 2 * H + i])
        vals = np.concatenate([Ad.data, -np.ones(H), np.zeros(lt.size), np.ones(H), -np.ones(H)])
        self._tril = (lt, lj)
        self._l_at = slice(Ad.nnz + H, Ad.nnz + H + lt.size)  # the factor's place in ``vals``
        # CSC order of the triplets: built once with their positions as values
        order = sp.csc_matrix((np.arange(1, vals.size + 1, dtype=np.float64), (rows, cols)), shape=(2 * H, n + 3 * H))
        self._order = order.data.astype(np.int64) - 1
        self.A = order
        self._vals = vals
        if dso["G"] is not None:
            Gd = dso["G"].tocoo()
            self.G, self.h_l, self.h_u = (sp.csc_matrix((Gd.data, (Gd.row, Gd.col)), shape=(Gd.shape[0], n + 3 * H)),
                                          dso["h_l"], dso["h_u"])
        else:
            self.G = self.h_l = self.h_u = None
        self.x_l = np.concatenate([dso["x_l"], np.full(H, -np.inf), np.zeros(2 * H)])
        self.x_u = np.concatenate([dso["x_u"], np.full(3 * H, np.inf)])
        self.b_dyn = dso["b"]
        self.qp: ParametricQP | None = None

    def solve(self, c_z: np.ndarray, lam, load, L, lo, hi) -> np.ndarray | None:
        """``w`` at the optimum (None where PIQP does not solve); ``c_z`` the storage QP's linear term."""
        H = self.H
        self._vals[self._l_at] = L[self._tril]
        self.A.data[:] = self._vals[self._order]
        c = np.concatenate([c_z, np.zeros(H), lam - lo, hi - lam])
        b = np.concatenate([self.b_dyn, -np.asarray(load, dtype=np.float64)])
        if self.qp is None:
            self.qp = ParametricQP(QP(P=self.P, c=c, A=self.A, b=b, G=self.G, h_l=self.h_l, h_u=self.h_u,
                                      x_l=self.x_l, x_u=self.x_u),
                                   eps_abs=_MODEL_QP_EPS[0], eps_rel=_MODEL_QP_EPS[1], assume_feasible=True)
        else:
            self.qp.update(c=c, A=self.A, b=b)
        result = self.qp.solve()
        if result.status is not SolverStatus.SOLVED:
            return None
        return result.x[self.n:self.n + H]
