"""The EVs' root search, their sensitivities and values, compiled (numba): EV after EV over its own
window only, in one pass over memory per iteration (`evsim.agents.ev.EvFleet`, the one caller;
the curvature's rank-one terms are in `evsim.agents.curvature_kernel`).
The root search takes the EVs in chunks of ``CHUNK_EVS``, which `roots_parallel` spreads over
numba's threads (``NUMBA_NUM_THREADS``, every core by default), with the same answer to the
last bit as `roots`, which runs them one after another.

``tests/test_ev_kernel.py`` checks it against the model: a scalar root finder per EV, the EVs'
KKT conditions, the curvature formula. The sums are reassociated (so vectorised): the last bits
of a result may differ between processors, as numpy's own do.

The compiled code is cached next to this module (numba's ``cache=True``): the first fleet on a new
install compiles it once (2-7 s on a 2-core machine, quiet to loaded); a process then loads it once
(numba's import and its compiler's set-up, then the cached code: 1.0-1.4 s in a slow hour of a
2-core machine, `benchmarks.sweep_rate`'s dependency floor).
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["CHUNK_EVS", "roots", "roots_parallel", "row_sensitivities", "sensitivities", "values", "values_parallel"]

_EPS4 = 4.0 * np.finfo(np.float64).eps
_TINY = 1e-100  # lambda + nu <= 0: unlimited power wanted, clipped to p_max
CHUNK_EVS = 256  # `roots`'s chunks of EVs (their sums' order, and what a core takes at once)


@numba.njit(cache=True, error_model="numpy", nogil=True, inline="always")
def _free(x, lo1, hi1):
    """An entry at ``x = 1 + p`` (unclipped) is free: strictly between its power limits (one exactly
    at a limit is at it, so that `sensitivities` tells it from the curve alone)."""
    return (x > lo1) & (x < hi1)


@numba.njit(cache=True, error_model="numpy", nogil=True, fastmath={"reassoc"})
def _sums(L, n_w, nu, w, lo1, hi1):
    """The sums of one EV's curve at ``nu`` over its effective prices ``L[:n_w]``: of ``1 + p``,
    and of the free entries' ``w / (L + nu)`` and its square (reassociated: vectorised).

    Reassociation alone: with ``nsz`` as well, LLVM folds ``Ff + (r if free else 0.0)`` into a
    select of the running sum, a reduction its vectoriser does not take, and the whole loop stays
    scalar (over 100,000 x 96 entries 1.9 ns an entry, 0.36 ns vectorised). No ``nnan``: a kernel
    compiled with it answered differently compiled in the process and loaded from numba's cache
    (``tests/test_ev_kernel.py`` checks that the two agree)."""
    F = 0.0
    Ff = 0.0
    R2 = 0.0
    for t in range(n_w):
        r = w / max(L[t] + nu, _TINY)
        rc = min(max(r, lo1), hi1)
        F += rc
        free = _free(r, lo1, hi1)
        Ff += r if free else 0.0
        R2 += r * r if free else 0.0
    return F, Ff, R2


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _effective_prices(lam, i, row_prices, early, has_early, n_w, f_i, L):
    """EV ``i``'s effective prices into ``L[:n_w]`` (a partial last entry's lambda / f, less the
    early value); returns the lowest less the largest early value (the bracket's end where every
    entry is at ``p_min``), and the prices' sum."""
    lam_min = np.inf
    mean = 0.0
    emax = 0.0
    for t in range(n_w):
        x = lam[i, t] if row_prices else lam[0, t]
        mean += x
        lam_min = min(lam_min, x)
        L[t] = x
    if 1.0 - f_i > 0.0:
        L[n_w - 1] /= f_i
        lam_min = min(lam_min, L[n_w - 1])
    if has_early:
        for t in range(n_w):
            emax = max(emax, early[i, t])
            L[t] -= early[i, t]
    return lam_min - emax, mean


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _first_point(st, lo, hi):
    """Where the search starts: the restart value ``st`` inside the bracket, else its end or middle."""
    mid = 0.5 * (lo + hi)
    if np.isnan(st):
        return mid
    if st > lo and st < hi:
        return st
    if st <= lo:
        return lo
    return mid


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _energy_error(L, n_w, nu, wi, lo1_i, hi1_i, g1, c_i, e_i):
    """``E(nu) - e`` of one EV with the sums Newton's step needs (a partial last entry counts the
    share ``1 - g1`` of its energy)."""
    F, Ff, R2 = _sums(L, n_w, nu, wi, lo1_i, hi1_i)
    if g1 > 0.0:
        r = wi / max(L[n_w - 1] + nu, _TINY)
        rc = min(max(r, lo1_i), hi1_i)
        F -= g1 * (rc - 1.0)
        if _free(r, lo1_i, hi1_i):
            Ff -= g1 * r
            R2 -= g1 * r * r
    return c_i * (F - n_w) - e_i, Ff, R2


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _root(L, n_w, wi, c_i, e_i, g1, lo1_i, hi1_i, tol_i, lo, hi, nu, guess, f_hi, max_iter):
    """One EV's root of ``E(nu) = e`` in ``[lo, hi]`` from ``nu``: a Newton step on the free
    entries' curve where it stays in the bracket, else Illinois regula falsi; restarted at
    ``guess`` when ``E`` at ``nu_min = lo`` is above the request. Returns ``nu``, the error, whether
    the EV is short at ``nu_min``, the free entries' ``sum r^2`` and the passes taken."""
    numin = lo
    f_lo = np.nan
    side = 0
    it = 0
    while True:
        it += 1
        err, Ff, R2 = _energy_error(L, n_w, nu, wi, lo1_i, hi1_i, g1, c_i, e_i)
        at_min = nu <= numin
        short = at_min and err <= 0.0
        if abs(err) <= tol_i or short or hi - lo <= _EPS4 * max(1.0, abs(nu)) or it == max_iter:
            return nu, err, short, R2, it
        above = err > 0.0
        if above and side == 1:  # Illinois
            f_hi *= 0.5
        if (not above) and side == -1:
            f_lo *= 0.5
        if above:
            lo, f_lo = nu, err
        else:
            hi, f_hi = nu, err
        side = 1 if above else -1
        slope = -c_i * R2 / wi
        target = Ff - err / c_i
        newton = nu - err / slope * (Ff / target if target > 0.0 else 1.0)
        falsi = lo - f_lo * (hi - lo) / (f_hi - f_lo)
        if not (np.isfinite(falsi) and falsi > lo and falsi < hi):
            falsi = 0.5 * (lo + hi)
        if (not above) and np.isnan(f_lo) and not (newton > lo):
            nu = numin  # heading below nu_min, never tried there
        elif not np.isfinite(newton) or newton <= lo or newton >= hi:
            nu = falsi
        else:
            nu = newton
        if at_min and above and guess > lo and guess < hi:
            nu = guess  # E(nu_min) above the request: restart with every entry free


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _curve(L, n_w, nu, wi, f_i, lo1_i, hi1_i, p, i, sum_p, sum_s):
    """EV ``i``'s curve at ``nu`` into its row of ``p`` (indexed, not through a row view: a view per
    EV and round costs its reference counting; 0 beyond the window), its entries added to
    ``sum_p`` and their sensitivities to ``sum_s``: ``(1 + p)^2 / w`` on free entries, else 0, a
    partial last entry's (which sees ``lambda / f``) divided by ``f``."""
    s_t = 0.0
    for t in range(n_w):
        r = wi / max(L[t] + nu, _TINY)
        rc = min(max(r, lo1_i), hi1_i)
        p[i, t] = rc - 1.0
        sum_p[t] += rc - 1.0
        s_t = _sensitivity(r, wi, lo1_i, hi1_i)
        sum_s[t] += s_t
    if 1.0 - f_i > 0.0:  # (s_t: the last entry's)
        sum_s[n_w - 1] += (1.0 / f_i - 1.0) * s_t
    for t in range(n_w, p.shape[1]):
        p[i, t] = 0.0


