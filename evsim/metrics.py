"""The summary metrics of one run, computed from its frames (pure functions)."""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from evsim.formulation import WelfareParts, dso_cost_rate, over_limit, price_cap, storage_penalty_rate, utility_rate

if TYPE_CHECKING:  # pragma: no cover
    from evsim.counts import RunCounts
    from evsim.outcome import SlotOutcome
    from evsim.scenario import Scenario

__all__ = ["FULLY_CHARGED_KWH", "REQUEST_BINS_KWH", "WALL_TIME_KEYS", "SlotMoney", "driver_surplus_c", "driver_value_c",
           "fairness", "fairness_by", "summarise", "value_slot", "worse_off"]

WALL_TIME_KEYS = ("wall_time_s", "mechanism_time_s", "mechanism_time_per_slot_ms_median",
                  "mechanism_time_per_slot_ms_max")
# a session short of its request by at most this counts as fully charged (sessions_fully_charged)
FULLY_CHARGED_KWH = 1e-6
_AT_CAP_REL = 1e-9  # a price within this share below the price cap is at it (slots_at_price_cap)
# a node's load within this share (and this many kW) below its limit is at it (node_slots_at_limit)
_AT_LIMIT_REL, _AT_LIMIT_KW = 1e-6, 1e-9
_ROUNDING_REL = 1e-9  # a driver's surplus below 0 by at most this share of its payment is rounding
_DECILE = 0.1  # the worst-served share whose part of the unmet energy `fairness` reports


def _stat(f, x) -> float:
    """A statistic of a possibly empty array (a run interrupted before its first slot)."""
    return _f(f(x)) if np.size(x) else float("nan")


def _f(x) -> float:
    x = float(x)
    return x if np.isfinite(x) else float("nan")


@dataclass(frozen=True)
class SlotMoney:
    """A realised slot in money [c] (docs/formulation.md, "Welfare"; docs/results.md, "The
    market's books"): each EV's utility for the share of the slot it charged, the DSO's cost of
    the slot's mean net power (of which the energy at the exogenous price ``b``), the storage's
    penalty at its state of charge after the slot and what it earned at the slot's price, what
    each EV pays for the energy it drew (the energy price, plus the congestion prices of the nodes
    above it), and each node's congestion rent (its congestion price times its load)."""

    utility_c: np.ndarray  # per EV of the slot's problem
    dso_cost_c: float
    energy_cost_c: float
    storage_penalty_c: float
    storage_revenue_c: float
    paid_c: np.ndarray  # per EV: energy and congestion
    congestion_paid_c: np.ndarray  # per EV: its part of paid_c for congestion
    congestion_rent_c: np.ndarray  # per node below the root (none without node limits)

    @property
    def budget_balance_c(self) -> float:
        """What the drivers paid less what the DSO's supply cost: the market's surplus."""
        return float(self.paid_c.sum()) - self.dso_cost_c


def value_slot(scenario: Scenario, outcome: SlotOutcome) -> SlotMoney:
    """What slot ``outcome`` was worth, term by term (`evsim.formulation`'s rates times the slot)."""
    dt = scenario.dt_h
    g = outcome.load_kw - outcome.p_s_kw
    b = float(outcome.problem.b_c_per_kwh[0])
    st = scenario.storage
    energy_kwh = outcome.mean_kw * dt  # drawn from the station
    nodes, node_price = outcome.problem.nodes, outcome.decision.node_price_c_per_kwh
    if nodes is not None and nodes.n_nodes and node_price is not None and outcome.p_kw.size:
        mu = node_price[:, :1]
        congestion_paid = energy_kwh * nodes.ev_price(mu)[:, 0]
        rent = mu[:, 0] * nodes.loads(outcome.mean_kw) * dt
    else:
        congestion_paid = np.zeros_like(energy_kwh)
        rent = np.zeros(nodes.n_nodes if nodes is not None else 0)
    return SlotMoney(
        utility_c=dt * utility_rate(outcome.problem.w, outcome.p_kw, outcome.present),
        dso_cost_c=dt * float(dso_cost_rate(scenario.a_c_per_kw2h, g, b)),
        energy_cost_c=dt * b * g,
        storage_penalty_c=dt * float(storage_penalty_rate(st.rho, outcome.x_kwh, st.x_ref_kwh)) if st is not None
        else 0.0,
        storage_revenue_c=dt * outcome.price_c_per_kwh * outcome.p_s_kw,
        paid_c=energy_kwh * outcome.price_c_per_kwh + congestion_paid, congestion_paid_c=congestion_paid,
        congestion_rent_c=rent)


