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
   planned as its information model tells (`evsim.information.InformationModel`; by default up to
   the announced departure, corrected by the sessions that ended: `evsim.information`);
3. has the comms clear it (`evsim.comms`: ``mechanism.clear`` at once, or the negotiation in
   simulated time) and applies the `SlotDecision` after physical checks (power limits, request,
   station limit, storage power and state-of-charge limits), counting each clip.

Between 2 and 3 the clock calls ``before_clear(problem)`` where one is set; a SimPy event it
returns holds the clock at the boundary until it is triggered (an agent outside the world takes
its turn there: `evsim.gym.env`). ``run`` runs the whole scenario; ``start`` starts its processes
for a caller that runs the SimPy environment itself.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import simpy

from evsim.battery import power_limit_kw
from evsim.comms import CommsSlot, Instant, SimulatedComms
from evsim.errors import ProblemError, SolverError
from evsim.formulation import INITIAL_PRICE_C_PER_KWH, marginal_cost
from evsim.market import Mechanism, SlotDecision, SlotProblem, StorageState
from evsim.outcome import SlotOutcome
from evsim.outlook import InformationModel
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


def _no_arrivals(k: int) -> np.ndarray:
    """An information model without ``arrivals``: no session still to come is planned."""
    return np.zeros(0, dtype=np.int64)


@dataclass
class _Applied:
    p_kw: np.ndarray  # setpoints of the rows in `rows`
    rows: np.ndarray
    p_s_kw: float
    price: float
    decision: SlotDecision
    problem: SlotProblem
    wall_s: float
    comms: CommsSlot | None


