"""How the agents talk in simulated time (``comms=NAME``, docs/comms.md).

With ``comms.clock=instant`` (``comms=ideal``, the default) the world calls ``mechanism.clear``
and every message is answered at once. With ``comms.clock=simulated`` each slot's negotiation
runs as a SimPy process on a clock of its own, in integer microseconds from the negotiation's
opening; the world's clock, in integer minutes, stands still at the slot boundary meanwhile (the
negotiation is an instant of the world, of known length: a negotiation that needs ``t`` seconds
is one held ``t`` seconds before its slot on a state known that far ahead, and an EV that plugs
in while it runs, at a later minute, joins the next one).

A mechanism that negotiates (`evsim.negotiation.Negotiating`: `LagrangianMPC`) hands over its
negotiation step by step: each `evsim.negotiation.Exchange` is a message from the aggregator to every
EV and the DSO (or to the DSO alone), answered by each recipient after its compute time.
Messages go one way in ``latency`` and are lost with probability ``loss``; the EVs' messages of
an exchange are drawn together, as arrays (one SimPy event per exchange, at the reply the
aggregator waits for), so that a fleet of thousands costs no per-EV event. Synchronous: the
aggregator waits for every reply, sends a message again after ``timeout_ms`` (at most
``retries`` times), and gives up when a recipient stays silent. Asynchronous: it waits for a
``quorum`` of replies to its last broadcast (or ``timeout_ms``) and steps the prices with each
agent's latest reply. A mechanism that does not negotiate is charged a round trip to collect the
EVs' reports, its compute time, and a round trip to hand out the setpoints.

A negotiation that has not ended by its deadline, or that gave up, falls back (``on_deadline``):
the last accepted iterate (unconverged, the world's enforcement keeps every limit) or the last
slot's plan shifted by one slot. Each slot's simulated time, exchanges, messages and outcome are
a `CommsSlot`, recorded as columns of ``slots.parquet``.
"""

from __future__ import annotations

import math
import time

import numpy as np
import simpy

from evsim.comms.config import Clock, CommsConfig, ComputeTime, LatencyModel, OnDeadline, UpdateMode
from evsim.comms.slot import BYTES_PER_FLOAT, CommsSlot
from evsim.formulation import shifted_horizon
from evsim.market import Mechanism, Plan, SlotDecision, SlotDiagnostics, SlotProblem
from evsim.negotiation import Heard, Negotiating

__all__ = ["BYTES_PER_FLOAT", "CommsConfig", "CommsSlot", "Instant", "SimulatedComms", "make_comms"]

_US_PER_MS = 1000.0
# what a mechanism that does not negotiate exchanges with each EV: its report (request, departure,
# power limit, efficiency, utility weight), then its setpoint
_REPORT_FLOATS, _SETPOINT_FLOATS = 5, 1


class Instant:
    """``comms.clock=instant``: the mechanism clears the slot at once (no `CommsSlot`)."""

    simulated = False

    def clear(self, mechanism: Mechanism, problem: SlotProblem) -> tuple[SlotDecision, CommsSlot | None]:
        return mechanism.clear(problem), None


def make_comms(cfg: CommsConfig, seed: int) -> Instant | SimulatedComms:
    """The run's comms from its ``comms`` node, its values checked (`evsim.config.validate`);
    ``seed``: the run's (the latencies and losses are its third stream, after the scenario's two)."""
    if Clock(cfg.clock) is Clock.instant:
        return Instant()
    rng = np.random.default_rng(np.random.SeedSequence(int(seed)).spawn(3)[2])
    return SimulatedComms(cfg, rng)


class _Tally:
    """What one negotiation sent, lost and retried, and how it ended."""

    def __init__(self) -> None:
        self.exchanges = self.sent = self.lost = self.retried = 0
        self.payload_floats = 0.0
        self.done = False  # the aggregator ended it itself (not the deadline, nor a recipient silent)
        self.decision: SlotDecision | None = None  # a mechanism that does not negotiate: its decision