def summarise(slots: pd.DataFrame, sessions: pd.DataFrame, timings: pd.DataFrame, *, dt_h: float,
              pi_c_per_kwh: float, has_storage: bool, counts: RunCounts,
              treatments: dict[str, int], nodes: pd.DataFrame | None = None) -> dict:
    """Metrics of a run: sessions, energy, load, grid, price, money, storage, welfare, solver."""
    summary: dict[str, Any] = {
        **_session_metrics(sessions),
        **_load_metrics(slots),
        **_price_metrics(slots, sessions, pi_c_per_kwh),
        **_money_metrics(slots, sessions, pi_c_per_kwh, dt_h=dt_h, has_storage=has_storage),
        **_solver_metrics(slots, timings),
        **_books(slots, sessions),
        **_fairness_metrics(sessions),
    }
    summary.update(_node_metrics(nodes))
    summary.update(_comms_metrics(slots))
    summary.update(counts.amounts_kwh())
    summary["counts"] = counts.counts()
    summary["data_treatments"] = {k: int(v) for k, v in sorted(treatments.items())}
    return summary


def _session_metrics(sessions: pd.DataFrame) -> dict[str, Any]:
    """How the sessions went, and the energy requested, delivered and unmet [kWh]."""
    requested = float(sessions["requested_kwh"].sum())
    delivered = float(sessions["delivered_kwh"].sum())
    status = sessions["status"]
    return {
        "sessions_arrived": len(sessions),
        "sessions_served": int(np.sum(sessions["plug_in_min"].to_numpy() >= 0)),
        "sessions_rejected": int(np.sum(status == "rejected")),
        "sessions_left_queue": int(np.sum(status == "left_queue")),
        "sessions_plugged_at_end": int(np.sum(status == "plugged_at_end")),
        "sessions_fully_charged": int(np.sum(sessions["unmet_kwh"].to_numpy() <= FULLY_CHARGED_KWH)),
        "energy_requested_kwh": requested,
        "energy_delivered_kwh": delivered,
        "energy_unmet_kwh": float(sessions["unmet_kwh"].sum()),
        "delivered_fraction": delivered / requested if requested > 0 else 1.0,
    }


def _load_metrics(slots: pd.DataFrame) -> dict[str, Any]:
    """The station's load against its limit, and the grid's draw [kW]."""
    load = slots["load_kw"].to_numpy()
    grid = slots["grid_kw"].to_numpy()
    peak = float(load.max()) if load.size else 0.0
    mean = float(load.mean()) if load.size else 0.0
    over = load - slots["station_limit_kw"].to_numpy()
    return {
        "peak_load_kw": peak,
        "mean_load_kw": mean,
        "load_factor": mean / peak if peak > 0 else 0.0,
        "slots_over_limit": int(slots["over_limit"].sum()),  # the recorder's test (formulation.over_limit)
        "max_over_limit_kw": float(max(over.max(initial=0.0), 0.0)),
        "peak_grid_kw": float(grid.max()) if grid.size else 0.0,
        "min_grid_kw": float(grid.min()) if grid.size else 0.0,
    }


