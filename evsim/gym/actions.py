"""What a policy's action does to one slot: the `SlotDecision` the world applies.

Three modes (`ActionMode`), one per environment or policy mechanism:

- ``prices``: the price of energy per slot over the horizon [c/kWh] (``price_slots=full``, one
  entry per slot of ``horizon_slots``, those past the slot problem's horizon unused), or one
  price for every slot (``price_slots=next``). The EVs answer it with their own best responses
  (`evsim.agents.ev`) and the DSO's storage with its own (`evsim.agents.dso`), as in one round
  of the paper's market; the slot's power is the EVs' answers for its first slot, the world
  holds the station and the network's nodes to their limits (`evsim.world.physics`). The
  nodes' congestion is not priced in this mode.
- ``price_offset``: offsets [c/kWh] added to lagrangian_mpc's clearing prices (its congestion
  prices unchanged), one per slot of the horizon (``price_slots=full``) or one on the slot
  being cleared alone (``price_slots=next``), which the agents then answer as above; 0 is
  lagrangian_mpc's own decision. (An offset equal in every slot moves little: an EV that must
  meet its request answers it with its energy multiplier; the storage and the unmet energy move.)
- ``setpoints``: each plugged-in EV's power as a share of its charger's, in ``[0, 1]``, in the
  observation's row order (`evsim.gym.observation`), entries past the plugged-in EVs unused;
  with storage one entry more, in ``[-1, 1]``, the storage's power as a share of its discharge
  (``> 0``) or charge (``< 0``) limit. The world enforces every limit; the reported price is
  the DSO's marginal cost of the load.
"""

from __future__ import annotations

import time
from enum import StrEnum

import numpy as np

from evsim.agents.dso import DsoAgent
from evsim.agents.ev import EvFleet
from evsim.errors import ConfigError
from evsim.market import Mechanism, Plan, SlotDecision, SlotDiagnostics, SlotProblem, marginal_cost
from evsim.negotiation import round_traffic
from evsim.scenario import Scenario

__all__ = ["ActionMode", "Actuator", "PriceSlots", "answer_prices"]


class ActionMode(StrEnum):
    PRICES = "prices"
    PRICE_OFFSET = "price_offset"
    SETPOINTS = "setpoints"


class PriceSlots(StrEnum):
    FULL = "full"  # one price per slot of the horizon
    NEXT = "next"  # one price, for every slot


def _choice(enum_cls, value, key: str):
    try:
        return enum_cls(getattr(value, "value", value))
    except ValueError:
        allowed = ", ".join(m.value for m in enum_cls)
        raise ConfigError(f"{key}={value!r} is invalid: allowed: {allowed}") from None


def answer_prices(problem: SlotProblem, lam: np.ndarray, *, node_price: np.ndarray | None = None,
                  before: SlotDiagnostics | None = None) -> SlotDecision:
    """The slot's decision at prices ``lam`` ``(H,)``: every EV's best response (on top of the
    congestion prices ``node_price`` ``(K, H)`` of its nodes, if given) and the DSO's offer and
    storage plan, one market round; the rounds, messages and floats of the negotiation that found
    the prices (``before``) are added to the round's, and its note kept. The diagnostics' residual
    is the market's imbalance at these prices, ``max |P_l - sum p|``."""
    t0 = time.perf_counter()
    n, H = problem.n_ev, problem.horizon
    lam = np.asarray(lam, dtype=np.float64)
    rows = None
    if node_price is not None and problem.nodes is not None and np.any(node_price):
        rows = problem.nodes.ev_price(node_price)
    fleet = EvFleet(problem).respond(lam, row_price=rows)
    offer = DsoAgent(problem).respond(lam)
    residual = float(np.max(np.abs(offer.p_l_kw - fleet.load_kw))) if H else 0.0
    p0 = fleet.p_kw[:, 0].copy() if n else np.zeros(0)
    messages, floats = round_traffic(problem)
    b = before if before is not None else SlotDiagnostics(iterations=0)
    diag = SlotDiagnostics(iterations=b.iterations + 1, residual_kw=residual, converged=True,
                           wall_s=time.perf_counter() - t0, messages=b.messages + messages, floats=b.floats + floats,
                           status="ok", note=b.note)
    plan = Plan(p_kw=fleet.p_kw, p_l_kw=offer.p_l_kw, p_s_kw=offer.p_s_kw, u_kwh=fleet.u_kwh)
    return SlotDecision(p_kw=p0, p_s_kw=float(offer.p_s_kw[0]), price_c_per_kwh=lam, plan=plan, diagnostics=diag,
                        node_price_c_per_kwh=node_price)


