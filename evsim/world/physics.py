"""The physics of a slot: what the world does with a mechanism's decision, and what happens
during the slot. Pure functions of the slot's state; every clip is counted in ``counts``."""

from __future__ import annotations

import numpy as np

import evsim.battery as curve
from evsim.counts import RunCounts
from evsim.evse import Pilot
from evsim.formulation import marginal_cost, over_limit
from evsim.market import SlotDecision, SlotDiagnostics, SlotProblem
from evsim.network import fit_to_limits

__all__ = ["apply_decision", "fallback_decision", "integrate_slot"]

_TOL_KW = 1e-7
_ROUNDING = 1e-9  # a comparison of powers [kW] passes within this (relative, or absolute in kW)
_NO_POWER_KW = 1e-300  # a setpoint of 0 divides as this: the share of the slot it charged stays 1


def fallback_decision(problem: SlotProblem, reason: str) -> SlotDecision:
    """The documented fallback when a mechanism fails: every EV at the most it can take, scaled
    down to the station limit, storage idle, price = DSO marginal cost of the load."""
    p = np.where(problem.window > 0, problem.full_power_kw, 0.0)
    p = fit_to_limits(p, problem.nodes)
    total = p.sum()
    limit = problem.p_l_max_kw[0]
    if total > limit > 0:
        p = p * (limit / total)
    elif limit <= 0:
        p = np.zeros_like(p)
    g = p.sum()
    price = marginal_cost(problem.a_c_per_kw2h, g, problem.b_c_per_kwh[0])
    diag = SlotDiagnostics(converged=False, fallback=True, status="fallback", note=reason)
    return SlotDecision(p_kw=p, p_s_kw=0.0, price_c_per_kwh=np.full(problem.horizon, price),
                        diagnostics=diag)


def apply_decision(problem: SlotProblem, decision: SlotDecision, scenario, x_kwh: float,
                   counts: RunCounts) -> tuple[np.ndarray, float]:
    """The setpoints the world applies: each EV within its power limits; the station within its
    limit (when the decision asks for it); the storage within its power and state-of-charge
    limits and never turning the station into an exporter. Returns the EVs' powers and the
    storage power. A setpoint above what fills the request stands: the charger stops once the
    request is met (`integrate_slot`). Lowered to fill it over the part of the slot the EV is
    *planned* to stay, it would leave energy undelivered whenever the EV leaves earlier in the
    slot than planned."""
    sc = scenario
    p = np.asarray(decision.p_kw, dtype=float).copy()
    neg = p < -_TOL_KW
    over = p > problem.p_max_kw + _TOL_KW
    if neg.any() or over.any():
        counts.setpoints_clipped_to_power_limits += int(neg.sum() + over.sum())
    p = np.minimum(np.maximum(p, 0.0), problem.p_max_kw)
    limit = sc.p_l_max_kw
    if decision.enforce_station_limit:  # the nodes' limits, then the station's (both only lower p)
        p = fit_to_limits(p, problem.nodes, counts)
    total = p.sum()
    if decision.enforce_station_limit and total > limit:
        if over_limit(total, limit):  # more than rounding: the mechanism overdrew
            counts.slots_station_limit_enforced_by_world += 1
        p *= limit / total
    if sc.pilot is not None:
        p = _round_to_pilot(problem, p, sc.pilot, limit if decision.enforce_station_limit else None, sc.dt_h,
                            counts)
    p_s = decision.p_s_kw
    if sc.storage is not None:
        st = sc.storage
        lo = max(st.p_min_kw, (x_kwh - st.capacity_kwh) / (st.delta * sc.dt_h))
        hi = min(st.p_max_kw, x_kwh / (st.delta * sc.dt_h), p.sum() - sc.g_min_kw)
        hi = max(hi, lo)
        if p_s < lo - _TOL_KW or p_s > hi + _TOL_KW:
            counts.storage_setpoints_clipped += 1
        p_s = float(min(max(p_s, lo), hi))
    else:
        p_s = 0.0
    return p, p_s