class World:
    """One simulated run of a scenario under a mechanism."""

    def __init__(self, scenario: Scenario, mechanism: Mechanism, recorder: Recorder, *,
                 information: InformationModel, initial_price_c_per_kwh: float = INITIAL_PRICE_C_PER_KWH,
                 on_solver_failure: str = "fallback", progress: Callable[[int], None] | None = None,
                 comms: Instant | SimulatedComms | None = None):
        self.sc = scenario
        self.mechanism = mechanism
        self.rec = recorder
        # what the market is told of each EV (evsim.information); never told what will happen
        self.information = information
        information.start(scenario)
        self.on_failure = on_solver_failure
        self.comms = comms if comms is not None else Instant()  # how the market's agents talk (evsim.comms)
        self.progress = progress  # called with k at each slot boundary k = 0..n_slots
        s = scenario.sessions
        n = len(s)
        self.arrival = s["arrival_min"].to_numpy(np.int64)
        self.departure = s["departure_min"].to_numpy(np.int64)
        self.announced = s["announced_departure_min"].to_numpy(np.int64)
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
        self._ended: list[int] = []  # sessions left since the information model was last told
        self.env = simpy.Environment()
        self._applied: _Applied | None = None
        # called with (world, k) once slot k has been integrated and recorded (checkpoints)
        self.after_slot: Callable[[World, int], None] | None = None
        # called with each slot's problem before it is cleared; a SimPy event it returns holds the
        # market clock at the slot boundary until it is triggered (`evsim.gym`: the agent's turn)
        self.before_clear: Callable[[SlotProblem], simpy.Event | None] | None = None
        self.clock: simpy.Process | None = None  # the market clock's process, once `start` made it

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
            delay = k * sc.dt_min - int(env.now)  # the world's clock is in integer minutes
            yield PhaseTimeout(env, delay, PHASE_MARKET)
            if k > 0:
                self._integrate(k - 1)
                if self.after_slot is not None and k < sc.n_slots:
                    self.after_slot(self, k - 1)
            if self.progress is not None:
                self.progress(k)
            if k == sc.n_slots:
                return
            problem, rows = self._problem(k)
            if self.before_clear is not None and (turn := self.before_clear(problem)) is not None:
                yield turn
            self._clear(k, problem, rows)

    def _power_limit(self, rows: np.ndarray) -> np.ndarray:
        """What each EV can take at the start of the slot: its charger's power, and with a battery
        curve what the curve allows at its state of charge (the mechanisms see it as p_max)."""
        if self.soc is None or self.sc.battery is None:
            return self.p_max[rows]
        return power_limit_kw(self.p_max[rows], self.soc[rows], self.sc.battery.taper_soc)

    def _problem(self, k: int) -> tuple[SlotProblem, np.ndarray]:
        sc = self.sc
        rows = np.flatnonzero((self.status == PLUGGED) & (self.remaining > 1e-12))
        p_max = self._power_limit(rows)
        if self.soc is not None:  # a full battery takes nothing: the EV leaves the slot problem
            able = p_max > 0
            rows, p_max = rows[able], p_max[able]
        if self._ended:
            done = np.asarray(self._ended)
            self.information.departed(done, self.leave[done])
            self._ended.clear()
        # sessions still to come that the information model plans too (a clairvoyant planner's)
        coming = np.asarray(getattr(self.information, "arrivals", _no_arrivals)(k), dtype=np.int64)
        if coming.size:
            coming = coming[(self.status[coming] == PENDING) & (self.remaining[coming] > 1e-12)]
            limit = self._power_limit(coming)
            if (limit > 0).any():  # (a battery full on arrival takes nothing, as a plugged-in one)
                rows, p_max = np.concatenate([rows, coming[limit > 0]]), np.concatenate([p_max, limit[limit > 0]])
        told = self.information.plan(k, rows)
        self.rec.counts.overstay_reestimates += told.overstay_reestimates
        H, window, frac = told.horizon, told.window, told.last_fraction
        e = self.remaining[rows]
        eta = self.eta[rows]
        # p_min cannot force more energy than requested: it is lowered where it would (and is 0
        # for an EV still to come)
        start = told.window_start
        planned = (np.where(window > 0, window - 1 + frac, 1.0) if start is None
                   else np.where(window > start, window - start - 1 + frac, 1.0))
        p_min = np.minimum(np.minimum(self.p_min[rows], e / np.maximum(eta * sc.dt_h * planned, 1e-300)), p_max)
        if start is not None:
            p_min = np.where(start > 0, 0.0, p_min)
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
            pi_c_per_kwh=float(sc.pi_c_per_kwh), prev_price_c_per_kwh=self.prev_price, last_fraction=frac,
            nodes=sc.node_limits(rows, k, H, self.prev_node_price), early_value_c_per_kwh=told.early_value_c_per_kwh,
            unmet_weight=told.unmet_weight, window_start=told.window_start,
        )
        return self.information.revise(problem), rows

    def _clear(self, k: int, problem: SlotProblem, rows: np.ndarray) -> None:
        t0 = time.perf_counter()
        talk = None
        try:
            decision, talk = self.comms.clear(self.mechanism, problem)
            decision.check_against(problem)
        except (SolverError, ProblemError) as exc:
            if self.on_failure == "stop":
                raise SolverError(f"mechanism {getattr(self.mechanism, 'name', '?')} failed: {exc}",
                                  slot=k, n_ev=problem.n_ev) from exc
            decision = fallback_decision(problem, f"{type(exc).__name__}: {exc}")
        wall = time.perf_counter() - t0
        diag = decision.diagnostics
        cut = talk is not None and bool(talk.fallback)  # the negotiation's deadline, not a solver's failure
        if not diag.converged and not diag.fallback and not cut and self.on_failure == "stop":
            raise SolverError(f"mechanism {getattr(self.mechanism, 'name', '?')} did not converge "
                              f"(residual {diag.residual_kw:.3g} kW after {diag.iterations} iterations)",
                              status="not_converged", slot=k, n_ev=problem.n_ev)
        here = problem.arrived
        if not here.all():  # the EVs still to come drew nothing (check_against): the world keeps
            # the plugged-in ones, their problem and their setpoints
            keep = np.flatnonzero(here)
            problem, rows = problem.take(keep), rows[keep]
            decision = dataclasses.replace(decision, p_kw=decision.p_kw[keep])
        p, p_s = apply_decision(problem, decision, self.sc, self.x_kwh, self.rec.counts)
        self.prev_price = np.asarray(decision.price_c_per_kwh, dtype=float)
        self.prev_node_price = decision.node_price_c_per_kwh
        self._applied = _Applied(p_kw=p, rows=rows, p_s_kw=p_s, price=float(self.prev_price[0]),
                                 decision=decision, problem=problem, wall_s=wall, comms=talk)

    def _integrate(self, k: int) -> None:
        a = self._applied
        if a is None:
            raise RuntimeError(f"slot {k} integrated before it was cleared")
        sc = self.sc
        rows = a.rows
        cells = sc.battery if self.soc is not None else None
        soc_start = None if self.soc is None else self.soc[rows].copy()
        battery = {} if cells is None else {"soc": soc_start, "capacity_kwh": cells.capacity_kwh[rows],
                                            "p_max_kw": self.p_max[rows]}
        energy, frac, load, p_s, self.x_kwh = integrate_slot(
            sc, k, a.p_kw, a.p_s_kw, self.leave[rows], self.eta[rows], self.remaining[rows], self.x_kwh,
            self.rec.counts, **battery)
        self.delivered[rows] += energy
        if self.soc is not None and cells is not None:
            self.soc[rows] = np.minimum(soc_start + energy / cells.capacity_kwh[rows], 1.0)
        self.remaining[rows] = np.maximum(self.remaining[rows] - energy, 0.0)
        price = a.price
        if load <= max(sc.p_l_min_kw, sc.g_min_kw) + 1e-6:
            # the station drew nothing: any price up to the DSO's marginal cost clears the slot,
            # and the mechanism's multiplier there is arbitrary; report the marginal cost
            price = marginal_cost(sc.a_c_per_kw2h, load - p_s, float(a.problem.b_c_per_kwh[0]))
            self.rec.counts.slots_price_set_to_marginal_cost += 1
        self.rec.record(SlotOutcome(k=k, problem=a.problem, decision=a.decision, rows=rows, p_kw=a.p_kw, present=frac,
                                    energy_kwh=energy, load_kw=load, p_s_kw=p_s, x_kwh=self.x_kwh,
                                    price_c_per_kwh=price, wall_s=a.wall_s,
                                    n_plugged=int(np.count_nonzero(self.status == PLUGGED)), soc=soc_start,
                                    comms=a.comms))

    def finish_sessions(self) -> None:
        """Hand the sessions' state to the recorder (at the end, or when the run stops)."""
        self.rec.finish_sessions(status=self.status, arrival_min=self.arrival, departure_min=self.departure,
                                 announced_min=self.announced, plug_in_min=self.plug_in, p_max_kw=self.p_max,
                                 eta=self.eta, w=self.w, requested_kwh=self.request, delivered_kwh=self.delivered,
                                 soc=self.soc)

    # ---------------------------------------------------------------- run
    def start(self) -> simpy.Process:
        """Prepare the mechanism and start the EVs' processes and the market clock (whose
        process is returned); ``env.run(until=...)`` then runs them."""
        prepare = getattr(self.mechanism, "prepare", None)
        if callable(prepare):
            prepare(self.sc)
        for i in range(len(self.arrival)):
            self.env.process(self._ev(i))
        self.clock = self.env.process(self._clock())
        return self.clock

    def run(self) -> Recorder:
        self.env.run(until=self.start())
        self.finish_sessions()
        return self.rec
