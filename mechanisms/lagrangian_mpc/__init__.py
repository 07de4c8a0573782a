"""The paper's mechanism: Lagrangian dual decomposition of the slot problem, cleared by an
aggregator that iterates on a real-time price vector (Di Giorgio et al., Section V).

Each iteration is one market round: the aggregator broadcasts ``lambda`` (H floats) to every
EV and to the DSO; each EV answers its best-response curve (`evsim.agents.ev`), the DSO its
offer ``P_l`` and storage plan (`evsim.agents.dso`); the aggregator updates the prices from the
imbalance ``r = P_l - sum_i p_i`` (the gradient of the dual function D). It stops when
``max_tau |r_tau| <= tol_kw`` and the value of the imbalance at the prices, ``sum_tau
|lambda_tau r_tau|`` (which bounds the dual gap ``D(lambda) - W(plan) = lambda . r``), is at most
``gap_tol_rel`` of the plan's welfare (or 1e-4 c/h), or after ``max_iter`` rounds. The kW test alone is not
enough where the station limit binds: prices there are near the unmet-energy penalty, and an
imbalance of ``tol_kw`` there is worth ``tol_kw`` times that price.

Price rules (``price_rule``):

- ``fixed``: the paper's projected gradient, ``lambda <- max(lambda - step_size * r, floor)``;
- ``newton`` (default): a projected Newton step on the dual with a line search on D. Besides
  its curve, each EV reports the curve's price sensitivity (one more float per slot of its
  window); with the DSO's Jacobian they make the dual Hessian
  ``dP_l/dlambda + sum_i (diag(s_i) - s_i s_i'/S_i)`` (an ``H x H`` system). Without node
  limits the step is not the plain Newton step (the DSO's Jacobian is asked for only where the
  plain step is taken): the aggregator sends the DSO the EVs' load and
  curvature (the Hessian's EV part) and the DSO answers the prices at which its own offer would
  meet that linearised load (`DsoAgent.clearing_prices`), the minimiser of a model of the dual
  whose DSO part is exact, so that the kinks at the station limits (and the storage's bounds)
  do not throw the step out. No step to tune; benchmarks/results/bench.md has the rounds per
  slot from 10 EVs to 10,000.
- ``bb``: spectral projected gradient, Barzilai-Borwein steps with a non-monotone line search
  on D (Birgin, Martinez & Raydan 2000): curves only, no tuning, but many more rounds.

Warm start (``warm_start``): ``paper`` sets every price to the previous slot's real-time price;
``shift`` uses the previous slot's price vector shifted by one slot (its last entry repeated).
With no previous slot (the first slot of a run, or a problem of one's own), ``cold_start``:
``flat`` (default) starts from the single initial price; ``spread`` from the DSO's marginal cost
at the load of every EV spreading its request over its window (`spread_prices`); docs/mechanisms.md
says why `flat` is the default.

Node limits (``network`` other than ``single``, `evsim.network`): each node's limit
``sum_i c_k,i p_i,tau <= limit_k,tau`` is relaxed with its own congestion price ``mu_k,tau >= 0``
(K more price vectors, exchanged like the energy price); EV i pays ``lambda + sum_k c_k,i mu_k``, so
its best response is the same water-filling with a price row of its own. The aggregator updates
``(lambda, mu)`` together with the same rule: the dual gradient in ``mu_k`` is the node's slack
``limit_k - load_k``, its Hessian is assembled per group of EVs with equal coefficients, and
Newton's system keeps only the node entries that may bind (``mu > 0`` or the node over its
limit); a node with slack and no price stays out of it. Once a step has had to be cut back, the
EVs report, for their curve entries at a power limit, the secants over the last step's price
range instead of their derivatives, 0 there (one float more per EV and round, the range;
`node_prices.projected_newton`).

If a slot does not converge the station still draws only what the EVs draw, clipped to the
station limit (and the node limits); the slot is flagged (``converged = False``) and counted in
the summary.

The package, one room each: `LagrangianMPC` here (its parameters, the choice of rule, the
slot's decision and diagnostics); `loop` (one slot's market rounds, traces and stopping rule,
shared by every rule); `starts` (warm and cold starts); `gradient` (``fixed``, ``bb``);
`newton` (``newton`` without node limits: model and plain steps, line search, price box);
`node_prices` (``newton`` with node limits); `hessian` (the dual Hessian from the agents'
reports).
"""

from __future__ import annotations

import time

import numpy as np

