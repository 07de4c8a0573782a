"""The seam between the world and the market mechanisms.

At every slot boundary the world builds one `SlotProblem` (the active EVs as rows of arrays,
the DSO and storage state, the previous price vector), hands it to ``mechanism.clear`` and
applies the returned `SlotDecision`. A mechanism never sees SimPy, so it can be tested with a
hand-made problem and no simulator at all.

Sign convention (stated once, here): ``p_kw > 0`` is power drawn from the station by an EV;
``p_s_kw > 0`` is the storage *discharging* into the station; the DSO's net generation is
``g = P_l - P_s``. Prices are in euro cents per kWh.

The slot problem (``docs/formulation.md``; its terms are coded once, in `evsim.formulation`),
horizon ``tau = 0..H-1``, in money::

    maximise  dt sum_tau [ sum_i f_i,tau U_i(p_i,tau) - (a g_tau^2 + b_tau g_tau)
                           - rho (x_tau - x_ref)^2 ]  -  pi sum_i u_i
    s.t.      p_min_i <= p_i,tau <= p_max_i  for tau < window_i, else p_i,tau = 0
              eta_i dt sum_tau f_i,tau p_i,tau + u_i = e_i,  u_i >= 0
              sum_i p_i,tau = P_l,tau                     (multiplier: the price lambda_tau)
              P_l_min <= P_l <= P_l_max,  g_min <= P_l - P_s
              P_s_min <= P_s <= P_s_max,  x_tau = x_0 - delta dt sum_{j<=tau} P_s,j in [0, capacity]

with ``U_i(p) = w_i log(1 + p)`` [c/h] and ``f_i,tau`` the share of the slot EV i is planned to
be plugged in: 1, and ``last_fraction_i`` in its window's last slot (an announced departure
inside a slot). ``p`` is the power while plugged in, so the station limit holds at every instant.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

import evsim.formulation as formulation
from evsim.errors import ProblemError
from evsim.formulation import entry_weights, marginal_cost, soc_kwh, welfare_parts
from evsim.network import NodeLimits
from evsim.problem_checks import shape_errors, value_errors

__all__ = [
    "Mechanism",
    "Plan",
    "SlotDecision",
    "SlotDiagnostics",
    "SlotProblem",
    "StorageState",
    "marginal_cost",
    "objective",
    "plan_welfare",
    "storage_trajectory",
]

_F = np.float64


def _frozen_array(value: Any, dtype=_F) -> np.ndarray:
    arr = np.array(value, dtype=dtype, copy=True)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, slots=True, eq=False)
class StorageState:
    """The DSO's storage unit as the market sees it at one slot boundary.

    Parameters
    ----------
    x_kwh : state of charge now [kWh]
    x_ref_kwh : reference state of charge [kWh]
    capacity_kwh : usable capacity [kWh]; ``0 <= x <= capacity``
    p_min_kw, p_max_kw : power limits [kW]; ``p > 0`` discharges into the station
    delta : efficiency factor of ``x_tau = x_0 - delta * dt * sum P_s`` [-]
    rho : penalty rate of ``(x - x_ref)^2`` [c/(kWh^2 h)] (the paper's 1 per 15-min slot is 4)
    """

    x_kwh: float
    x_ref_kwh: float
    capacity_kwh: float
    p_min_kw: float
    p_max_kw: float
    delta: float = 1.0
    rho: float = 1.0

    def __post_init__(self) -> None:
        errors = []
        if not self.capacity_kwh > 0:
            errors.append(f"capacity_kwh ({self.capacity_kwh}) must be > 0")
        if not (0 <= self.x_kwh <= self.capacity_kwh * (1 + 1e-12) + 1e-9):
            errors.append(f"x_kwh ({self.x_kwh}) must be in [0, capacity_kwh={self.capacity_kwh}]")
        if not self.p_min_kw <= 0 <= self.p_max_kw:
            errors.append(f"p_min_kw ({self.p_min_kw}) <= 0 <= p_max_kw ({self.p_max_kw}) must hold")
        if not self.delta > 0:
            errors.append(f"delta ({self.delta}) must be > 0")
        if not self.rho >= 0:
            errors.append(f"rho ({self.rho}) must be >= 0")
        if errors:
            raise ProblemError("invalid storage state: " + "; ".join(errors))


@dataclass(frozen=True, slots=True, eq=False)
class SlotProblem:
    """One MPC step: everything a mechanism may know at slot ``slot``.

    EV arrays have one row per active EV (``n_ev`` rows); DSO arrays have ``horizon`` entries.

    Parameters
    ----------
    slot : index of the slot being cleared
    dt_h : slot length [h]
    horizon : number of slots planned, ``H >= 1``
    ev_id : stable identifier of each EV (session index) [-]
    e_kwh : energy still requested [kWh]
    p_max_kw, p_min_kw : charging power limits [kW]
    eta : charging efficiency ``1 - xi`` in (0, 1]
    w : utility weight of ``U(p) = w log(1 + p)`` [c/h]
    window : slots the EV may still draw in, ``0 <= window <= H``
    last_fraction : share of the window's last slot the EV is planned to be plugged in, in
        (0, 1] (its planned departure falls inside that slot; with departure risk, the share it
        is expected to stay); default 1
    early_value_c_per_kwh : ``(n_ev, H)`` what a kWh delivered in each slot is worth on top of
        the unmet energy it avoids, of either sign (departure risk, >= 0, and the time
        preference counted from now, <= 0: `evsim.departures`), or None: 0. Each EV's objective
        gains ``eta * early_value * p``
    unmet_weight : ``(n_ev,)`` share in (0, 1] of ``pi`` that a kWh unmet at the window's end
        costs (the probability that the EV is still there then: with the early value, a kWh
        planned in slot tau is worth ``pi * P(still there at tau)``), or None: 1
    a_c_per_kw2h : DSO quadratic cost coefficient ``a`` of ``C(g) = a g^2 + b g``
    b_c_per_kwh : DSO linear cost ``b_tau`` over the horizon [c/kWh]
    p_l_min_kw, p_l_max_kw : station limits over the horizon [kW]
    g_min_kw : lower bound of net generation (0: no export; ``-inf``: export allowed) [kW]
    storage : storage state, or None when there is none
    pi_c_per_kwh : penalty of unmet energy [c/kWh]
    prev_price_c_per_kwh : the previous slot's price vector (its first entry is the
        previous slot's real-time price) [c/kWh]
    nodes : the limits of the network's nodes below the station (`evsim.network.NodeLimits`:
        ``sum_i c_k,i p_i,tau <= limit_k,tau``), or None: the station limit alone
    window_start : ``(n_ev,)`` the first slot each EV may draw in, ``< window``: 0 for an EV that
        is plugged in, later for one that has not arrived (a planner told the arrivals to come,
        `evsim.information.Revealed`; its ``p_min_kw`` is 0 and it draws nothing this slot), or
        None: 0 for every EV
    """

    slot: int
    dt_h: float
    horizon: int
    ev_id: np.ndarray
    e_kwh: np.ndarray
    p_max_kw: np.ndarray
    p_min_kw: np.ndarray
    eta: np.ndarray
    w: np.ndarray
    window: np.ndarray
    a_c_per_kw2h: float
    b_c_per_kwh: np.ndarray
    p_l_min_kw: np.ndarray
    p_l_max_kw: np.ndarray
    g_min_kw: float = 0.0
    storage: StorageState | None = None
    pi_c_per_kwh: float = formulation.PAPER_PI_C_PER_KWH
    prev_price_c_per_kwh: np.ndarray = field(default_factory=lambda: np.array([formulation.INITIAL_PRICE_C_PER_KWH]))
    last_fraction: np.ndarray = None  # type: ignore[assignment]  # None: 1 for every EV (set in __post_init__)
    early_value_c_per_kwh: np.ndarray | None = None
    unmet_weight: np.ndarray | None = None
    nodes: NodeLimits | None = None
    window_start: np.ndarray | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        H = int(self.horizon)
        set_(self, "horizon", H)
        set_(self, "slot", int(self.slot))
        set_(self, "dt_h", float(self.dt_h))
        set_(self, "ev_id", _frozen_array(self.ev_id, np.int64).reshape(-1))
        for name in ("e_kwh", "p_max_kw", "p_min_kw", "eta", "w"):
            set_(self, name, _frozen_array(getattr(self, name)).reshape(-1))
        set_(self, "window", _frozen_array(self.window, np.int64).reshape(-1))
        frac = np.ones(self.window.shape[0]) if self.last_fraction is None else self.last_fraction
        set_(self, "last_fraction", _frozen_array(frac).reshape(-1))
        if self.early_value_c_per_kwh is not None:
            set_(self, "early_value_c_per_kwh", _frozen_array(self.early_value_c_per_kwh))
        if self.unmet_weight is not None:
            set_(self, "unmet_weight", _frozen_array(self.unmet_weight).reshape(-1))
        if self.window_start is not None:
            set_(self, "window_start", _frozen_array(self.window_start, np.int64).reshape(-1))
        for name in ("b_c_per_kwh", "p_l_min_kw", "p_l_max_kw"):
            arr = np.asarray(getattr(self, name), dtype=_F)
            if arr.ndim == 0:
                arr = np.full(max(H, 0), float(arr))
            set_(self, name, _frozen_array(arr))
        prev = np.atleast_1d(np.asarray(self.prev_price_c_per_kwh, dtype=_F))
        set_(self, "prev_price_c_per_kwh", _frozen_array(prev))
        set_(self, "a_c_per_kw2h", float(self.a_c_per_kw2h))
        set_(self, "g_min_kw", float(self.g_min_kw))
        set_(self, "pi_c_per_kwh", float(self.pi_c_per_kwh))
        self._check()

    def _check(self) -> None:
        errors = shape_errors(self)  # shapes first: the value checks need consistent shapes
        if not errors:
            errors = value_errors(self)
        if errors:
            raise ProblemError("invalid SlotProblem: " + "; ".join(errors))

    @property
    def n_ev(self) -> int:
        """Number of active EVs."""
        return int(self.ev_id.shape[0])

    @property
    def start(self) -> np.ndarray:
        """``(n_ev,)`` each EV's ``window_start`` (0 where None)."""
        return np.zeros(self.n_ev, dtype=np.int64) if self.window_start is None else self.window_start

    @property
    def arrived(self) -> np.ndarray:
        """``(n_ev,)`` booleans: the EV is plugged in (it may draw this slot)."""
        return np.ones(self.n_ev, dtype=bool) if self.window_start is None else self.window_start == 0

    @property
    def mask(self) -> np.ndarray:
        """``(n_ev, H)`` booleans: EV i may draw at tau (``start_i <= tau < window_i``)."""
        return formulation.in_window(self.start, self.window, np.arange(self.horizon))

    @property
    def weights(self) -> np.ndarray:
        """``(n_ev, H)`` share of each slot each EV is planned to be plugged in (`mask`, with
        ``last_fraction`` in the window's last slot)."""
        return entry_weights(self.window, self.last_fraction, self.horizon, self.window_start)

    @property
    def planned_slots(self) -> np.ndarray:
        """Slots each EV is planned to be plugged in, ``window - start - 1 + last_fraction`` (0
        without a window)."""
        return np.where(self.window > 0, self.window - self.start - 1 + self.last_fraction, 0.0)

    @property
    def full_power_kw(self) -> np.ndarray:
        """``(n_ev,)`` the most each EV takes this slot: the power that fills its request over the
        whole slot, at most ``p_max_kw``; 0 for an EV not yet arrived."""
        return np.where(self.arrived, np.minimum(self.p_max_kw, self.e_kwh / (self.eta * self.dt_h)), 0.0)

    def take(self, rows: np.ndarray) -> SlotProblem:
        """The problem of the EVs ``rows`` (indices into its rows) alone, the rest as it is."""
        rows = np.asarray(rows, dtype=np.int64)
        per_ev = {name: getattr(self, name)[rows] for name in
                  ("ev_id", "e_kwh", "p_max_kw", "p_min_kw", "eta", "w", "window", "last_fraction")}
        for name in ("early_value_c_per_kwh", "unmet_weight", "window_start"):
            value = getattr(self, name)
            per_ev[name] = None if value is None else value[rows]
        nodes = None if self.nodes is None else dataclasses.replace(self.nodes, group=self.nodes.group[rows])
        return dataclasses.replace(self, nodes=nodes, **per_ev)

    @property
    def has_partial_slots(self) -> bool:
        """Some EV's window ends with a partial slot."""
        return bool(np.any((self.last_fraction < 1.0) & (self.window > 0)))

    @property
    def has_storage(self) -> bool:
        return self.storage is not None

    @property
    def has_nodes(self) -> bool:
        """Some node limit below the station's."""
        return self.nodes is not None and self.nodes.n_nodes > 0

    def replace(self, **changes: Any) -> SlotProblem:
        """A copy with some fields changed (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)


@dataclass(slots=True)
class SlotDiagnostics:
    """What a mechanism reports about how it cleared one slot."""

    iterations: int = 0
    residual_kw: float = 0.0
    converged: bool = True
    wall_s: float = 0.0
    messages: int = 0
    floats: int = 0
    status: str = "ok"
    fallback: bool = False
    note: str = ""
    residual_trace_kw: np.ndarray | None = None
    price_change_trace: np.ndarray | None = None


@dataclass(frozen=True, slots=True, eq=False)
class Plan:
    """A full-horizon plan: EV curves, station load, storage power, unmet energy."""

    p_kw: np.ndarray  # (n_ev, H)
    p_l_kw: np.ndarray  # (H,)
    p_s_kw: np.ndarray  # (H,)
    u_kwh: np.ndarray  # (n_ev,)


@dataclass(frozen=True, slots=True, eq=False)
class SlotDecision:
    """What the world applies for one slot.

    Parameters
    ----------
    p_kw : setpoint of each active EV for this slot, in the problem's row order [kW]
    p_s_kw : storage power for this slot (> 0 discharges) [kW]
    price_c_per_kwh : price vector over the horizon; entry 0 is this slot's real-time price
    enforce_station_limit : False only for mechanisms that ignore the station limit
        (``uncontrolled``); the world then measures the violation instead (of the node limits too)
    plan : the full-horizon plan, when the mechanism has one
    diagnostics : how the slot was cleared
    node_price_c_per_kwh : ``(K, H)`` the nodes' congestion prices, when the mechanism has them
    """

    p_kw: np.ndarray
    p_s_kw: float
    price_c_per_kwh: np.ndarray
    enforce_station_limit: bool = True
    plan: Plan | None = None
    diagnostics: SlotDiagnostics = field(default_factory=SlotDiagnostics)
    node_price_c_per_kwh: np.ndarray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "p_kw", _frozen_array(self.p_kw).reshape(-1))
        object.__setattr__(self, "p_s_kw", float(self.p_s_kw))
        object.__setattr__(self, "price_c_per_kwh", _frozen_array(np.atleast_1d(self.price_c_per_kwh)))
        if self.node_price_c_per_kwh is not None:
            object.__setattr__(self, "node_price_c_per_kwh", _frozen_array(np.atleast_2d(self.node_price_c_per_kwh)))

    def check_against(self, problem: SlotProblem) -> None:
        """Raise `ProblemError` if the decision does not fit the problem it answers."""
        errors = []
        if self.p_kw.shape != (problem.n_ev,):
            errors.append(f"p_kw has shape {self.p_kw.shape}, expected ({problem.n_ev},)")
        if not np.isfinite(self.p_kw).all():
            errors.append("p_kw has non-finite entries")
        if not np.isfinite(self.p_s_kw):
            errors.append(f"p_s_kw ({self.p_s_kw}) is not finite")
        elif problem.window_start is not None and (np.abs(self.p_kw[~problem.arrived]) > 1e-9).any():
            errors.append(f"p_kw is not 0 for an EV not yet arrived: ev_id "
                          f"{problem.ev_id[~problem.arrived & (np.abs(self.p_kw) > 1e-9)][:5].tolist()}")
        if self.price_c_per_kwh.size < 1 or not np.isfinite(self.price_c_per_kwh).all():
            errors.append("price_c_per_kwh must be a non-empty finite vector")
        npr = self.node_price_c_per_kwh
        if npr is not None and (problem.nodes is None or npr.shape[0] != problem.nodes.n_nodes
                                or not np.all(np.isfinite(npr))):
            errors.append(f"node_price_c_per_kwh must be finite with one row per node of the problem, "
                          f"got shape {npr.shape}")
        if errors:
            raise ProblemError(f"slot {problem.slot}: invalid SlotDecision: " + "; ".join(errors))


@runtime_checkable
class Mechanism(Protocol):
    """A market mechanism: clears one slot at a time.

    Mechanisms that need the whole scenario in advance (perfect foresight) may also define
    ``prepare(scenario)``, called once before the first slot.
    """

    name: str

    def clear(self, problem: SlotProblem) -> SlotDecision: ...


def storage_trajectory(problem: SlotProblem, p_s_kw: np.ndarray) -> np.ndarray:
    """State of charge after each slot of the horizon (`evsim.formulation.soc_kwh`)."""
    st = problem.storage
    if st is None:
        return np.zeros_like(np.asarray(p_s_kw, dtype=_F))
    return soc_kwh(st.x_kwh, st.delta, problem.dt_h, p_s_kw)


def objective(problem: SlotProblem, plan: Plan) -> float:
    """Welfare of a plan for the slot problem, in euro cents (`evsim.formulation.welfare_parts`)."""
    return plan_welfare(problem, plan).welfare_c


def plan_welfare(problem: SlotProblem, plan: Plan):
    """The `evsim.formulation.WelfareParts` of a plan [c]."""
    wt = problem.weights
    return welfare_parts(dt_h=problem.dt_h, w=problem.w, p_kw=np.where(wt > 0, plan.p_kw, 0.0), weight=wt,
                         a_c_per_kw2h=problem.a_c_per_kw2h, b_c_per_kwh=problem.b_c_per_kwh,
                         g_kw=plan.p_l_kw - plan.p_s_kw, pi_c_per_kwh=problem.pi_c_per_kwh, u_kwh=plan.u_kwh,
                         storage=problem.storage, p_s_kw=plan.p_s_kw, eta=problem.eta,
                         early_value_c_per_kwh=problem.early_value_c_per_kwh, unmet_weight=problem.unmet_weight)
