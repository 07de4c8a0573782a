"""What a learned policy is shown of one slot: a fixed-size vector of the market's state, and
optionally a padded table of the plugged-in EVs.

Everything is read off the slot's `SlotProblem`, so a policy sees exactly what the market's
information model tells the mechanisms (`evsim.information`), and nothing of the future that
a mechanism is not told either. The vector's entries (`Observer.names` lists them):

- ``run_share``: the share of the run elapsed, ``k / n_slots``;
- ``hour_sin``, ``hour_cos``: the local time of day at the slot's start, on the unit circle;
- ``station_limit_kw``: the station's limit in this slot;
- ``n_evs``: the plugged-in EVs with energy still to charge;
- ``requested_kwh``: the energy they still request;
- ``max_draw_kw``: the most they could draw together (their chargers' power);
- ``storage_soc_share``: the storage's state of charge over its capacity (0 without storage);
- ``prev_price_c_per_kwh``: the previous slot's real-time price;
- ``laxity_le_0h`` ... ``laxity_gt_8h``: the EVs counted by laxity, the planned time left minus
  the time their request takes at full power [h], in the bins of `LAXITY_EDGES_H`;
- ``node_limit_kw[name]``: each node's limit in this slot (the network's nodes, in its order);
- ``b_c_per_kwh[tau]``: the DSO's exogenous price over the next ``horizon_slots`` slots.

The per-EV table (``per_ev``) has one row per plugged-in EV, in the problem's row order (the
order of the ``setpoints`` action), padded with zeros to ``max_evs`` rows; its columns are
`EV_COLUMNS`.
"""

from __future__ import annotations

import math

import numpy as np

from evsim.market import SlotProblem
from evsim.scenario import Scenario

__all__ = ["EV_COLUMNS", "LAXITY_EDGES_H", "Observer"]

LAXITY_EDGES_H = (0.0, 1.0, 2.0, 4.0, 8.0)  # the laxity histogram's bins: <= 0, (0, 1], ..., > 8 h
EV_COLUMNS = ("present", "requested_kwh", "p_max_kw", "time_left_h", "laxity_h", "w_c_per_h")
_MARKET = ("run_share", "hour_sin", "hour_cos", "station_limit_kw", "n_evs", "requested_kwh", "max_draw_kw",
           "storage_soc_share", "prev_price_c_per_kwh")


def _laxity_names() -> tuple[str, ...]:
    edges = LAXITY_EDGES_H
    return (f"laxity_le_{edges[0]:g}h", *(f"laxity_le_{b:g}h" for b in edges[1:]), f"laxity_gt_{edges[-1]:g}h")


