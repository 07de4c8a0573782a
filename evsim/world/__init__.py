"""The SimPy world: EV processes, the station's plugs, the storage, the DSO and the market clock.

`evsim.world.plugs` holds the phased timeouts and the plugs with their queue,
`evsim.world.physics` what a slot does (the decision applied with every clip counted, the slot
integrated, the fallback); this module the processes, the clock and the slot problem.

Simulated time is an integer number of minutes. Events at the same instant run in fixed
phases: departures, then arrivals, then the market clock, so that the clock sees every EV that
arrives at a slot boundary and an arrival finds the plug that a departure at the same instant
has freed. EV processes own events only; their state lives in arrays indexed by session row.

At each slot boundary ``k`` the market clock

1. integrates slot ``k - 1`` exactly: an EV that left at ``t_leave`` inside the slot receives
   ``eta * p * (t_leave - t_k-1) / 60`` kWh, and no EV more than it still requested (its charger
   stops); the storage follows its setpoint, reduced when an early departure would have turned
   its discharge into export;
2. builds the `SlotProblem` of slot ``k`` from the plugged EVs with energy left to charge, each
   planned up to its announced departure (`evsim.formulation.stay_slots`: the last, partial slot
   with its fraction);
3. calls ``mechanism.clear`` and applies the `SlotDecision` after physical checks (power limits,
   request, station limit, storage power and state-of-charge limits), counting each clip.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass

import numpy as np
import simpy

from evsim.battery import power_limit_kw
from evsim.departures import STAY_BINS_H, DepartureModel
from evsim.errors import ProblemError, SolverError
from evsim.formulation import INITIAL_PRICE_C_PER_KWH, marginal_cost, stay_slots, time_preference_from_now
from evsim.market import Mechanism, SlotDecision, SlotProblem, StorageState
from evsim.recorder import Recorder
from evsim.scenario import Scenario
from evsim.status import CODE_NAMES, DEPARTED, LEFT_QUEUE, PENDING, PLUGGED, QUEUED, REJECTED
from evsim.world.physics import apply_decision, fallback_decision, integrate_slot
from evsim.world.plugs import PHASE_ARRIVE, PHASE_DEPART, PHASE_MARKET, PhaseTimeout, Plugs

__all__ = [
    "PHASE_ARRIVE",
    "PHASE_DEPART",
    "PHASE_MARKET",
    "STATUS",
    "PhaseTimeout",
    "World",
    "fallback_decision",
]

STATUS = CODE_NAMES  # the session status codes (evsim.status)


@dataclass
class _Applied:
    p_kw: np.ndarray  # setpoints of the rows in `rows`
    rows: np.ndarray
    p_s_kw: float
    price: float
    decision: SlotDecision
    problem: SlotProblem
    wall_s: float


def _duration(seconds: float) -> str:
    seconds = round(seconds)
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}" if seconds >= 3600 else \
        f"{seconds // 60}:{seconds % 60:02d}"


class _Progress:
    """A progress bar on stderr: slots done, time elapsed and the time left at the pace so far."""

    def __init__(self, total: int, mode: str, label: str = ""):
        self.total = total
        self.on = mode == "always" or (mode == "auto" and sys.stderr.isatty())
        self.label = f" {label}" if label else ""
        self._last = -1
        self._t0 = time.monotonic()

    def update(self, k: int) -> None:
        if not self.on:
            return
        pct = int(100 * k / max(self.total, 1))
        if pct != self._last:
            self._last = pct
            bar = "#" * (pct // 4)
            elapsed = time.monotonic() - self._t0
            left = f", {_duration(elapsed * (self.total - k) / k)} left" if 0 < k < self.total else ""
            sys.stderr.write(f"\revsim{self.label} [{bar:<25}] {k}/{self.total} slots, "
                             f"{_duration(elapsed)} elapsed{left}   ")
            sys.stderr.flush()
        if k >= self.total:
            sys.stderr.write("\n")
            self.on = False

    def close(self) -> None:
        """End the bar's line (a run that stops early)."""
        if self.on and self._last >= 0:
            sys.stderr.write("\n")
            sys.stderr.flush()
        self.on = False


