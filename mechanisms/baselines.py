"""The peers' scheduling baselines (as acnportal defines them): no market, no prices asked of anyone.

Every slot each active EV can take ``need = min(p_max, e / (eta dt f))`` (what fills its request
in the part of the slot it is planned to be there). The station limit is shared out:

- ``edf``, earliest deadline first, and ``llf``, least laxity first: the EVs in order of their
  planned departure (``edf``) or of their laxity, the time left minus the time it takes to charge
  the rest at full power (``llf``); each takes its need while the limit lasts, the next one the
  rest (a stable sort: ties keep the order of arrival). Vectorised: a cumulative sum in that order.
- ``round_robin``: every EV gets the same power, up to its need, which is the limit of acnportal's
  round robin when its increments go to zero (max-min fair sharing; a water level over the needs).

With node limits below the station (`evsim.network`) each rule respects every one of them: the
sorted rules give each EV, in order, the most it can take with the EVs before it served (every
node above it and the station keep their limits); round robin raises one level for all until a
node (or the station) is full, then freezes the EVs below it and raises the others (max-min
fairness, progressive filling). Both vectorised over the EVs: the sorted rule as a fixed point of
its triangular system (Jacobi sweeps, exact after at most n, in practice a few), round robin one
level per node that fills.

Departures are what the world plans (the announced ones, re-estimated for EVs that overstay:
`evsim.departures`), never the real ones. The storage stays idle; the reported price is the DSO's
marginal cost of the load.
"""

from __future__ import annotations

import time

import numpy as np

from evsim.formulation import marginal_cost
from evsim.market import SlotDecision, SlotDiagnostics, SlotProblem

__all__ = [
    "EarliestDeadlineFirst",
    "LeastLaxityFirst",
    "RoundRobin",
    "allocate_in_order",
    "equal_share",
    "need_kw",
]


def need_kw(problem: SlotProblem) -> np.ndarray:
    """The power that fills each EV's request in this slot, at most ``p_max`` [kW]; 0 for an EV
    that has not arrived (``SlotProblem.window_start``)."""
    f0 = np.where(problem.window == 1, problem.last_fraction, 1.0)
    need = np.minimum(problem.p_max_kw, problem.e_kwh / (problem.eta * problem.dt_h * f0))
    return np.where(problem.arrived, need, 0.0)


def _limits(problem: SlotProblem, limit_kw: float) -> tuple[np.ndarray, np.ndarray]:
    """The slot's constraints as rows: the station (every EV, coefficient 1) and each node."""
    nodes = problem.nodes
    if nodes is None:
        return np.ones((1, problem.n_ev)), np.array([limit_kw])
    A = np.vstack([np.ones(problem.n_ev), nodes.row_coeff])
    return A, np.concatenate([[limit_kw], nodes.limit_kw[:, 0]])