def _price_metrics(slots: pd.DataFrame, sessions: pd.DataFrame, pi_c_per_kwh: float) -> dict[str, Any]:
    """The energy price's statistics [c/kWh], and how often it sat at the price cap."""
    price = slots["price_c_per_kwh"].to_numpy()
    eta = sessions["eta"].to_numpy(float) if len(sessions) else np.ones(1)
    w = sessions["w"].to_numpy(float) if len(sessions) else np.zeros(1)
    # an EV short of energy bids pi * eta + U'(p): at or above pi * eta the penalty sets the price
    return {
        "price_mean_c_per_kwh": _stat(np.mean, price),
        "price_std_c_per_kwh": _stat(np.std, price),
        "price_min_c_per_kwh": _stat(np.min, price),
        "price_max_c_per_kwh": _stat(np.max, price),
        "pi_c_per_kwh": float(pi_c_per_kwh),
        "price_cap_c_per_kwh": float(np.max(price_cap(pi_c_per_kwh, eta, w))),
        "slots_at_price_cap": int(np.sum(price >= pi_c_per_kwh * float(np.min(eta)) * (1 - _AT_CAP_REL))),
    }


def _money_metrics(slots: pd.DataFrame, sessions: pd.DataFrame, pi_c_per_kwh: float, *, dt_h: float,
                   has_storage: bool) -> dict[str, Any]:
    """Payments, the welfare's parts and the welfare [EUR]; the storage's throughput and state of
    charge [kWh]."""
    soc = slots["storage_soc_kwh"].to_numpy()
    utility_c = float(slots["utility_c"].sum())
    dso_c = float(slots["dso_cost_c"].sum())
    storage_c = float(slots["storage_penalty_c"].sum())
    unmet_c = pi_c_per_kwh * float(sessions["unmet_kwh"].sum())
    return {
        "dso_cost_eur": dso_c / 100.0,
        "storage_throughput_kwh": float(np.sum(np.abs(slots["storage_kw"].to_numpy())) * dt_h) if has_storage else 0.0,
        "storage_soc_min_kwh": _stat(np.nanmin, soc) if has_storage else float("nan"),
        "storage_soc_max_kwh": _stat(np.nanmax, soc) if has_storage else float("nan"),
        "utility_eur": utility_c / 100.0,
        "storage_penalty_eur": storage_c / 100.0,
        "unmet_penalty_eur": unmet_c / 100.0,
        "social_welfare_eur": WelfareParts(utility_c=utility_c, dso_cost_c=dso_c, storage_penalty_c=storage_c,
                                           unmet_penalty_c=unmet_c).welfare_c / 100.0,
    }


def driver_surplus_c(sessions: pd.DataFrame, pi_c_per_kwh: float) -> np.ndarray:
    """Each session's gain over not charging [c] (individual rationality): its utility, plus the
    unmet energy's value ``pi`` that the energy delivered avoided, minus what it paid. Not charging
    leaves all of the request unmet and pays nothing."""
    met = sessions["requested_kwh"].to_numpy(float) - sessions["unmet_kwh"].to_numpy(float)
    return driver_value_c(sessions["utility_c"].to_numpy(float), met, sessions["paid_c"].to_numpy(float),
                          pi_c_per_kwh)


def driver_value_c(utility_c, met_kwh, paid_c, pi_c_per_kwh: float):
    """What a driver got, against not charging [c]: the utility of its charging, plus ``pi`` for
    each kWh of its need that was met, minus what it paid."""
    return utility_c + pi_c_per_kwh * met_kwh - paid_c


def worse_off(sessions: pd.DataFrame) -> np.ndarray:
    """The sessions left worse off than by not charging: a surplus below 0 by more than rounding
    (1e-9 of what they paid, at least 1e-9 c)."""
    surplus, paid = sessions["surplus_c"].to_numpy(float), sessions["paid_c"].to_numpy(float)
    return surplus < -_ROUNDING_REL * np.maximum(np.abs(paid), 1.0)


