"""The dual Hessian from the agents' reports: the DSO's Jacobian and the EVs' price
sensitivities, with node limits per group of EVs with equal node coefficients, and the Newton
system's solve on that Hessian's structure (`NodeHessian.solve`)."""

from __future__ import annotations

from collections.abc import Callable
from functools import cached_property
from typing import NamedTuple

import numpy as np

from evsim.mechanisms.lagrangian_mpc.loop import PriceLoop

__all__ = ["HessianParts", "NodeHessian", "dso_jacobian", "hessian", "hessian_parts"]


class HessianParts(NamedTuple):
    """The dual Hessian as the Newton step uses it: its diagonal, a function of (rows[, columns])
    that gives a block of it, and a function of (rows, right-hand side, shift) that solves the
    system on those rows, ``(Hess[rows, rows] + shift I) x = rhs``, or answers None where the dense
    solve on ``block(rows)`` is the cheaper one (None: always dense)."""

    diag: np.ndarray
    block: Callable[..., np.ndarray]
    solve: Callable[[np.ndarray, np.ndarray, float], np.ndarray | None] | None = None


def hessian(loop: PriceLoop) -> np.ndarray:
    """Dual Hessian ``dP_l/dlambda - sum_i dp_i/dlambda`` at the loop's point from the agents'
    reports (the EVs' part by `EvFleet.add_curvature`)."""
    return loop.agents.add_curvature(dso_jacobian(loop.offer), loop.fleet)


def hessian_parts(loop: PriceLoop, secant_c_per_kwh: float = 0.0) -> HessianParts:
    """The dual Hessian at the loop's point (`HessianParts`): `NodeHessian` with node limits, with
    the secants at the EVs' power limits for ``secant_c_per_kwh`` > 0; `hessian` without node
    limits (``H x H``, solved dense)."""
    if loop.K:
        return NodeHessian(loop, secant_c_per_kwh).parts()
    Hm = hessian(loop)
    Hm = 0.5 * (Hm + Hm.T)

    def block(idx, cols=None):
        return Hm[np.ix_(idx, idx if cols is None else cols)]
    return HessianParts(np.diag(Hm), block)


def dso_jacobian(offer) -> np.ndarray:
    jac = offer.jacobian
    return np.array(jac, dtype=float) if jac.ndim == 2 else np.diag(jac)


