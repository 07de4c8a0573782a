"""Random `SlotProblem` instances of any size, for tests, property checks and benchmarks.

>>> import numpy as np
>>> from evsim.testing import random_slot_problem
>>> pb = random_slot_problem(np.random.default_rng(0), n_ev=1000, horizon=96, storage=True)
>>> pb.n_ev, pb.horizon
(1000, 96)
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from evsim.formulation import INITIAL_PRICE_C_PER_KWH, PAPER_PI_C_PER_KWH, time_preference_from_now
from evsim.market import SlotDecision, SlotProblem, StorageState

__all__ = ["COLD_START_KINDS", "cold_start_problem", "next_slot", "random_slot_problem", "replicated", "with_feeders"]

COLD_START_KINDS = ("loose", "tight")


def random_slot_problem(rng: np.random.Generator, n_ev: int, horizon: int, *, storage: bool = True,
                        station_limit: str = "loose", infeasible_fraction: float = 0.1,
                        rho: float = 4.0, dt_h: float = 0.25, slot: int = 0,
                        partial_fraction: float = 0.0, departure_risk: bool = False) -> SlotProblem:
    """A random, valid slot problem.

    Parameters
    ----------
    n_ev, horizon : size of the problem (``n_ev`` may be 0)
    storage : include the paper's storage unit (200 kWh, +-100 kW) with a random state of charge
    station_limit : ``"loose"`` (never binds), ``"binding"`` (about half of the fleet's peak
        demand) or ``"tight"`` (5 kW per 10 EVs)
    infeasible_fraction : share of EVs whose request exceeds what their window allows
        (the soft energy constraint must absorb it)
    rho : storage penalty rate [c/(kWh^2 h)]
    partial_fraction : share of EVs whose window ends with a partial slot (its fraction uniform
        in (0, 1)), as an announced departure inside a slot gives
    departure_risk : give each EV a random, decreasing probability of still being plugged in over
        its window and the early values and unmet weights it implies, plus a time preference
        counted from now of U(0, 12) c/kWh per hour (as the world builds them)
    """
    n, H = int(n_ev), int(horizon)
    window = rng.integers(1, H + 1, size=n) if H > 0 else np.zeros(n, dtype=int)
    p_max = rng.choice([3.7, 7.4, 11.0, 22.0], size=n)
    eta = rng.uniform(0.85, 1.0, size=n)
    frac = np.where(rng.uniform(size=n) < partial_fraction, rng.uniform(0.05, 1.0, size=n), 1.0)
    reachable = p_max * eta * dt_h * (window - 1 + frac)
    e = rng.uniform(0.05, 0.95, size=n) * reachable
    hard = rng.uniform(size=n) < infeasible_fraction
    e = np.where(hard, reachable * rng.uniform(1.1, 2.0, size=n), e)
    w = rng.uniform(5.0, 15.0, size=n)
    b = rng.uniform(0.5, 20.0, size=H)
    peak = float(p_max.sum())
    limit = {"loose": 10.0 * peak + 100.0, "binding": 0.5 * peak + 1.0,
             "tight": 0.5 * n + 1.0}[station_limit]
    st = None
    if storage:
        st = StorageState(x_kwh=float(rng.uniform(0, 200)), x_ref_kwh=100.0, capacity_kwh=200.0,
                          p_min_kw=-100.0, p_max_kw=100.0, delta=1.0, rho=rho)
    risk = {}
    if departure_risk and n and H:
        s = np.exp(-rng.uniform(0.0, 0.1, size=(n, 1)) * np.arange(H)[None, :])
        last = np.maximum(window - 1, 0)
        s_last = np.clip(s[np.arange(n), last], 1e-3, 1.0)
        value = np.maximum(PAPER_PI_C_PER_KWH * (s - s_last[:, None]), 0.0) * (np.arange(H)[None, :] < window[:, None])
        value += time_preference_from_now(rng.uniform(0.0, 12.0), window, H, dt_h)
        risk = {"early_value_c_per_kwh": value, "unmet_weight": s_last}
    return SlotProblem(
        slot=slot, dt_h=dt_h, horizon=H, ev_id=np.arange(n), e_kwh=e, p_max_kw=p_max,
        p_min_kw=np.zeros(n), eta=eta, w=w, window=window, a_c_per_kw2h=0.06, b_c_per_kwh=b,
        p_l_min_kw=np.zeros(H), p_l_max_kw=np.full(H, limit), storage=st,
        prev_price_c_per_kwh=np.array([INITIAL_PRICE_C_PER_KWH]),
        last_fraction=frac,
        **risk,
    )


def cold_start_problem(rng: np.random.Generator, n_ev: int, kind: str = "loose", *, storage: bool = False,
                       horizon: int = 96, dt_h: float = 0.25) -> SlotProblem:
    """A day-long slot problem of the kind that is hard from a cold start (the cold-start families).

    ``b_tau`` = 0.9 + U(0, 5) c/kWh over the horizon; ``a = 0.06 / (n/20)`` (the paper's DSO per 20
    EVs); ``p_max`` from {7.4, 11, 22} kW; ``eta`` U(0.9, 1); each window uniform in 1..H slots.
    ``loose``: requests 10-45% of what the window allows, station limit 100 kW per 20 EVs (it
    does not bind). ``tight``: requests 10-90%, station limit 60 kW per 20 EVs: the limit binds,
    prices near the value of unmet energy (the paper's 1000 c/kWh), some energy unmet. Storage
    (``storage``): +-100 kW and 200 kWh per 20 EVs, starting at and held towards half, rho = 1
    c/(kWh^2 h).
    """
    if kind not in COLD_START_KINDS:
        raise ValueError(f"kind={kind!r} is invalid: allowed: {', '.join(COLD_START_KINDS)}")
    n, H = int(n_ev), int(horizon)
    scale = n / 20.0
    b = 0.9 + rng.uniform(0.0, 5.0, size=H)
    p_max = rng.choice([7.4, 11.0, 22.0], size=n)
    eta = rng.uniform(0.9, 1.0, size=n)
    window = rng.integers(1, H + 1, size=n)
    share = rng.uniform(0.10, 0.45 if kind == "loose" else 0.90, size=n)
    e = share * p_max * eta * dt_h * window
    limit = (100.0 if kind == "loose" else 60.0) * scale
    st = None
    if storage:
        cap = 200.0 * scale
        st = StorageState(x_kwh=cap / 2, x_ref_kwh=cap / 2, capacity_kwh=cap, p_min_kw=-100.0 * scale,
                          p_max_kw=100.0 * scale, delta=1.0, rho=1.0)
    return SlotProblem(
        slot=0, dt_h=dt_h, horizon=H, ev_id=np.arange(n), e_kwh=e, p_max_kw=p_max, p_min_kw=np.zeros(n), eta=eta,
        w=np.full(n, 10.0), window=window, a_c_per_kw2h=0.06 / scale, b_c_per_kwh=b, p_l_min_kw=np.zeros(H),
        p_l_max_kw=np.full(H, limit), storage=st, pi_c_per_kwh=PAPER_PI_C_PER_KWH,
        prev_price_c_per_kwh=np.array([INITIAL_PRICE_C_PER_KWH]))


_PER_EV = ("e_kwh", "p_max_kw", "p_min_kw", "eta", "w", "window", "last_fraction", "early_value_c_per_kwh",
           "unmet_weight", "window_start")


def replicated(problem: SlotProblem, k: int) -> SlotProblem:
    """The same market ``k`` times over, as one: every EV ``k`` times (``ev_id`` renumbered), the
    station's limits and the storage's capacity, state and power ``k`` times, the DSO's ``a`` and
    the storage's ``rho`` over ``k`` (``k`` DSOs each with the same share of the load, ``k``
    storage units each with the same deviation). Its optimal prices are the problem's, each
    EV's curve its copy's, the welfare ``k`` times: a fleet-size invariance with nothing else
    changed. Node limits are refused (a network does not replicate by scaling)."""
    if int(k) != k or k < 1:
        raise ValueError(f"k={k!r} is invalid: allowed: a whole number >= 1")
    if problem.has_nodes:
        raise ValueError("problem.nodes is invalid for replicated: allowed: a problem without node limits")
    k = int(k)
    per_ev: dict[str, Any] = {}
    for name in _PER_EV:
        x = getattr(problem, name)
        if x is not None:
            per_ev[name] = np.tile(x, (k, 1)) if np.ndim(x) == 2 else np.tile(x, k)
    st = problem.storage
    if st is not None:
        st = dataclasses.replace(st, x_kwh=k * st.x_kwh, x_ref_kwh=k * st.x_ref_kwh, capacity_kwh=k * st.capacity_kwh,
                                 p_min_kw=k * st.p_min_kw, p_max_kw=k * st.p_max_kw, rho=st.rho / k)
    return dataclasses.replace(problem, ev_id=np.arange(k * problem.n_ev), a_c_per_kw2h=problem.a_c_per_kw2h / k,
                               p_l_min_kw=k * problem.p_l_min_kw, p_l_max_kw=k * problem.p_l_max_kw,
                               g_min_kw=k * problem.g_min_kw, storage=st, **per_ev)


def next_slot(problem: SlotProblem, decision: SlotDecision) -> SlotProblem:
    """The slot after ``problem`` once ``decision`` is applied, as a rolling horizon sees it: each
    EV's request less what its first-slot power delivered, its window one slot shorter (EVs whose
    window ends leave), the horizon as long (the DSO's prices and limits shifted, the last one
    held), the storage moved by its setpoint, and the decision's prices as the previous ones
    (a warm start)."""
    dt = problem.dt_h
    keep = problem.window > 1
    e = np.maximum(problem.e_kwh - problem.eta * dt * np.asarray(decision.p_kw, dtype=float), 0.0)
    st = problem.storage
    if st is not None:
        x = min(max(st.x_kwh - st.delta * dt * float(decision.p_s_kw), 0.0), st.capacity_kwh)
        st = dataclasses.replace(st, x_kwh=x)

    def shift(v):
        v = np.asarray(v, dtype=float)
        return np.concatenate([v[1:], v[-1:]]) if v.ndim == 1 and v.size > 1 else v

    rows = np.flatnonzero(keep)
    pick = {name: getattr(problem, name)[rows] for name in ("ev_id", "p_max_kw", "p_min_kw", "eta", "w")}
    last = None if problem.last_fraction is None else np.asarray(problem.last_fraction)[rows]
    return dataclasses.replace(
        problem, slot=problem.slot + 1, e_kwh=e[rows], window=problem.window[rows] - 1, last_fraction=last,
        b_c_per_kwh=shift(problem.b_c_per_kwh), p_l_min_kw=shift(problem.p_l_min_kw),
        p_l_max_kw=shift(problem.p_l_max_kw), storage=st, early_value_c_per_kwh=None, unmet_weight=None,
        prev_price_c_per_kwh=np.asarray(decision.price_c_per_kwh, dtype=float), **pick)


def with_feeders(problem: SlotProblem, rng: np.random.Generator, shares=(0.25, 0.35, 0.40),
                 load_share: float = 0.5) -> SlotProblem:
    """The problem with three feeders under its station (`evsim.network.NodeLimits`), each EV on
    one drawn uniformly, rated at ``shares`` of ``load_share`` times the fleet's summed power
    limits (the ``feeders`` preset's proportions; with the default, a feeder binds whenever more
    than about 40 % of its EVs would charge at full power)."""
    from evsim.network import NodeLimits
    n, H = problem.n_ev, problem.horizon
    total = load_share * float(problem.p_max_kw.sum())
    nodes = NodeLimits(names=("feeder_a", "feeder_b", "feeder_c"), coeff=np.eye(3), group=rng.integers(0, 3, n),
                       limit_kw=np.outer(np.asarray(shares, dtype=float) * total, np.ones(H)))
    return problem.replace(nodes=nodes)
