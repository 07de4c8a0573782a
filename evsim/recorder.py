"""Collects what happens in a run into preallocated arrays, then tidy pandas frames.

Frames (column names carry units):

- ``slots``: one row per slot (load, storage, grid, price, limits, diagnostics);
- ``sessions``: one row per session (times, request, delivered, unmet, status, payment);
- ``iterations``: one row per price iteration of an iterative mechanism;
- ``ev_slots``: one row per (slot, session) with a non-zero setpoint;
- ``nodes``: one row per node of the network and slot (the root first: the station limit, with
  the energy price; then the nodes below it, with their congestion prices where the mechanism
  has them, else NaN): the slot's mean load and the load of the setpoints at its start (every EV
  still there: the highest load of the slot).
"""

from __future__ import annotations

from collections import defaultdict
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from evsim.formulation import dso_cost_rate, marginal_cost, over_limit, storage_penalty_rate, utility_rate
from evsim.market import SlotDecision, SlotProblem
from evsim.status import result_names

if TYPE_CHECKING:  # pragma: no cover
    from evsim.scenario import Scenario

__all__ = ["Recorder"]


_UNMET_NOISE_KWH = 1e-9  # per kWh requested: the solvers' rounding, not energy a driver misses


def _unmet(requested: np.ndarray, delivered: np.ndarray) -> np.ndarray:
    """Energy not delivered [kWh]; a shortfall within solver rounding (1e-9 of the request) is 0."""
    unmet = np.maximum(requested - delivered, 0.0)
    return np.where(unmet > _UNMET_NOISE_KWH * np.maximum(requested, 1.0), unmet, 0.0)