class Observer:
    """Turns each slot's problem into the policy's observation (see the module docstring).

    Parameters
    ----------
    scenario : the run's scenario (its length, start hour, storage and network)
    horizon_slots : how many slots of the exogenous price the vector carries
    max_evs : the per-EV table's rows (the most EVs plugged in at once)
    per_ev : also build the per-EV table
    """

    def __init__(self, scenario: Scenario, *, horizon_slots: int, max_evs: int, per_ev: bool = False):
        self.sc = scenario
        self.horizon_slots, self.max_evs, self.per_ev = int(horizon_slots), int(max_evs), bool(per_ev)
        site = scenario.site
        self.node_names: tuple[str, ...] = tuple(site.network.node_names) if site is not None else ()
        self.names: tuple[str, ...] = (*_MARKET, *_laxity_names(), *(f"node_limit_kw[{n}]" for n in self.node_names),
                                       *(f"b_c_per_kwh[{t}]" for t in range(self.horizon_slots)))
        self._edges = np.asarray(LAXITY_EDGES_H)

    @property
    def size(self) -> int:
        """The length of the market vector."""
        return len(self.names)

    @property
    def shape(self) -> tuple[int, ...] | dict[str, tuple[int, ...]]:
        """The observation's shape: the market vector's, or with ``per_ev`` each part's."""
        market = (self.size,)
        return {"market": market, "evs": (self.max_evs, len(EV_COLUMNS))} if self.per_ev else market

    def market(self, problem: SlotProblem) -> np.ndarray:
        """The market vector of slot ``problem.slot`` (float32)."""
        sc, k = self.sc, problem.slot
        here = slice(None) if problem.window_start is None else problem.arrived  # (every EV plugged in)
        e, p_max = problem.e_kwh[here], problem.p_max_kw[here]
        hour = sc.start_hour + k * sc.dt_h
        st = problem.storage
        head = [k / sc.n_slots, math.sin(2 * math.pi * hour / 24), math.cos(2 * math.pi * hour / 24),
                float(problem.p_l_max_kw[0]), float(e.size), float(e.sum()), float(p_max.sum()),
                st.x_kwh / st.capacity_kwh if st is not None else 0.0, float(problem.prev_price_c_per_kwh[0])]
        laxity = self.laxity_h(problem)[here]
        counts = np.bincount(np.searchsorted(self._edges, laxity, side="left"), minlength=self._edges.size + 1)
        out = np.empty(self.size, dtype=np.float32)
        n_head, n_bins, K = len(head), self._edges.size + 1, len(self.node_names)
        out[:n_head] = head
        out[n_head:n_head + n_bins] = counts
        site = sc.site
        if K and site is not None:
            out[n_head + n_bins:n_head + n_bins + K] = site.limit_kw[:, int(min(k, site.limit_kw.shape[1] - 1))]
        out[n_head + n_bins + K:] = sc.b_over(k, self.horizon_slots)
        return out

    def time_left_h(self, problem: SlotProblem) -> np.ndarray:
        """``(n_ev,)`` the time each EV is planned to stay from now [h] (its window, the last
        slot counted by its planned share)."""
        start = 0 if problem.window_start is None else problem.window_start
        return (problem.window - start - 1 + problem.last_fraction) * problem.dt_h

    def laxity_h(self, problem: SlotProblem) -> np.ndarray:
        """``(n_ev,)`` the planned time left minus the time the request takes at full power [h]."""
        need = problem.e_kwh / (problem.eta * np.maximum(problem.p_max_kw, 1e-300))
        return self.time_left_h(problem) - need

    def evs(self, problem: SlotProblem) -> np.ndarray:
        """The per-EV table, ``(max_evs, len(EV_COLUMNS))`` (float32): the plugged-in EVs first,
        in the problem's order, then rows of zeros."""
        here = np.flatnonzero(problem.arrived)[:self.max_evs]
        out = np.zeros((self.max_evs, len(EV_COLUMNS)), dtype=np.float32)
        n = here.size
        out[:n, 0] = 1.0
        out[:n, 1] = problem.e_kwh[here]
        out[:n, 2] = problem.p_max_kw[here]
        out[:n, 3] = self.time_left_h(problem)[here]
        out[:n, 4] = self.laxity_h(problem)[here]
        out[:n, 5] = problem.w[here]
        return out

    def observe(self, problem: SlotProblem) -> np.ndarray | dict[str, np.ndarray]:
        """The observation: the market vector, or with ``per_ev`` ``{"market": ..., "evs": ...}``."""
        if self.per_ev:
            return {"market": self.market(problem), "evs": self.evs(problem)}
        return self.market(problem)

    def final(self) -> np.ndarray | dict[str, np.ndarray]:
        """The observation after the run's last slot: zeros but the run's share (1) and the time of day."""
        hour = self.sc.start_hour + self.sc.n_slots * self.sc.dt_h
        market = np.zeros(self.size, dtype=np.float32)
        market[:3] = (1.0, math.sin(2 * math.pi * hour / 24), math.cos(2 * math.pi * hour / 24))
        if self.per_ev:
            return {"market": market, "evs": np.zeros((self.max_evs, len(EV_COLUMNS)), dtype=np.float32)}
        return market


def max_evs_of(scenario: Scenario) -> int:
    """The most EVs plugged in at once: the plugs, or the sessions where there are fewer."""
    return max(1, min(int(scenario.n_plugs), scenario.n_sessions))
