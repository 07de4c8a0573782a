"""The slot problem's terms, written once: agents, solvers, the recorder and the metrics call them.

Units (``docs/formulation.md``, "Time" and "The slot problem"): every weight is a rate per hour
or a value per kWh, never a value per slot. The welfare of a plan over slots of ``dt_h`` hours is
an amount of money::

    W [c] = dt_h * sum_tau [ sum_i f_i,tau w_i log(1 + p_i,tau)              utility rate [c/h]
                             - (a g_tau^2 + b_tau g_tau)                     DSO cost rate [c/h]
                             - rho (x_tau - x_ref)^2 ]                       storage penalty rate [c/h]
            - pi * sum_i u_i                                                 unmet energy [c]

with ``g = P_l - P_s`` and ``f_i,tau`` the share of slot ``tau`` EV i is planned to be plugged in
(1, or its announced departure's fraction in its last slot; 0 outside its window). Its energy is
``eta_i dt_h sum_tau f_i,tau p_i,tau + u_i = e_i``.

Every optimiser in evsim works on the *rate form* ``W / dt_h``: the hourly rates as they stand,
and the unmet energy weighted by `unmet_rate` ``= pi / dt_h``. Its balance multiplier is then
the price in c/kWh whatever the slot length, and an EV that cannot get its energy bids at most
``pi * eta + U'(p)`` (`price_cap`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # scipy.sparse is imported where a storage QP is built (start-up without storage skips it)
    import scipy.sparse

__all__ = [
    "DRIVER_PI_C_PER_KWH",
    "INITIAL_PRICE_C_PER_KWH",
    "MARGINAL_COST_AT_LIMIT_C_PER_KWH",
    "PAPER_PI_C_PER_KWH",
    "StorageBlocks",
    "StorageQP",
    "WelfareParts",
    "dso_cost_rate",
    "early_value_rate",
    "entry_weights",
    "horizon_slots",
    "in_window",
    "marginal_cost",
    "over_limit",
    "price_cap",
    "scale_dso_cost",
    "shifted_horizon",
    "soc_kwh",
    "soc_matrix",
    "stay_slots",
    "storage_penalty_rate",
    "storage_qp",
    "storage_qp_blocks",
    "time_preference_from_now",
    "unmet_rate",
    "utility_rate",
    "welfare_parts",
]

# the paper's DSO at its station limit: 2 * 0.06 * 100 + 0.9 [c/kWh]
MARGINAL_COST_AT_LIMIT_C_PER_KWH = 12.9
# what a driver loses per kWh not delivered: the price of a kWh at a public fast charger
# (Fastned's standard tariff in NL, BE and DE since November 2021: 0.69 EUR/kWh) [c/kWh]
DRIVER_PI_C_PER_KWH = 69.0
# the paper's hard terminal condition e(t_f) = 0, as a large value of unmet energy [c/kWh]
PAPER_PI_C_PER_KWH = 1000.0
# the price announced before the first slot, when none is given [c/kWh]
INITIAL_PRICE_C_PER_KWH = 16.0


def utility_rate(w, p_kw, weight=None) -> np.ndarray:
    """Utility rate of each entry, ``f w log(1 + p)`` [c/h] (``weight`` f: 1 when omitted).

    ``w`` broadcasts against ``p_kw`` (one weight per EV row: pass ``w[:, None]``)."""
    u = np.asarray(w) * np.log1p(np.maximum(p_kw, 0.0))
    return u if weight is None else u * weight


def dso_cost_rate(a_c_per_kw2h: float, g_kw, b_c_per_kwh):
    """The DSO's cost rate of net generation, ``C(g) = a g^2 + b g`` [c/h]."""
    return a_c_per_kw2h * g_kw * g_kw + b_c_per_kwh * g_kw


def marginal_cost(a_c_per_kw2h: float, g_kw, b_c_per_kwh):
    """The DSO's marginal cost ``dC/dg = 2 a g + b`` of net generation ``g`` [c/kWh]."""
    return 2.0 * a_c_per_kw2h * g_kw + b_c_per_kwh


def soc_matrix(delta: float, dt_h: float, horizon: int) -> np.ndarray:
    """``K`` of ``x = x_0 - K P_s``: ``K[tau, j] = delta dt`` for ``j <= tau`` [h]."""
    return delta * dt_h * np.tri(horizon)


def soc_kwh(x0_kwh: float, delta: float, dt_h: float, p_s_kw) -> np.ndarray:
    """State of charge after each slot, ``x_tau = x_0 - delta dt sum_{j<=tau} P_s,j`` [kWh]."""
    return x0_kwh - delta * dt_h * np.cumsum(np.asarray(p_s_kw, dtype=np.float64))