class World:
    """One simulated run of a scenario under a mechanism."""

    def __init__(self, scenario: Scenario, mechanism: Mechanism, recorder: Recorder, *,
                 horizon: str = "latest_departure", horizon_slots: int = 96,
                 initial_price_c_per_kwh: float = INITIAL_PRICE_C_PER_KWH, departure_risk: str = "early_value",
                 departure_stay_bins_h=STAY_BINS_H,
                 on_solver_failure: str = "fallback", progress: str = "never", progress_label: str = ""):
        self.sc = scenario
        self.mechanism = mechanism
        self.rec = recorder
        self.horizon_mode = horizon
        self.horizon_slots = int(horizon_slots)
        self.pi_c_per_kwh = float(scenario.pi_c_per_kwh)
        self.on_failure = on_solver_failure
        self.progress = _Progress(scenario.n_slots, progress, progress_label)
        s = scenario.sessions
        n = len(s)
        self.arrival = s["arrival_min"].to_numpy(np.int64)
        self.departure = s["departure_min"].to_numpy(np.int64)
        self.announced = s["announced_departure_min"].to_numpy(np.int64)
        # whose session it is (-1: unknown): the departure model's per-driver histories
        self.driver = (s["driver"].to_numpy(np.int64) if "driver" in s.columns else np.full(n, -1, dtype=np.int64))
        # planned up to the announced departure: its last, partial slot with its fraction
        self.end_slot, self.end_fraction = stay_slots(self.announced, scenario.dt_min, scenario.n_slots)
        self.request = s["energy_kwh"].to_numpy(float)
        self.p_max = s["p_max_kw"].to_numpy(float)
        self.p_min = s["p_min_kw"].to_numpy(float)
        self.eta = s["eta"].to_numpy(float)
        self.w = s["w"].to_numpy(float)
        self.remaining = self.request.copy()
        # the batteries' states of charge (scenario.ev.battery=taper), else None
        self.soc = scenario.battery.soc_arrival.copy() if scenario.battery is not None else None
        self.delivered = np.zeros(n)
        self.status = np.full(n, PENDING, dtype=np.int8)
        self.plug_in = np.full(n, -1, dtype=np.int64)
        self.leave = np.full(n, -1, dtype=np.int64)
        self.x_kwh = scenario.storage.x_kwh if scenario.storage is not None else 0.0
        self.prev_price = np.array([float(initial_price_c_per_kwh)])
        self.prev_node_price: np.ndarray | None = None  # the last slot's congestion prices (K, H)
        self.plugs = Plugs(scenario.n_plugs)
        # what the market believes of departures: the announcements, corrected by the overruns of
        # sessions that have already ended (evsim.departures); never a session's real departure
        self.departure_risk = departure_risk
        self.time_preference = float(scenario.time_preference_c_per_kwh_h)
        self.departures = DepartureModel(scenario.history_overrun_min, scenario.history_announced_stay_min,
                                         stay_bins_h=departure_stay_bins_h, driver=scenario.history_driver)
        self._ended: list[int] = []  # sessions left since the model was last updated
        self.env = simpy.Environment()
        self._applied: _Applied | None = None
        # called with (world, k) once slot k has been integrated and recorded (checkpoints)
        self.after_slot = None

    # ---------------------------------------------------------------- EV processes
    def _ev(self, i: int):
        env = self.env
        yield PhaseTimeout(env, int(self.arrival[i]), PHASE_ARRIVE)
        if self.plugs.take():
            self._plugged(i)
        elif self.sc.on_plugs_full == "queue":
            self.status[i] = QUEUED
            self.plugs.wait(i)
        else:
            self.status[i] = REJECTED
            return
        yield PhaseTimeout(env, int(self.departure[i] - env.now), PHASE_DEPART)
        self.leave[i] = env.now
        if self.status[i] == QUEUED:
            self.plugs.stop_waiting(i)
            self.status[i] = LEFT_QUEUE
            return
        self.status[i] = DEPARTED
        self._ended.append(i)
        for j in self.plugs.release():
            self._plugged(j)

    def _plugged(self, i: int) -> None:
        self.status[i] = PLUGGED
        self.plug_in[i] = self.env.now

    # ---------------------------------------------------------------- market clock
    def _clock(self):
        env, sc = self.env, self.sc
        for k in range(sc.n_slots + 1):
            delay = k * sc.dt_min - env.now
            yield PhaseTimeout(env, delay, PHASE_MARKET)
            if k > 0:
                self._integrate(k - 1)
                if self.after_slot is not None and k < sc.n_slots:
                    self.after_slot(self, k - 1)
            self.progress.update(k)
            if k == sc.n_slots:
                return
            self._clear(k)

    def _planned_ends(self, k: int, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each EV's planned window end and last fraction: its announcement, or, for an EV
        already past it, the median remaining stay of sessions that overran as long; with
        departure risk, a last slot it leaves inside counts the share it is expected to stay."""
        end, frac = self.end_slot[rows], self.end_fraction[rows]
        if self._ended:
            done = np.asarray(self._ended)
            self.departures.add(self.leave[done] - self.announced[done], self.announced[done] - self.arrival[done],
                                self.driver[done])
            self._ended.clear()
        now = k * self.sc.dt_min
        over = self.announced[rows] <= now
        if np.any(over):
            r = rows[over]
            until = now + np.ceil(self.departures.reestimate(now - self.announced[r], floor_min=self.sc.dt_min,
                                                             stay_min=self.announced[r] - self.arrival[r],
                                                             driver=self.driver[r])).astype(np.int64)
            e2, f2 = stay_slots(until, self.sc.dt_min, self.sc.n_slots)
            end, frac = end.copy(), frac.copy()
            end[over], frac[over] = e2, f2
            self.rec.counts["overstay_reestimates"] += int(over.sum())
        if self.departure_risk == "early_value" and self.departures.trusted():
            # a planned departure inside a slot: the share of it the EV is expected to stay. On the
            # announced share, one who announced 17:01 would be planned on one minute of the slot
            # from 17:00, pay the slot's power for that minute's energy and decline it, while more
            # than half of the drivers stay over 14 minutes past their announcement (ACN, JPL)
            part = np.flatnonzero(frac < 1.0)
            if part.size:
                r = rows[part]
                frac = frac.copy()
                frac[part] = self.departures.stay_share((end[part] - 1) * self.sc.dt_min - self.announced[r],
                                                        self.sc.dt_min, stay_min=self.announced[r] - self.arrival[r],
                                                        driver=self.driver[r])
        return end, frac

    def _departure_risk(self, k: int, rows: np.ndarray, H: int, window: np.ndarray) -> dict:
        """What a kWh delivered in each slot of the horizon is worth on top of the unmet energy it
        avoids [c/kWh] (``early_value_c_per_kwh``) and what share of ``pi`` a kWh unmet at the end
        costs (``unmet_weight``). With ``S_tau`` the probability that the EV is still plugged in
        at slot tau (`evsim.departures`), the expected unmet energy falls by ``S_tau`` per kWh
        delivered at tau: ``early_value = pi (S_tau - S_last)`` and ``unmet_weight = S_last``, so
        that a kWh at tau is worth ``pi S_tau`` to an EV that falls short. The drivers' time
        preference takes its value per hour from now off every later slot
        (`evsim.formulation.time_preference_from_now`), so the price cap stays ``pi eta + U'``."""
        out = {}
        if not rows.size:
            return out
        last = np.clip(window - 1, 0, H - 1)
        value = time_preference_from_now(self.time_preference, window, H, self.sc.dt_h)
        if self.departure_risk == "early_value" and self.departures.trusted():
            now = k * self.sc.dt_min
            s = self.departures.survival(now - self.announced[rows], np.arange(H) * self.sc.dt_min,
                                         stay_min=self.announced[rows] - self.arrival[rows],
                                         driver=self.driver[rows])
            s_last = np.clip(s[np.arange(rows.size), last], 1e-3, 1.0)
            value += np.maximum(self.pi_c_per_kwh * (s - s_last[:, None]), 0.0)
            if np.any(s_last < 1.0):
                out["unmet_weight"] = s_last
        value *= np.arange(H)[None, :] < window[:, None]
        if np.any(value != 0):
            out["early_value_c_per_kwh"] = value
        return out

    def _power_limit(self, rows: np.ndarray) -> np.ndarray:
        """What each EV can take at the start of the slot: its charger's power, and with a battery
        curve what the curve allows at its state of charge (the mechanisms see it as p_max)."""
        if self.soc is None:
            return self.p_max[rows]
        return power_limit_kw(self.p_max[rows], self.soc[rows], self.sc.battery.taper_soc)

    def _problem(self, k: int) -> tuple[SlotProblem, np.ndarray]:
        sc = self.sc
        rows = np.flatnonzero((self.status == PLUGGED) & (self.remaining > 1e-12))
        p_max = self._power_limit(rows)
        if self.soc is not None:  # a full battery takes nothing: the EV leaves the slot problem
            able = p_max > 0
            rows, p_max = rows[able], p_max[able]
        end_slot, end_fraction = self._planned_ends(k, rows)
        # the run's end is a hard horizon: nothing can be planned past the last slot
        rel = end_slot - k
        if self.horizon_mode == "fixed":
            H = self.horizon_slots
        else:
            H = int(min(max(1, rel.max(initial=1)), self.horizon_slots))
        window = np.clip(rel, 0, H)
        frac = np.where(rel <= H, end_fraction, 1.0)  # a horizon cut ends on a whole slot
        e = self.remaining[rows]
        eta = self.eta[rows]
        # p_min cannot force more energy than requested: it is lowered where it would
        planned = np.where(window > 0, window - 1 + frac, 1.0)
        p_min = np.minimum.reduce([self.p_min[rows], e / np.maximum(eta * sc.dt_h * planned, 1e-300), p_max])
        storage = None
        if sc.storage is not None:
            st = sc.storage
            storage = StorageState(x_kwh=min(max(self.x_kwh, 0.0), st.capacity_kwh), x_ref_kwh=st.x_ref_kwh,
                                   capacity_kwh=st.capacity_kwh, p_min_kw=st.p_min_kw,
                                   p_max_kw=st.p_max_kw, delta=st.delta, rho=st.rho)
        problem = SlotProblem(
            slot=k, dt_h=sc.dt_h, horizon=H, ev_id=rows, e_kwh=e, p_max_kw=p_max,
            p_min_kw=p_min, eta=eta, w=self.w[rows], window=window, a_c_per_kw2h=sc.a_c_per_kw2h,
            b_c_per_kwh=sc.b_over(k, H), p_l_min_kw=np.full(H, sc.p_l_min_kw),
            p_l_max_kw=np.full(H, sc.p_l_max_kw), g_min_kw=sc.g_min_kw, storage=storage,
            pi_c_per_kwh=self.pi_c_per_kwh, prev_price_c_per_kwh=self.prev_price, last_fraction=frac,
            nodes=sc.node_limits(rows, k, H, self.prev_node_price), **self._departure_risk(k, rows, H, window),
        )
        return problem, rows

    def _clear(self, k: int) -> None:
        problem, rows = self._problem(k)
        t0 = time.perf_counter()
        try:
            decision = self.mechanism.clear(problem)
            decision.check_against(problem)
        except (SolverError, ProblemError) as exc:
            if self.on_failure == "stop":
                raise SolverError(f"mechanism {getattr(self.mechanism, 'name', '?')} failed: {exc}",
                                  slot=k, n_ev=problem.n_ev) from exc
            decision = fallback_decision(problem, f"{type(exc).__name__}: {exc}")
        wall = time.perf_counter() - t0
        diag = decision.diagnostics
        if not diag.converged and not diag.fallback and self.on_failure == "stop":
            raise SolverError(f"mechanism {getattr(self.mechanism, 'name', '?')} did not converge "
                              f"(residual {diag.residual_kw:.3g} kW after {diag.iterations} iterations)",
                              status="not_converged", slot=k, n_ev=problem.n_ev)
        p, p_s = apply_decision(problem, decision, self.sc, self.x_kwh, self.rec.counts)
        self.prev_price = np.asarray(decision.price_c_per_kwh, dtype=float)
        self.prev_node_price = decision.node_price_c_per_kwh
        self._applied = _Applied(p_kw=p, rows=rows, p_s_kw=p_s, price=float(self.prev_price[0]),
                                 decision=decision, problem=problem, wall_s=wall)

    def _integrate(self, k: int) -> None:
        a = self._applied
        sc = self.sc
        rows = a.rows
        soc_start = None if self.soc is None else self.soc[rows].copy()
        battery = {} if self.soc is None else {"soc": soc_start, "capacity_kwh": sc.battery.capacity_kwh[rows],
                                               "p_max_kw": self.p_max[rows]}
        energy, p_avg, frac, load, p_s, self.x_kwh = integrate_slot(
            sc, k, a.p_kw, a.p_s_kw, self.leave[rows], self.eta[rows], self.remaining[rows], self.x_kwh,
            self.rec.counts, **battery)
        self.delivered[rows] += energy
        if self.soc is not None:
            self.soc[rows] = np.minimum(soc_start + energy / sc.battery.capacity_kwh[rows], 1.0)
        self.remaining[rows] = np.maximum(self.remaining[rows] - energy, 0.0)
        price = a.price
        if load <= max(sc.p_l_min_kw, sc.g_min_kw) + 1e-6:
            # the station drew nothing: any price up to the DSO's marginal cost clears the slot,
            # and the mechanism's multiplier there is arbitrary; report the marginal cost
            price = marginal_cost(sc.a_c_per_kw2h, load - p_s, float(a.problem.b_c_per_kwh[0]))
            self.rec.counts["slots_price_set_to_marginal_cost"] += 1
        self.rec.record_slot(k, a.problem, a.decision, rows=rows, p_kw=a.p_kw, present=frac, energy_kwh=energy,
                             load_kw=load, p_s_kw=p_s, x_kwh=self.x_kwh, price=price, wall_s=a.wall_s,
                             n_plugged=int(np.sum(self.status == PLUGGED)), soc=soc_start,
                             p_avg_kw=p_avg)

    def finish_sessions(self) -> None:
        """Hand the sessions' state to the recorder (at the end, or when the run stops)."""
        self.rec.finish_sessions(status=self.status, arrival_min=self.arrival, departure_min=self.departure,
                                 announced_min=self.announced, plug_in_min=self.plug_in, p_max_kw=self.p_max,
                                 eta=self.eta, w=self.w, requested_kwh=self.request, delivered_kwh=self.delivered,
                                 soc=self.soc)

    # ---------------------------------------------------------------- run
    def run(self) -> Recorder:
        prepare = getattr(self.mechanism, "prepare", None)
        if callable(prepare):
            prepare(self.sc)
        for i in range(len(self.arrival)):
            self.env.process(self._ev(i))
        clock = self.env.process(self._clock())
        self.env.run(until=clock)
        self.finish_sessions()
        return self.rec