def _books(slots: pd.DataFrame, sessions: pd.DataFrame) -> dict[str, Any]:
    """The market's books [EUR] (docs/results.md): what the drivers paid, the energy at the
    exogenous price (part of the DSO's cost), the congestion rent, what the storage earned at the
    market price, the budget balance (drivers' payments less the DSO's cost); and the drivers
    left worse off than by not charging."""
    bad = worse_off(sessions) if len(sessions) else np.zeros(0, dtype=bool)
    return {
        "drivers_paid_eur": float(sessions["paid_c"].sum()) / 100.0,
        "energy_cost_eur": float(slots["energy_cost_c"].sum()) / 100.0,
        "congestion_rent_eur": float(slots["congestion_rent_c"].sum()) / 100.0,
        "storage_revenue_eur": float(slots["storage_revenue_c"].sum()) / 100.0,
        "budget_balance_eur": float(slots["budget_balance_c"].sum()) / 100.0,
        "drivers_worse_off": int(bad.sum()),
        "drivers_worse_off_share": float(bad.mean()) if bad.size else 0.0,
    }


def _fairness_metrics(sessions: pd.DataFrame) -> dict[str, Any]:
    """Jain's index of the sessions' delivered / requested and the share of the unmet energy the
    worst-served tenth bears (`fairness`)."""
    jain, worst = fairness(sessions)
    return {"jain_index": jain, "unmet_share_worst_decile": worst}


def fairness(sessions: pd.DataFrame) -> tuple[float, float]:
    """Over the sessions that requested energy: Jain's index of ``x = delivered / requested``,
    ``(sum x)^2 / (n sum x^2)`` (1: all served alike; 1 as well when none got anything, which is
    equal too), and the share of all unmet energy borne by the tenth with the lowest ``x`` (at
    least one session; NaN when nothing is unmet)."""
    req = sessions["requested_kwh"].to_numpy(float)
    asked = req > 0
    if not asked.any():
        return 1.0, float("nan")
    x = sessions["delivered_kwh"].to_numpy(float)[asked] / req[asked]
    sq = float(np.sum(x * x))
    jain = float(x.sum() ** 2 / (x.size * sq)) if sq > 0 else 1.0
    unmet = sessions["unmet_kwh"].to_numpy(float)[asked]
    total = float(unmet.sum())
    if total <= 0:
        return jain, float("nan")
    worst = np.argsort(x, kind="stable")[:max(1, int(np.ceil(_DECILE * x.size)))]
    return jain, float(unmet[worst].sum() / total)


REQUEST_BINS_KWH = (0.0, 5.0, 10.0, 20.0, 40.0, np.inf)  # `fairness_by`'s request sizes


