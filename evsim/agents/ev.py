"""The EV fleet's best response to a price vector, for all active EVs at once.

EV i, given prices ``lambda``, solves (the rate form of `evsim.formulation`: money / dt)::

    max  sum_{tau in window_i} f_tau w_i log(1 + p_tau) + v_tau eta f_tau p_tau - lambda_tau p_tau  -  (pi / dt) u
    s.t. p_min <= p_tau <= p_max,   eta dt sum_tau f_tau p_tau + u = e,   u >= 0

where the window is ``start_i <= tau < window_i`` and ``f_tau`` is 1 except in its last slot, the
share of that slot the EV is planned to stay (``last_fraction``). Its KKT conditions give the water-filling curve
``p_tau(nu) = clip(w / (lambda_tau / f_tau - eta v_tau + nu) - 1, p_min, p_max)`` (``v``: the
early value of energy, `SlotProblem.early_value_c_per_kwh`, 0 unless given; ``p_max`` where
``lambda_tau / f_tau + nu <= w / (1 + p_max)``) with one scalar ``nu`` per EV,
``nu >= nu_min = -pi eta``: in a partial last slot the EV pays the station's power for the
whole slot but gets energy for its share of it. The delivered energy ``E(nu)`` is non-increasing in
``nu``: if ``E(nu_min) <= e`` the EV takes ``nu = nu_min`` and reports ``u = e - E(nu_min)``
exactly; otherwise ``E(nu) = e`` has a root, found for every EV at once by Newton steps kept
inside a shrinking bracket (regula falsi where Newton would leave it) until the energy is met
to ``energy_tol_kwh`` or the bracket collapses to machine precision.

`EvFleet` holds one slot's fleet and answers price vectors round after round; it remembers each
EV's multiplier, so that the next round's root search starts from it less the mean price change
over the EV's window (exact for an EV whose free entries are equally sensitive): near the
equilibrium at most two passes over an EV's curve per round. A round writes the curves alone: their
sensitivities are made from them where the price rule asks (`FleetResponse.sens`).

The root search (and the EVs' rank-one curvature, `EvFleet.add_curvature`) is compiled
(`evsim.agents.ev_kernel`, numba): EV after EV over its own window only, one pass over memory per
iteration. A process loads it once, with its first fleet (numba's import and its compiler's
set-up, then the cached code: about 0.3 s on a quiet 2-core machine, more on a loaded one).
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from evsim.agents.ev_entries import PartialEntries, limit_secants
from evsim.agents.fleet_response import FleetResponse
from evsim.formulation import in_window, unmet_rate
from evsim.market import SlotProblem

if TYPE_CHECKING:
    from evsim.network import NodeLimits

__all__ = ["EvFleet", "FleetResponse", "fleet_best_response"]

_MAX_ROOT_ITER = 200
# the root search goes on numba's threads from this many active EVs (16 chunks of
# `evsim.agents.ev_kernel.CHUNK_EVS`): on the 2-core VM two threads took a round 1.5-1.8x as fast
# at 10,000 and 100,000 EVs, 1.3x at 3,000, and at 1,000 now faster, now slower (0.7-1.7x)
_PARALLEL_EVS = 4096
_NO_PATCH = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros((0, 0)))  # `FleetResponse.sens_patch`
NOT_ARRIVED_C_PER_KWH = 1e9  # an entry's extra price before its EV arrives: w / (lambda + it) < 1, p = 0


class EvFleet:
    """The active EVs of one slot problem, answering price vectors (see the module docstring).

    Only EVs with energy to charge and a non-empty window take part; the others report
    ``p = 0`` and, with a request but no window, ``u = e``. The root search is
    `evsim.agents.ev_kernel`'s.
    """

    def __init__(self, problem: SlotProblem, energy_tol_kwh: float = 1e-11):
        self.problem = problem
        n, H = problem.n_ev, problem.horizon
        e, window = problem.e_kwh, problem.window
        c = problem.eta * problem.dt_h
        active = (e > 0) & (window > 0)
        self._u_idle = np.where((e > 0) & (window == 0), e, 0.0)
        idx = np.flatnonzero(active)
        self._idx, self._all = idx, idx.size == n
        p_min = problem.p_min_kw[idx]
        self._w = problem.w[idx][:, None]
        # energy now is worth more than at the window's end: a per-entry price discount eta * v
        ev = problem.early_value_c_per_kwh
        self._early = None if ev is None else np.where(problem.mask[idx], ev[idx], 0.0) * problem.eta[idx][:, None]
        if (window_start := problem.window_start) is not None:  # not arrived: the prefix it runs over costs more
            self._early = np.where(np.arange(H) < window_start[idx][:, None], -NOT_ARRIVED_C_PER_KWH,
                                   0.0 if self._early is None else self._early)
        self._lo1 = (1.0 + p_min)[:, None]
        self._hi1 = (1.0 + problem.p_max_kw[idx])[:, None]
        self._c, self._e, self._win = c[idx], e[idx], window[idx]
        self._pi_rate = unmet_rate(problem.pi_c_per_kwh, problem.dt_h)
        self._uw = np.ones(n) if problem.unmet_weight is None else problem.unmet_weight
        self._nu_min = -self._pi_rate * self._c * self._uw[idx]  # = -pi eta (times the unmet weight)
        # a partial last slot (f < 1): its entry sees the price lambda / f and counts f of its energy
        frac = problem.last_fraction[idx]
        part = np.flatnonzero(frac < 1.0)
        self._partials = PartialEntries(part, self._win[part] - 1, frac[part], idx.size, H)
        self._first = problem.start[idx]  # outside [first, window): infinite prices (`_entry_prices`)
        self._e_floor = self._c * p_min * np.where(frac < 1.0, self._win - 1 + frac, self._win)  # at p_min (<= e)
        self._tol = np.minimum(energy_tol_kwh * np.maximum(1.0, self._e), 5e-10)
        # the last answer, for the next warm start
        self._nu: np.ndarray | None = None
        self._lam = np.zeros(0)
        self._short = np.zeros(0, dtype=bool)  # who fell short in the last answer
        # the kernel's per-EV constants, as contiguous arrays of fixed types: those that make each
        # EV's effective prices and its objective (`ev_kernel.values` takes these alone), then
        # those of its root search
        f_row = np.ones(idx.size)
        f_row[part] = frac[part]
        c64 = np.ascontiguousarray
        self._price_args = (
            c64(self._early) if self._early is not None else np.zeros((1, 1)), self._early is not None,
            c64(self._win, dtype=np.int64), f_row, c64(self._w[:, 0]))
        self._search_args = (
            c64(self._lo1[:, 0]), c64(self._hi1[:, 0]), c64(self._c, dtype=np.float64),
            c64(self._e, dtype=np.float64), c64(self._tol), c64(self._nu_min, dtype=np.float64),
            c64(self._e_floor, dtype=np.float64))
        self._all_win = c64(window, dtype=np.int64)
        # every EV's w, 1 + p_min, 1 + p_max: a response's sensitivities are made from its curves
        self._curve_limits = (c64(problem.w, dtype=np.float64), c64(1.0 + problem.p_min_kw, dtype=np.float64),
                              c64(1.0 + problem.p_max_kw, dtype=np.float64))
        self._nodes = problem.nodes if problem.has_nodes else None  # the node limits, if any
        # each EV's group for the curvature kernel: all 0 (the station), or the node limits'
        # (a writable int64 copy of their read-only array: numba compiles read-only ones apart)
        self._kernel_groups = (np.zeros(n, dtype=np.int64),
                               self._nodes.group.astype(np.int64) if self._nodes is not None else None)

    # -- warm start --------------------------------------------------------------------------
    def _free_guess(self, lam):
        """The multiplier at which every entry of the window would be free at its mean price
        (``lam``: one price vector, or one row per active EV)."""
        win = self._win
        return self._w[:, 0] / (self._e / (self._c * win) + 1.0) - _window_mean(lam, win)

    def _start(self, lam, nu0, lam0):
        """Initial multipliers: the caller's or the last answer's, less the window's mean price
        change since (the exact move of an EV whose free entries are equally sensitive), or a
        guess with every entry free; an EV short in the last answer at ``nu_min``."""
        win = self._win
        if nu0 is not None:
            start = np.asarray(nu0, dtype=np.float64)[self._idx]
            if lam0 is not None:  # windows are prefixes: mean price change from a prefix sum
                start = start - _window_mean(lam - np.asarray(lam0, dtype=np.float64), win)
            return np.where(np.isfinite(start), start, np.nan)
        if self._nu is None:
            return self._free_guess(lam)
        return np.where(self._short, self._nu_min, self._nu - _window_mean(lam - self._lam, win))

    # -- one answer ----------------------------------------------------------------------------
    def respond(self, lam: np.ndarray, *, sensitivities: bool = False, value: bool = False,
                nu0: np.ndarray | None = None, lam0: np.ndarray | None = None,
                row_price: np.ndarray | None = None) -> FleetResponse:
        """Every active EV's optimal curve for the price vector ``lam`` (shape ``(H,)``), plus, with
        ``row_price`` ``(n_ev, H)``, each EV's own charges on top of it (the congestion prices of
        the nodes above it, `evsim.network.NodeLimits.ev_price`).

        ``nu0`` (one entry per EV of the problem), found at prices ``lam0``, overrides the
        warm start from the previous answer. With ``sensitivities`` the response also carries
        each curve's sensitivity ``s_tau = w / (lambda_tau / f_tau + nu)^2 = (1 + p_tau)^2 / w`` on
        its free entries, from which the curve's Jacobian is ``dp/dlambda = -(diag(s / f) - s s' /
        sum(f s))`` for an EV whose energy constraint binds and ``-diag(s / f)`` for one that
        reports unmet energy (``sens_price`` = the fleet's ``sum_i s_i / f_i``, ``sens_energy`` =
        each EV's ``sum(f s)``). ``value`` adds the EVs' summed local objective (a log per entry).
        """
        pb = self.problem
        n, H = pb.n_ev, pb.horizon
        lam = np.asarray(lam, dtype=np.float64)
        k = self._idx.size
        passes = 0
        price = lam if row_price is None else lam[None, :] + np.asarray(row_price, dtype=np.float64)[self._idx]
        if k:
            start = self._start(price, nu0, lam0)
            nu_k, u_k, p_k, S_k, passes, v_k, load_k, sens_price = self._roots(price, start, value)
            short = u_k > 0
            self._nu, self._lam, self._short = nu_k, price, short
        binding: np.ndarray | None = None
        sens_energy: np.ndarray | None = None
        if k and self._all:  # every EV takes part: the answer is the search's own arrays
            p, nu, u = p_k, nu_k, u_k
            if sensitivities:
                binding, sens_energy = ~short, S_k
        else:
            p, nu, u = np.zeros((n, H)), np.full(n, np.inf), self._u_idle.copy()
            if k:
                p[self._idx], nu[self._idx], u[self._idx] = p_k, nu_k, u_k
            if sensitivities:
                binding, sens_energy = np.zeros(n, dtype=bool), np.zeros(n)
                if k:
                    binding[self._idx], sens_energy[self._idx] = ~short, S_k
        if not sensitivities:
            sens_price = None
        elif not k:
            sens_price = np.zeros(H)
        val = float("nan")
        if value:  # the kernel's sums, plus the unmet energy's term
            val = (float(v_k.sum()) if k else 0.0) - self._pi_rate * float(np.sum(self._uw * u))
        response = FleetResponse(p_kw=p, load_kw=load_k if k else np.zeros(H), u_kwh=u, nu=nu, value=val,
                                 root_iterations=passes, binding=binding, sens_price=sens_price,
                                 sens_energy=sens_energy, curve_limits=self._curve_limits if sensitivities else None)
        if sensitivities and self._nodes is not None:  # the same sums per group of the nodes' EVs
            groups = self._group_sens(_reported(response.sens)) if k else np.zeros((self._nodes.coeff.shape[1], H))
            response = replace(response, sens_price_groups=groups)
        return response

    def secant_response(self, response: FleetResponse, price: np.ndarray, half_width: float,
                        slots: np.ndarray | None = None) -> FleetResponse:
        """``response`` (one with sensitivities, to the prices ``price``: one vector, or one row per
        EV of the problem) with the sensitivity of each curve entry at a power limit replaced by
        its secant over the prices ``half_width`` [c/kWh, in the entry's ``lambda / f``] either
        side, at the EV's ``nu``: ``(p(x - h) - p(x + h)) / 2h`` with ``p(x) = clip(w / x - 1,
        p_min, p_max)``; an entry between its limits keeps its derivative. At a limit the
        derivative is 0, yet with a small ``w`` an entry goes from ``p_max`` to ``p_min`` within
        ``w (p_max - p_min) / ((1 + p_min)(1 + p_max))`` c/kWh (0.87 c/kWh at ``w = 1``, 0 to
        6.6 kW): a step of the prices of that size moves it. The secant is what it moves over a
        step of ``half_width`` either way (0 for an entry further than that from its kink); one
        float per entry, as the derivative. ``slots`` (a mask over the horizon): the secants in
        those slots only, the derivatives elsewhere."""
        if response.curve_limits is None or response.sens_patch is not None:
            raise ValueError("secant_response takes a response with sensitivities and no secants yet")
        k = self._idx.size
        if not k or not half_width > 0 or (slots is not None and not np.any(slots)):
            return response
        cols = np.arange(self.problem.horizon) if slots is None else np.flatnonzero(slots)
        evs = np.flatnonzero(self._win > cols[0])  # the active EVs with an entry there (windows are prefixes)
        ev_ids = self._idx[evs]
        rows = np.asarray(price, dtype=np.float64)
        rows = rows[ev_ids] if rows.ndim == 2 else rows
        x = self._entry_prices(rows, cols, evs) + response.nu[ev_ids][:, None]
        from evsim.agents.ev_kernel import sensitivities
        at = np.ix_(ev_ids, cols)
        derivative = sensitivities(np.ascontiguousarray(response.p_kw[at]),
                                   *(lim[ev_ids] for lim in self._curve_limits))
        secant = limit_secants(x, derivative, self._w[evs], self._lo1[evs], self._hi1[evs], half_width)
        # the sums move by the entries that changed alone (those EVs' entries in ``cols``)
        change = secant - derivative
        sens_energy = _reported(response.sens_energy).copy()
        sens_energy[ev_ids] += self._energy_sens(change, cols, evs)
        sens_price = _reported(response.sens_price).copy()
        sens_price[cols] += self._price_sens(change, cols=cols, evs=evs)
        out = replace(response, sens_patch=(ev_ids, cols, secant), sens_energy=sens_energy, sens_price=sens_price)
        if self._nodes is not None:
            out = replace(out, sens_price_groups=self._group_sens(_reported(out.sens)))
        return out

    def _entry_prices(self, lam: np.ndarray, cols: np.ndarray, evs: np.ndarray) -> np.ndarray:
        """``(evs.size, cols.size)`` the price per curve entry of the active EVs ``evs`` (positions
        among them) in the slots ``cols``, ``lambda / f - eta v`` (``lam``: one vector, or one row
        per EV of ``evs``), infinite outside its window (where the curve is at ``p_min``): the
        water-filling curve is ``clip(w / (L + nu) - 1, p_min, p_max)``."""
        at = np.ix_(evs, cols)
        L = np.broadcast_to((lam if lam.ndim == 2 else lam[None, :])[:, cols], (evs.size, cols.size)) + 0.0  # copy
        rows, j, f = self._partials.among(cols, evs)
        L[rows, j] /= f
        if self._early is not None:
            L -= self._early[at]
        L[~in_window(self._first[evs], self._win[evs], cols)] = np.inf
        return L

    def _energy_sens(self, s_k: np.ndarray, cols: np.ndarray, evs: np.ndarray) -> np.ndarray:
        """Each active EV's ``sum_tau f_tau s_tau`` (a partial last entry counts f of its energy);
        ``s_k`` over the slots ``cols`` and the active EVs ``evs``, its sums over those."""
        S_k = s_k.sum(axis=1)
        rows, j, f = self._partials.among(cols, evs)
        S_k[rows] -= (1.0 - f) * s_k[rows, j]
        return S_k

    def _price_sens(self, s_k: np.ndarray, cols: np.ndarray, evs: np.ndarray) -> np.ndarray:
        """The ``sum_i s_i / f_i`` per slot (as ``sens_price``; a partial entry sees lambda / f) of
        ``s_k``, over the slots ``cols`` and the active EVs ``evs``."""
        sens_price = s_k.sum(axis=0)
        rows, j, f = self._partials.among(cols, evs)
        np.add.at(sens_price, j, (1.0 / f - 1.0) * s_k[rows, j])
        return sens_price

    def add_curvature(self, M: np.ndarray, response: FleetResponse) -> np.ndarray:
        """``M`` (``H x H``, changed in place) plus the EVs' part of the dual Hessian from their
        reports in ``response`` (one with sensitivities): ``sum_i diag(s_i / f_i) - sum_{i binding}
        s_i s_i' / sum(f_i s_i)``."""
        M[np.diag_indices(M.shape[0])] += response.sens_price
        self._subtract_rank_one(M[None], response, None)
        return M

    def group_curvature(self, response: FleetResponse) -> np.ndarray:
        """``(G, H, H)``: per group of the node limits' EVs (`evsim.network.NodeLimits.group`), the
        same as `add_curvature` over the group's EVs alone."""
        H = self.problem.horizon
        groups = _reported(response.sens_price_groups)
        J = np.zeros((groups.shape[0], H, H))
        J[:, np.arange(H), np.arange(H)] = groups
        self._subtract_rank_one(J, response, self._node_limits().group)
        return J

    def _subtract_rank_one(self, J: np.ndarray, response: FleetResponse, group: np.ndarray | None) -> None:
        """``J[g] -= sum_{i in g, binding} s_i s_i' / S_i`` (``J``: ``(G, H, H)``, in place; every EV
        in group 0 without ``group``)."""
        binding = _reported(response.binding)
        if not np.any(binding):
            return
        from evsim.agents.curvature_kernel import subtract_rank_ones
        S = _reported(response.sens_energy)
        weight = np.where(binding & (S > 0), 1.0 / np.where(S > 0, S, 1.0), 0.0)
        part = np.zeros_like(J)  # over each window only
        # the kernel makes each row's sensitivities from its curve, the secants' entries patched in
        patched = np.full(self.problem.n_ev, -1, dtype=np.int64)
        evs, slots, values = response.sens_patch or _NO_PATCH
        patched[evs] = np.arange(evs.size)
        subtract_rank_ones(part, np.ascontiguousarray(response.p_kw, dtype=np.float64), *self._curve_limits,
                           patched, np.ascontiguousarray(slots, dtype=np.int64),
                           np.ascontiguousarray(values, dtype=np.float64), weight, self._all_win,
                           self._kernel_groups[group is not None], _spread_over_cores(self._idx.size))
        J += part

    def _node_limits(self) -> NodeLimits:
        if self._nodes is None:
            raise ValueError("the fleet's problem has no node limits: its answers have no node groups")
        return self._nodes

    def _group_sens(self, sens: np.ndarray) -> np.ndarray:
        """``(G, H)`` per group of the nodes' EVs, ``sum_i s_i / f_i`` (as ``sens_price``) of the
        sensitivities ``sens`` (a row per EV of the problem)."""
        sf = sens[self._idx]  # (a copy)
        rows, j, f = self._partials.among()
        sf[rows, j] /= f
        return self._node_limits().group_sums(sf, rows=self._idx)

    def value(self, lam: np.ndarray, p: np.ndarray, u: np.ndarray) -> float:
        """The EVs' summed local objective (rate form) for curves ``p`` and unmet energy ``u``, at
        prices ``lam`` (one vector, or one row per EV of the problem): the kernel's sums
        (`evsim.agents.ev_kernel.values`, as `respond` with ``value`` gives them) and the unmet
        energy's term."""
        from evsim.agents.ev_kernel import values, values_parallel
        unmet = self._pi_rate * float(np.sum(self._uw * u))
        if not self._idx.size:
            return -unmet
        lam, p = np.asarray(lam, dtype=np.float64), np.asarray(p, dtype=np.float64)
        rows = lam.ndim == 2
        prices = np.ascontiguousarray((lam if self._all else lam[self._idx]) if rows else lam[None, :])
        own = np.ascontiguousarray(p if self._all else p[self._idx])  # (every EV active: no copy)
        kernel = values_parallel if _spread_over_cores(self._idx.size) else values
        return float(kernel(prices, rows, *self._price_args, own).sum()) - unmet

    def _roots(self, lam, start, value: bool):
        """Safeguarded Newton on ``E(nu) = e`` for every active EV (`evsim.agents.ev_kernel.roots`;
        ``lam``: one price vector, or one row per active EV), with ``nu >= nu_min``: each EV keeps
        a bracket ``[lo, hi]`` with ``E(lo) > e >= E(hi)`` (``lo`` from ``nu_min``, ``hi`` where
        every entry is at ``p_min``); a Newton step (on 1 / the free energy) that would leave it
        is a regula-falsi step with the Illinois modification, one below ``lo`` tries ``nu_min``
        (the EV may be short). An EV is done when its energy is met to its tolerance, when
        ``E(nu_min) <= e`` (short: ``u = e - E(nu_min)``) or when its bracket has collapsed to
        machine precision. Returns ``nu``, ``u``, the curves ``p`` (0 outside the windows), each
        EV's ``sum(f s)`` over its sensitivities ``s`` (``(1 + p)^2 / w`` on free entries, else 0),
        the most passes an EV took, with ``value`` each EV's local objective without the unmet
        energy's term, and the sums of ``p`` and of ``s / f`` per slot (``sens_price``)."""
        from evsim.agents.ev_kernel import roots, roots_parallel
        rows = lam.ndim == 2
        prices = np.ascontiguousarray(lam if rows else lam[None, :], dtype=np.float64)
        # from _PARALLEL_EVS on, from the main thread (numba's fallback threading layer takes one
        # caller at a time): the chunks on numba's threads, the same answer
        kernel = roots_parallel if _spread_over_cores(start.size) else roots
        return kernel(prices, rows, *self._price_args, *self._search_args,
                      np.ascontiguousarray(start, dtype=np.float64), _MAX_ROOT_ITER, bool(value))


def _spread_over_cores(n_active: int) -> bool:
    """A kernel over ``n_active`` EVs may run on numba's threads: at least ``_PARALLEL_EVS`` of them,
    more than one thread, and called from the main thread."""
    import threading

    import numba
    return (n_active >= _PARALLEL_EVS and numba.get_num_threads() > 1
            and threading.current_thread() is threading.main_thread())


def _reported(x: np.ndarray | None) -> np.ndarray:
    """A sensitivity a response carries only when asked for (``respond(..., sensitivities=True)``)."""
    if x is None:
        raise ValueError("the response carries no sensitivities: it was not asked for them (sensitivities=True)")
    return x


def _window_mean(x: np.ndarray, win: np.ndarray) -> np.ndarray:
    """Each row's mean of ``x`` over its window ``tau < win`` (``x``: one vector for every row,
    or one row each); windows are prefixes, so a prefix sum."""
    if x.ndim == 2:
        return np.cumsum(x, axis=1)[np.arange(win.size), win - 1] / win
    return np.concatenate([[0.0], np.cumsum(x)])[win] / win


def fleet_best_response(problem: SlotProblem, lam: np.ndarray, nu0: np.ndarray | None = None,
                        energy_tol_kwh: float = 1e-11, sensitivities: bool = False,
                        lam0: np.ndarray | None = None, value: bool = True) -> FleetResponse:
    """One answer of a fresh `EvFleet` (see `EvFleet.respond`); ``nu0``, found at prices
    ``lam0``, warm-starts the root search."""
    return EvFleet(problem, energy_tol_kwh).respond(lam, sensitivities=sensitivities, value=value,
                                                    nu0=nu0, lam0=lam0)