def _rows(A: np.ndarray | None, L: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    if A is None or L is None:
        raise ValueError(f"constraint rows need both A and L: got A={'absent' if A is None else 'given'}, "
                         f"L={'absent' if L is None else 'given'}")
    return A, L


def allocate_in_order(need: np.ndarray, order: np.ndarray, limit_kw: float, A: np.ndarray | None = None,
                      L: np.ndarray | None = None) -> np.ndarray:
    """Each EV in ``order`` takes its need while ``limit_kw`` lasts (the last one what is left);
    with constraint rows ``A p <= L`` (`_limits`), the most that every row it is on leaves it."""
    if A is not None or L is not None:
        return _in_order_rows(need, order, *_rows(A, L))
    p = np.zeros_like(need)
    sorted_need = need[order]
    before = np.cumsum(sorted_need) - sorted_need
    p[order] = np.clip(limit_kw - before, 0.0, sorted_need)
    return p


def _in_order_rows(need: np.ndarray, order: np.ndarray, A: np.ndarray, L: np.ndarray) -> np.ndarray:
    """The greedy in ``order`` under ``A p <= L``: ``p_i = min(need_i, min_rows (L - A p_before) / A_i)^+``,
    a triangular system solved by Jacobi sweeps from ``need`` (each sweep fixes at least the next
    EV in order, so at most n + 1)."""
    ns, As = need[order], A[:, order]
    a = ns.copy()
    with np.errstate(divide="ignore", invalid="ignore"):
        for _ in range(ns.size + 1):
            used = np.cumsum(As * a, axis=1) - As * a  # each row's load of the EVs before
            room = np.where(As > 0, (L[:, None] - used) / As, np.inf).min(axis=0)
            new = np.clip(room, 0.0, ns)
            if np.array_equal(new, a):
                break
            a = new
    p = np.zeros_like(need)
    p[order] = a
    return p


def _level(need: np.ndarray, coeff: np.ndarray, room: float) -> float:
    """The level ``t`` with ``sum_i coeff_i min(need_i, t) = room`` (inf if every need fits)."""
    if coeff @ need <= room:
        return np.inf
    o = np.argsort(need, kind="stable")
    s, c = need[o], coeff[o]
    below = np.concatenate([[0.0], np.cumsum(c * s)])[:-1]  # the needs under each breakpoint, met
    above = np.cumsum(c[::-1])[::-1]  # the coefficients of the EVs at or above it
    at = below + s * above  # load at level s_k
    k = int(np.argmax(at >= room))
    return float((room - below[k]) / above[k])


def _fair_rows(need: np.ndarray, A: np.ndarray, L: np.ndarray) -> np.ndarray:
    """Max-min fair shares under ``A p <= L`` by progressive filling: one level for every EV not
    yet frozen, raised until a row fills; the EVs on it (and those whose need is met) freeze."""
    p = np.zeros_like(need)
    frozen = need <= 0
    for _ in range(A.shape[0] + 1):
        free = ~frozen
        if not free.any():
            break
        room = L - A @ np.where(frozen, p, 0.0)
        on = np.asarray((A[:, free] > 0).any(axis=1))
        levels = np.array([_level(need[free], A[r, free], max(room[r], 0.0)) if on[r] else np.inf
                           for r in range(A.shape[0])])  # one per constraint row (K + 1), not per EV
        t = float(levels.min())
        p[free] = np.minimum(need[free], t)
        full = levels <= t * (1 + 1e-12)
        frozen |= (need <= t) | ((A[full] > 0).any(axis=0) & free)
    return p


def equal_share(need: np.ndarray, limit_kw: float, A: np.ndarray | None = None,
                L: np.ndarray | None = None) -> np.ndarray:
    """Max-min fair shares: ``min(need, level)`` with the level that uses the whole limit; with
    constraint rows ``A p <= L`` (`_limits`), by progressive filling."""
    if A is not None or L is not None:
        return _fair_rows(need, *_rows(A, L))
    if need.sum() <= limit_kw:
        return need.copy()
    s = np.sort(need)
    n = s.size
    # with the k smallest needs met, the others share what is left equally
    used = np.concatenate([[0.0], np.cumsum(s)])[:n]
    level = (limit_kw - used) / (n - np.arange(n))
    k = int(np.argmax(level <= s))  # the first need above its level: the others share from there
    return np.minimum(need, level[k])


class _Sorted:
    name = "sorted"

    def _key(self, problem: SlotProblem, need: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def clear(self, problem: SlotProblem) -> SlotDecision:
        t0 = time.perf_counter()
        need = need_kw(problem)
        limit = float(problem.p_l_max_kw[0])
        p = self._allocate(problem, need, limit)
        price = marginal_cost(problem.a_c_per_kw2h, float(p.sum()), problem.b_c_per_kwh[0])
        return SlotDecision(p_kw=p, p_s_kw=0.0, price_c_per_kwh=np.full(problem.horizon, price),
                            diagnostics=SlotDiagnostics(wall_s=time.perf_counter() - t0, status="ok"))

    def _allocate(self, problem: SlotProblem, need: np.ndarray, limit: float) -> np.ndarray:
        order = np.argsort(self._key(problem, need), kind="stable")
        if problem.has_nodes:
            return allocate_in_order(need, order, limit, *_limits(problem, limit))
        return allocate_in_order(need, order, limit)


def _hours_left(problem: SlotProblem) -> np.ndarray:
    """Time to each EV's planned departure [h]."""
    return problem.planned_slots * problem.dt_h


class EarliestDeadlineFirst(_Sorted):
    """The EV that is planned to leave first charges first."""

    name = "edf"

    def _key(self, problem, need):
        return _hours_left(problem)


class LeastLaxityFirst(_Sorted):
    """The EV with the least slack (time left minus the time to charge the rest at full power)
    charges first."""

    name = "llf"

    def _key(self, problem, need):
        return _hours_left(problem) - problem.e_kwh / (problem.eta * problem.p_max_kw)


class RoundRobin(_Sorted):
    """Every EV the same power, up to its need (max-min fair sharing of the station limit)."""

    name = "round_robin"

    def _allocate(self, problem, need, limit):
        if problem.has_nodes:
            return equal_share(need, limit, *_limits(problem, limit))
        return equal_share(need, limit)
