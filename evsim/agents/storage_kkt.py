"""The DSO + storage QP (`evsim.formulation.storage_qp`) on one active set: its KKT system, banded
by time, factorised once (LAPACK's banded LU) and then solved for the QP's solution at new prices
and for the Jacobian ``dP_l/dlambda``; and the primal-dual active-set search
(Hintermueller, Ito and Kunisch 2002) that finds the QP's solution from the last one's active set.

The unknowns are ordered by slot, five a slot: ``[nu_t, P_l,t, P_s,t, y_t, gamma_t]`` (the
dynamics' multiplier, the QP's variables with ``y = x - x_ref``, the multiplier of ``g = P_l - P_s
>= g_min``), so that every equation couples unknowns at most three places apart::

    nu_t:    delta dt P_s,t + y_t - y_t-1 = b_t                (the dynamics)
    P_l,t:   2a (P_l,t - P_s,t) - gamma_t = lambda_t - b_t     (stationarity)
    P_s,t:   2a (P_s,t - P_l,t) + delta dt nu_t + gamma_t = b_t
    y_t:     2 rho y_t + nu_t - nu_t+1 = 0
    gamma_t: P_s,t - P_l,t = -g_min                            (where g is held at g_min)

A variable held at a bound has the equation ``variable = bound`` instead (and leaves the others'
left-hand sides); so has a ``gamma_t`` whose row is not held, ``gamma_t = 0``, and a ``nu_t``
whose dynamics have no free variable left, ``nu_t = 0``. The active set's solution is the QP's
when it is feasible and every held bound's multiplier has the right sign (the KKT conditions of
a convex QP); `StorageKKT.answer` checks that, and moves the active set by the violations until
it holds, or gives up (the caller then asks PIQP)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numba
import numpy as np
from scipy.linalg import lapack

if TYPE_CHECKING:  # pragma: no cover
    from evsim.formulation import StorageQP

__all__ = ["ActiveSet", "StorageKKT"]

_SLOT = 5  # unknowns a slot: nu, P_l, P_s, y, gamma
_NU, _PL, _PS, _Y, _GAMMA = range(_SLOT)
_BAND = 3  # the farthest two unknowns of one equation lie apart (either side of the diagonal)
_SEARCH_STEPS = 6  # active sets tried by `StorageKKT.answer` before it gives up
_KKT_TOL = 1e-9  # a bound or a multiplier's sign violated by less than this share of its scale is rounding
_SINGULAR = 1e-13  # a pivot below this share of the largest: the system is singular (dependent equations)


@dataclass(frozen=True, slots=True, eq=False)
class ActiveSet:
    """The QP's variables ``[P_l; P_s; y]`` held at their lower / upper bound, and the slots whose
    ``g = P_l - P_s`` is held at ``g_min``."""

    lower: np.ndarray  # (3H,) bool
    upper: np.ndarray  # (3H,) bool
    g: np.ndarray  # (H,) bool

    def same(self, other: ActiveSet | None) -> bool:
        return (other is not None and np.array_equal(self.lower, other.lower)
                and np.array_equal(self.upper, other.upper) and np.array_equal(self.g, other.g))


class StorageKKT:
    """The KKT systems of one slot's storage QP ``qp`` (`evsim.formulation.StorageQP`: its ``P``,
    ``A``, linear terms and dynamics' right-hand side, set in the slot order above), with ``g =
    P_l - P_s >= g_min_kw``, ``z_lo <= z <= z_hi`` its bounds in ``[P_l; P_s; y]`` and ``x_ref``
    the reference that the bounds' tests add back to ``y`` (`active_set`)."""

    def __init__(self, qp: StorageQP, g_min_kw: float, z_lo: np.ndarray, z_hi: np.ndarray, x_ref_kwh: float):
        H = qp.c_l.size
        self.H, self.n = H, _SLOT * H
        self.b = qp.c_l  # the DSO's linear cost b [c/kWh]: P_l's linear term is b - lambda
        self.g_min = float(g_min_kw)
        self.z_lo, self.z_hi = z_lo, z_hi
        self._to_x = np.concatenate([np.zeros(2 * H), np.full(H, x_ref_kwh)])
        self._u = u = _SLOT * np.arange(H)  # each slot's first unknown
        self._z_at = np.concatenate([u + _PL, u + _PS, u + _Y])  # the QP's variables among the unknowns
        # the equations' left-hand sides with nothing held, as (row, column, value) triplets: P and
        # A' in the variables' rows, A in the dynamics', and g's row with its multiplier (-G', -G)
        P, A = qp.P.tocoo(), qp.A.tocoo()
        one = np.ones(H)
        rows = [self._z_at[P.row], self._z_at[A.col], u[A.row] + _NU, u + _PL, u + _PS, u + _GAMMA, u + _GAMMA]
        cols = [self._z_at[P.col], u[A.row] + _NU, self._z_at[A.col], u + _GAMMA, u + _GAMMA, u + _PL, u + _PS]
        vals = [P.data, A.data, A.data, -one, one, -one, one]
        self._rows: np.ndarray = np.concatenate(rows).astype(np.int64)
        self._cols: np.ndarray = np.concatenate(cols).astype(np.int64)
        self._vals: np.ndarray = np.concatenate(vals)
        if np.abs(self._rows - self._cols).max() > _BAND:
            raise RuntimeError(f"the storage QP's KKT system is not banded within {_BAND} in slot order")
        # the right-hand sides but the prices' part (lambda on the P_l rows): -c, the dynamics' b, -g_min
        self._rhs = np.zeros(self.n)
        self._rhs[self._z_at[:2 * H]] = -np.concatenate([qp.c_l, qp.c_s])
        self._rhs[u + _NU] = qp.b
        self._rhs[u + _GAMMA] = -self.g_min if np.isfinite(self.g_min) else 0.0
        self.active: ActiveSet | None = None  # the factorised system's
        self._lu = self._piv = None
        self._held_value = np.zeros(self.n)  # the held unknowns' values (bounds, zero multipliers)
        self._free = np.ones(self.n, dtype=bool)
        self._moved: np.ndarray = np.zeros(self.n)  # the held unknowns' columns' part of the right-hand sides
        self._ab_at = (2 * _BAND + self._rows - self._cols) * self.n + self._cols  # in LAPACK's band storage
        # `_check`'s tolerances: a bound's (the state of charge's, not its deviation's), a g row's
        finite = np.where(np.isfinite(z_lo), z_lo, 0.0), np.where(np.isfinite(z_hi), z_hi, 0.0)
        self._tol_z = _KKT_TOL * (1.0 + np.abs(self._to_x + finite[0]) + np.abs(self._to_x + finite[1]))
        self._tol_g = _KKT_TOL * (1.0 + abs(self.g_min))

    def _rhs_at(self, lam: np.ndarray) -> np.ndarray:
        """The right-hand sides with nothing held at prices ``lam``."""
        rhs = self._rhs.copy()
        rhs[self._u + _PL] += lam
        return rhs

    # ---------------------------------------------------------------- one active set
    def factor(self, active: ActiveSet) -> bool:
        """Set up and factorise the system of ``active`` (a no-op where it is the one set up);
        False where it is singular (dependent equations: a degenerate active set)."""
        if active.same(self.active):
            return self._lu is not None
        n, u = self.n, self._u
        held = np.zeros(n, dtype=bool)
        value = np.zeros(n)
        held[self._z_at] = active.lower | active.upper
        value[self._z_at] = np.where(active.lower, self.z_lo, np.where(active.upper, self.z_hi, 0.0))
        held[u + _GAMMA] = ~active.g
        # dynamics left without a free variable: their multiplier is held at 0
        dyn_free = ~held[u + _PS] | ~held[u + _Y]
        dyn_free[1:] |= ~held[u[:-1] + _Y]
        held[u + _NU] |= ~dyn_free
        r, c, v = self._rows, self._cols, self._vals
        keep = ~held[r] & ~held[c]
        moved = ~held[r] & held[c]  # the held unknowns' columns go to the right-hand side
        self._moved = np.bincount(r[moved], weights=v[moved] * value[c[moved]], minlength=n)
        self._held_value, self._free = value, ~held
        self.active = active
        ab = np.zeros((3 * _BAND + 1, n))
        ab.flat[self._ab_at[keep]] = v[keep]
        ab[2 * _BAND, held] = 1.0
        lu, piv, info = lapack.dgbtrf(ab, _BAND, _BAND)
        pivots = np.abs(lu[2 * _BAND])  # U's diagonal: one at rounding's level of the largest is 0
        regular = info == 0 and pivots.min() > _SINGULAR * pivots.max()
        self._lu, self._piv = (lu, piv) if regular else (None, None)
        return regular

    def _solve(self, rhs: np.ndarray) -> np.ndarray:
        x = np.array(rhs, dtype=np.float64, order="C", ndmin=2).reshape(self.n, -1)
        _lu_solve(self._lu, self._piv, _BAND, _BAND, x)
        return x.reshape(np.shape(rhs))

    def solution(self, lam: np.ndarray) -> np.ndarray:
        """The factorised active set's unknowns at prices ``lam`` (all ``5H``, in slot order)."""
        rhs = self._rhs_at(lam) - self._moved
        rhs[~self._free] = self._held_value[~self._free]
        return self._solve(rhs)

    def jacobian(self) -> np.ndarray:
        """``dP_l/dlambda`` (H, H) of the active set set up (`factor`; 0 in the rows and columns of a
        ``P_l`` held at a bound); least squares where its system is singular (a degenerate active
        set: dependent equations)."""
        H = self.H
        pl = self._u + _PL
        free = self._free[pl]
        rhs = np.zeros((self.n, int(free.sum())))
        rhs[pl[free], np.arange(rhs.shape[1])] = 1.0
        X = self._solve(rhs) if self._lu is not None else np.linalg.lstsq(self.dense(), rhs, rcond=None)[0]
        J = np.zeros((H, H))
        J[:, free] = X[pl]
        return J

    def z(self, x: np.ndarray) -> np.ndarray:
        """The QP's variables ``[P_l; P_s; y]`` among the unknowns ``x``."""
        return x[self._z_at]

    def dense(self) -> np.ndarray:
        """The factorised active set's matrix, dense (for a least-squares solve where it is singular)."""
        r, c, v = self._rows, self._cols, self._vals
        held = ~self._free
        keep = ~held[r] & ~held[c]
        m = np.zeros((self.n, self.n))
        np.add.at(m, (r[keep], c[keep]), v[keep])
        m[held, held] = 1.0
        return m

    # ---------------------------------------------------------------- the active set of a solution
    def active_set(self, z: np.ndarray, tol: float = 1e-7) -> ActiveSet:
        """The bounds and ``g`` rows that ``z`` (``[P_l; P_s; y]``, such as PIQP's solution) sits at,
        within ``tol`` of each bound's scale (the state of charge's, not its deviation's)."""
        H = self.H

        def at(v, bound):
            finite = np.isfinite(bound)
            return finite & (np.abs(v - bound) <= tol * (1.0 + np.abs(np.where(finite, bound, 0.0))))

        x = z + self._to_x
        g = z[:H] - z[H:2 * H]
        return ActiveSet(lower=at(x, self.z_lo + self._to_x), upper=at(x, self.z_hi + self._to_x),
                         g=at(g, np.full(H, self.g_min)))

    def answer(self, lam: np.ndarray, start: ActiveSet) -> np.ndarray | None:
        """The QP's solution ``[P_l; P_s; y]`` at prices ``lam``, by active sets from ``start``: each
        set's solution checked against the KKT conditions (`_check`) and the set moved by what
        they find, at most `_SEARCH_STEPS` sets; None where none holds (or one is singular)."""
        active: ActiveSet | None = start
        for _ in range(_SEARCH_STEPS):
            if active is None or not self.factor(active):
                return None
            x = self.solution(lam)
            holds, active = self._check(x, lam, active)
            if holds:
                return self.z(x)
        return None

    def _check(self, x: np.ndarray, lam: np.ndarray, act: ActiveSet) -> tuple[bool, ActiveSet | None]:
        """Whether ``x`` (the solution of ``act``, the set factorised) meets the QP's KKT conditions within
        `_KKT_TOL` of their scales: feasible, every held bound's and ``g`` row's multiplier of the
        right sign. Where not, the next active set: the bounds and rows ``x`` breaks held, those
        with a wrong-signed multiplier released (None: dynamics that no free variable can meet)."""
        H, u = self.H, self._u
        z, tol_p = self.z(x), self._tol_z
        tol_d = _KKT_TOL * (1.0 + float(np.max(np.abs(lam - self.b))))
        # each equation with nothing held: the dynamics' residuals, the Lagrangian's gradient on z
        residual = np.bincount(self._rows, weights=self._vals * x[self._cols], minlength=self.n) - self._rhs_at(lam)
        if np.any(np.abs(residual[u + _NU]) > tol_p[2 * H:]):
            return False, None
        grad = residual[self._z_at]
        free = ~(act.lower | act.upper)
        below = free & (z < self.z_lo - tol_p)
        above = free & (z > self.z_hi + tol_p)
        release = (act.lower & (grad < -tol_d)) | (act.upper & (grad > tol_d))
        g_break = ~act.g & (z[:H] - z[H:2 * H] < self.g_min - self._tol_g)
        g_release = act.g & (x[u + _GAMMA] < -tol_d)
        if not (below.any() or above.any() or release.any() or g_break.any() or g_release.any()):
            return True, None
        return False, ActiveSet(lower=(act.lower & ~release) | below, upper=(act.upper & ~release) | above,
                                g=(act.g & ~g_release) | g_break)


@numba.njit(cache=True, nogil=True)
def _lu_solve(lu, piv, kl, ku, b):  # pragma: no cover - compiled
    """``b`` (n, m) overwritten by the solution of the system whose banded LU LAPACK's ``dgbtrf``
    left in ``lu``, ``piv`` (0-based): what ``dgbtrs`` does, with the right-hand sides innermost
    (``dgbtrs`` takes one at a time: 12 us each at n = 480)."""
    n, m = b.shape
    kd = kl + ku  # the diagonal's row in ``lu``; U has kd bands above it, L's multipliers kl below
    for j in range(n - 1):
        p = piv[j]
        if p != j:
            for c in range(m):
                b[p, c], b[j, c] = b[j, c], b[p, c]
        for i in range(1, min(kl, n - 1 - j) + 1):
            f = lu[kd + i, j]
            if f != 0.0:
                for c in range(m):
                    b[j + i, c] -= f * b[j, c]
    for j in range(n - 1, -1, -1):
        d = lu[kd, j]
        for c in range(m):
            b[j, c] /= d
        for i in range(max(0, j - kd), j):
            f = lu[kd + i - j, j]
            if f != 0.0:
                for c in range(m):
                    b[i, c] -= f * b[j, c]
