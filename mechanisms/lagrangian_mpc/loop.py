"""One slot's price loop: the market rounds (the agents' answers to a price vector), the traces
and the stopping rule, which every price rule shares.

A round is a message exchange: `probe` and `start` are generators that yield the `Exchange`
(`evsim.market`) before the agents' answers are read, so that a clock of simulated time
(`evsim.comms`) can deliver it; every price rule that uses them is a generator too."""

from __future__ import annotations

import numpy as np

from evsim.agents.dso import DsoAgent, DsoResponse
from evsim.agents.ev import EvFleet
from evsim.agents.fleet_response import FleetResponse
from evsim.market import SlotProblem
from evsim.negotiation import Exchange

__all__ = ["PriceLoop"]

_GAP_FLOOR_C_PER_H = 1e-4  # the dual gap that always counts as closed (rate form, c/h)


class PriceLoop:
    """One slot's price loop: the agents, the rounds counted, the traces, the current prices and
    the responses to them, and the stopping rule.

    The prices are one vector ``y``: the energy prices (H) and, with node limits, the K nodes'
    congestion prices after them (``lam`` and ``r`` hold the whole vector and its dual gradient:
    the imbalance, then the nodes' slacks)."""

    # the iterate, from the first round on (`start`, `accept`, `started`)
    lam: np.ndarray
    fleet: FleetResponse
    offer: DsoResponse
    r: np.ndarray
    D: float

    def __init__(self, problem: SlotProblem, floor: float, *, price_rule: str, tol_kw: float, gap_tol_rel: float,
                 max_iter: int):
        """The stopping rule's ``tol_kw``, ``gap_tol_rel`` and ``max_iter``; ``price_rule``: what
        the agents report besides their curves."""
        self.problem, self.floor = problem, floor
        self.tol_kw, self.gap_tol_rel, self.max_iter = tol_kw, gap_tol_rel, max_iter
        self.dso = DsoAgent(problem)
        self.agents = EvFleet(problem)
        self.sensitivities = price_rule == "newton"
        self.dso_jacobians = 0  # DSO Jacobians asked for apart (plain Newton steps; node limits with storage)
        self.secant_rounds = 0  # steps on the EVs' secants (`newton.model_step`, `node_prices.projected_newton`)
        # rounds whose answers carried the agents' objective values after all (`newton.line_search`)
        self.value_reports = 0
        self.evals = 0
        self.residuals: list[float] = []
        self.changes: list[float] = []
        self.converged = False
        self.nodes = problem.nodes if problem.has_nodes else None
        self.K = self.nodes.n_nodes if self.nodes is not None else 0
        # bb's line search compares dual values, and so does the node limits' Armijo search, for
        # which the EVs' root search sums them at little cost
        self.values = price_rule == "bb" or self.K > 0
        H = problem.horizon
        self.floor_v = floor if not self.K else np.concatenate([np.full(H, floor), np.zeros(self.K * H)])

    def _node_part(self, y: np.ndarray) -> np.ndarray:
        return y[self.problem.horizon:].reshape(self.K, self.problem.horizon)

    def evaluate(self, lam: np.ndarray):
        """One market round: the EVs' and the DSO's responses to ``lam``, the imbalance, D(lam)."""
        if self.K:
            return self._evaluate_nodes(lam)
        fleet = self.agents.respond(lam, sensitivities=self.sensitivities, value=self.values)
        offer = self.dso.respond(lam)  # the model step needs no DSO Jacobian (`model_direction`)
        r = offer.p_l_kw - fleet.load_kw
        self.evals += 1
        return fleet, offer, r, fleet.value + offer.value

    def _node_term(self, mu: np.ndarray) -> float:
        """The node limits' part of the dual, ``sum mu * limit`` (0 without node limits)."""
        return 0.0 if self.nodes is None else float(np.sum(mu * self.nodes.limit_kw))

    def _evaluate_nodes(self, y: np.ndarray):
        H, nodes = self.problem.horizon, self.nodes
        if nodes is None:
            raise ValueError("the node-limits round needs node limits: the problem has none")
        lam, mu = y[:H], self._node_part(y)
        # no node priced: every EV sees the energy price alone (the one-vector water-filling)
        rows = nodes.ev_price(mu) if mu.any() else None
        fleet = self.agents.respond(lam, sensitivities=self.sensitivities, value=self.values, row_price=rows)
        # with storage the DSO's Jacobian is asked for at the accepted points alone (`node_prices`)
        offer = self.dso.respond(lam, jacobian=self.sensitivities and self.problem.storage is None)
        slack = nodes.limit_kw - nodes.loads(fleet.p_kw)
        g = np.concatenate([offer.p_l_kw - fleet.load_kw, slack.ravel()])
        self.evals += 1
        return fleet, offer, g, fleet.value + offer.value + self._node_term(mu)

    def dual(self, y: np.ndarray, fleet, offer) -> float:
        """D(y) from the responses to ``y`` (rate form): from the EVs' value where they reported
        it, else from their curves."""
        mu = self._node_part(y)
        if np.isfinite(fleet.value):
            return fleet.value + offer.value + self._node_term(mu)
        return self.agents.value(self.ev_prices(y), fleet.p_kw, fleet.u_kwh) + offer.value + self._node_term(mu)

    def ev_prices(self, y: np.ndarray) -> np.ndarray:
        """What the EVs pay at ``y``: the energy price, and with a priced node one row per EV with
        the congestion prices of the nodes above it (`evsim.network.NodeLimits.ev_price`)."""
        H, mu = self.problem.horizon, self._node_part(y)
        return y[None, :H] + self.nodes.ev_price(mu) if self.nodes is not None and mu.any() else y[:H]

    def residual(self, y: np.ndarray, g: np.ndarray) -> float:
        """The largest violation of the optimality conditions [kW]: the imbalance; with node
        limits also a priced node's slack and an unpriced node's overload."""
        if not self.K:
            return float(np.abs(g).max())
        H = self.problem.horizon
        slack, mu = g[H:], y[H:]
        node = np.where(mu > 0, np.abs(slack), np.maximum(-slack, 0.0))
        return max(float(np.abs(g[:H]).max()), float(node.max(initial=0.0)))

    def probe(self, lam: np.ndarray):
        """A round at a trial price vector (a generator: the broadcast's `Exchange`, then `evaluate`),
        recording its residual and its price change from the current prices (the iteration traces)."""
        yield Exchange()
        fleet, offer, r, D = self.evaluate(lam)
        self.residuals.append(self.residual(lam, r))
        self.note_change(lam)
        return fleet, offer, r, D

    def ask_dso_jacobian(self):
        """The DSO's Jacobian at the accepted point, where its answer does not carry it already (a
        generator: the exchange with the DSO alone; `evsim.agents.dso.DsoAgent.jacobian`, no
        second solve). The Newton step asks at the point it starts from, so that a probe the
        line search rejects needs none."""
        if self.offer.jacobian is None:
            yield Exchange(evs=False)
            self.offer = self.dso.jacobian(self.offer)
            self.dso_jacobians += 1

    def note_change(self, lam: np.ndarray) -> None:
        """Trace the largest price change from the current prices to ``lam`` (0 for the first)."""
        self.changes.append(float(np.abs(lam - self.lam).max()) if self.started else 0.0)

    def start(self, lam: np.ndarray):
        """The first round, at ``lam`` (a generator, as `probe`)."""
        yield Exchange()
        self.note_change(lam)
        self.accept(lam, *self.evaluate(lam))

    @property
    def started(self) -> bool:
        """The first round has been answered: there is an iterate."""
        return hasattr(self, "lam")

    def accept(self, lam, fleet, offer, r, D, record: bool = True) -> None:
        """Move to ``lam`` (whose responses were computed); ``record``: append its residual
        (the line searches record each point they evaluate themselves)."""
        self.lam, self.fleet, self.offer, self.r, self.D = lam, fleet, offer, r, D
        if record:
            self.residuals.append(self.residual(lam, r))
        self.converged = self.done()

    def done(self) -> bool:
        """Balanced to ``tol_kw`` and the imbalance worth at most ``gap_tol_rel`` of welfare."""
        lam, r = self.lam, self.r
        if self.K:
            if not self.residual(lam, r) <= self.tol_kw:
                return False
        elif not float(np.abs(r).max(initial=0.0)) <= self.tol_kw:
            return False
        value_gap = float(np.abs(lam * r).sum())
        if value_gap == 0.0:
            return True
        if self.K:
            dual = self.D if self.values else self.dual(lam, self.fleet, self.offer)
        else:
            dual = self.agents.value(lam, self.fleet.p_kw, self.fleet.u_kwh) + self.offer.value  # D, rate form
        welfare = dual - float(lam @ r)  # the plan's welfare, rate form
        # relative to the welfare rate; 1e-4 c/h at least: an empty slot's welfare is about 0,
        # and the DSO's QP answers P_l to about 1e-7 kW, not exactly 0
        return value_gap <= max(self.gap_tol_rel * max(abs(welfare), abs(dual)), _GAP_FLOOR_C_PER_H)