class Recorder:
    def __init__(self, scenario: Scenario, keep_ev_slots: bool = True):
        n = scenario.n_slots
        self.sc = scenario
        self.counts: defaultdict[str, int] = defaultdict(int)
        self.keep_ev_slots = keep_ev_slots

        def f():
            return np.full(n, np.nan)

        def i():
            return np.zeros(n, dtype=np.int64)

        self.s = {
            "load_kw": f(), "storage_kw": f(), "grid_kw": f(), "price_c_per_kwh": f(),
            "dso_marginal_cost_c_per_kwh": f(), "storage_soc_kwh": f(), "station_limit_kw": f(),
            "b_c_per_kwh": f(), "energy_delivered_kwh": f(), "utility_c": f(), "dso_cost_c": f(),
            "storage_penalty_c": f(), "residual_kw": f(), "wall_s": f(), "mechanism_wall_s": f(),
            "planned_load_kw": f(),
        }
        self.si = {"n_active": i(), "n_plugged": i(), "horizon_slots": i(), "iterations": i(),
                   "messages": i(), "floats": i()}
        self.sb = {"converged": np.ones(n, dtype=bool), "fallback": np.zeros(n, dtype=bool),
                   "over_limit": np.zeros(n, dtype=bool)}
        self.status = np.array([""] * n, dtype=object)
        self._iters: list[pd.DataFrame] = []
        self._ev: list[tuple[np.ndarray, ...]] = []
        self.sessions: pd.DataFrame | None = None
        self.paid_c = np.zeros(scenario.n_sessions)
        site = scenario.site
        self.node_names = ((site.network.root, *site.network.node_names)) if site is not None else ("site",)
        self.node = {name: np.full((len(self.node_names), n), np.nan)
                     for name in ("load_kw", "setpoint_load_kw", "limit_kw", "price_c_per_kwh")}
        self.slots_recorded = 0  # slots integrated so far (all of them once the run is over)

    def record_slot(self, k: int, problem: SlotProblem, decision: SlotDecision, *, rows: np.ndarray,
                    p_kw: np.ndarray, present: np.ndarray, energy_kwh: np.ndarray, load_kw: float, p_s_kw: float,
                    x_kwh: float, price: float, wall_s: float, n_plugged: int, soc: np.ndarray | None = None,
                    p_avg_kw: np.ndarray | None = None) -> None:
        sc = self.sc
        s, si, sb = self.s, self.si, self.sb
        self.slots_recorded = k + 1
        g = load_kw - p_s_kw
        b = float(problem.b_c_per_kwh[0])
        a = sc.a_c_per_kw2h
        s["load_kw"][k] = load_kw
        s["storage_kw"][k] = p_s_kw
        s["grid_kw"][k] = g
        s["price_c_per_kwh"][k] = price
        s["dso_marginal_cost_c_per_kwh"][k] = marginal_cost(a, g, b)
        s["storage_soc_kwh"][k] = x_kwh if sc.storage is not None else np.nan
        s["station_limit_kw"][k] = sc.p_l_max_kw
        s["b_c_per_kwh"][k] = b
        s["energy_delivered_kwh"][k] = float(energy_kwh.sum())
        # welfare terms of the realised slot in money [c] (evsim.formulation): each EV's utility
        # rate for the share of the slot it was there, the DSO's cost of the slot's mean net power
        dt = sc.dt_h
        p_avg_kw = p_kw * present
        s["utility_c"][k] = dt * float(np.sum(utility_rate(problem.w, p_kw, present)))  # rows are problem.ev_id
        self.paid_c[rows] += p_avg_kw * dt * price
        s["dso_cost_c"][k] = dt * float(dso_cost_rate(a, g, b))
        s["storage_penalty_c"][k] = (dt * float(storage_penalty_rate(sc.storage.rho, x_kwh, sc.storage.x_ref_kwh))
                                     if sc.storage is not None else 0.0)
        d = decision.diagnostics
        s["residual_kw"][k] = d.residual_kw
        s["mechanism_wall_s"][k] = d.wall_s
        s["wall_s"][k] = wall_s
        s["planned_load_kw"][k] = float(decision.p_kw.sum())
        si["n_active"][k] = problem.n_ev
        si["n_plugged"][k] = n_plugged
        si["horizon_slots"][k] = problem.horizon
        si["iterations"][k] = d.iterations
        si["messages"][k] = d.messages
        si["floats"][k] = d.floats
        sb["converged"][k] = d.converged
        sb["fallback"][k] = d.fallback
        sb["over_limit"][k] = bool(over_limit(load_kw, sc.p_l_max_kw))
        nd = self.node
        nd["load_kw"][0, k], nd["limit_kw"][0, k], nd["price_c_per_kwh"][0, k] = load_kw, sc.p_l_max_kw, price
        nd["setpoint_load_kw"][0, k] = float(p_kw.sum())
        if problem.has_nodes:  # the nodes' loads of the slot's mean powers and of its setpoints
            nodes = problem.nodes
            mean_kw = p_avg_kw if p_avg_kw is not None else p_kw * present
            nd["load_kw"][1:, k] = nodes.loads(mean_kw) if mean_kw.size else 0.0
            nd["setpoint_load_kw"][1:, k] = nodes.loads(p_kw) if p_kw.size else 0.0
            nd["limit_kw"][1:, k] = nodes.limit_kw[:, 0]
            if decision.node_price_c_per_kwh is not None:
                nd["price_c_per_kwh"][1:, k] = decision.node_price_c_per_kwh[:, 0]
        self.status[k] = d.status
        if d.fallback:
            self.counts["slots_fallback"] += 1
        if not d.converged:
            self.counts["slots_not_converged"] += 1
        if d.residual_trace_kw is not None and len(d.residual_trace_kw):
            r = np.asarray(d.residual_trace_kw, dtype=float)
            dp = (np.asarray(d.price_change_trace, dtype=float) if d.price_change_trace is not None
                  else np.full(r.size, np.nan))
            self._iters.append(pd.DataFrame({
                "slot": np.full(r.size, k, dtype=np.int64), "iteration": np.arange(1, r.size + 1, dtype=np.int64),
                "residual_kw": r, "max_price_change_c_per_kwh": dp}))
        if self.keep_ev_slots:
            nz = p_avg_kw > 0
            self._ev.append((np.full(int(nz.sum()), k, dtype=np.int64), rows[nz], p_avg_kw[nz],
                             energy_kwh[nz], np.full(int(nz.sum()), price), p_kw[nz])
                            + ((soc[nz],) if soc is not None else ()))

    def finish_sessions(self, *, status: np.ndarray, arrival_min: np.ndarray, departure_min: np.ndarray,
                        announced_min: np.ndarray, plug_in_min: np.ndarray, p_max_kw: np.ndarray, eta: np.ndarray,
                        w: np.ndarray, requested_kwh: np.ndarray, delivered_kwh: np.ndarray,
                        soc: np.ndarray | None = None) -> None:
        """The ``sessions`` frame from the world's per-session arrays (``status``: `evsim.status` codes)."""
        ses = self.sc.sessions
        self.sessions = pd.DataFrame({
            "session_id": ses["session_id"].to_numpy(),
            "arrival_min": arrival_min, "departure_min": departure_min,
            "announced_departure_min": announced_min,
            "plug_in_min": plug_in_min,
            "p_max_kw": p_max_kw, "eta": eta, "w": w,
            "requested_kwh": requested_kwh, "delivered_kwh": delivered_kwh,
            "unmet_kwh": _unmet(requested_kwh, delivered_kwh),
            "paid_c": self.paid_c, "status": result_names(status),
        })
        if self.sc.site is not None:  # the EVSE each session was placed on (network)
            self.sessions["evse"] = np.asarray(self.sc.site.network.evse_ids, dtype=object)[self.sc.site.evse]
        if soc is not None:  # scenario.ev.battery=taper: the batteries and their states of charge
            bat = self.sc.battery
            self.sessions["capacity_kwh"] = bat.capacity_kwh
            self.sessions["soc_arrival"] = bat.soc_arrival
            self.sessions["soc_departure"] = soc.copy()
        self.sessions.index.name = "ev_id"

    # ---------------------------------------------------------------- frames
    def slots_frame(self) -> pd.DataFrame:
        """One row per slot recorded (every slot of a finished run; those up to an interruption)."""
        sc = self.sc
        n = self.slots_recorded
        k = np.arange(n, dtype=np.int64)
        df = pd.DataFrame({"slot": k, "t_min": k * sc.dt_min})
        if sc.start is not None:
            time = sc.start + pd.to_timedelta(df["t_min"], unit="min")
            df["time"] = time.dt.tz_localize(None) if getattr(sc.start, "tzinfo", None) is not None else time
        for src in (self.s, self.si, self.sb):
            for name, arr in src.items():
                df[name] = arr[:n]
        df["status"] = self.status[:n].astype(str)
        return df

    def nodes_frame(self) -> pd.DataFrame:
        """One row per node and slot recorded: ``node``, ``slot``, ``load_kw`` (mean over the slot),
        ``setpoint_load_kw`` (at its start), ``limit_kw``, ``price_c_per_kwh`` (the root's is the
        energy price; a node's its congestion price)."""
        n, K = self.slots_recorded, len(self.node_names)
        frame = pd.DataFrame({
            "node": pd.Categorical(np.repeat(np.asarray(self.node_names, dtype=object), n), categories=self.node_names),
            "slot": np.tile(np.arange(n, dtype=np.int64), K),
        })
        for name, arr in self.node.items():
            frame[name] = arr[:, :n].reshape(-1)
        return frame

    def iterations_frame(self) -> pd.DataFrame:
        if not self._iters:
            return pd.DataFrame({"slot": pd.Series([], dtype=np.int64), "iteration": pd.Series([], dtype=np.int64),
                                 "residual_kw": pd.Series([], dtype=float),
                                 "max_price_change_c_per_kwh": pd.Series([], dtype=float)})
        return pd.concat(self._iters, ignore_index=True)

    def ev_slots_frame(self) -> pd.DataFrame:
        battery = self.sc.battery is not None
        if not self._ev:
            cols = {"slot": np.int64, "ev_id": np.int64, "p_kw": float, "energy_kwh": float, "price_c_per_kwh": float,
                    "setpoint_kw": float, **({"soc": float} if battery else {})}
            return pd.DataFrame({c: pd.Series([], dtype=t) for c, t in cols.items()})
        parts = list(zip(*self._ev, strict=True))
        frame = pd.DataFrame({
            "slot": np.concatenate(parts[0]), "ev_id": np.concatenate(parts[1]).astype(np.int64),
            "p_kw": np.concatenate(parts[2]), "energy_kwh": np.concatenate(parts[3]),
            "price_c_per_kwh": np.concatenate(parts[4]), "setpoint_kw": np.concatenate(parts[5]),
        })
        if battery:  # the state of charge at the start of the slot (0..1)
            frame["soc"] = np.concatenate(parts[6])
        return frame