@numba.njit(cache=True, error_model="numpy", nogil=True, inline="always")
def _sensitivity(x, w_i, lo1_i, hi1_i):
    """An entry's ``-dp/d(lambda / f) = x^2 / w`` at ``x = 1 + p``, where it is free (strictly between
    the power limits ``lo1 - 1`` and ``hi1 - 1``), else 0."""
    return x * x / w_i if _free(x, lo1_i, hi1_i) else 0.0


@numba.njit(cache=True, error_model="numpy", nogil=True)
def row_sensitivities(p, i, w_i, lo1_i, hi1_i, n_w, out):
    """Row ``i``'s sensitivities from its curve into ``out[:n_w]`` (`sensitivities`)."""
    for t in range(n_w):
        out[t] = _sensitivity(1.0 + p[i, t], w_i, lo1_i, hi1_i)  # 1 + p: exactly the search's x


@numba.njit(cache=True, error_model="numpy", nogil=True)
def sensitivities(p, w, lo1, hi1):
    """The sensitivities ``s = (1 + p)^2 / w = -dp/d(lambda / f)`` of the curves ``p`` (``n x H``)
    at their free entries, strictly between ``lo1 - 1`` and ``hi1 - 1`` (per row), else 0: the
    same floats as the search's ``w / (lambda / f + nu)^2`` (an entry exactly at a limit is at it),
    since ``1 + (x - 1) = x`` exactly for ``1 <= x < 2^53``."""
    n, H = p.shape
    s = np.empty((n, H))
    for i in range(n):
        for t in range(H):
            s[i, t] = _sensitivity(1.0 + p[i, t], w[i], lo1[i], hi1[i])
    return s


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _objective(L, n_w, wi, f_i, p_i):
    """One EV's local objective without its unmet energy's term over its effective prices ``L``,
    ``sum_tau f (w log(1 + p) - L p) = sum_tau f w log(1 + p) - lambda p + eta v f p``."""
    value = 0.0
    for t in range(n_w):
        p = p_i[t]
        if p == 0.0:  # an entry at no power adds nothing (and no log)
            continue
        ft = f_i if t == n_w - 1 else 1.0
        value += ft * (wi * np.log1p(p) - L[t] * p)
    return value