from evsim.errors import ConfigError
from evsim.market import Plan, SlotDecision, SlotDiagnostics, SlotProblem
from evsim.mechanisms.lagrangian_mpc.asynchronous import asynchronous_gradient
from evsim.mechanisms.lagrangian_mpc.gradient import fixed_step, spg
from evsim.mechanisms.lagrangian_mpc.loop import PriceLoop
from evsim.mechanisms.lagrangian_mpc.newton import newton, price_box
from evsim.mechanisms.lagrangian_mpc.node_prices import projected_newton
from evsim.mechanisms.lagrangian_mpc.starts import node_start_prices, spread_prices, spread_start, warm_start_prices
from evsim.negotiation import negotiate_instantly, round_traffic
from evsim.network import fit_to_limits
from evsim.solvers.piqp_qp import RETRY_LOOSENING

__all__ = ["LagrangianMPC", "SlotNegotiation", "node_start_prices", "price_box", "spread_prices", "warm_start_prices"]

PRICE_RULES = ("newton", "bb", "fixed")
WARM_STARTS = ("shift", "paper")
COLD_STARTS = ("spread", "flat")


class LagrangianMPC:
    """Aggregator of the decomposed market (see the module docstring for the parameters)."""

    name = "lagrangian_mpc"

    def __init__(self, price_rule: str = "newton", step_size: float = 0.01, tol_kw: float = 1e-3,
                 gap_tol_rel: float = 1e-7, max_iter: int = 2000, warm_start: str = "shift",
                 price_floor_c_per_kwh: float | str | None = "auto", bb_memory: int = 10,
                 record_iterations: bool = True, cold_start: str = "flat"):
        if price_rule not in PRICE_RULES:
            raise ConfigError(f"mechanism.price_rule={price_rule!r} is invalid: allowed: {', '.join(PRICE_RULES)}")
        if warm_start not in WARM_STARTS:
            raise ConfigError(f"mechanism.warm_start={warm_start!r} is invalid: allowed: {', '.join(WARM_STARTS)}")
        if cold_start not in COLD_STARTS:
            raise ConfigError(f"mechanism.cold_start={cold_start!r} is invalid: allowed: {', '.join(COLD_STARTS)}")
        if not (isinstance(step_size, (int, float)) and step_size > 0):
            raise ConfigError(f"mechanism.step_size={step_size!r} is invalid: must be > 0")
        if not (isinstance(tol_kw, (int, float)) and tol_kw > 0):
            raise ConfigError(f"mechanism.tol_kw={tol_kw!r} is invalid: must be > 0")
        if not (isinstance(gap_tol_rel, (int, float)) and gap_tol_rel > 0):
            raise ConfigError(f"mechanism.gap_tol_rel={gap_tol_rel!r} is invalid: must be > 0")
        if not (isinstance(max_iter, int) and max_iter >= 1):
            raise ConfigError(f"mechanism.max_iter={max_iter!r} is invalid: must be an integer >= 1")
        if not (isinstance(bb_memory, int) and bb_memory >= 1):
            raise ConfigError(f"mechanism.bb_memory={bb_memory!r} is invalid: must be an integer >= 1")
        if not (price_floor_c_per_kwh is None or price_floor_c_per_kwh == "auto"
                or isinstance(price_floor_c_per_kwh, (int, float))):
            raise ConfigError(f"mechanism.price_floor_c_per_kwh={price_floor_c_per_kwh!r} is invalid: "
                              "a number, 'auto' (0 for the fixed rule, none otherwise) or null (no floor)")
        self.price_rule = price_rule
        self.step_size = float(step_size)
        self.tol_kw = float(tol_kw)
        self.gap_tol_rel = float(gap_tol_rel)
        self.max_iter = int(max_iter)
        self.warm_start = warm_start
        self.cold_start = cold_start
        self.price_floor = price_floor_c_per_kwh
        self.bb_memory = int(bb_memory)
        self.record_iterations = bool(record_iterations)
        self._alpha: float | None = None  # the last BB step, carried to the next slot

    def _floor(self, problem: SlotProblem) -> float:
        if self.price_floor is None:
            return -np.inf
        if self.price_floor == "auto":  # the paper projects its gradient step on lambda >= 0
            return 0.0 if self.price_rule == "fixed" else -np.inf
        return float(self.price_floor)

    def clear(self, problem: SlotProblem) -> SlotDecision:
        return negotiate_instantly(self.negotiation(problem))

    def negotiation(self, problem: SlotProblem, asynchronous: bool = False) -> SlotNegotiation:
        """The slot's negotiation step by step (`evsim.negotiation.Negotiation`): synchronous, the
        configured price rule; ``asynchronous``, the projected gradient of `asynchronous_gradient`
        on each agent's latest reply."""
        return SlotNegotiation(self, problem, asynchronous)

    def _extra_floats(self, problem: SlotProblem, window_floats: int, K: int) -> int:
        """Floats sent per round beyond prices and curves: the agents' objective values (bb);
        the EVs' sensitivities and binding flags (newton), and with node limits the DSO's
        Jacobian without storage (plus its marginal cost; with storage it is asked for at the
        accepted points, counted apart) and the agents' objective values
        (which the Armijo search compares), without them the EVs' load and curvature to the DSO
        (``H + H(H+1)/2``) and its clearing prices back (``H``)."""
        n, H = problem.n_ev, problem.horizon
        if self.price_rule == "bb":
            return n + 1
        if self.price_rule == "newton":
            if K:
                # the DSO's Jacobian with every answer without storage (its diagonal, and its
                # marginal cost); with storage only when asked for (``dso_jacobians`` below)
                return window_floats + n + (0 if problem.storage is not None else 2 * H) + n + 1
            return window_floats + n + 2 * H + H * (H + 1) // 2
        return 0


