"""The EV fleet's best response to a price vector, for all active EVs at once.

EV i, given prices ``lambda``, solves::

    max  sum_{tau < window_i} w_i log(1 + p_tau) - lambda_tau p_tau  -  pi u
    s.t. p_min <= p_tau <= p_max,   eta dt sum_tau p_tau + u = e,   u >= 0

Its KKT conditions give the water-filling curve ``p_tau(nu) = clip(w / (lambda_tau + nu) - 1,
p_min, p_max)`` (``p_max`` where ``lambda_tau + nu <= w / (1 + p_max)``) with one scalar ``nu``
per EV, ``nu >= nu_min = -pi eta dt``. The delivered energy ``E(nu)`` is non-increasing in
``nu``: if ``E(nu_min) <= e`` the EV takes ``nu = nu_min`` and reports ``u = e - E(nu_min)``
exactly; otherwise ``E(nu) = e`` has a root, found for every EV at once by Newton steps kept
inside a shrinking bracket (bisection where Newton would leave it) until the energy is met to
``energy_tol_kwh`` or the bracket collapses to machine precision.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from evsim.market import SlotProblem

__all__ = ["FleetResponse", "fleet_best_response", "curve_at"]

_MAX_ROOT_ITER = 200


@dataclass(frozen=True, slots=True, eq=False)
class FleetResponse:
    p_kw: np.ndarray  # (n, H) curves, 0 outside each window
    u_kwh: np.ndarray  # (n,) unmet energy
    nu: np.ndarray  # (n,) energy multipliers (+inf for EVs with nothing to charge)
    value: float  # sum of the EVs' local objectives at their optimum (nan when not asked for)
    root_iterations: int
    sens: np.ndarray | None = None  # (n, H) -dp/dlambda at fixed nu, on free entries, else 0
    binding: np.ndarray | None = None  # (n,) energy constraint met exactly (nu free, not at nu_min)


def curve_at(lam: np.ndarray, nu: np.ndarray, w: np.ndarray, p_min: np.ndarray, p_max: np.ndarray,
             mask: np.ndarray) -> np.ndarray:
    """Water-filling curves ``clip(w / (lam + nu) - 1, p_min, p_max)`` on each EV's window."""
    q = lam[None, :] + nu[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        p = w[:, None] / q - 1.0
    p = np.where(q * (1.0 + p_max[:, None]) <= w[:, None], p_max[:, None], p)
    p = np.minimum(np.maximum(p, p_min[:, None]), p_max[:, None])
    return np.where(mask, p, 0.0)


def _energy_and_slope(lam, nu, w, p_min, p_max, mask, c):
    q = lam[None, :] + nu[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        raw = w[:, None] / q - 1.0
        slope_terms = -w[:, None] / (q * q)
    at_max = q * (1.0 + p_max[:, None]) <= w[:, None]
    p = np.where(at_max, p_max[:, None], np.minimum(np.maximum(raw, p_min[:, None]), p_max[:, None]))
    free = mask & ~at_max & (raw > p_min[:, None]) & (raw < p_max[:, None])
    p = np.where(mask, p, 0.0)
    energy = c * p.sum(axis=1)
    slope = c * np.where(free, slope_terms, 0.0).sum(axis=1)
    return energy, slope, p


def fleet_best_response(problem: SlotProblem, lam: np.ndarray, nu0: np.ndarray | None = None,
                        energy_tol_kwh: float = 1e-11, sensitivities: bool = False,
                        lam0: np.ndarray | None = None, value: bool = True) -> FleetResponse:
    """Every active EV's optimal curve for the price vector ``lam`` (shape ``(H,)``).

    ``nu0`` warm-starts the root search (the previous iteration's multipliers, found at prices
    ``lam0``): the water level ``lambda + nu`` moves little when prices move, so each EV starts
    from ``nu0 - mean(lam - lam0)`` over its window. ``value=False`` skips the local objective
    (a log per entry) when the caller does not need it. With
    ``sensitivities`` the response also carries each curve's local price sensitivity
    ``s_tau = w / (lambda_tau + nu)^2 = (1 + p_tau)^2 / w`` on its free entries, from which the
    curve's Jacobian is ``dp/dlambda = -(diag(s) - s s' / sum(s))`` for an EV whose energy
    constraint binds, and ``-diag(s)`` for one that reports unmet energy.
    """
    n, H = problem.n_ev, problem.horizon
    lam = np.asarray(lam, dtype=np.float64)
    mask = problem.mask
    w, p_min, p_max, e = problem.w, problem.p_min_kw, problem.p_max_kw, problem.e_kwh
    c = problem.eta * problem.dt_h
    nu = np.full(n, np.inf)
    p = np.zeros((n, H))
    u = np.zeros(n)
    iters = 0
    active = (e > 0) & (problem.window > 0)
    u[(e > 0) & (problem.window == 0)] = e[(e > 0) & (problem.window == 0)]
    if np.any(active):
        idx = np.flatnonzero(active)
        lam_b = lam
        wi, lo_p, hi_p, mi, ci, ei = w[idx], p_min[idx], p_max[idx], mask[idx], c[idx], e[idx]
        nu_min = -problem.pi_c_per_kwh * ci
        # Windows are prefixes of the horizon, so per-window price extremes are prefix extremes.
        win = problem.window[idx]
        lam_max = np.maximum.accumulate(lam)[win - 1]
        lam_min = np.minimum.accumulate(lam)[win - 1]
        # At nu_min an EV whose dearest slot still leaves it at p_max takes p_max everywhere:
        # its energy is c p_max window, no pass over its curve needed.
        all_max = (lam_max + nu_min) * (1.0 + hi_p) <= wi
        e_max = ci * hi_p * win
        p_at_min = np.where(mi, hi_p[:, None], 0.0)
        some = np.flatnonzero(~all_max)
        if some.size:
            e_s, _, p_s = _energy_and_slope(lam_b, nu_min[some], wi[some], lo_p[some], hi_p[some], mi[some], ci[some])
            e_max[some] = e_s
            p_at_min[some] = p_s
        short = e_max <= ei  # even the highest willingness cannot meet the request
        nu_i = nu_min.copy()
        p_i = p_at_min
        u_i = np.where(short, ei - e_max, 0.0)
        todo = np.flatnonzero(~short)
        if todo.size:
            start = None
            if nu0 is not None:
                start = np.asarray(nu0, dtype=np.float64)[idx[todo]]
                if lam0 is not None:  # windows are prefixes: mean price change from a prefix sum
                    csum = np.concatenate([[0.0], np.cumsum(lam - np.asarray(lam0, dtype=np.float64))])
                    win = problem.window[idx[todo]]
                    start = start - csum[win] / np.maximum(win, 1)
            # upper end of the bracket: every p at p_min, reached at w/(1+p_min) - min price
            nu_top = np.maximum(wi[todo] / (1.0 + lo_p[todo]) - lam_min[todo], nu_min[todo])
            r_nu, r_p, iters = _solve_roots(lam_b, wi[todo], lo_p[todo], hi_p[todo], mi[todo], ci[todo],
                                            ei[todo], nu_min[todo], start, energy_tol_kwh,
                                            e_lo=e_max[todo], nu_hi=nu_top)
            nu_i[todo] = r_nu
            p_i[todo] = r_p
        nu[idx], p[idx], u[idx] = nu_i, p_i, u_i
    val = float("nan")
    if value:
        val = float(np.sum(np.where(mask, w[:, None] * np.log1p(p) - lam[None, :] * p, 0.0))
                    - problem.pi_c_per_kwh * np.sum(u))
    sens = binding = None
    if sensitivities:
        free = mask & (p > p_min[:, None]) & (p < p_max[:, None]) & np.isfinite(nu)[:, None]
        sens = np.where(free, (1.0 + p) ** 2 / w[:, None], 0.0)
        binding = np.isfinite(nu) & (u <= 0.0)
    return FleetResponse(p_kw=p, u_kwh=u, nu=nu, value=val, root_iterations=iters, sens=sens, binding=binding)


def _solve_roots(lam, w, p_min, p_max, mask, c, e, nu_lo, nu0, tol, e_lo=None, nu_hi=None):
    """Safeguarded Newton on ``E(nu) = e`` for each row; ``E(nu_lo) > e`` holds for every row.

    Each row keeps a bracket ``[lo, hi]`` with ``E(lo) > e >= E(hi)``. A Newton step that
    leaves the bracket (a kink of E) is replaced by a regula-falsi step on the bracket, with
    the Illinois modification so that a stale end cannot stall it: superlinear either way.
    """
    H = lam.shape[0]
    if nu_hi is None:  # upper end of the bracket: every p at p_min there, E(nu_hi) = c p_min window <= e
        nu_hi = np.max(np.where(mask, w[:, None] / (1.0 + p_min[:, None]) - lam[None, :], -np.inf), axis=1)
        nu_hi = np.maximum(nu_hi, nu_lo)
    lo, hi = nu_lo.copy(), np.array(nu_hi, dtype=np.float64)
    if e_lo is None:
        e_lo = _energy_and_slope(lam, lo, w, p_min, p_max, mask, c)[0]
    f_lo = e_lo - e  # > 0
    f_hi = c * p_min * mask.sum(axis=1) - e  # <= 0
    if nu0 is not None:
        nu = np.where(np.isfinite(nu0), nu0, np.nan)
    else:
        nu = np.full(w.shape, np.nan)
    missing = ~np.isfinite(nu) | (nu <= lo) | (nu >= hi)
    if np.any(missing):  # guess: every slot of the window free at the mean price
        window = mask.sum(axis=1)
        lam_mean = np.where(mask, lam[None, :], 0.0).sum(axis=1) / np.maximum(window, 1)
        guess = w / (e / (c * np.maximum(window, 1)) + 1.0) - lam_mean
        guess = np.where((guess > lo) & (guess < hi), guess, 0.5 * (lo + hi))
        nu = np.where(missing, guess, nu)
    tol_row = np.minimum(tol * np.maximum(1.0, e), 5e-10)  # the energy constraint holds to 1e-9 kWh
    out_nu = np.empty_like(nu)
    out_p = np.zeros((w.shape[0], H))
    rows = np.arange(w.shape[0])
    side = np.zeros(w.shape[0], dtype=np.int8)  # which end moved last (Illinois)
    it = 0
    while rows.size and it < _MAX_ROOT_ITER:
        it += 1
        energy, slope, p = _energy_and_slope(lam, nu, w, p_min, p_max, mask, c)
        err = energy - e
        done = (np.abs(err) <= tol_row) | (hi - lo <= 4 * np.finfo(float).eps * np.maximum(1.0, np.abs(nu)))
        if np.any(done):
            out_nu[rows[done]] = nu[done]
            out_p[rows[done]] = p[done]
            keep = ~done
            rows = rows[keep]
            w, p_min, p_max, mask, c, e = w[keep], p_min[keep], p_max[keep], mask[keep], c[keep], e[keep]
            nu, lo, hi, err, slope, tol_row = nu[keep], lo[keep], hi[keep], err[keep], slope[keep], tol_row[keep]
            f_lo, f_hi, side = f_lo[keep], f_hi[keep], side[keep]
            if not rows.size:
                break
        above = err > 0  # too much energy: the root lies at larger nu
        # Illinois: halve the function value kept at the end that did not move twice in a row
        f_hi = np.where(above & (side == 1), 0.5 * f_hi, f_hi)
        f_lo = np.where(~above & (side == -1), 0.5 * f_lo, f_lo)
        lo = np.where(above, nu, lo)
        f_lo = np.where(above, err, f_lo)
        hi = np.where(above, hi, nu)
        f_hi = np.where(above, f_hi, err)
        side = np.where(above, 1, -1).astype(np.int8)
        with np.errstate(divide="ignore", invalid="ignore"):
            newton = nu - err / slope
            falsi = lo - f_lo * (hi - lo) / (f_hi - f_lo)
        bad = ~np.isfinite(newton) | (newton <= lo) | (newton >= hi)
        falsi = np.where(np.isfinite(falsi) & (falsi > lo) & (falsi < hi), falsi, 0.5 * (lo + hi))
        nu = np.where(bad, falsi, newton)
    if rows.size:  # bracket exhausted without meeting the tolerance: take the last iterate
        energy, slope, p = _energy_and_slope(lam, nu, w, p_min, p_max, mask, c)
        out_nu[rows] = nu
        out_p[rows] = p
    return out_nu, out_p, it