@numba.njit(cache=True, error_model="numpy", nogil=True)
def values(lam, row_prices, early, has_early, win, part_f, w, p):
    """Each EV's local objective (`_objective`) for its curve ``p`` at the prices ``lam`` (one row,
    or with ``row_prices`` one per EV): the sums `roots` returns with ``want_value``."""
    out = np.zeros(w.size)
    for chunk in range((w.size + CHUNK_EVS - 1) // CHUNK_EVS):
        _chunk_of_values(chunk, lam, row_prices, early, has_early, win, part_f, w, p, out)
    return out


@numba.njit(cache=True, error_model="numpy", nogil=True, parallel=True)
def values_parallel(lam, row_prices, early, has_early, win, part_f, w, p):
    """`values` with its chunks of EVs spread over numba's threads: the same answer (one float
    per EV; a function of its own, as `roots_parallel`)."""
    out = np.zeros(w.size)
    for chunk in numba.prange((w.size + CHUNK_EVS - 1) // CHUNK_EVS):
        _chunk_of_values(chunk, lam, row_prices, early, has_early, win, part_f, w, p, out)
    return out


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _chunk_of_values(chunk, lam, row_prices, early, has_early, win, part_f, w, p, out):
    """`values` for the EVs of one chunk of ``CHUNK_EVS``, into ``out``."""
    L = np.empty(lam.shape[1])
    for i in range(chunk * CHUNK_EVS, min(w.size, (chunk + 1) * CHUNK_EVS)):
        n_w = win[i]
        _effective_prices(lam, i, row_prices, early, has_early, n_w, part_f[i], L)
        out[i] = _objective(L, n_w, w[i], part_f[i], p[i])


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _chunk_of_roots(chunk, lam, row_prices, early, has_early, win, part_f, w, lo1, hi1, c, e, tol, nu_lo, e_floor,
                    start, max_iter, want_value, out):
    """`roots` for the EVs of one chunk, into the arrays ``out`` (`_outputs`): the chunk's sums added
    EV after EV into its row of ``chunk_p`` and ``chunk_s``."""
    out_nu, out_u, p, out_S, out_v, chunk_p, chunk_s, chunk_passes = out
    k, H = w.size, lam.shape[1]
    L = np.empty(H)
    for i in range(chunk * CHUNK_EVS, min(k, (chunk + 1) * CHUNK_EVS)):
        n_w = win[i]
        wi, c_i, e_i, f_i, lo1_i, hi1_i = w[i], c[i], e[i], part_f[i], lo1[i], hi1[i]
        lam_min, mean = _effective_prices(lam, i, row_prices, early, has_early, n_w, f_i, L)
        # the bracket from nu_min to the level where every entry is at p_min, the restart guess
        lo = nu_lo[i]
        hi = max(wi / lo1_i - lam_min, lo)
        guess = wi / (e_i / (c_i * n_w) + 1.0) - mean / n_w
        nu, err, short, R2, it = _root(L, n_w, wi, c_i, e_i, 1.0 - f_i, lo1_i, hi1_i, tol[i], lo, hi,
                                       _first_point(start[i], lo, hi), guess, e_floor[i] - e_i, max_iter)
        out_nu[i] = nu
        out_u[i] = -err if short else 0.0
        out_S[i] = R2 / wi
        _curve(L, n_w, nu, wi, f_i, lo1_i, hi1_i, p, i, chunk_p[chunk], chunk_s[chunk])
        if want_value:
            out_v[i] = _objective(L, n_w, wi, f_i, p[i])
        chunk_passes[chunk] = max(chunk_passes[chunk], it)


@numba.njit(cache=True, nogil=True)
def _outputs(k, H):
    """`roots`'s arrays for ``k`` EVs over ``H`` slots, and the number of chunks."""
    n_chunks = (k + CHUNK_EVS - 1) // CHUNK_EVS
    # p: each row written once, by `_curve`
    out = (np.empty(k), np.zeros(k), np.empty((k, H)), np.empty(k), np.zeros(k),
           np.zeros((n_chunks, H)), np.zeros((n_chunks, H)), np.zeros(n_chunks, dtype=np.int64))
    return out, n_chunks


@numba.njit(cache=True, nogil=True)
def _answer(out):
    """`roots`'s answer from its arrays: the chunks' sums added in order, their most passes."""
    out_nu, out_u, p, out_S, out_v, chunk_p, chunk_s, chunk_passes = out
    H = p.shape[1]
    p_sum = np.zeros(H)
    s_sum = np.zeros(H)
    for chunk in range(chunk_p.shape[0]):
        for t in range(H):
            p_sum[t] += chunk_p[chunk, t]
            s_sum[t] += chunk_s[chunk, t]
    passes = chunk_passes.max() if chunk_passes.size else 0
    return out_nu, out_u, p, out_S, passes, out_v, p_sum, s_sum


@numba.njit(cache=True, error_model="numpy", nogil=True)
def roots(lam, row_prices, early, has_early, win, part_f, w, lo1, hi1, c, e, tol, nu_lo, e_floor, start,
          max_iter, want_value):
    """Every EV's root of ``E(nu) = e`` (`evsim.agents.ev.EvFleet._roots` says how): returns ``nu``, ``u``,
    the curves ``p`` (0 outside the windows), each EV's ``sum(f s)`` over its sensitivities ``s``
    (`sensitivities`), the largest number of passes an EV took, with ``want_value`` each EV's
    local objective without its unmet energy's term, ``sum_tau f w log(1 + p) - lambda p + eta v
    f p`` (else 0), and the sums over the EVs of ``p`` and of ``s / f`` per slot.

    The EVs go in chunks of ``CHUNK_EVS``, each chunk's sums added EV after EV and then the
    chunks' in order: the same floats whether the chunks run one after another (here) or on the
    cores at once (`roots_parallel`)."""
    out, n_chunks = _outputs(w.size, lam.shape[1])
    for chunk in range(n_chunks):
        _chunk_of_roots(chunk, lam, row_prices, early, has_early, win, part_f, w, lo1, hi1, c, e, tol, nu_lo,
                        e_floor, start, max_iter, want_value, out)
    return _answer(out)


@numba.njit(cache=True, error_model="numpy", nogil=True, parallel=True)
def roots_parallel(lam, row_prices, early, has_early, win, part_f, w, lo1, hi1, c, e, tol, nu_lo, e_floor, start,
                   max_iter, want_value):
    """`roots` with its chunks spread over numba's threads (``NUMBA_NUM_THREADS``): the same answer.
    (A function of its own, not `roots` compiled a second time: numba's cache names its entries
    after the function, and the two compilations would share one.)"""
    out, n_chunks = _outputs(w.size, lam.shape[1])
    for chunk in numba.prange(n_chunks):
        _chunk_of_roots(chunk, lam, row_prices, early, has_early, win, part_f, w, lo1, hi1, c, e, tol, nu_lo,
                        e_floor, start, max_iter, want_value, out)
    return _answer(out)
