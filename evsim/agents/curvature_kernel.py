"""The EVs' part of the dual Hessian's rank-one terms, compiled (numba): ``M[g] -= sum_i weight_i
s_i s_i'`` over each binding EV's window, its sensitivities ``s_i`` made from its curve as the
root search's own floats (`evsim.agents.ev_kernel`); `evsim.agents.ev.EvFleet._subtract_rank_one`
is the one caller. A fleet of at least ``PARALLEL_RANK_ONE_EVS`` rows is summed in runs of rows
(`rank_one_parts`), each run on its own and the runs added in order, which
`subtract_rank_one_parallel` spreads over numba's threads with the same answer to the last bit
as `subtract_rank_one`: the runs depend on the problem alone, not on the machine's cores.
``tests/test_ev_kernel.py`` checks both against the curvature formula.
"""

from __future__ import annotations

import numba
import numpy as np

from evsim.agents.ev_kernel import row_sensitivities

__all__ = ["PARALLEL_RANK_ONE_EVS", "rank_one_parts", "subtract_rank_one", "subtract_rank_one_parallel",
           "subtract_rank_ones"]

# `subtract_rank_one`'s runs of rows for a fleet of at least PARALLEL_RANK_ONE_EVS (fewer with more
# groups: each run holds its own G x H x H sums), summed apart and added in order
RANK_ONE_PARTS, RANK_ONE_PARTS_GROUPS, PARALLEL_RANK_ONE_EVS = 8, 64, 4096


def rank_one_parts(n_rows: int, n_groups: int) -> int:
    """How many runs `subtract_rank_one` sums ``n_rows`` rows in: one below ``PARALLEL_RANK_ONE_EVS``
    rows, else ``RANK_ONE_PARTS`` (at most ``RANK_ONE_PARTS_GROUPS / n_groups``, at least one). A
    property of the problem alone, not of the machine's cores, so that every machine sums alike."""
    if n_rows < PARALLEL_RANK_ONE_EVS:
        return 1
    return max(1, min(RANK_ONE_PARTS, RANK_ONE_PARTS_GROUPS // max(n_groups, 1)))


@numba.njit(cache=True, nogil=True)
def _rank_one_rows(M, first, last, p, w, lo1, hi1, patched, patch_slots, patch_values, weight, win, group):
    """`subtract_rank_one`'s lower triangles for the rows ``first`` to ``last - 1``, into ``M``."""
    s_i = np.empty(M.shape[1])
    for i in range(first, last):
        a = weight[i]
        if a == 0.0:
            continue
        g = group[i]
        n_w = win[i]
        row_sensitivities(p, i, w[i], lo1[i], hi1[i], n_w, s_i)
        k = patched[i]
        if k >= 0:
            for j in range(patch_slots.size):
                if patch_slots[j] < n_w:
                    s_i[patch_slots[j]] = patch_values[k, j]
        for t in range(n_w):
            x = a * s_i[t]
            if x != 0.0:
                for u in range(t + 1):
                    M[g, t, u] -= x * s_i[u]


@numba.njit(cache=True, nogil=True)
def _add_parts(M, partial):
    """``M += sum_k partial[k]`` on the lower triangles, the parts in order; then ``M`` mirrored."""
    n_groups, H = M.shape[0], M.shape[1]
    for k in range(partial.shape[0]):
        for g in range(n_groups):
            for t in range(H):
                for u in range(t + 1):
                    M[g, t, u] += partial[k, g, t, u]
    _mirror(M)


@numba.njit(cache=True, nogil=True)
def _mirror(M):
    """Each ``M[g]``'s lower triangle copied onto its upper one."""
    n_groups, H = M.shape[0], M.shape[1]
    for g in range(n_groups):
        for t in range(H):
            for u in range(t):
                M[g, u, t] = M[g, t, u]


@numba.njit(cache=True, nogil=True)
def subtract_rank_one(M, p, w, lo1, hi1, patched, patch_slots, patch_values, weight, win, group, parts):
    """``M[g] -= sum_{i in g} weight_i s_i s_i'`` for symmetric ``M[g]`` (``G x H x H``, zero on
    entry: filled in place; ``group_i``: row ``i``'s ``g``), each row ``s_i`` zero beyond its
    window ``win_i``: the lower triangles over each window, mirrored at the end. The rows ``s_i``
    are made from the curves ``p`` (`sensitivities`, with ``w``, ``lo1``, ``hi1`` per row), one at
    a time; a row with ``patched[i] = k >= 0`` takes ``patch_values[k]`` in the slots
    ``patch_slots``. ``parts`` > 1: the rows in that many equal runs, each summed on its own and
    the runs added in order (`subtract_rank_one_parallel` runs them on numba's threads, with the
    same answer)."""
    n = p.shape[0]
    if parts <= 1:
        _rank_one_rows(M, 0, n, p, w, lo1, hi1, patched, patch_slots, patch_values, weight, win, group)
        _mirror(M)
        return
    partial = np.zeros((parts, M.shape[0], M.shape[1], M.shape[2]))
    for k in range(parts):
        _rank_one_rows(partial[k], k * n // parts, (k + 1) * n // parts, p, w, lo1, hi1, patched, patch_slots,
                       patch_values, weight, win, group)
    _add_parts(M, partial)


@numba.njit(cache=True, nogil=True, parallel=True)
def subtract_rank_one_parallel(M, p, w, lo1, hi1, patched, patch_slots, patch_values, weight, win, group, parts):
    """`subtract_rank_one` with its ``parts`` on numba's threads: the same answer."""
    n = p.shape[0]
    partial = np.zeros((parts, M.shape[0], M.shape[1], M.shape[2]))
    for k in numba.prange(parts):
        _rank_one_rows(partial[k], k * n // parts, (k + 1) * n // parts, p, w, lo1, hi1, patched, patch_slots,
                       patch_values, weight, win, group)
    _add_parts(M, partial)


def subtract_rank_ones(M, p, w, lo1, hi1, patched, patch_slots, patch_values, weight, win, group, spread: bool):
    """`subtract_rank_one` in `rank_one_parts`'s runs of rows; on numba's threads with ``spread``
    (the caller's say: enough active EVs, more than one thread, the main thread)."""
    parts = rank_one_parts(p.shape[0], M.shape[0])
    kernel = subtract_rank_one_parallel if parts > 1 and spread else subtract_rank_one
    kernel(M, p, w, lo1, hi1, patched, patch_slots, patch_values, weight, win, group, parts)