def storage_penalty_rate(rho_c_per_kwh2h: float, x_kwh, x_ref_kwh: float):
    """The storage penalty rate ``rho (x - x_ref)^2`` [c/h]."""
    return rho_c_per_kwh2h * (np.asarray(x_kwh) - x_ref_kwh) ** 2


def early_value_rate(early_value_c_per_kwh, eta, p_kw, weight) -> np.ndarray:
    """The early value of each entry's energy, ``v eta f p`` [c/h] (v: what a kWh delivered in
    that slot is worth on top of the unmet energy it avoids, of either sign: the departure risk's
    ``pi (S_tau - S_last)``, `evsim.departures`, and the time preference)."""
    return np.asarray(early_value_c_per_kwh) * np.asarray(eta)[:, None] * np.asarray(weight) * np.maximum(p_kw, 0.0)


def unmet_rate(pi_c_per_kwh: float, dt_h: float) -> float:
    """Weight of unmet energy in the rate form of the objective, ``pi / dt`` [c/(kWh h)]."""
    return pi_c_per_kwh / dt_h


def price_cap(pi_c_per_kwh: float, eta, w):
    """The highest price an EV bids, ``pi eta + U'(0) = pi eta + w`` [c/kWh]."""
    return pi_c_per_kwh * np.asarray(eta) + np.asarray(w)


@dataclass(frozen=True, slots=True, eq=False)
class StorageBlocks:
    """The DSO + storage part of the rate-form objective, as a QP in ``z = [P_l; P_s]``::

        min  1/2 z' P z + (c_l' P_l + c_s' P_s)   (+ constants)

    ``P = 2 [[a I, -a I], [-a I, a I + rho K'K]]``, ``c_l = b``, ``c_s = -b - 2 rho (x_0 - x_ref) K'1``."""

    K: np.ndarray  # (H, H) state-of-charge map [h]
    P: np.ndarray  # (2H, 2H)
    c_l: np.ndarray  # (H,)
    c_s: np.ndarray  # (H,)


def storage_qp_blocks(storage, a_c_per_kw2h: float, b_c_per_kwh: np.ndarray, dt_h: float) -> StorageBlocks:
    """Hessian and linear terms of the DSO's cost and storage penalty in ``[P_l; P_s]``."""
    b = np.asarray(b_c_per_kwh, dtype=np.float64)
    H = b.size
    K = soc_matrix(storage.delta, dt_h, H)
    a = a_c_per_kw2h
    I = np.eye(H)
    P = 2.0 * np.block([[a * I, -a * I], [-a * I, a * I + storage.rho * (K.T @ K)]])
    c_s = -b - 2.0 * storage.rho * (storage.x_kwh - storage.x_ref_kwh) * K.sum(axis=0)
    return StorageBlocks(K=K, P=P, c_l=b.copy(), c_s=c_s)


@dataclass(frozen=True, slots=True, eq=False)
class StorageQP:
    """The same objective as `StorageBlocks`, as a QP in ``z = [P_l; P_s; y]`` with the state of
    charge's deviation from its reference, ``y = x - x_ref``, as variables (every matrix banded: a
    sparse solve is ``O(H)``; the DSO's response)::

        min  1/2 z' P z + c_l' P_l + c_s' P_s   (+ constants)
        s.t. A z = b:  y_tau - y_tau-1 + delta dt P_s,tau = 0,  y_-1 = x_0 - x_ref

    ``P = 2 [[a I, -a I, 0], [-a I, a I, 0], [0, 0, rho I]]`` (``a g^2`` with ``g = P_l - P_s``,
    ``rho y^2``), ``c_l = b``, ``c_s = -b``; ``y``'s bounds are ``[-x_ref, capacity - x_ref]``.

    In ``y``, not ``x``: ``rho x^2`` and ``-2 rho x_ref x`` are each of the order of ``rho
    capacity^2`` and cancel near the reference, and PIQP's tests are relative to such terms: in
    ``x`` a large unit's response is answered to hundreds of kW (a 1,000 MWh unit: 160 kW in a
    slot at tolerances 1e-11 / 1e-12)."""

    P: scipy.sparse.csc_matrix  # (3H, 3H)
    c_l: np.ndarray  # (H,)
    c_s: np.ndarray  # (H,)
    A: scipy.sparse.csc_matrix  # (H, 3H), the state-of-charge dynamics
    b: np.ndarray  # (H,)
    y_lo_kwh: float  # the deviation's bounds: -x_ref, capacity - x_ref
    y_hi_kwh: float