class Actuator:
    """Turns a policy's action into the slot's `SlotDecision` (see the module docstring).

    Parameters
    ----------
    scenario : the run's scenario (its storage)
    mode : an `ActionMode`
    horizon_slots : the ``prices`` action's length with ``price_slots=full``
    max_evs : the ``setpoints`` action's EV entries
    price_slots : ``full`` or ``next`` (``prices`` and ``price_offset``)
    price_range_c_per_kwh : the ``prices`` action's bounds
    max_offset_c_per_kwh : the ``price_offset`` action's bound, ``[-it, it]``
    market : the mechanism whose prices ``price_offset`` shifts
    where : the parameters' prefix in error messages
    """

    def __init__(self, scenario: Scenario, mode: ActionMode | str, *, horizon_slots: int, max_evs: int,
                 price_slots: PriceSlots | str = PriceSlots.FULL,
                 price_range_c_per_kwh: tuple[float, float] | None = None, max_offset_c_per_kwh: float = 20.0,
                 market: Mechanism | None = None, where: str = ""):
        self.sc = scenario
        self.mode = _choice(ActionMode, mode, where + "action")
        self.price_slots = _choice(PriceSlots, price_slots, where + "price_slots")
        self.horizon_slots, self.max_evs = int(horizon_slots), int(max_evs)
        if price_range_c_per_kwh is None:  # no driver pays more for a kWh than its unmet value
            price_range_c_per_kwh = (-float(scenario.pi_c_per_kwh), float(scenario.pi_c_per_kwh))
        lo, hi = (float(x) for x in price_range_c_per_kwh)
        if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
            raise ConfigError(f"{where}price_range_c_per_kwh={[lo, hi]} is invalid: two finite prices, low < high")
        if not (np.isfinite(max_offset_c_per_kwh) and max_offset_c_per_kwh > 0):
            raise ConfigError(f"{where}max_offset_c_per_kwh={max_offset_c_per_kwh!r} is invalid: must be > 0")
        self.price_range = (lo, hi)
        self.max_offset = float(max_offset_c_per_kwh)
        if self.mode is ActionMode.PRICE_OFFSET and market is None:
            raise ConfigError(f"{where}action=price_offset needs the mechanism whose prices it shifts (market)")
        self.market = market
        self.bounds = self._bounds()  # the action's lower and upper bounds (float32, the action's shape)
        self._bounds64 = tuple(b.astype(np.float64) for b in self.bounds)

    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        n = self.horizon_slots if self.price_slots is PriceSlots.FULL else 1
        if self.mode is ActionMode.PRICES:
            low, high = self.price_range
            return np.full(n, low, dtype=np.float32), np.full(n, high, dtype=np.float32)
        if self.mode is ActionMode.PRICE_OFFSET:
            return np.full(n, -self.max_offset, dtype=np.float32), np.full(n, self.max_offset, dtype=np.float32)
        lo = np.zeros(self.max_evs + (self.sc.storage is not None), dtype=np.float32)
        hi = np.ones_like(lo)
        if self.sc.storage is not None:
            lo[-1] = -1.0
        return lo, hi

    def check(self, action) -> np.ndarray:
        """The action as a float64 vector; `ValueError` naming the shape or the non-finite entry. A
        ``prices`` vector (``price_slots=full``) may have any length: cut to the slot problem's
        horizon, or held at its last price past its end."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        lo = self.bounds[0]
        free = self.mode is ActionMode.PRICES and self.price_slots is PriceSlots.FULL
        if a.size == 0 or (not free and a.shape != lo.shape):
            raise ValueError(f"action has {a.size} entries, expected {lo.size} ({self.mode.value})")
        if not np.isfinite(a).all():
            raise ValueError(f"action has a non-finite entry at {np.flatnonzero(~np.isfinite(a))[:5].tolist()}")
        return a

    def decide(self, problem: SlotProblem, action) -> SlotDecision:
        """The decision of slot ``problem.slot`` under ``action`` (clipped to its bounds)."""
        a = self.check(action)
        H = problem.horizon
        if self.mode is ActionMode.PRICES:
            a = np.minimum(np.maximum(a, self.price_range[0]), self.price_range[1])
            lam = a[:H] if self.price_slots is PriceSlots.FULL else np.full(H, a[0])
            if lam.size < H:
                lam = np.concatenate([lam, np.full(H - lam.size, lam[-1])])
            return answer_prices(problem, lam)
        a = np.minimum(np.maximum(a, self._bounds64[0]), self._bounds64[1])
        if self.mode is ActionMode.PRICE_OFFSET:
            if self.price_slots is PriceSlots.FULL:
                offset = np.concatenate([a[:H], np.full(max(H - a.size, 0), a[-1])])
            else:
                offset = np.zeros(H)
                offset[0] = a[0]
            if self.market is None:
                raise RuntimeError("action=price_offset without the mechanism whose prices it shifts")
            base = self.market.clear(problem)
            return answer_prices(problem, np.asarray(base.price_c_per_kwh, dtype=float)[:H] + offset,
                                 node_price=base.node_price_c_per_kwh, before=base.diagnostics)
        return self._setpoints(problem, a)

    def _setpoints(self, problem: SlotProblem, a: np.ndarray) -> SlotDecision:
        here = (np.arange(min(problem.n_ev, self.max_evs)) if problem.window_start is None
                else np.flatnonzero(problem.arrived)[:self.max_evs])
        p = np.zeros(problem.n_ev)
        p[here] = a[:here.size] * problem.p_max_kw[here]
        p_s = 0.0
        st = problem.storage
        if st is not None:
            share = a[-1]
            p_s = share * (st.p_max_kw if share > 0 else -st.p_min_kw)
        g = float(p.sum()) - p_s
        price = marginal_cost(problem.a_c_per_kw2h, g, problem.b_c_per_kwh[0])
        return SlotDecision(p_kw=p, p_s_kw=float(p_s), price_c_per_kwh=np.full(problem.horizon, price),
                            diagnostics=SlotDiagnostics(status="ok"))