def fairness_by(sessions: pd.DataFrame, by: str) -> pd.DataFrame:
    """The sessions that requested energy in groups, ``by`` ``arrival_hour`` (the hour of the
    day it arrived, 0-23, from the run's start) or ``request_kwh`` (`REQUEST_BINS_KWH`): each
    group's sessions, energy requested and delivered, delivered / requested, Jain's index within
    it, and its share of all unmet energy."""
    ses = sessions[sessions["requested_kwh"] > 0]
    if by == "arrival_hour":
        key = (ses["arrival_min"] // 60 % 24).astype(int).rename("arrival_hour")
    elif by == "request_kwh":
        edges = REQUEST_BINS_KWH
        labels = [f"{lo:g}-{hi:g}" if np.isfinite(hi) else f">= {lo:g}" for lo, hi in itertools.pairwise(edges)]
        key = pd.cut(ses["requested_kwh"], edges, right=False, labels=labels).rename("request_kwh")
    else:
        raise ValueError(f"by={by!r} is invalid: allowed: arrival_hour, request_kwh")
    total_unmet = float(ses["unmet_kwh"].sum())
    rows = []
    for group, part in ses.groupby(key, sort=True, observed=True):
        req, got = float(part["requested_kwh"].sum()), float(part["delivered_kwh"].sum())
        rows.append({by: group, "sessions": len(part), "requested_kwh": req, "delivered_kwh": got,
                     "delivered_share": got / req, "jain_index": fairness(part)[0],
                     "unmet_share": float(part["unmet_kwh"].sum()) / total_unmet if total_unmet > 0 else 0.0})
    return pd.DataFrame(rows, columns=[by, "sessions", "requested_kwh", "delivered_kwh", "delivered_share",
                                       "jain_index", "unmet_share"])


def _solver_metrics(slots: pd.DataFrame, timings: pd.DataFrame) -> dict[str, Any]:
    """The mechanism's convergence, rounds, messages and time."""
    iters = slots["iterations"].to_numpy()
    mech_ms = timings["mechanism_wall_s"].to_numpy() * 1e3 if len(timings) else np.zeros(0)
    return {
        "slots": len(slots),
        "slots_not_converged": int(np.sum(~slots["converged"].to_numpy())),
        "slots_fallback": int(np.sum(slots["fallback"].to_numpy())),
        "iterations_median": float(np.median(iters)) if iters.size else 0.0,
        "iterations_max": int(iters.max()) if iters.size else 0,
        "iterations_total": int(iters.sum()),
        "residual_max_kw": _f(np.nanmax(slots["residual_kw"].to_numpy())) if len(slots) else 0.0,
        "messages_total": int(slots["messages"].sum()),
        "floats_total": int(slots["floats"].sum()),
        "mechanism_time_s": float(mech_ms.sum() / 1e3),
        "mechanism_time_per_slot_ms_median": float(np.median(mech_ms)) if mech_ms.size else 0.0,
        "mechanism_time_per_slot_ms_max": float(mech_ms.max()) if mech_ms.size else 0.0,
    }


def _comms_metrics(slots: pd.DataFrame) -> dict[str, Any]:
    """The negotiations in simulated time (``comms.clock=simulated``, `evsim.comms`): the time to
    clear, the deadlines missed, the slots that fell back, the messages."""
    if "clear_ms" not in slots:
        return {}
    clear_ms = slots["clear_ms"].to_numpy()
    return {
        "comms_clear_ms_median": float(np.median(clear_ms)) if clear_ms.size else 0.0,
        "comms_clear_ms_max": float(clear_ms.max()) if clear_ms.size else 0.0,
        "comms_deadline_misses": int(np.sum(~slots["deadline_met"].to_numpy())),
        "comms_fallback_slots": int(np.sum(slots["comms_fallback"].to_numpy() != "")),
        "comms_exchanges_total": int(slots["exchanges"].sum()),
        "messages_sent_total": int(slots["messages_sent"].sum()),
        "messages_lost_total": int(slots["messages_lost"].sum()),
        "messages_retried_total": int(slots["messages_retried"].sum()),
        "payload_bytes_total": int(slots["payload_bytes"].sum()),
    }


def _node_metrics(nodes: pd.DataFrame | None) -> dict:
    """The nodes below the station (``nodes`` frame without its root), on the load of the slots'
    setpoints (the highest of each slot): node-slots over their limit (the test
    `evsim.formulation.over_limit`) and by how much at most, node-slots at their limit (within
    ``_AT_LIMIT_REL`` relative), and which nodes reached it."""
    if nodes is None or not len(nodes):
        return {}
    below = nodes[nodes["node"] != nodes["node"].cat.categories[0]]
    if not len(below):
        return {}
    load, limit = below["setpoint_load_kw"].to_numpy(), below["limit_kw"].to_numpy()
    at = load >= limit * (1 - _AT_LIMIT_REL) - _AT_LIMIT_KW
    return {
        "node_slots_over_limit": int(np.sum(over_limit(load, limit))),
        "max_node_over_limit_kw": float(max(np.max(load - limit, initial=0.0), 0.0)),
        "node_slots_at_limit": int(at.sum()),
        "nodes_at_limit": sorted(str(x) for x in below["node"][at].unique()),
    }