class NodeHessian:
    """The dual Hessian in ``(lambda, mu)`` from the agents' reports, per group of EVs with equal
    node coefficients ``C_g = [1; c_g]``: ``sum_g C_g C_g' (x) J_g`` plus the DSO's Jacobian on
    the energy block, with ``J_g = diag(sum_{i in g} s_i / f_i) - sum_{i in g, binding} s_i s_i' /
    S_i`` (`hessian` for one group). `parts` gives its diagonal, a function that assembles the
    block of chosen entries (never the whole ``(1+K)H`` square) and `solve`."""

    def __init__(self, loop: PriceLoop, secant_c_per_kwh: float = 0.0):
        fleet, nodes = loop.fleet, loop.nodes
        H = loop.problem.horizon
        G = nodes.coeff.shape[1]
        self.H, self.group = H, nodes.group
        jac = loop.offer.jacobian
        self.dso_diagonal = jac.ndim == 1  # without storage the DSO's slots are independent
        self.dso = dso_jacobian(loop.offer)
        self.C = np.vstack([np.ones(G), nodes.coeff])  # (1 + K, G)
        if secant_c_per_kwh > 0:  # the secants at the EVs' power limits (`projected_newton`)
            loop.secant_rounds += 1
            fleet = loop.agents.secant_response(fleet, loop.ev_prices(loop.lam), secant_c_per_kwh)
        self.fleet = fleet
        self.J = loop.agents.group_curvature(fleet)

    def parts(self) -> HessianParts:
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

        return HessianParts(diag, block, self.solve)

    def solve(self, idx: np.ndarray, rhs: np.ndarray, shift: float) -> np.ndarray | None:
        """``(Hess[idx, idx] + shift I)^-1 rhs`` from the Hessian's structure, or None where the
        dense solve is cheaper (many binding EVs) or this one fails.

        Without the binding EVs' rank-one terms the Hessian couples the prices of one slot alone
        (the ``1 + K`` of ``C diag(sum s / f) C'``), except for the DSO's Jacobian with storage,
        a dense energy block: ``B``, solved slot by slot with the energy prices' Schur complement
        (diagonal without storage, ``H x H`` with it). The rank-one terms ``sum_i u_i u_i'``, ``u_i
        = C_{g_i} (x) s_i / sqrt(S_i)`` over the ``m`` binding EVs, come back by Woodbury's
        identity: ``(B - U U')^-1 = B^-1 + B^-1 U (I - U' B^-1 U)^-1 U' B^-1``. A row not in
        ``idx`` is a unit row of ``B`` and a zero row of ``U``, so that the system on ``idx`` is
        solved exactly. Cost ``H (1+K)^3 + m^2 (1+K) H + m^3`` (and ``H^3`` with storage) against
        the dense ``|idx|^3 / 3``: 0.6 against 2.4 ms a system (the dense one's block assembled and
        solved) on the 20-EV phase lines of `benchmarks.node_limits` (seed 0). The slots' node
        prices are eliminated by a compiled kernel (`slot_kernel.eliminate_node_prices`)."""
        H = self.H
        A = self.C.shape[0]
        m = self._binding.size
        cost = H * A ** 3 + m * m * A * H + m ** 3 + (0 if self.dso_diagonal else H ** 3)
        if not cost < idx.size ** 3 / 3.0:
            return None
        keep = np.zeros(A * H, dtype=bool)
        keep[idx] = True
        keep = keep.reshape(A, H)
        U = self._rank_one_factors * keep[:, :, None]  # (A, H, m)
        x = np.zeros((A, H))
        x.flat[idx] = rhs
        try:
            Z = self._solve_slots(keep, shift, np.concatenate([x[:, :, None], U], axis=2))
            x, Y = Z[:, :, 0].ravel(), Z[:, :, 1:].reshape(A * H, m)
            if m:
                Uf = U.reshape(A * H, m)
                x = x + Y @ np.linalg.solve(np.eye(m) - Uf.T @ Y, Uf.T @ x)
        except np.linalg.LinAlgError:
            return None
        out = x[idx]
        return out if np.all(np.isfinite(out)) else None

    @cached_property
    def _binding(self) -> np.ndarray:
        """The binding EVs with a rank-one term (`solve`'s ``m``)."""
        return np.flatnonzero(self.fleet.binding & (self.fleet.sens_energy > 0))

    @cached_property
    def _rank_one_factors(self) -> np.ndarray:
        """``(1+K, H, m)``: ``u_i = C_{g_i} (x) s_i / sqrt(S_i)`` of the binding EVs (`solve`), made
        once for the re-solves of one direction."""
        fleet, b = self.fleet, self._binding
        s = fleet.sens[b] / np.sqrt(fleet.sens_energy[b])[:, None]  # (m, H)
        return self.C[:, self.group[b]][:, None, :] * s.T[None, :, :]

    @cached_property
    def _slot_blocks(self) -> np.ndarray:
        """``(H, 1+K, 1+K)``: `solve`'s ``B`` per slot before its shift (the DSO's diagonal in the
        energy entry)."""
        C = self.C
        P = np.einsum("ag,bg,gt->tab", C, C, self.fleet.sens_price_groups)
        P[:, 0, 0] += np.diag(self.dso)
        return P

    @cached_property
    def _dso_off_diagonal(self) -> np.ndarray:
        """The DSO's symmetrised Jacobian with a zero diagonal (with storage: `_solve_slots`)."""
        off = 0.5 * (self.dso + self.dso.T)
        off[np.diag_indices(self.H)] = 0.0
        return off

    def _solve_slots(self, keep: np.ndarray, shift: float, X: np.ndarray) -> np.ndarray:
        """``B^-1 X`` for `solve`'s ``B`` (rows not kept: unit rows), ``X``: ``(1+K, H, c)``. Per slot
        the node prices are eliminated (``(K x K)`` solves, `slot_kernel.eliminate_node_prices`)
        and the energy prices solved on their Schur complement."""
        from evsim.mechanisms.lagrangian_mpc.slot_kernel import eliminate_node_prices
        H = self.H
        A, c = self.C.shape[0], X.shape[2]
        W = np.empty((H, A - 1, 1 + c))
        schur, energy = np.empty(H), np.empty((H, c))
        if not eliminate_node_prices(self._slot_blocks, float(shift), keep, np.ascontiguousarray(X), W, schur, energy):
            raise np.linalg.LinAlgError("a slot's node block is singular")
        if self.dso_diagonal:
            x0 = energy / schur[:, None]
        else:
            off = self._dso_off_diagonal * (keep[0][:, None] & keep[0][None, :])
            off[np.diag_indices(H)] = schur
            x0 = np.linalg.solve(off, energy)
        xn = W[:, :, 1:] - W[:, :, :1] * x0[:, None, :]  # (H, K, c)
        return np.concatenate([x0[None], xn.transpose(1, 0, 2)], axis=0)