class SimulatedComms:
    """``comms.clock=simulated``: each slot's negotiation as a SimPy process on a clock of
    integer microseconds (the module docstring)."""

    simulated = True

    def __init__(self, cfg: CommsConfig, rng: np.random.Generator):
        self.cfg, self.rng = cfg, rng
        self.asynchronous = UpdateMode(cfg.update_mode) is UpdateMode.asynchronous
        self.measured = ComputeTime(cfg.compute) is ComputeTime.measured
        self.lognormal = LatencyModel(cfg.latency) is LatencyModel.lognormal
        self.timeout_us = float(cfg.timeout_ms) * _US_PER_MS
        self.deadline_us = round(float(cfg.deadline_s) * 1e6)
        self._last: tuple[SlotProblem, SlotDecision] | None = None  # the last slot's, for previous_plan

    # ------------------------------------------------------------ the slot
    def clear(self, mechanism: Mechanism, problem: SlotProblem) -> tuple[SlotDecision, CommsSlot]:
        """Negotiate slot ``problem`` in simulated time; the decision the world applies and the
        slot's `CommsSlot`."""
        env = simpy.Environment()
        tally = _Tally()
        negotiation = None
        if isinstance(mechanism, Negotiating):
            negotiation = mechanism.negotiation(problem, asynchronous=self.asynchronous)
            body = self._negotiate(env, negotiation, problem, tally)
        else:
            body = self._solve(env, mechanism, problem, tally)
        deadline = env.timeout(self.deadline_us)
        env.run(until=env.any_of([env.process(body), deadline]))
        decision, fallback = None, ""
        if tally.done and not deadline.processed:
            decision = negotiation.decision() if negotiation is not None else tally.decision
        elif OnDeadline(self.cfg.on_deadline) is OnDeadline.last_iterate and negotiation is not None:
            decision, fallback = negotiation.decision(), "last_iterate"
        if decision is None:
            decision, fallback = self._previous_plan(problem)
        floats = tally.payload_floats if negotiation is None else _mean_payload(decision, tally)
        slot = CommsSlot(clear_ms=env.now / _US_PER_MS, exchanges=tally.exchanges, messages_sent=tally.sent,
                         messages_lost=tally.lost, messages_retried=tally.retried,
                         payload_bytes=round(floats * BYTES_PER_FLOAT),
                         deadline_met=not deadline.processed, fallback=fallback)
        self._last = (problem, decision)
        return decision, slot

    def _negotiate(self, env: simpy.Environment, negotiation, problem: SlotProblem, tally: _Tally):
        """The aggregator's process: each exchange of the negotiation, delivered."""
        n = problem.n_ev
        steps = negotiation.steps()
        heard_ev, heard_dso, generation = np.full(n, -1, dtype=np.int64), -1, -1
        pending: list[tuple[int, np.ndarray, float]] = []  # asynchronous: replies on their way
        reply: Heard | None = None  # (sending None to the fresh generator starts it)
        while True:
            t0 = time.perf_counter()
            try:
                exchange = steps.send(reply)
            except StopIteration:
                tally.done = True
                return
            yield env.timeout(self._compute_us(time.perf_counter() - t0))
            tally.exchanges += 1
            if exchange.evs:
                generation += 1
            compute = self._agents_compute_us(n if exchange.evs else 0)  # (0 EVs: a query to the DSO alone)
            if not (self.asynchronous and exchange.evs):
                answered, wait = self._round_trips(compute, tally)
                yield env.timeout(wait)
                if not answered.all():
                    return  # a recipient silent through every retry
            elif exchange.confirm:  # every reply waited for, with retries; those silent keep their latest
                answered, wait = self._round_trips(compute, tally)
                yield env.timeout(wait)
                heard_dso = self._collect(pending, heard_ev, heard_dso, env.now)
                heard_ev[answered[:n]] = generation
                heard_dso = generation if answered[n] else heard_dso
            else:
                arrival = env.now + self._one_way(compute, tally)
                pending.append((generation, arrival[:n], float(arrival[n])))
                yield env.timeout(self._quorum_wait(arrival - env.now))
                heard_dso = self._collect(pending, heard_ev, heard_dso, env.now)
            pending_from = min((g for g, _, _ in pending), default=generation + 1)
            reply = Heard(ev=heard_ev.copy(), dso=heard_dso, pending=pending_from) if self.asynchronous else None

    def _solve(self, env: simpy.Environment, mechanism: Mechanism, problem: SlotProblem, tally: _Tally):
        """A mechanism that does not negotiate: the EVs' reports in, its solve, the setpoints out."""
        n = problem.n_ev
        compute = self._agents_compute_us(n)
        for stage in ("reports", "solve", "setpoints"):
            if stage == "solve":
                t0 = time.perf_counter()
                tally.decision = mechanism.clear(problem)
                yield env.timeout(self._compute_us(time.perf_counter() - t0))
                continue
            tally.exchanges += 1
            tally.payload_floats += n * (_REPORT_FLOATS if stage == "reports" else _SETPOINT_FLOATS)
            answered, wait = self._round_trips(compute, tally)
            yield env.timeout(wait)
            if not answered.all():
                return  # a recipient silent through every retry
        tally.done = True

    # ------------------------------------------------------------ messages
    def _compute_us(self, wall_s: float) -> int:
        """The aggregator's compute time before a message [us]: measured, or the model's."""
        return math.ceil(wall_s * 1e6 if self.measured else self.cfg.aggregator_compute_ms * _US_PER_MS)

    def _agents_compute_us(self, n: int) -> np.ndarray:
        """The recipients of an exchange, the ``n`` EVs (0: a query to the DSO alone) then the DSO:
        each one's compute time [us] (0 when measured: the aggregator's wall time includes their
        answers)."""
        ev, dso = (0.0, 0.0) if self.measured else (self.cfg.ev_compute_ms, self.cfg.dso_compute_ms)
        return np.concatenate([np.full(n, ev * _US_PER_MS), [dso * _US_PER_MS]])

    def _delays_us(self, k: int) -> np.ndarray:
        """``k`` one-way delays [us]."""
        median = float(self.cfg.latency_ms) * _US_PER_MS
        if not self.lognormal or self.cfg.latency_sigma == 0:
            return np.full(k, median)
        return median * np.exp(float(self.cfg.latency_sigma) * self.rng.standard_normal(k))

    def _delivered(self, k: int, tally: _Tally) -> np.ndarray:
        """Which of ``k`` messages arrive; each sent message counted, each lost one too."""
        ok = self.rng.random(k) >= float(self.cfg.loss)
        tally.sent += k
        tally.lost += int(k - ok.sum())
        return ok

    def _one_way(self, compute_us: np.ndarray, tally: _Tally) -> np.ndarray:
        """One attempt to each recipient: when its reply arrives after the message was sent [us]
        (inf: the message or the reply was lost)."""
        k = compute_us.size
        down = self._delivered(k, tally)
        t = self._delays_us(k) + compute_us + self._delays_us(k)
        up = np.zeros(k, dtype=bool)
        up[down] = self._delivered(int(down.sum()), tally)
        return np.where(up, t, np.inf)

    def _round_trips(self, compute_us: np.ndarray, tally: _Tally) -> tuple[np.ndarray, int]:
        """A synchronous exchange: each recipient's message sent, and sent again ``timeout_ms``
        after each attempt that has no reply yet, ``retries`` times at most (a late reply to an
        earlier attempt counts). Which recipients answered, and the time the aggregator waited
        [us]: for the last reply, or until it gave up (``timeout_ms`` after the last attempt)."""
        reply = np.full(compute_us.size, np.inf)
        waiting = np.arange(compute_us.size)
        for attempt in range(int(self.cfg.retries) + 1):
            sent_at = attempt * self.timeout_us
            if attempt:
                waiting = waiting[reply[waiting] > sent_at]
                if not waiting.size:
                    break
                tally.retried += int(waiting.size)
            reply[waiting] = np.minimum(reply[waiting], sent_at + self._one_way(compute_us[waiting], tally))
        give_up = (int(self.cfg.retries) + 1) * self.timeout_us
        answered = reply <= give_up
        return answered, math.ceil(float(reply.max(initial=0.0)) if answered.all() else give_up)

    def _quorum_wait(self, arrival_us: np.ndarray) -> int:
        """Asynchronous: how long the aggregator waits for a quorum of replies [us], at most
        ``timeout_ms``."""
        need = max(1, math.ceil(float(self.cfg.quorum) * arrival_us.size))
        t = float(np.partition(arrival_us, need - 1)[need - 1])
        return math.ceil(min(t, self.timeout_us))

    @staticmethod
    def _collect(pending: list, heard_ev: np.ndarray, heard_dso: int, now: float) -> int:
        """Asynchronous: the replies arrived by ``now`` become each agent's latest (a reply to a
        later broadcast wins); the broadcasts all of whose replies arrived (or were lost) leave
        ``pending``. Returns the DSO's latest."""
        keep = []
        for generation, ev, dso in pending:
            got = ev <= now
            heard_ev[got] = np.maximum(heard_ev[got], generation)
            if dso <= now:
                heard_dso = max(heard_dso, generation)
            if np.any(np.isfinite(ev) & ~got) or (math.isfinite(dso) and dso > now):
                keep.append((generation, ev, dso))
        pending[:] = keep
        return heard_dso

    # ------------------------------------------------------------ fallback
    def _previous_plan(self, problem: SlotProblem) -> tuple[SlotDecision, str]:
        """The last slot's plan shifted by one slot: each EV in it at its plan's next entry, the
        storage too; an EV not in it draws nothing. Without a plan: every EV at 0 (``nothing``)."""
        n, H = problem.n_ev, problem.horizon
        last = self._last
        plan = last[1].plan if last is not None else None
        prices = shifted_horizon(problem.prev_price_c_per_kwh, problem.prev_price_c_per_kwh.size)
        diag = SlotDiagnostics(converged=False, status="comms_fallback", note="the previous plan shifted")
        if last is None or plan is None or plan.p_kw.shape[1] < 2:
            diag.note = "no plan to shift: every EV at 0"
            return SlotDecision(p_kw=np.zeros(n), p_s_kw=0.0, price_c_per_kwh=prices, diagnostics=diag), "nothing"
        ids = last[0].ev_id
        found, row = np.zeros(n, dtype=bool), np.zeros(n, dtype=np.int64)  # each EV's row in the plan
        if ids.size:
            order = np.argsort(ids, kind="stable")
            pos = np.minimum(np.searchsorted(ids[order], problem.ev_id), ids.size - 1)
            found, row = (ids[order][pos] == problem.ev_id) & problem.arrived, order[pos]
        p = np.zeros((n, H))
        p[found] = shifted_horizon(plan.p_kw[row[found]], H, fill=0.0)
        u = np.where(found, plan.u_kwh[row] if ids.size else 0.0, problem.e_kwh)
        kept = Plan(p_kw=p, p_l_kw=shifted_horizon(plan.p_l_kw, H, 0.0), p_s_kw=shifted_horizon(plan.p_s_kw, H, 0.0),
                    u_kwh=u)
        return SlotDecision(p_kw=p[:, 0], p_s_kw=float(kept.p_s_kw[0]), price_c_per_kwh=prices, plan=kept,
                            diagnostics=diag), "previous_plan"


def _mean_payload(decision: SlotDecision, tally: _Tally) -> float:
    """A negotiation's payload [floats]: the mechanism's count of what it exchanged, each message
    sent again counted at the mean message size."""
    d = decision.diagnostics
    if not d.messages:
        return 0.0
    return d.floats * (1.0 + tally.retried / d.messages)
