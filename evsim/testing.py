"""Random `SlotProblem` instances of any size, for tests, property checks and benchmarks.

>>> import numpy as np
>>> from evsim.testing import random_slot_problem
>>> pb = random_slot_problem(np.random.default_rng(0), n_ev=1000, horizon=96, storage=True)
>>> pb.n_ev, pb.horizon
(1000, 96)
"""

from __future__ import annotations

import numpy as np

from evsim.formulation import INITIAL_PRICE_C_PER_KWH, PAPER_PI_C_PER_KWH
from evsim.market import SlotProblem, StorageState

__all__ = ["random_slot_problem"]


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
        its window and the early values and unmet weights it implies (as the world builds them)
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
        risk = {"early_value_c_per_kwh": value, "unmet_weight": s_last}
    return SlotProblem(
        slot=slot, dt_h=dt_h, horizon=H, ev_id=np.arange(n), e_kwh=e, p_max_kw=p_max,
        p_min_kw=np.zeros(n), eta=eta, w=w, window=window, a_c_per_kw2h=0.06, b_c_per_kwh=b,
        p_l_min_kw=0.0, p_l_max_kw=limit, storage=st, prev_price_c_per_kwh=np.array([INITIAL_PRICE_C_PER_KWH]),
        last_fraction=frac,
        **risk,
    )
