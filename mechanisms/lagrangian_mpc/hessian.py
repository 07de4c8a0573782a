"""The dual Hessian from the agents' reports: the DSO's Jacobian and the EVs' price
sensitivities, with node limits per group of EVs with equal node coefficients."""

from __future__ import annotations

import numpy as np

from evsim.mechanisms.lagrangian_mpc.loop import PriceLoop

__all__ = ["NodeHessian", "dso_jacobian", "hessian", "hessian_parts"]


def hessian(loop: PriceLoop) -> np.ndarray:
    """Dual Hessian ``dP_l/dlambda - sum_i dp_i/dlambda`` at the loop's point from the agents'
    reports (the EVs' part by `EvFleet.add_curvature`)."""
    return loop.agents.add_curvature(dso_jacobian(loop.offer), loop.fleet)


def hessian_parts(loop: PriceLoop, secant_c_per_kwh: float = 0.0):
    """The dual Hessian at the loop's point as its diagonal and a function of (rows[, columns])
    that gives a block of it (`NodeHessian` with node limits, with the secants at the EVs'
    power limits for ``secant_c_per_kwh`` > 0; `hessian` without node limits)."""
    if loop.K:
        return NodeHessian(loop, dso_jacobian(loop.offer), secant_c_per_kwh).parts()
    Hm = hessian(loop)
    Hm = 0.5 * (Hm + Hm.T)

    def block(idx, cols=None):
        return Hm[np.ix_(idx, idx if cols is None else cols)]
    return np.diag(Hm), block


def dso_jacobian(offer) -> np.ndarray:
    jac = offer.jacobian
    return np.array(jac, dtype=float) if jac.ndim == 2 else np.diag(jac)


class NodeHessian:
    """The dual Hessian in ``(lambda, mu)`` from the agents' reports, per group of EVs with equal
    node coefficients ``C_g = [1; c_g]``: ``sum_g C_g C_g' (x) J_g`` plus the DSO's Jacobian on
    the energy block, with ``J_g = diag(sum_{i in g} s_i / f_i) - sum_{i in g, binding} s_i s_i' /
    S_i`` (`hessian` for one group). `parts` gives its diagonal and a function
    that assembles the block of chosen entries (never the whole ``(1+K)H`` square)."""

    def __init__(self, loop: PriceLoop, dso_jacobian: np.ndarray, secant_c_per_kwh: float = 0.0):
        fleet, nodes = loop.fleet, loop.nodes
        H = loop.problem.horizon
        G = nodes.coeff.shape[1]
        self.H, self.dso = H, dso_jacobian
        self.C = np.vstack([np.ones(G), nodes.coeff])  # (1 + K, G)
        if secant_c_per_kwh > 0:  # the secants at the EVs' power limits (`projected_newton`)
            loop.secant_rounds += 1
            fleet = loop.agents.secant_response(fleet, loop.ev_prices(loop.lam), secant_c_per_kwh)
        self.J = loop.agents.group_curvature(fleet)

    def parts(self):
        H, C, J = self.H, self.C, self.J
        diag = ((C * C) @ J[:, np.arange(H), np.arange(H)]).ravel()
        diag[:H] += np.diag(self.dso)

        def block(idx: np.ndarray, cols: np.ndarray | None = None) -> np.ndarray:
            """The Hessian's rows ``idx`` and columns ``cols`` (``idx``: the symmetric block)."""
            square = cols is None
            cols = idx if square else cols
            a, t = idx // H, idx % H
            b, u = cols // H, cols % H
            M = np.einsum("eg,fg,gef->ef", C[a], C[b], J[:, t][:, :, u])
            e0, f0 = np.flatnonzero(a == 0), np.flatnonzero(b == 0)
            if e0.size and f0.size:
                M[np.ix_(e0, f0)] += self.dso[np.ix_(t[e0], u[f0])]
            return 0.5 * (M + M.T) if square else M

        return diag, block
