"""The DSO's (and its storage's) best response to a price vector.

Given prices ``lambda`` the DSO solves (rate form, `evsim.formulation`; welfare / dt)::

    max  sum_tau lambda_tau P_l,tau - a g_tau^2 - b_tau g_tau - rho sum_tau (x_tau - x_ref)^2
    s.t. P_l_min <= P_l <= P_l_max,  g = P_l - P_s >= g_min,  P_s_min <= P_s <= P_s_max,
         x_tau = x_tau-1 - delta dt P_s,tau,  0 <= x_tau <= capacity

Without storage the problem separates per slot: ``P_l = clip((lambda - b) / 2a, lo, P_l_max)``.
With storage it is a strictly convex QP, kept in ``[P_l; P_s; x - x_ref]`` with the state of
charge's deviation from its reference as variables (`evsim.formulation.storage_qp`: every matrix
banded). A slot's first answer is PIQP's (its sparse solver, set up once per slot); the later
ones solve the KKT system of the last answer's active set and check the KKT conditions, moving
the active set by what breaks them (`evsim.agents.storage_kkt`), with PIQP where that does not
end. Its Jacobian ``dP_l/dlambda`` comes from the same banded KKT system with the active
constraints held.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from evsim.formulation import dso_cost_rate, storage_penalty_rate
from evsim.market import SlotProblem, storage_trajectory
from evsim.solvers.piqp_qp import ParametricQP

if TYPE_CHECKING:  # pragma: no cover
    from evsim.agents.storage_response import StorageResponse

__all__ = ["DsoAgent", "DsoResponse"]

# `DsoAgent.clearing_prices` without storage, a projected Newton on its model: at most _MODEL_ITER
# steps, done once the model's gradient on the free prices is within _MODEL_GRAD_TOL of the load's
# largest entry [kW]; a slot with no curvature of its own gets _MODEL_CURVATURE_MIN of the largest;
# each step backtracks (halving, at most _MODEL_TRIALS times) until the model falls by
# _MODEL_DECREASE of its first-order prediction, or that prediction is within _MODEL_ROUNDING of it
_MODEL_ITER, _MODEL_TRIALS = 30, 40
_MODEL_GRAD_TOL, _MODEL_CURVATURE_MIN, _MODEL_DECREASE, _MODEL_ROUNDING = 1e-9, 1e-12, 1e-4, 1e-12


@dataclass(frozen=True, slots=True, eq=False)
class DsoResponse:
    p_l_kw: np.ndarray  # (H,)
    p_s_kw: np.ndarray  # (H,)
    value: float  # the DSO's local objective at its optimum
    jacobian: np.ndarray | None = None  # dP_l/dlambda, (H,) diagonal or (H, H), when asked for
    qp_solution: np.ndarray | None = None  # with storage: the QP's [P_l; P_s; x - x_ref] (`DsoAgent.jacobian`)


class DsoAgent:
    """Answers price vectors for one slot problem (the QP is built once, in the constructor)."""

    def __init__(self, problem: SlotProblem, *, eps_abs: float = 1e-11, eps_rel: float = 1e-12):
        self.problem = problem
        self.lo = np.maximum(problem.p_l_min_kw, problem.g_min_kw)
        self.qp: ParametricQP | None = None  # the storage QP's solver (its retries are reported)
        self._storage: StorageResponse | None = None
        if problem.storage is None:
            return
        # the storage QP and its solvers live in their own module: scipy.sparse costs 0.1 s to
        # import, which a run without storage does not need
        from evsim.agents.storage_response import StorageResponse
        self._storage = StorageResponse(problem, eps_abs=eps_abs, eps_rel=eps_rel)
        self.qp = self._storage.qp

    def respond(self, lam: np.ndarray, jacobian: bool = False) -> DsoResponse:
        """The offer for prices ``lam``; with ``jacobian`` also ``dP_l/dlambda`` at that point
        (diagonal ``1/2a`` on unclipped slots without storage; from the QP's active set with it)."""
        pb = self.problem
        lam = np.asarray(lam, dtype=np.float64)
        jac = z = None
        if self._storage is None:
            p_l, slope = self._closed_form(lam)
            p_s = np.zeros_like(p_l)
            if jacobian:
                jac = slope
        else:
            z = self._storage.solve(lam)
            H = pb.horizon
            p_l, p_s = z[:H].copy(), z[H:2 * H].copy()
            if jacobian:
                jac = self._storage.jacobian(z)
        return DsoResponse(p_l_kw=p_l, p_s_kw=p_s, value=self.value(lam, p_l, p_s), jacobian=jac, qp_solution=z)

    def jacobian(self, offer: DsoResponse) -> DsoResponse:
        """``offer`` (one of this agent's answers) with its Jacobian, asked for after the answer:
        with storage from the QP's solution the answer kept (no second solve); without storage the
        slope of the clipped line at the answer (``1/2a`` where ``P_l`` lies inside its bounds).
        The same floats as ``respond(lam, jacobian=True)`` at the answer's own solution."""
        if offer.jacobian is not None:
            return offer
        if self._storage is None:
            return replace(offer, jacobian=self._slope(offer.p_l_kw))
        if offer.qp_solution is None:
            raise ValueError("DsoAgent.jacobian: the offer has no QP solution to take the Jacobian at "
                             "(it is not an answer of this agent's storage QP)")
        return replace(offer, jacobian=self._storage.jacobian(offer.qp_solution))

    def _slope(self, p_l_kw: np.ndarray) -> np.ndarray:
        """Without storage: ``dP_l/dlambda`` of the clipped line at ``P_l`` (``1/2a`` strictly inside
        ``(lo, P_l_max)``, else 0)."""
        pb = self.problem
        return np.where((p_l_kw > self.lo) & (p_l_kw < pb.p_l_max_kw), 1.0 / (2.0 * pb.a_c_per_kw2h), 0.0)

    def _closed_form(self, lam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Without storage: the offer ``P_l = clip((lambda - b) / 2a, lo, P_l_max)`` (marginal cost
        = price) and its slope ``dP_l/dlambda`` (`_slope`)."""
        pb = self.problem
        p_l = np.clip((lam - pb.b_c_per_kwh) / (2.0 * pb.a_c_per_kw2h), self.lo, pb.p_l_max_kw)
        return p_l, self._slope(p_l)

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
        if self._storage is None:
            return self._clearing_closed_form(lam, load_kw, curvature, lo, hi)
        return self._storage.clearing_prices(lam, load_kw, curvature, lo, hi)

    def _clearing_closed_form(self, lam, load, M, lo, hi) -> np.ndarray:
        no_storage = np.zeros_like(lam)

        def model(x):
            p_l, slope = self._closed_form(x)
            dx = x - lam
            return self.value(x, p_l, no_storage) - load @ x + 0.5 * dx @ M @ dx, p_l, slope

        x = lam.copy()
        m_x, p_l, slope = model(x)
        tol = _MODEL_GRAD_TOL * max(1.0, float(np.abs(load).max(initial=0.0)))
        tiny = _MODEL_CURVATURE_MIN * max(float(np.diag(M).max(initial=0.0)), 1.0 / (2.0 * self.problem.a_c_per_kw2h))
        for _ in range(_MODEL_ITER):
            grad = p_l - load + M @ (x - lam)
            free = ~(((x <= lo) & (grad > 0)) | ((x >= hi) & (grad < 0)))  # not pushed out of the box
            idx = np.flatnonzero(free)
            if not idx.size or float(np.abs(grad[idx]).max()) <= tol:
                break
            every = idx.size == x.size
            J = M.copy() if every else M[np.ix_(idx, idx)]
            J.flat[::J.shape[0] + 1] += np.where(slope > 0, slope, tiny)[idx]
            step = np.zeros_like(x)
            step[idx] = -np.linalg.solve(J, grad if every else grad[idx])
            t, moved = 1.0, False
            for _ in range(_MODEL_TRIALS):
                trial = np.clip(x + t * step, lo, hi)
                m_t, p_t, s_t = model(trial)
                pred = float(grad @ (trial - x))
                if pred > -_MODEL_ROUNDING * max(1.0, abs(m_x)):  # below the model's rounding: take the step
                    moved = pred < 0
                    break
                if m_t <= m_x + _MODEL_DECREASE * pred:
                    moved = m_t < m_x
                    break
                t *= 0.5
            if not moved:
                break
            x, m_x, p_l, slope = trial, m_t, p_t, s_t
        return x

    def value(self, lam: np.ndarray, p_l: np.ndarray, p_s: np.ndarray) -> float:
        pb = self.problem
        v = float(lam @ p_l - np.sum(dso_cost_rate(pb.a_c_per_kw2h, p_l - p_s, pb.b_c_per_kwh)))
        if pb.storage is not None:
            x = storage_trajectory(pb, p_s)
            v -= float(np.sum(storage_penalty_rate(pb.storage.rho, x, pb.storage.x_ref_kwh)))
        return v
