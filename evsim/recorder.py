"""Collects what happens in a run into preallocated arrays, then tidy pandas frames.

Frames (column names carry units):

- ``slots``: one row per slot (load, storage, grid, price, limits, diagnostics; with
  ``comms.clock=simulated`` the negotiation's, `evsim.comms.CommsSlot`);
- ``sessions``: one row per session (times, request, delivered, unmet, status, payment, utility,
  the surplus over not charging);
- ``iterations``: one row per price iteration of an iterative mechanism;
- ``ev_slots``: one row per (slot, session) with a non-zero setpoint;
- ``nodes``: one row per node of the network and slot (the root first: the station limit, with
  the energy price; then the nodes below it, with their congestion prices and rents where the
  mechanism has them, else NaN): the slot's mean load and the load of the setpoints at its start
  (every EV still there: the highest load of the slot).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from evsim.comms.slot import NO_NEGOTIATION, CommsSlot, comms_columns
from evsim.counts import RunCounts
from evsim.formulation import marginal_cost, over_limit
from evsim.metrics import driver_surplus_c, value_slot
from evsim.outcome import SlotOutcome
from evsim.status import result_names
from evsim.streaming import ParquetStream

if TYPE_CHECKING:  # pragma: no cover
    from evsim.scenario import Scenario

__all__ = ["Recorder", "unmet_kwh"]


_UNMET_NOISE_KWH = 1e-9  # per kWh requested: the solvers' rounding, not energy a driver misses


def unmet_kwh(requested: np.ndarray, delivered: np.ndarray) -> np.ndarray:
    """Energy not delivered [kWh]; a shortfall within solver rounding (1e-9 of the request) is 0."""
    unmet = np.maximum(requested - delivered, 0.0)
    return np.where(unmet > _UNMET_NOISE_KWH * np.maximum(requested, 1.0), unmet, 0.0)


class Recorder:
    """A run's record: one `SlotOutcome` a slot into preallocated arrays, the sessions at the
    end, the counters the world and its information model keep (`RunCounts`); frames on request."""

    def __init__(self, scenario: Scenario, keep_ev_slots: bool = True, comms: bool = False):
        n = scenario.n_slots
        self.sc = scenario
        self.counts = RunCounts()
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
            # the market's books (evsim.metrics.SlotMoney, docs/results.md)
            "drivers_paid_c": f(), "energy_cost_c": f(), "congestion_rent_c": f(), "storage_revenue_c": f(),
            "budget_balance_c": f(),
        }
        self.si = {"n_active": i(), "n_plugged": i(), "horizon_slots": i(), "iterations": i(),
                   "messages": i(), "floats": i()}
        self.sb = {"converged": np.ones(n, dtype=bool), "fallback": np.zeros(n, dtype=bool),
                   "over_limit": np.zeros(n, dtype=bool)}
        self.status = np.array([""] * n, dtype=object)
        # each slot's negotiation in simulated time (evsim.comms.CommsSlot), where the run has them
        self.comms: list[CommsSlot] | None = [] if comms else None
        self._iters: list[pd.DataFrame] = []
        self._ev: list[tuple[np.ndarray, ...]] = []  # the ev_slots rows not yet in a frame
        self._ev_rows = 0
        self._ev_stream: ParquetStream | None = None  # where they go as the run goes (`stream_ev_slots`)
        self.sessions: pd.DataFrame | None = None
        self.paid_c = np.zeros(scenario.n_sessions)
        self.congestion_paid_c = np.zeros(scenario.n_sessions)
        self.utility_c = np.zeros(scenario.n_sessions)
        site = scenario.site
        self.node_names = ((site.network.root, *site.network.node_names)) if site is not None else ("site",)
        self.node = {name: np.full((len(self.node_names), n), np.nan)
                     for name in ("load_kw", "setpoint_load_kw", "limit_kw", "price_c_per_kwh", "congestion_rent_c")}
        self.slots_recorded = 0  # slots integrated so far (all of them once the run is over)

    def record(self, outcome: SlotOutcome) -> None:
        """Slot ``outcome.k`` as it happened, and what it was worth (`evsim.metrics.value_slot`)."""
        sc, o = self.sc, outcome
        k, problem, load_kw = o.k, o.problem, o.load_kw
        s, si, sb = self.s, self.si, self.sb
        self.slots_recorded = k + 1
        g = load_kw - o.p_s_kw
        b = float(problem.b_c_per_kwh[0])
        s["load_kw"][k] = load_kw
        s["storage_kw"][k] = o.p_s_kw
        s["grid_kw"][k] = g
        s["price_c_per_kwh"][k] = o.price_c_per_kwh
        s["dso_marginal_cost_c_per_kwh"][k] = marginal_cost(sc.a_c_per_kw2h, g, b)
        s["storage_soc_kwh"][k] = o.x_kwh if sc.storage is not None else np.nan
        s["station_limit_kw"][k] = sc.p_l_max_kw
        s["b_c_per_kwh"][k] = b
        s["energy_delivered_kwh"][k] = float(o.energy_kwh.sum())
        money = value_slot(sc, o)
        s["utility_c"][k] = float(money.utility_c.sum())
        s["dso_cost_c"][k] = money.dso_cost_c
        s["storage_penalty_c"][k] = money.storage_penalty_c
        s["drivers_paid_c"][k] = float(money.paid_c.sum())
        s["energy_cost_c"][k] = money.energy_cost_c
        s["congestion_rent_c"][k] = float(money.congestion_rent_c.sum())
        s["storage_revenue_c"][k] = money.storage_revenue_c
        s["budget_balance_c"][k] = money.budget_balance_c
        self.paid_c[o.rows] += money.paid_c
        self.congestion_paid_c[o.rows] += money.congestion_paid_c
        self.utility_c[o.rows] += money.utility_c
        d = o.decision.diagnostics
        s["residual_kw"][k] = d.residual_kw
        s["mechanism_wall_s"][k] = d.wall_s
        s["wall_s"][k] = o.wall_s
        s["planned_load_kw"][k] = float(o.decision.p_kw.sum())
        si["n_active"][k] = problem.n_ev
        si["n_plugged"][k] = o.n_plugged
        si["horizon_slots"][k] = problem.horizon
        si["iterations"][k] = d.iterations
        si["messages"][k] = d.messages
        si["floats"][k] = d.floats
        sb["converged"][k] = d.converged
        sb["fallback"][k] = d.fallback
        sb["over_limit"][k] = bool(over_limit(load_kw, sc.p_l_max_kw))
        self.status[k] = d.status
        if self.comms is not None:  # (a slot whose mechanism failed in the negotiation has none)
            self.comms.append(o.comms if o.comms is not None else NO_NEGOTIATION)
        self._record_nodes(o, money.congestion_rent_c)
        if d.residual_trace_kw is not None and len(d.residual_trace_kw):
            r = np.asarray(d.residual_trace_kw, dtype=float)
            dp = (np.asarray(d.price_change_trace, dtype=float) if d.price_change_trace is not None
                  else np.full(r.size, np.nan))
            self._iters.append(pd.DataFrame({
                "slot": np.full(r.size, k, dtype=np.int64), "iteration": np.arange(1, r.size + 1, dtype=np.int64),
                "residual_kw": r, "max_price_change_c_per_kwh": dp}))
        if self.keep_ev_slots:
            self._record_ev_slots(o)

    def _record_ev_slots(self, o: SlotOutcome) -> None:
        """The slot's rows of ev_slots (its EVs with a non-zero mean power); a row group's worth
        goes to the stream, where the run has one."""
        mean_kw = o.mean_kw
        nz = mean_kw > 0
        n_rows = int(nz.sum())
        self._ev.append((np.full(n_rows, o.k, dtype=np.int64), o.rows[nz], mean_kw[nz], o.energy_kwh[nz],
                         np.full(n_rows, o.price_c_per_kwh), o.p_kw[nz]) + ((o.soc[nz],) if o.soc is not None else ()))
        self._ev_rows += n_rows
        if self._ev_stream is not None and self._ev_rows >= self._ev_stream.rows_per_group:
            self._flush_ev_slots()

    def _record_nodes(self, o: SlotOutcome, rent_c: np.ndarray) -> None:
        """The root's load, limit and energy price; each node's load of the slot's mean powers and
        of its setpoints, its limit, its congestion price (where the mechanism has one) and its
        congestion rent ``rent_c`` (the root has none: its price is the energy price)."""
        nd, k = self.node, o.k
        nd["load_kw"][0, k], nd["limit_kw"][0, k], nd["price_c_per_kwh"][0, k] = (o.load_kw, self.sc.p_l_max_kw,
                                                                                  o.price_c_per_kwh)
        nd["setpoint_load_kw"][0, k] = float(o.p_kw.sum())
        nodes = o.problem.nodes
        if nodes is not None and nodes.n_nodes:
            nd["load_kw"][1:, k] = nodes.loads(o.mean_kw) if o.p_kw.size else 0.0
            nd["setpoint_load_kw"][1:, k] = nodes.loads(o.p_kw) if o.p_kw.size else 0.0
            nd["limit_kw"][1:, k] = nodes.limit_kw[:, 0]
            if o.decision.node_price_c_per_kwh is not None:
                nd["price_c_per_kwh"][1:, k] = o.decision.node_price_c_per_kwh[:, 0]
                nd["congestion_rent_c"][1:, k] = rent_c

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
            "unmet_kwh": unmet_kwh(requested_kwh, delivered_kwh),
            "paid_c": self.paid_c, "congestion_paid_c": self.congestion_paid_c, "utility_c": self.utility_c,
            "status": result_names(status),
        })
        if self.sc.site is not None:  # the EVSE each session was placed on (network)
            self.sessions["evse"] = np.asarray(self.sc.site.network.evse_ids, dtype=object)[self.sc.site.evse]
        bat = self.sc.battery
        if soc is not None and bat is not None:  # scenario.ev.battery=taper: the batteries and their states
            self.sessions["capacity_kwh"] = bat.capacity_kwh
            self.sessions["soc_arrival"] = bat.soc_arrival
            self.sessions["soc_departure"] = soc.copy()
        # the driver's gain over not charging (individual rationality, evsim.metrics.driver_surplus_c)
        self.sessions["surplus_c"] = driver_surplus_c(self.sessions, float(self.sc.pi_c_per_kwh))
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
        if self.comms is not None:
            for name, values in comms_columns(self.comms[:n]).items():
                df[name] = values
        return df

    def nodes_frame(self) -> pd.DataFrame:
        """One row per node and slot recorded: ``node``, ``slot``, ``load_kw`` (mean over the slot),
        ``setpoint_load_kw`` (at its start), ``limit_kw``, ``price_c_per_kwh`` (the root's is the
        energy price; a node's its congestion price), ``congestion_rent_c`` (a node's; NaN for the
        root)."""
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

    # ------------------------------------------------------- ev_slots, streamed
    def stream_ev_slots(self, run_dir: Path) -> None:
        """From now on, the ev_slots rows go to ``run_dir/ev_slots.parquet`` as the run goes
        (`evsim.streaming.ParquetStream`), fewer than a row group of them held in memory."""
        if not self.keep_ev_slots:
            return
        self._ev_stream = ParquetStream(Path(run_dir) / "ev_slots.parquet")
        self._flush_ev_slots()  # the rows so far (none before the run), and the frame's columns

    def _flush_ev_slots(self) -> None:
        if self._ev_stream is None:
            raise RuntimeError("the ev_slots rows are not streamed (Recorder.stream_ev_slots)")
        self._ev_stream.write(self.ev_slots_frame())
        self._ev, self._ev_rows = [], 0

    def ev_slots_to_disk(self, *, final: bool) -> Path | None:
        """A streamed run's ev_slots rows so far on disk: where they can be read from
        (`evsim.streaming.read_frame`), ``final``: in ``ev_slots.parquet``, the stream ended; else in
        closed parts (a checkpoint). None when the rows are not streamed (`ev_slots_frame` has them)."""
        stream = self._ev_stream
        if stream is None:
            return None
        if not stream.finished:
            self._flush_ev_slots()
            if final:
                stream.finish()
            else:
                stream.close_part()
        return stream.path

    def ev_slots_frame(self) -> pd.DataFrame:
        """The ev_slots rows held in memory (all of them when they are not streamed)."""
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