def storage_qp(storage, a_c_per_kw2h: float, b_c_per_kwh: np.ndarray, dt_h: float) -> StorageQP:
    """The DSO's cost and storage penalty as a QP in ``[P_l; P_s; x - x_ref]`` (`StorageQP`)."""
    import scipy.sparse as sp  # here, not at the top: 0.1 s of start-up that runs without storage skip

    b = np.asarray(b_c_per_kwh, dtype=np.float64)
    H = b.size
    a, i = a_c_per_kw2h, np.arange(H)
    # triplets straight into CSC: scipy's block constructors cost milliseconds per slot
    p_vals = np.concatenate([np.full(2 * H, 2 * a), np.full(2 * H, -2 * a), np.full(H, 2 * storage.rho)])
    p_rows = np.concatenate([i, H + i, i, H + i, 2 * H + i])
    p_cols = np.concatenate([i, H + i, H + i, i, 2 * H + i])
    P = sp.csc_matrix((p_vals, (p_rows, p_cols)), shape=(3 * H, 3 * H))
    A = sp.csc_matrix((np.concatenate([np.full(H, storage.delta * dt_h), np.ones(H), -np.ones(H - 1)]),
                       (np.concatenate([i, i, i[1:]]), np.concatenate([H + i, 2 * H + i, 2 * H + i[:-1]]))),
                      shape=(H, 3 * H))
    rhs = np.zeros(H)
    rhs[0] = storage.x_kwh - storage.x_ref_kwh
    return StorageQP(P=P, c_l=b.copy(), c_s=-b, A=A, b=rhs, y_lo_kwh=-storage.x_ref_kwh,
                     y_hi_kwh=storage.capacity_kwh - storage.x_ref_kwh)


def in_window(start, end, slots) -> np.ndarray:
    """``(n, len(slots))`` booleans: the slot ``slots[j]`` lies in row ``i``'s window, ``start_i <=
    tau < end_i``."""
    tau = np.asarray(slots)[None, :]
    return (tau >= np.asarray(start)[:, None]) & (tau < np.asarray(end)[:, None])


def entry_weights(window, last_fraction, horizon: int, start=None) -> np.ndarray:
    """``(n, H)`` share of each slot an EV is planned to be plugged in: 1 inside its window
    (``start <= tau < window``; ``start`` None: 0), its ``last_fraction`` in the window's last
    slot, 0 outside."""
    window = np.asarray(window, dtype=np.int64)
    start = np.zeros_like(window) if start is None else np.asarray(start, dtype=np.int64)
    wt = in_window(start, window, np.arange(horizon)).astype(np.float64)
    rows = np.flatnonzero(window > start)  # those with a window
    wt[rows, window[rows] - 1] = np.asarray(last_fraction, dtype=np.float64)[rows]
    return wt