class SlotNegotiation:
    """One slot's negotiation under `LagrangianMPC` (`evsim.negotiation.Negotiation`)."""

    def __init__(self, mechanism: LagrangianMPC, problem: SlotProblem, asynchronous: bool):
        self.t0 = time.perf_counter()
        self.mechanism, self.problem, self.asynchronous = mechanism, problem, asynchronous
        m = mechanism
        self.loop = PriceLoop(problem, m._floor(problem), price_rule=m.price_rule, tol_kw=m.tol_kw,
                              gap_tol_rel=m.gap_tol_rel, max_iter=m.max_iter)

    def steps(self):
        m, problem, loop = self.mechanism, self.problem, self.loop
        start = np.maximum(warm_start_prices(problem, m.warm_start, m.cold_start), loop.floor)
        start = start if not loop.K else np.concatenate([start, node_start_prices(problem, m.warm_start)])
        if self.asynchronous:
            yield from asynchronous_gradient(loop, start, m.step_size)
            return
        yield from loop.start(start)
        if m.price_rule == "fixed":
            yield from fixed_step(loop, m.step_size)
        elif m.price_rule == "newton":
            yield from (projected_newton if loop.K else newton)(loop)
        else:
            m._alpha = yield from spg(loop, m._alpha, m.bb_memory)

    def decision(self) -> SlotDecision | None:
        """The decision at the loop's last accepted iterate (None before the first round)."""
        m, problem, loop = self.mechanism, self.problem, self.loop
        if not loop.started:
            return None
        n, H = problem.n_ev, problem.horizon
        fleet, offer, lam = loop.fleet, loop.offer, loop.lam[:H]
        node_price = loop.lam[H:].reshape(loop.K, H) if loop.K else None
        p0 = fleet.p_kw[:, 0].copy() if n else np.zeros(0)
        note = ""
        if loop.K:
            fitted = fit_to_limits(p0, problem.nodes)
            if not np.array_equal(fitted, p0):
                p0, note = fitted, "EV setpoints scaled to the node limits"
        total = p0.sum()
        limit = problem.p_l_max_kw[0]
        if total > limit:
            # never more than the station may draw: unbalanced, or within tol_kw of a binding limit
            p0 *= limit / total
            note = "; ".join(x for x in (note, f"EV setpoints scaled by {limit / total:.6f} to the station limit")
                             if x)
        iters = loop.evals
        dso = loop.dso
        if dso.qp is not None and dso.qp.retries:
            retried = f"DSO QP solved again {RETRY_LOOSENING:g}x looser in {dso.qp.retries} round(s)"
            note = "; ".join(x for x in (note, retried) if x)
        window_floats = int(problem.window.sum())
        cold = spread_start(problem, m.warm_start, m.cold_start)
        round_messages, round_floats = round_traffic(problem)
        diag = SlotDiagnostics(
            iterations=iters, residual_kw=loop.residuals[-1], converged=bool(loop.converged),
            wall_s=time.perf_counter() - self.t0, messages=iters * round_messages,
            floats=iters * (round_floats + m._extra_floats(problem, window_floats, loop.K)
                            + 2 * loop.K * H)  # node limits: their prices out, their loads back
            + (4 * n if cold else 0)  # a cold start's reports: request, window, power limit, efficiency
            + loop.dso_jacobians * (H * H if problem.storage is not None else H)  # DSO Jacobians asked for apart
            + loop.secant_rounds * n  # the secants' half width, sent to every EV
            + loop.value_reports * (n + 1),  # the agents' objective values a line search asked for
            status="converged" if loop.converged else "max_iter", note=note,
            residual_trace_kw=np.asarray(loop.residuals) if m.record_iterations else None,
            price_change_trace=np.asarray(loop.changes) if m.record_iterations else None,
        )
        plan = Plan(p_kw=fleet.p_kw, p_l_kw=offer.p_l_kw, p_s_kw=offer.p_s_kw, u_kwh=fleet.u_kwh)
        return SlotDecision(p_kw=p0, p_s_kw=float(offer.p_s_kw[0]), price_c_per_kwh=lam, plan=plan,
                            diagnostics=diag, node_price_c_per_kwh=node_price)
