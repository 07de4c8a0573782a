"""Where a slot's price loop starts: the previous slot's prices (shifted, or the paper's single
real-time price), or with no previous slot a cold start (`spread_prices`), and the congestion
prices of the node limits."""

from __future__ import annotations

import numpy as np

from evsim.formulation import marginal_cost, shifted_horizon
from evsim.market import SlotProblem

__all__ = ["node_start_prices", "spread_prices", "spread_start", "warm_start_prices"]


def spread_prices(problem: SlotProblem) -> np.ndarray:
    """A cold start's prices: the DSO's marginal cost at the load the EVs would draw if each spread
    its request evenly over its window (at most its power limit), the station's limit at most.
    Each EV reports its request, window, power limit and efficiency once for it."""
    inside = problem.mask
    even = problem.e_kwh / (problem.eta * problem.dt_h * np.maximum(inside.sum(axis=1), 1))
    load = (np.minimum(even, problem.p_max_kw)[:, None] * inside).sum(axis=0)
    return marginal_cost(problem.a_c_per_kw2h, np.minimum(load, problem.p_l_max_kw), problem.b_c_per_kwh)


def spread_start(problem: SlotProblem, mode: str, cold_start: str) -> bool:
    """No previous slot (a single previous price) and ``cold_start=spread`` (never with ``paper``)."""
    return mode != "paper" and problem.prev_price_c_per_kwh.size < 2 and cold_start == "spread" and problem.n_ev > 0


def warm_start_prices(problem: SlotProblem, mode: str, cold_start: str = "flat") -> np.ndarray:
    """Initial price vector of the slot's price loop: the previous slot's prices (``shift``: shifted
    by one slot; ``paper``: all at its real-time price); with no previous slot (a single previous
    price), ``cold_start``: ``spread`` (`spread_prices`) or ``flat`` (that price everywhere)."""
    prev = problem.prev_price_c_per_kwh
    H = problem.horizon
    if spread_start(problem, mode, cold_start):
        return spread_prices(problem)
    if mode == "paper" or prev.size < 2:
        return np.full(H, float(prev[0]))
    return shifted_horizon(prev, H)


def node_start_prices(problem: SlotProblem, mode: str) -> np.ndarray:
    """The congestion prices a slot's loop starts from, flattened node after node: the previous
    slot's, shifted by one slot as the energy prices (``shift``) or at their first entry
    (``paper``); 0 without a previous slot."""
    nodes = problem.nodes
    if nodes is None:
        return np.zeros(0)
    K, H = nodes.n_nodes, problem.horizon
    prev = nodes.prev_price_c_per_kwh
    if prev is None or prev.shape[0] != K:
        return np.zeros(K * H)
    if mode == "paper":
        return np.repeat(np.maximum(prev[:, 0], 0.0), H)
    return np.maximum(shifted_horizon(prev, H), 0.0).ravel()