def _round_to_pilot(problem: SlotProblem, p: np.ndarray, pilot: Pilot, limit_kw: float | None, dt_h: float,
                    counts: RunCounts) -> np.ndarray:
    """The setpoints rounded down to the pilot signals the chargers can take (`evsim.evse`);
    ``limit_kw``: the station's limit, when it is enforced (then every node's too)."""
    # the power that fills the request in the part of this slot the EV is planned to be there
    f0 = np.where(problem.window == 1, problem.last_fraction, 1.0)
    full = problem.e_kwh / (problem.eta * dt_h * f0)
    rounded = pilot.round_down(p)
    # an EV that the lowest current finishes: set to it where the station (and every node
    # above it) has room
    lowest = np.minimum(pilot.lowest_kw, problem.p_max_kw)
    lift = (rounded == 0) & (p > _TOL_KW) & (full <= lowest * (1 + _ROUNDING))
    if lift.any():
        room = np.inf if limit_kw is None else limit_kw - rounded.sum()
        extra = np.where(lift, lowest, 0.0)
        ok = lift & (np.cumsum(extra) <= room + _ROUNDING)
        nodes = problem.nodes
        if limit_kw is not None and nodes is not None and nodes.n_nodes:
            rc = nodes.row_coeff
            node_room = nodes.limit_kw[:, 0] - rc @ rounded
            ok &= np.all(np.cumsum(rc * extra, axis=1) <= node_room[:, None] + _ROUNDING, axis=0)
        rounded = np.where(ok, lowest, rounded)
    cut = p - rounded > _TOL_KW
    counts.setpoints_rounded_down_by_pilot += int(cut.sum())
    # the energy the rounding costs, were the EV there the whole slot
    counts.pilot_rounding_kwh += float(np.sum((p - rounded) * problem.eta * dt_h * f0))
    return rounded


def integrate_slot(scenario, k: int, p_kw: np.ndarray, p_s_kw: float, leave_min: np.ndarray, eta: np.ndarray,
                   remaining_kwh: np.ndarray, x_kwh: float, counts: RunCounts, soc: np.ndarray | None = None,
                   capacity_kwh: np.ndarray | None = None, p_max_kw: np.ndarray | None = None):
    """Slot ``k`` as it happened: an EV that left at ``t_leave`` inside the slot charged until
    then, and none more than it still requested (its charger stops) nor, with a battery curve
    (``soc`` given), more than the curve lets it take (`evsim.battery.energy_kwh`); the storage
    followed its setpoint, reduced where departures would have turned its discharge into export.
    Returns each EV's energy [kWh] and the share of the slot it charged at its setpoint (its
    mean power over the slot is setpoint times share), the station load [kW], the storage power
    [kW] and the storage's state of charge after the slot [kWh]."""
    sc = scenario
    t0, t1 = k * sc.dt_min, (k + 1) * sc.dt_min
    end = np.where((leave_min >= 0) & (leave_min < t1), leave_min, t1)
    frac = (end - t0) / sc.dt_min
    # the charger stops once the request is met (an EV that stays past its planned departure)
    energy = np.minimum(eta * p_kw * frac * sc.dt_h, remaining_kwh)
    if soc is not None:
        on_curve = curve.energy_kwh(soc, p_kw, p_max_kw, eta, capacity_kwh, sc.battery.taper_soc, frac * sc.dt_h)
        counts.battery_curve_shortfall_kwh += float(np.maximum(energy - on_curve, 0.0).sum())
        energy = np.minimum(energy, on_curve)
    p_avg = energy / (eta * sc.dt_h)  # average power over the slot [kW]
    frac = np.minimum(frac, p_avg / np.maximum(p_kw, _NO_POWER_KW))  # share of the slot it charged
    load = float(p_avg.sum())
    p_s = p_s_kw
    if sc.storage is not None:
        if load - p_s < sc.g_min_kw - _TOL_KW:  # departures mid-slot: do not export
            counts.storage_reduced_after_early_departures += 1
            p_s = load - sc.g_min_kw
        x_kwh = x_kwh - sc.storage.delta * sc.dt_h * p_s
        x_kwh = min(max(x_kwh, 0.0), sc.storage.capacity_kwh)
    return energy, frac, load, p_s, x_kwh
