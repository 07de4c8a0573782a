"""The peers' scheduling baselines (as acnportal defines them): no market, no prices asked of anyone.

Every slot each active EV can take ``need = min(p_max, e / (eta dt f))`` (what fills its request
in the part of the slot it is planned to be there). The station limit is shared out:

- ``edf``, earliest deadline first, and ``llf``, least laxity first: the EVs in order of their
  planned departure (``edf``) or of their laxity, the time left minus the time it takes to charge
  the rest at full power (``llf``); each takes its need while the limit lasts, the next one the
  rest (a stable sort: ties keep the order of arrival). Vectorised: a cumulative sum in that order.
- ``round_robin``: every EV gets the same power, up to its need, which is the limit of acnportal's
  round robin when its increments go to zero (max-min fair sharing; a water level over the needs).

Departures are what the world plans (the announced ones, re-estimated for EVs that overstay:
`evsim.departures`), never the real ones. The storage stays idle; the reported price is the DSO's
marginal cost of the load.
"""

from __future__ import annotations

import time

import numpy as np

from evsim.formulation import marginal_cost
from evsim.market import SlotDecision, SlotDiagnostics, SlotProblem

__all__ = ["EarliestDeadlineFirst", "LeastLaxityFirst", "RoundRobin", "need_kw", "allocate_in_order",
           "equal_share"]


def need_kw(problem: SlotProblem) -> np.ndarray:
    """The power that fills each EV's request in this slot, at most ``p_max`` [kW]."""
    f0 = np.where(problem.window == 1, problem.last_fraction, 1.0)
    return np.minimum(problem.p_max_kw, problem.e_kwh / (problem.eta * problem.dt_h * f0))


def allocate_in_order(need: np.ndarray, order: np.ndarray, limit_kw: float) -> np.ndarray:
    """Each EV in ``order`` takes its need while ``limit_kw`` lasts (the last one what is left)."""
    p = np.zeros_like(need)
    sorted_need = need[order]
    before = np.cumsum(sorted_need) - sorted_need
    p[order] = np.clip(limit_kw - before, 0.0, sorted_need)
    return p


def equal_share(need: np.ndarray, limit_kw: float) -> np.ndarray:
    """Max-min fair shares: ``min(need, level)`` with the level that uses the whole limit."""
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
        return allocate_in_order(need, np.argsort(self._key(problem, need), kind="stable"), limit)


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
        return equal_share(need, limit)