def horizon_slots(horizon_h: float, dt_min: int) -> int:
    """The number of whole slots of ``dt_min`` minutes in a horizon of ``horizon_h`` hours (>= 1):
    the horizon is a time, so it covers the same hours at any slot length."""
    return max(1, int(round(horizon_h * 60.0, 6)) // int(dt_min))


def shifted_horizon(x, length: int, fill: float | None = None) -> np.ndarray:
    """A horizon's array one slot on (along its last axis): its first entry dropped, unless it is
    the only one, then cut or padded to ``length`` entries with ``fill`` (None: its last entry).
    The warm starts shift the last slot's prices so; the comms' fallback its plan."""
    x = np.asarray(x, dtype=np.float64)
    rest = x[..., 1:] if x.shape[-1] > 1 else x
    if rest.shape[-1] >= length:
        return rest[..., :length].copy()
    pad = rest[..., -1:] if fill is None else np.full((*rest.shape[:-1], 1), float(fill))
    return np.concatenate([rest, np.repeat(pad, length - rest.shape[-1], axis=-1)], axis=-1)


def time_preference_from_now(time_preference_c_per_kwh_h: float, window, horizon: int, dt_h: float) -> np.ndarray:
    """``(n, H)`` the drivers' time preference in a slot problem [c/kWh]: a kWh delivered ``tau``
    slots from now is worth ``time_preference * tau * dt_h`` less than one delivered now (<= 0),
    for every EV alike, inside its window (``tau < window``); 0 outside.

    Counted from now, not from each EV's departure: all EVs value the current slot alike, so
    that under congestion a driver who announced a long stay does not outbid one who must charge
    now (counted from the departure, a kWh now was worth ``time_preference`` more per hour of its
    remaining stay), and no bid rises above the value of unmet energy. A planning term of the
    online market (not in the welfare; `offline_optimal`, which sees every departure, has none)."""
    tau = np.arange(horizon)[None, :]
    inside = tau < np.asarray(window)[:, None]
    return np.where(inside, -time_preference_c_per_kwh_h * dt_h * tau, 0.0)


def over_limit(load_kw, limit_kw):
    """A load above the station limit by more than rounding (1e-9 relative, 1e-9 kW): the one
    test the world, the recorder and the summary share."""
    return np.asarray(load_kw) > np.asarray(limit_kw) * (1 + 1e-9) + 1e-9


def stay_slots(departure_min, dt_min: int, n_slots: int) -> tuple[np.ndarray, np.ndarray]:
    """Slots up to a departure: ``end`` (one past the last slot the EV is plugged in for, at most
    ``n_slots``, the run's end) and the fraction of slot ``end - 1`` it is there, in (0, 1].

    A departure at a slot boundary ends a whole slot; one inside slot ``j`` gives ``end = j + 1``
    and the fraction ``(departure - j dt) / dt``. Times in integer minutes."""
    dep = np.asarray(departure_min, dtype=np.int64)
    ceil = -(-dep // dt_min)
    end = np.clip(ceil, 0, n_slots)
    frac = np.where((ceil <= n_slots) & (end > 0), (dep - (end - 1) * dt_min) / dt_min, 1.0)
    return end, np.clip(frac, 1e-12, 1.0)


@dataclass(frozen=True, slots=True)
class WelfareParts:
    """Welfare of a plan or a run and its parts, in euro cents (``welfare = utility - dso_cost -
    storage_penalty - unmet_penalty``)."""

    utility_c: float
    dso_cost_c: float
    storage_penalty_c: float
    unmet_penalty_c: float
    early_value_c: float = 0.0  # a plan's early value of energy (optimisers' objective only)

    @property
    def welfare_c(self) -> float:
        return (self.utility_c - self.dso_cost_c - self.storage_penalty_c - self.unmet_penalty_c
                + self.early_value_c)


def welfare_parts(*, dt_h: float, w, p_kw, weight, a_c_per_kw2h: float, b_c_per_kwh, g_kw,
                  pi_c_per_kwh: float, u_kwh, storage=None, p_s_kw=None, eta=None,
                  early_value_c_per_kwh=None, unmet_weight=None) -> WelfareParts:
    """The money of a plan over ``H`` slots: ``p_kw`` ``(n, H)`` with entry weights ``weight``
    (`entry_weights`), net generation ``g_kw`` ``(H,)``, unmet energy ``u_kwh`` ``(n,)`` and, with
    ``storage`` (a `evsim.market.StorageState`), the storage power ``p_s_kw`` ``(H,)``."""
    w = np.asarray(w, dtype=np.float64)
    utility = dt_h * float(np.sum(utility_rate(w[:, None], p_kw, weight))) if w.size else 0.0
    dso = dt_h * float(np.sum(dso_cost_rate(a_c_per_kw2h, np.asarray(g_kw, dtype=np.float64), b_c_per_kwh)))
    pen = 0.0
    if storage is not None:
        x = soc_kwh(storage.x_kwh, storage.delta, dt_h, p_s_kw)
        pen = dt_h * float(np.sum(storage_penalty_rate(storage.rho, x, storage.x_ref_kwh)))
    early = 0.0
    if early_value_c_per_kwh is not None:
        early = dt_h * float(np.sum(early_value_rate(early_value_c_per_kwh, eta, p_kw, weight)))
    return WelfareParts(utility_c=utility, dso_cost_c=dso, storage_penalty_c=pen,
                        unmet_penalty_c=pi_c_per_kwh * float(np.sum(u_kwh if unmet_weight is None
                                                                     else unmet_weight * np.asarray(u_kwh))),
                        early_value_c=early)


def scale_dso_cost(p_l_max_kw: float, b_c_per_kwh: float,
                   marginal_cost_at_limit_c_per_kwh: float = MARGINAL_COST_AT_LIMIT_C_PER_KWH) -> float:
    """The quadratic coefficient ``a`` [c/(kW^2 h)] that puts the DSO's marginal cost at the
    station limit at ``marginal_cost_at_limit`` (the paper's 12.9 c/kWh at 100 kW), so that a
    station of any size is as congested at its limit as the paper's."""
    a = (marginal_cost_at_limit_c_per_kwh - b_c_per_kwh) / (2.0 * p_l_max_kw)
    if not a > 0:
        raise ValueError(f"marginal cost at the limit ({marginal_cost_at_limit_c_per_kwh} c/kWh) must exceed "
                         f"b ({b_c_per_kwh} c/kWh)")
    return a
