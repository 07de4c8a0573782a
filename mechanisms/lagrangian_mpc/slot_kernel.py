"""`NodeHessian.solve`'s per-slot elimination of the node prices, compiled (numba): one slot's
``(1 + K) x (1 + K)`` block at a time in small work arrays, where numpy's batched solve paid a
LAPACK call per slot and a temporary array per step. `evsim.mechanisms.lagrangian_mpc.hessian`
is the one caller; ``tests/test_node_hessian.py`` checks the kernel against each slot's own
solve and the structured solve against the dense one."""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["eliminate_node_prices"]


@numba.njit(cache=True, nogil=True)
def _solve_in_place(M, R):
    """``M^-1 R`` into ``R`` (``M`` overwritten) by Gaussian elimination with partial pivoting;
    False where a pivot vanishes (``M`` singular)."""
    K, n = M.shape[0], R.shape[1]
    for k in range(K):
        piv = k
        big = abs(M[k, k])
        for r in range(k + 1, K):
            if abs(M[r, k]) > big:
                big, piv = abs(M[r, k]), r
        if not big > 0.0:
            return False
        if piv != k:
            for j in range(K):
                M[k, j], M[piv, j] = M[piv, j], M[k, j]
            for j in range(n):
                R[k, j], R[piv, j] = R[piv, j], R[k, j]
        for r in range(k + 1, K):
            f = M[r, k] / M[k, k]
            if f != 0.0:
                for j in range(k, K):
                    M[r, j] -= f * M[k, j]
                for j in range(n):
                    R[r, j] -= f * R[k, j]
    for k in range(K - 1, -1, -1):
        for r in range(k + 1, K):
            f = M[k, r]
            if f != 0.0:
                for j in range(n):
                    R[k, j] -= f * R[r, j]
        for j in range(n):
            R[k, j] /= M[k, k]
    return True


@numba.njit(cache=True, nogil=True)
def eliminate_node_prices(P, shift, keep, X, W, schur, energy):
    """For each slot ``t`` the block ``Q = P[t] + shift I`` with the rows and columns not kept
    (``keep[a, t]`` False) made unit ones, and its node rows eliminated (`_solve_in_place` on
    ``Q_nn [w | V] = [Q_n0 | X_n]``): ``W[t] = [w | V]`` (``(K, 1 + c)``), ``schur[t] = Q_00 -
    Q_n0 . w`` (the energy price's Schur complement) and ``energy[t] = X_0 - Q_n0 . V``. ``P``:
    ``(H, 1 + K, 1 + K)``, ``keep``: ``(1 + K, H)``, ``X``: ``(1 + K, H, c)``. False where a pivot
    vanishes (a slot's node block is singular), the outputs then partly written."""
    H, A = P.shape[0], P.shape[1]
    K, c = A - 1, X.shape[2]
    Q, M = np.empty((A, A)), np.empty((K, K))
    R = np.empty((K, 1 + c))
    for t in range(H):
        for a in range(A):
            for b in range(A):
                if keep[a, t] and keep[b, t]:
                    Q[a, b] = P[t, a, b] + (shift if a == b else 0.0)
                else:
                    Q[a, b] = 1.0 if a == b else 0.0
        for k in range(K):
            R[k, 0] = Q[k + 1, 0]
            for j in range(c):
                R[k, 1 + j] = X[k + 1, t, j]
        M[:, :] = Q[1:, 1:]
        if not _solve_in_place(M, R):
            return False
        s = Q[0, 0]
        for k in range(K):
            s -= Q[k + 1, 0] * R[k, 0]
        schur[t] = s
        for j in range(c):
            e = X[0, t, j]
            for k in range(K):
                e -= Q[k + 1, 0] * R[k, 1 + j]
            energy[t, j] = e
        for k in range(K):
            for j in range(1 + c):
                W[t, k, j] = R[k, j]
    return True
