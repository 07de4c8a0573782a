"""The paper's mechanism: Lagrangian dual decomposition of the slot problem, cleared by an
aggregator that iterates on a real-time price vector (Di Giorgio et al., Section V).

Each iteration is one market round: the aggregator broadcasts ``lambda`` (H floats) to every
EV and to the DSO; each EV answers its best-response curve (`evsim.agents.ev`), the DSO its
offer ``P_l`` and storage plan (`evsim.agents.dso`); the aggregator updates the prices from the
imbalance ``r = P_l - sum_i p_i`` (the gradient of the dual function D). It stops when
``max_tau |r_tau| <= tol_kw`` and the value of the imbalance at the prices, ``sum_tau
|lambda_tau r_tau|`` (which bounds the dual gap ``D(lambda) - W(plan) = lambda . r``), is at most
``gap_tol_rel`` of the plan's welfare (or 1e-4 c/h), or after ``max_iter`` rounds. The kW test alone is not
enough where the station limit binds: prices there are near the unmet-energy penalty, and 1e-3 kW
at 1,000 c/kWh left the welfare 1e-6 to 7e-6 (relative) off the optimum.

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
  whose DSO part is exact: the kinks at the station limits (and the storage's bounds) no longer
  throw the step out by orders of magnitude (the cold-start families of `evsim.testing.cold_start_problem`: median 81
  -> 16 rounds, max 416 -> 58). No step to tune, and a handful of rounds per slot from 1 EV to
  10,000 (docs/mechanisms.md has measurements).
- ``bb``: spectral projected gradient, Barzilai-Borwein steps with a non-monotone line search
  on D (Birgin, Martinez & Raydan 2000): curves only, no tuning, but many more rounds.

Warm start (``warm_start``): ``paper`` sets every price to the previous slot's real-time price;
``shift`` uses the previous slot's price vector shifted by one slot (its last entry repeated).
With no previous slot (the first slot of a run, or a problem of one's own), ``cold_start``:
``flat`` (default) starts from the single initial price; ``spread`` from the DSO's marginal cost
at the load of every EV spreading its request over its window (`spread_prices`). With the model
step: on the cold-start families of 20-1,000 EVs `spread` 7-68 rounds (median 13), `flat` 5-58
(median 15.5); on the benchmark's random 1,000-EV problems `spread` 32-47, `flat` 9-12
(benchmarks/README.md).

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
`LagrangianMPC._projected_newton`).

If a slot does not converge the station still draws only what the EVs draw, clipped to the
station limit (and the node limits); the slot is flagged (``converged = False``) and counted in
the summary.
"""

from __future__ import annotations

import time

import numpy as np

from evsim.agents.dso import DsoAgent
from evsim.agents.ev import COMPILED_AFTER_NUMPY_PASSES, EvFleet
from evsim.errors import ConfigError
from evsim.formulation import marginal_cost, price_cap
from evsim.market import Plan, SlotDecision, SlotDiagnostics, SlotProblem
from evsim.network import fit_to_limits
from evsim.solvers.piqp_qp import RETRY_LOOSENING

__all__ = ["LagrangianMPC", "node_start_prices", "spread_prices", "warm_start_prices"]

PRICE_RULES = ("newton", "bb", "fixed")
EV_SEARCHES = ("auto", "numpy", "compiled")  # the EVs' root search (`evsim.agents.ev.EvFleet`)
WARM_STARTS = ("shift", "paper")
COLD_STARTS = ("spread", "flat")
# the line search along a Newton direction stops once |phi'(t)| <= _LINE_SEARCH_C |phi'(0)|
_LINE_SEARCH_C = 0.7
_GAP_FLOOR_C_PER_H = 1e-4  # the dual gap that always counts as closed (rate form, c/h)
_MODEL_COSINE = 1e-3  # least cosine between a model step and -r (`LagrangianMPC._model_direction`)
# a step that moves no price by more than _STALL_STEP_C_PER_KWH and leaves the largest imbalance
# above _STALL of what it was: the next step is the plain Newton step
_STALL, _STALL_STEP_C_PER_KWH = 0.99, 1e-6
_DUAL_ROUNDING = 1e-9  # a change of the dual below this share of it is rounding (`LagrangianMPC._armijo`)
# the EVs' secants span half the last step's largest price change, and at least this share of the
# previous span: one step cut back to almost nothing does not bring back the derivative's
# curvature, whose step the cut was for (measured: `docs/network.md`)
_SECANT_SHRINK = 0.5
_MODEL_DAMPING = 1e-6  # least damping of the EVs' curvature in the model step (`LagrangianMPC._model_direction`)


def spread_prices(problem: SlotProblem) -> np.ndarray:
    """A cold start's prices: the DSO's marginal cost at the load the EVs would draw if each spread
    its request evenly over its window (at most its power limit), the station's limit at most.
    Each EV reports its request, window, power limit and efficiency once for it."""
    H = problem.horizon
    inside = np.arange(H)[None, :] < problem.window[:, None]
    even = problem.e_kwh / (problem.eta * problem.dt_h * np.maximum(problem.window, 1))
    load = (np.minimum(even, problem.p_max_kw)[:, None] * inside).sum(axis=0)
    return marginal_cost(problem.a_c_per_kw2h, np.minimum(load, problem.p_l_max_kw), problem.b_c_per_kwh)


def _spread_start(problem: SlotProblem, mode: str, cold_start: str) -> bool:
    """No previous slot (a single previous price) and ``cold_start=spread`` (never with ``paper``)."""
    return mode != "paper" and problem.prev_price_c_per_kwh.size < 2 and cold_start == "spread" and problem.n_ev > 0


def warm_start_prices(problem: SlotProblem, mode: str, cold_start: str = "flat") -> np.ndarray:
    """Initial price vector of the slot's price loop: the previous slot's prices (``shift``: shifted
    by one slot; ``paper``: all at its real-time price); with no previous slot (a single previous
    price), ``cold_start``: ``spread`` (`spread_prices`) or ``flat`` (that price everywhere)."""
    prev = problem.prev_price_c_per_kwh
    H = problem.horizon
    if _spread_start(problem, mode, cold_start):
        return spread_prices(problem)
    if mode == "paper" or prev.size < 2:
        return np.full(H, float(prev[0]))
    shifted = prev[1:]
    if shifted.size >= H:
        return shifted[:H].copy()
    return np.concatenate([shifted, np.full(H - shifted.size, shifted[-1])])


class LagrangianMPC:
    """Aggregator of the decomposed market (see the module docstring for the parameters)."""

    name = "lagrangian_mpc"

    def __init__(self, price_rule: str = "newton", step_size: float = 0.01, tol_kw: float = 1e-3,
                 gap_tol_rel: float = 1e-7, max_iter: int = 2000, warm_start: str = "shift",
                 price_floor_c_per_kwh: float | str | None = "auto", bb_memory: int = 10,
                 record_iterations: bool = True, cold_start: str = "flat", ev_search: str = "auto"):
        if price_rule not in PRICE_RULES:
            raise ConfigError(f"mechanism.price_rule={price_rule!r} is invalid: allowed: {', '.join(PRICE_RULES)}")
        if warm_start not in WARM_STARTS:
            raise ConfigError(f"mechanism.warm_start={warm_start!r} is invalid: allowed: {', '.join(WARM_STARTS)}")
        if cold_start not in COLD_STARTS:
            raise ConfigError(f"mechanism.cold_start={cold_start!r} is invalid: allowed: {', '.join(COLD_STARTS)}")
        if ev_search not in EV_SEARCHES:
            raise ConfigError(f"mechanism.ev_search={ev_search!r} is invalid: allowed: {', '.join(EV_SEARCHES)}")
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
        self.ev_search = ev_search
        self.price_floor = price_floor_c_per_kwh
        self.bb_memory = int(bb_memory)
        self.record_iterations = bool(record_iterations)
        self._alpha: float | None = None  # the last BB step, carried to the next slot
        self._numpy_passes = 0  # the numpy root search's passes in the slots cleared so far

    def compiled_search(self) -> bool | None:
        """The EVs' root search for the next slot (`evsim.agents.ev.EvFleet`'s ``compiled``):
        ``ev_search=auto`` leaves it to the fleet's size (None: compiled from
        `evsim.agents.ev.KERNEL_MIN_ENTRIES` entries) until this mechanism's slots have made
        `evsim.agents.ev.COMPILED_AFTER_NUMPY_PASSES` passes of the numpy search, the compiled one
        from then on: a long run of small fleets pays numba's start-up once it has cost as much in
        numpy. Counted, not timed: the same run switches at the same slot every time."""
        if self.ev_search != "auto":
            return self.ev_search == "compiled"
        return True if self._numpy_passes >= COMPILED_AFTER_NUMPY_PASSES else None

    def _floor(self, problem: SlotProblem) -> float:
        if self.price_floor is None:
            return -np.inf
        if self.price_floor == "auto":  # the paper projects its gradient step on lambda >= 0
            return 0.0 if self.price_rule == "fixed" else -np.inf
        return float(self.price_floor)

    def clear(self, problem: SlotProblem) -> SlotDecision:
        t0 = time.perf_counter()
        n, H = problem.n_ev, problem.horizon
        floor = self._floor(problem)
        loop = _PriceLoop(problem, self, floor)
        cold = _spread_start(problem, self.warm_start, self.cold_start)
        start = np.maximum(warm_start_prices(problem, self.warm_start, self.cold_start), floor)
        loop.start(start if not loop.K else np.concatenate([start, node_start_prices(problem, self.warm_start)]))
        if self.price_rule == "fixed":
            while not loop.converged and loop.evals < self.max_iter:
                new = np.maximum(loop.lam - self.step_size * loop.r, loop.floor_v)
                loop.accept(new, *loop.probe(new), record=False)
        elif self.price_rule == "newton":
            if loop.K:
                self._projected_newton(loop)
            else:
                self._newton(loop)
        else:
            self._spg(loop)
        self._numpy_passes += loop.agents.numpy_passes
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
        diag = SlotDiagnostics(
            iterations=iters, residual_kw=loop.residuals[-1], converged=bool(loop.converged),
            wall_s=time.perf_counter() - t0, messages=iters * 2 * (n + 1),
            floats=iters * (H * (n + 1) + window_floats + H + self._extra_floats(problem, window_floats, loop.K)
                            + 2 * loop.K * H)  # node limits: their prices out, their loads back
            + (4 * n if cold else 0)  # a cold start's reports: request, window, power limit, efficiency
            + loop.dso_jacobians * (H * H if problem.storage is not None else H)  # plain Newton steps' DSO Jacobians
            + loop.secant_rounds * n,  # node limits: the secants' half width, sent to every EV
            status="converged" if loop.converged else "max_iter", note=note,
            residual_trace_kw=np.asarray(loop.residuals) if self.record_iterations else None,
            price_change_trace=np.asarray(loop.changes) if self.record_iterations else None,
        )
        plan = Plan(p_kw=fleet.p_kw, p_l_kw=offer.p_l_kw, p_s_kw=offer.p_s_kw, u_kwh=fleet.u_kwh)
        return SlotDecision(p_kw=p0, p_s_kw=float(offer.p_s_kw[0]), price_c_per_kwh=lam, plan=plan,
                            diagnostics=diag, node_price_c_per_kwh=node_price)

    def _extra_floats(self, problem: SlotProblem, window_floats: int, K: int) -> int:
        """Floats sent per round beyond prices and curves: the agents' objective values (bb);
        the EVs' sensitivities and binding flags (newton), and with node limits the DSO's
        Jacobian (plus its marginal cost without storage) and the agents' objective values
        (which the Armijo search compares), without them the EVs' load and curvature to the DSO
        (``H + H(H+1)/2``) and its clearing prices back (``H``)."""
        n, H = problem.n_ev, problem.horizon
        if self.price_rule == "bb":
            return n + 1
        if self.price_rule == "newton":
            if K:
                return window_floats + n + (H * H if problem.storage is not None else 2 * H) + n + 1
            return window_floats + n + 2 * H + H * (H + 1) // 2
        return 0

    @staticmethod
    def _hessian(loop: _PriceLoop) -> np.ndarray:
        """Dual Hessian ``dP_l/dlambda - sum_i dp_i/dlambda`` at the loop's point from the agents'
        reports (the EVs' part by `EvFleet.add_curvature`)."""
        return loop.agents.add_curvature(LagrangianMPC._dso_jacobian(loop.offer), loop.fleet)

    @staticmethod
    def price_box(problem: SlotProblem, floor: float) -> tuple[float, float]:
        """A box that contains an optimal price vector. Where the station draws between its limits
        the price is the DSO's marginal cost ``2 a g + b``, bounded on the range of ``g``; where it
        is at its upper limit the price is what the EVs bid for the last kW, at most their price
        cap (`evsim.formulation.price_cap`); at its lower limit any price up to the marginal cost
        clears the slot. The storage moves ``g``, not the price, so it adds its power range; and
        where it must discharge through the station (no export) more than the EVs can take, the
        price falls to what its penalty makes that power worth, at most ``2 rho capacity delta dt
        H`` per kW below."""
        st = problem.storage
        g_span = float(np.max(problem.p_l_max_kw)) + (abs(st.p_min_kw) + abs(st.p_max_kw) if st else 0.0)
        ev_max = float(np.max(price_cap(problem.pi_c_per_kwh, problem.eta, problem.w), initial=0.0))
        if problem.early_value_c_per_kwh is not None:  # an EV pays up to its early value more
            ev_max += float(np.max(problem.early_value_c_per_kwh * problem.eta[:, None], initial=0.0))
        pi_eta = problem.pi_c_per_kwh * float(np.max(problem.eta, initial=1.0))
        hi = max(ev_max, 2 * problem.a_c_per_kw2h * g_span + float(np.max(problem.b_c_per_kwh))) + 1.0
        dump = 2.0 * st.rho * st.capacity_kwh * st.delta * problem.dt_h * problem.horizon if st else 0.0
        lo = floor if np.isfinite(floor) else (float(np.min(problem.b_c_per_kwh)) - 2 * problem.a_c_per_kw2h * g_span
                                               - pi_eta - dump - 1.0)
        return lo, hi

    def _newton(self, loop: _PriceLoop) -> None:
        """Projected Newton on the dual, with a line minimisation along the Newton direction.

        The line search uses only the imbalance (the dual gradient): ``phi'(t) = r(lambda + t d) . d``
        is non-decreasing in t, so the minimiser along d is bracketed by expansion and found by
        regula falsi (Illinois) until ``|phi'(t)| <= 0.7 |phi'(0)|``. Near the optimum the full
        step passes at once. The direction is the DSO's answer to the EVs' linearised load
        (`_model_direction`); where that fails, the plain Newton step, in which slots where no
        agent responds to its price (every EV at a power limit, the DSO at a station limit) have
        no curvature and get the gradient, scaled by the expansion. Prices stay in `price_box`,
        which contains an optimal price vector.
        """
        problem = loop.problem
        lo, hi = self.price_box(problem, loop.floor)
        mu_rel = 1e-8  # Levenberg-Marquardt damping, relative to the largest curvature
        t_first = 1.0  # first trial step: three times the last accepted one, at most the full step
        alpha = np.full(problem.horizon, 2.0 * problem.a_c_per_kw2h)  # gradient steps of flat slots
        stalled = False
        while not loop.converged and loop.evals < self.max_iter:
            d, flat = self._model_direction(loop, lo, hi, mu_rel, alpha, plain=stalled)
            r_before, lam_before = loop.r, loop.lam
            slope0 = float(loop.r @ d)
            if not slope0 < 0:
                break
            best, t = self._line_search(loop, d, slope0, t_first, lo, hi)
            loop.accept(*best, record=False)  # the line search recorded its points
            # a model step that moved no price and left the imbalance where it was (the DSO's
            # clearing solve is only as accurate as its tolerance: seen at a storage's last slot,
            # 0.014 kW for 7 rounds at 10,000 EVs): the next step is the plain one
            stalled = (float(np.abs(best[0] - lam_before).max()) <= _STALL_STEP_C_PER_KWH
                       and float(np.abs(loop.r).max()) > _STALL * float(np.abs(r_before).max()))
            t_first = min(1.0, 3.0 * t)
            # a flat slot whose imbalance kept its sign is still short of the next kink: go 4x
            # further next time; one that overshot comes back with a quarter of the step
            same = np.sign(loop.r) == np.sign(r_before)
            alpha = np.where(flat & same, alpha * 4.0, np.where(flat, alpha * 0.25, alpha))
            alpha = np.clip(alpha, 1e-12, hi - lo)
            mu_rel = _damping(mu_rel, t)

    def _model_direction(self, loop: _PriceLoop, lo: float, hi: float, mu_rel: float,
                         alpha: np.ndarray, plain: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """The step to the prices at which the DSO's offer clears the EVs' load linearised at the
        current prices (`DsoAgent.clearing_prices`): the minimiser over the price box of a model
        of the dual with the DSO's part exact and the EVs' part quadratic (their load ``q`` and
        curvature ``M = sum_i (diag(s_i / f_i) - s_i s_i' / S_i)``, damped as the Newton step,
        at least ``_MODEL_DAMPING`` of the largest curvature). The DSO's kinks (the station
        limits, and with storage its power and state-of-charge bounds) are where the plain
        Newton step fails: a slot at the station limit has only the EVs' curvature, often
        nearly zero, and the step overshoots by orders of magnitude. The model agrees with the
        dual's gradient at the current prices, so its step descends the dual; where the DSO's
        solve fails or the step does not descend (rounding near the optimum), the plain step of
        `_newton_direction` (and with ``plain``: the last model step did not move the imbalance).
        Returns the step and the flat slots (none for a model step)."""
        problem, fleet, offer = loop.problem, loop.fleet, loop.offer
        H = problem.horizon
        if plain:
            return self._plain_direction(loop, lo, hi, mu_rel, alpha)
        M = loop.agents.add_curvature(np.zeros((H, H)), fleet)
        M = 0.5 * (M + M.T)
        scale = max(float(fleet.sens_price.max(initial=0.0)), 1.0 / (2.0 * problem.a_c_per_kw2h))
        M.flat[::H + 1] += max(mu_rel, _MODEL_DAMPING) * scale
        x = loop.dso.clearing_prices(loop.lam, offer.p_l_kw - loop.r, M, lo, hi)
        if x is not None:
            d = x - loop.lam
            # near the optimum the DSO's answer is only as accurate as its solver: a step at
            # right angles to the imbalance (cosine 1e-5 to 1e-9 seen at 10,000 EVs) is noise
            if float(loop.r @ d) < -_MODEL_COSINE * float(np.linalg.norm(loop.r) * np.linalg.norm(d)):
                return d, np.zeros(H, dtype=bool)
        return self._plain_direction(loop, lo, hi, mu_rel, alpha)

    def _plain_direction(self, loop: _PriceLoop, lo: float, hi: float, mu_rel: float, alpha: np.ndarray):
        """The plain Newton step of `_newton_direction`, the DSO's Jacobian asked for first."""
        if loop.offer.jacobian is None:
            loop.offer = loop.dso.respond(loop.lam, jacobian=True)
            loop.dso_jacobians += 1
        return self._newton_direction(loop, lo, hi, mu_rel, alpha)

    def _projected_newton(self, loop: _PriceLoop) -> None:
        """Projected Newton on the dual in ``(lambda, mu)`` (Bertsekas 1982), for node limits.

        The prices at a bound whose gradient pushes them out (a node with slack and no price)
        stay there; on the others the damped Newton direction of `_newton_direction`. The step
        follows the projected arc ``P(y + t d)`` (prices kept in the box, ``mu >= 0``), from
        ``t = 1``, cut back by safeguarded quadratic interpolation until the dual falls by
        ``1e-4`` of its first-order prediction (Armijo): with inequality prices the active set
        changes along the arc, where the imbalance-only line search of `_newton` needs a
        straight line.

        Once a step has had to be cut below half, the EVs' part of the Hessian takes, for each
        curve entry at a power limit, its secant over half the last step's largest price change
        either side (at least half the previous span; `evsim.agents.ev.EvFleet.secant_response`)
        instead of its derivative, 0. With the ACN drivers' ``w = 1`` an EV's curve goes from
        full power to none within 0.87 c/kWh: most entries sit at a limit, the derivatives see
        no curvature there, and the Newton step overshoots to the price box, to be cut back by
        Armijo probe after probe. The secant is what such an entry moves over a step of the
        size just taken; near the optimum, as the steps shrink, the derivative again. A price
        with no curvature at all gets the gradient step of `_newton_direction`, ``alpha r``;
        while its slack keeps its sign, the next one goes 4x as far as the step it took. Measured
        on the JPL network day: 1,775 rounds against 3,786 (at most 86 in a slot against 446);
        of 200 random ``w = 1`` node problems none left unconverged (11 before); docs/network.md."""
        problem = loop.problem
        H, KH = problem.horizon, loop.K * problem.horizon
        lo_e, hi_e = self.price_box(problem, loop.floor)
        # an EV under node k pays c_k mu_k of its price (at most its price cap): a node's price is
        # at most the span of the energy price over its smallest coefficient
        c = loop.nodes.coeff
        c_min = np.where(c > 0, c, np.inf).min(axis=1, initial=np.inf)
        span = np.where(np.isfinite(c_min), (hi_e - lo_e) / np.where(np.isfinite(c_min), c_min, 1.0), 0.0)
        # a node that carries every EV with coefficient 1 and is no tighter than the station is
        # the station limit again: its price and the energy price would be perfect substitutes
        # (a flat dual along lambda + t, mu - t), so it stays at 0
        every = np.all(loop.nodes.row_coeff == 1.0, axis=1) if problem.n_ev else np.ones(loop.K, dtype=bool)
        same = every[:, None] & (loop.nodes.limit_kw >= problem.p_l_max_kw[None, :])
        lo = np.concatenate([np.full(H, lo_e), np.zeros(KH)])
        hi = np.concatenate([np.full(H, hi_e), np.where(same, 0.0, span[:, None]).ravel()])
        mu_rel = 1e-8
        t_first = 1.0
        alpha = np.full(loop.lam.size, 2.0 * problem.a_c_per_kw2h)
        secant = False  # a step had to be cut back: from then on the secants at the EVs' power limits
        half_step = 0.0  # half the last step's largest price change [c/kWh]
        while not loop.converged and loop.evals < self.max_iter:
            y, g = loop.lam, loop.r
            d, flat = self._active_direction(loop, lo, hi, mu_rel, alpha, half_step if secant else 0.0)
            r_before = g
            if np.all((y[H:] <= 0) & (g[H:] > 0)):
                # no node priced or overloaded: the step moves the energy prices only, along a
                # line, and `_newton`'s line search (regula falsi on the slope, steps beyond 1
                # allowed) takes it as it would without nodes
                slope0 = float(g @ d)
                if not slope0 < 0:
                    break
                best, t = self._line_search(loop, d, slope0, t_first, lo, hi)
                loop.accept(*best, record=False)
                half_step = max(0.5 * float(np.abs(loop.lam - y).max()), half_step * _SECANT_SHRINK)
                t_first = min(1.0, 3.0 * t)
                mu_rel = _damping(mu_rel, t)
                continue
            D = loop.dual(y, loop.fleet, loop.offer)  # the dual values only where Armijo needs them
            accepted, t = self._armijo(loop, d, D, lo, hi)
            if accepted is None:
                # the Newton arc does not descend where the search ends (its entries need not
                # each descend, and the box cuts them unevenly): the projected gradient's arc,
                # on which every price moves against its gradient, once
                accepted, t = self._armijo(loop, np.clip(y - alpha * g, lo, hi) - y, D, lo, hi)
            if accepted is None:
                break
            loop.accept(*accepted, record=False)
            half_step = max(0.5 * float(np.abs(loop.lam - y).max()), half_step * _SECANT_SHRINK)
            secant = secant or t < 0.5
            # a flat price whose slack kept its sign: 4x further than the step it took (t of
            # its alpha; growing alpha itself 4x while Armijo cut every step to almost nothing
            # made that price's step, and so the whole direction, ever longer: a slot stalled)
            same = np.sign(loop.r) == np.sign(r_before)
            alpha = np.where(flat & same, alpha * 4.0 * min(t, 1.0), np.where(flat, alpha * 0.25, alpha))
            alpha = np.clip(alpha, 1e-12, hi - lo)
            mu_rel = min(mu_rel * 10.0 / max(t, 1e-3), 1.0) if t < 0.5 else max(mu_rel * 0.1, 1e-12)

    def _armijo(self, loop: _PriceLoop, d: np.ndarray, D: float, lo: np.ndarray, hi: np.ndarray):
        """Backtracking along the projected arc ``P(y + t d)`` from ``t = 1`` (safeguarded quadratic
        interpolation) until the dual falls by 1e-4 of its first-order prediction; the accepted
        point (prices and responses) and its step, or None where the arc stops descending."""
        y, g = loop.lam, loop.r
        t = 1.0
        residual = loop.residual(y, g)
        rounding = _DUAL_ROUNDING * max(abs(D), 1.0)
        for _ in range(40):
            trial = np.clip(y + t * d, lo, hi)
            pred = float(g @ (trial - y))  # first-order change of D along the arc
            if not pred < 0:
                return None, t
            f_t, o_t, r_t, _ = loop.probe(trial)
            D_t = loop.dual(trial, f_t, o_t)
            # a predicted change within D's rounding cannot be checked on D (the EVs' and the
            # DSO's answers to nearly the same prices differ by 5e-13 to 1e-11 of D): there the
            # trial is taken if it cuts the largest violation
            unseen = -pred <= rounding and loop.residuals[-1] < residual
            if (D_t <= D + 1e-4 * pred or unseen or loop.evals >= self.max_iter
                    or loop.residuals[-1] <= self.tol_kw):
                return (trial, f_t, o_t, r_t, D_t), t
            denom = 2.0 * (D_t - D - pred)
            t_new = -pred * t / denom if denom > 0 else 0.5 * t
            t = float(np.clip(t_new, 0.1 * t, 0.5 * t))
        return None, t

    def _active_direction(self, loop: _PriceLoop, lo, hi, mu_rel: float, alpha: np.ndarray,
                          secant_c_per_kwh: float = 0.0):
        """The Newton direction with Bertsekas's active set: prices that the step would push
        through their bound while their gradient points there too (a node whose slack says its
        price should fall to 0) go to the bound instead, and the others' step is solved again
        without them, so that the projected arc descends; a projected gradient step if it still
        does not. ``secant_c_per_kwh``: the curvature of the EVs' entries at a power limit from
        their secants over that many c/kWh either side (`evsim.agents.ev.EvFleet.secant_response`);
        0: the derivatives."""
        y, g = loop.lam, loop.r
        to_bound = np.zeros(y.size, dtype=bool)
        parts = self._hessian_parts(loop, secant_c_per_kwh)  # one Hessian for the re-solves
        for _ in range(4):
            d, flat = self._newton_direction(loop, lo, hi, mu_rel, alpha, to_bound, parts)
            cross = ~to_bound & (((y + d < lo) & (g > 0)) | ((y + d > hi) & (g < 0)))
            if not cross.any():
                break
            to_bound |= cross
        if not (float(g @ d) < 0 and float(g @ (np.clip(y + d, lo, hi) - y)) < 0):
            d = np.clip(y - alpha * g, lo, hi) - y
        return d, flat

    def _hessian_parts(self, loop: _PriceLoop, secant_c_per_kwh: float = 0.0):
        """The dual Hessian at the loop's point as its diagonal and a function of (rows[, columns])
        that gives a block of it (`_NodeHessian` with node limits, with the secants at the EVs'
        power limits for ``secant_c_per_kwh`` > 0; `_hessian` without node limits)."""
        if loop.K:
            return _NodeHessian(loop, self._dso_jacobian(loop.offer), secant_c_per_kwh).parts()
        Hm = self._hessian(loop)
        Hm = 0.5 * (Hm + Hm.T)

        def block(idx, cols=None):
            return Hm[np.ix_(idx, idx if cols is None else cols)]
        return np.diag(Hm), block

    def _newton_direction(self, loop: _PriceLoop, lo: float, hi: float, mu_rel: float,
                          alpha: np.ndarray, to_bound: np.ndarray | None = None,
                          parts=None) -> tuple[np.ndarray, np.ndarray]:
        """The damped Newton direction on the slots with curvature, a scaled gradient step on the
        flat ones (none on slots held at the price box; ``to_bound``: entries that go to their
        bound); and which slots were flat. ``parts``: the Hessian's (`_hessian_parts`), when the
        caller has them."""
        problem, lam, r, offer = loop.problem, loop.lam, loop.r, loop.offer
        H = problem.horizon
        diag, block = parts if parts is not None else self._hessian_parts(loop)
        scale = max(float(diag.max(initial=0.0)), 1.0 / (2.0 * problem.a_c_per_kw2h))
        held = ((lam <= lo) & (r > 0)) | ((lam >= hi) & (r < 0))
        if to_bound is not None:
            held = held | to_bound
        flat = (diag <= 1e-9 * scale) & ~held
        curved = ~flat & ~held
        d = np.zeros(lam.size)
        rhs = r
        if to_bound is not None and to_bound.any():
            # prices sent to their bound move the others' gradient too (substitutes: an energy
            # price and the congestion price of a node over the same EVs): H_FB d_B
            d[to_bound] = np.where(r > 0, lo, hi)[to_bound] - lam[to_bound]
            tb = np.flatnonzero(to_bound)
            rhs = r.copy()
            rest = np.flatnonzero(curved)
            if rest.size:
                rhs[rest] += block(rest, tb) @ d[tb]
        if np.any(curved):
            idx = np.flatnonzero(curved)
            sub = block(idx) + mu_rel * scale * np.eye(idx.size)
            try:
                d[idx] = -np.linalg.solve(sub, rhs[idx])
            except np.linalg.LinAlgError:
                d[idx] = -rhs[idx] / np.maximum(diag[idx], 1e-12 * scale)
        d[flat] = -alpha[flat] * r[flat]
        if problem.storage is None:
            # a flat slot whose price is on the wrong side of the DSO's marginal cost (the DSO
            # sits at a station limit because of it) jumps to that marginal cost, where the DSO
            # starts to respond; exact for the closed-form DSO, so only without storage
            mc = marginal_cost(problem.a_c_per_kw2h, offer.p_l_kw, problem.b_c_per_kwh)
            lam_e, r_e, d_e = lam[:H], r[:H], d[:H]
            jump = flat[:H] & (((r_e < 0) & (lam_e < mc)) | ((r_e > 0) & (lam_e > mc)))
            d_e[jump] = mc[jump] - lam_e[jump]
        return d, flat

    @staticmethod
    def _dso_jacobian(offer) -> np.ndarray:
        jac = offer.jacobian
        return np.array(jac, dtype=float) if jac.ndim == 2 else np.diag(jac)

    def _line_search(self, loop: _PriceLoop, d: np.ndarray, slope0: float, t: float, lo: float,
                     hi: float) -> tuple[tuple, float]:
        """Minimise the dual along ``d`` (inside the price box) by bracketing and regula falsi on
        its monotone slope; returns the last point evaluated (prices and responses) and its step."""
        lam = loop.lam
        t_lo, s_lo = 0.0, slope0
        t_hi, s_hi = None, None
        best, side = None, 0  # side: the end the last evaluation moved (-1 low, +1 high)
        for _ in range(60):
            trial = np.clip(lam + t * d, lo, hi)
            f_t, o_t, r_t, D_t = loop.probe(trial)
            slope = float(r_t @ d)
            best = (trial, f_t, o_t, r_t, D_t)
            if (abs(slope) <= _LINE_SEARCH_C * abs(slope0) or loop.residuals[-1] <= self.tol_kw
                    or loop.evals >= self.max_iter):
                break
            # Illinois: an end kept twice in a row has its slope halved, so that regula falsi does
            # not creep towards a kink of phi' from one side (tens of evaluations at tight limits)
            if slope < 0:
                t_lo, s_lo = t, slope
                if side == -1 and s_hi is not None:
                    s_hi *= 0.5
                side = -1
                if np.array_equal(trial, np.clip(lam + 2 * t * d, lo, hi)):
                    break  # against the price box: no further to go along d
            else:
                t_hi, s_hi = t, slope
                if side == 1:
                    s_lo *= 0.5
                side = 1
            if t_hi is None:
                t *= 4.0
            else:  # regula falsi on the monotone phi'
                t = t_lo + (t_hi - t_lo) * (-s_lo) / (s_hi - s_lo)
                if not (t_lo < t < t_hi):
                    t = 0.5 * (t_lo + t_hi)
        return best, t

    def _spg(self, loop: _PriceLoop) -> None:
        """Spectral projected gradient on the dual: min D(lambda) s.t. lambda >= floor."""
        problem, floor = loop.problem, loop.floor_v
        gamma = 1e-4
        a_min, a_max = 1e-10, 1e10
        alpha = self._alpha if self._alpha is not None else 2.0 * problem.a_c_per_kw2h
        history = [loop.D]
        while not loop.converged and loop.evals < self.max_iter:
            lam, r, D = loop.lam, loop.r, loop.D
            d = np.maximum(lam - alpha * r, floor) - lam
            gd = float(r @ d)
            if gd >= 0:  # projected step is no descent direction: at a (numerically) optimal point
                break
            f_ref = max(history[-self.bb_memory:])
            t = 1.0
            while True:
                trial = lam + t * d
                f_t, o_t, r_t, D_t = loop.probe(trial)
                if D_t <= f_ref + gamma * t * gd or loop.evals >= self.max_iter or loop.residuals[-1] <= self.tol_kw:
                    break
                # safeguarded quadratic interpolation of the step
                denom = 2.0 * (D_t - D - t * gd)
                t_new = -gd * t * t / denom if denom > 0 else 0.5 * t
                t = float(np.clip(t_new, 0.1 * t, 0.5 * t))
            s = trial - lam
            y = r_t - r
            sy = float(s @ y)
            alpha = float(np.clip(float(s @ s) / sy, a_min, a_max)) if sy > 0 else a_max
            loop.accept(trial, f_t, o_t, r_t, D_t, record=False)
            history.append(loop.D)
        self._alpha = alpha


def _damping(mu_rel: float, t: float) -> float:
    """The next Levenberg-Marquardt damping from the step the line search kept: long steps that
    had to be cut back mean the local model is poor (kinks ahead), full steps that it is good,
    and steps that had to be stretched that it is too damped."""
    if t < 0.5:
        return min(mu_rel * 10.0 / max(t, 1e-3), 1.0)
    return max(mu_rel * (0.1 if t <= 2.0 else 1e-3), 1e-12)


class _PriceLoop:
    """One slot's price loop: the agents, the rounds counted, the traces, the current prices and
    the responses to them, and the stopping rule.

    The prices are one vector ``y``: the energy prices (H) and, with node limits, the K nodes'
    congestion prices after them (``lam`` and ``r`` hold the whole vector and its dual gradient:
    the imbalance, then the nodes' slacks)."""

    def __init__(self, problem: SlotProblem, mech: LagrangianMPC, floor: float):
        self.problem, self.floor = problem, floor
        self.tol_kw, self.gap_tol_rel = mech.tol_kw, mech.gap_tol_rel
        self.dso = DsoAgent(problem)
        self.agents = EvFleet(problem, compiled=mech.compiled_search())
        self.sensitivities = mech.price_rule == "newton"
        self.dso_jacobians = 0  # DSO Jacobians asked for by plain Newton steps (station only)
        self.secant_rounds = 0  # node limits: Newton steps on the EVs' secants (`_projected_newton`)
        self.evals = 0
        self.residuals: list[float] = []
        self.changes: list[float] = []
        self.converged = False
        self.nodes = problem.nodes if problem.has_nodes else None
        self.K = self.nodes.n_nodes if self.nodes is not None else 0
        # bb's line search compares dual values, and so does the node limits' Armijo search, for
        # which the compiled EV search sums them at little cost
        self.values = mech.price_rule == "bb" or (self.K > 0 and self.agents.compiled)
        H = problem.horizon
        self.floor_v = floor if not self.K else np.concatenate([np.full(H, floor), np.zeros(self.K * H)])

    def _node_part(self, y: np.ndarray) -> np.ndarray:
        return y[self.problem.horizon:].reshape(self.K, self.problem.horizon)

    def evaluate(self, lam: np.ndarray):
        """One market round: the EVs' and the DSO's responses to ``lam``, the imbalance, D(lam)."""
        if self.K:
            return self._evaluate_nodes(lam)
        fleet = self.agents.respond(lam, sensitivities=self.sensitivities, value=self.values)
        offer = self.dso.respond(lam)  # the model step needs no DSO Jacobian (`_model_direction`)
        r = offer.p_l_kw - fleet.p_kw.sum(axis=0)
        self.evals += 1
        return fleet, offer, r, fleet.value + offer.value

    def _evaluate_nodes(self, y: np.ndarray):
        H, nodes = self.problem.horizon, self.nodes
        lam, mu = y[:H], self._node_part(y)
        # no node priced: every EV sees the energy price alone (the one-vector water-filling)
        rows = nodes.ev_price(mu) if mu.any() else None
        fleet = self.agents.respond(lam, sensitivities=self.sensitivities, value=self.values, row_price=rows)
        offer = self.dso.respond(lam, jacobian=self.sensitivities)
        slack = nodes.limit_kw - nodes.loads(fleet.p_kw)
        g = np.concatenate([offer.p_l_kw - fleet.p_kw.sum(axis=0), slack.ravel()])
        self.evals += 1
        return fleet, offer, g, fleet.value + offer.value + float(np.sum(mu * nodes.limit_kw))

    def dual(self, y: np.ndarray, fleet, offer) -> float:
        """D(y) from the responses to ``y`` (rate form): from the EVs' value where they reported
        it, else from their curves."""
        nodes = self.nodes
        mu = self._node_part(y)
        if np.isfinite(fleet.value):
            return fleet.value + offer.value + float(np.sum(mu * nodes.limit_kw))
        return (self.agents.value(self.ev_prices(y), fleet.p_kw, fleet.u_kwh) + offer.value
                + float(np.sum(mu * nodes.limit_kw)))

    def ev_prices(self, y: np.ndarray) -> np.ndarray:
        """What the EVs pay at ``y``: the energy price, and with a priced node one row per EV with
        the congestion prices of the nodes above it (`evsim.network.NodeLimits.ev_price`)."""
        H, mu = self.problem.horizon, self._node_part(y)
        return y[None, :H] + self.nodes.ev_price(mu) if mu.any() else y[:H]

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
        """`evaluate` at a trial price vector, recording its residual and its price change from the
        current prices (the iteration traces)."""
        fleet, offer, r, D = self.evaluate(lam)
        self.residuals.append(self.residual(lam, r))
        self.changes.append(float(np.abs(lam - self.lam).max()))
        return fleet, offer, r, D

    def start(self, lam: np.ndarray) -> None:
        self.changes.append(0.0)
        self.accept(lam, *self.evaluate(lam))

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


class _NodeHessian:
    """The dual Hessian in ``(lambda, mu)`` from the agents' reports, per group of EVs with equal
    node coefficients ``C_g = [1; c_g]``: ``sum_g C_g C_g' (x) J_g`` plus the DSO's Jacobian on
    the energy block, with ``J_g = diag(sum_{i in g} s_i / f_i) - sum_{i in g, binding} s_i s_i' /
    S_i`` (`LagrangianMPC._hessian` for one group). `parts` gives its diagonal and a function
    that assembles the block of chosen entries (never the whole ``(1+K)H`` square)."""

    def __init__(self, loop: _PriceLoop, dso_jacobian: np.ndarray, secant_c_per_kwh: float = 0.0):
        fleet, nodes = loop.fleet, loop.nodes
        H = loop.problem.horizon
        G = nodes.coeff.shape[1]
        self.H, self.dso = H, dso_jacobian
        self.C = np.vstack([np.ones(G), nodes.coeff])  # (1 + K, G)
        if secant_c_per_kwh > 0:  # the secants at the EVs' power limits (`_projected_newton`)
            loop.secant_rounds += 1
            fleet = loop.agents.secant_response(fleet, loop.ev_prices(loop.lam), secant_c_per_kwh)
        self.J = loop.agents.group_curvature(fleet)

    def parts(self):
        H, C, J = self.H, self.C, self.J
        diag = ((C * C) @ J[:, np.arange(H), np.arange(H)]).ravel()
        diag[:H] += np.diag(self.dso)

        def block(idx: np.ndarray, cols: np.ndarray | None = None) -> np.ndarray:
            """The Hessian's rows ``idx`` and columns ``cols`` (``idx``: the symmetric block)."""
            square = cols is None
            cols = idx if square else cols
            a, t = idx // H, idx % H
            b, u = cols // H, cols % H
            M = np.einsum("eg,fg,gef->ef", C[a], C[b], J[:, t][:, :, u])
            e0, f0 = np.flatnonzero(a == 0), np.flatnonzero(b == 0)
            if e0.size and f0.size:
                M[np.ix_(e0, f0)] += self.dso[np.ix_(t[e0], u[f0])]
            return 0.5 * (M + M.T) if square else M

        return diag, block


def node_start_prices(problem: SlotProblem, mode: str) -> np.ndarray:
    """The congestion prices a slot's loop starts from, flattened node after node: the previous
    slot's, shifted by one slot as the energy prices (``shift``) or at their first entry
    (``paper``); 0 without a previous slot."""
    nodes = problem.nodes
    K, H = nodes.n_nodes, problem.horizon
    prev = nodes.prev_price_c_per_kwh
    if prev is None or prev.shape[0] != K:
        return np.zeros(K * H)
    if mode == "paper":
        return np.repeat(np.maximum(prev[:, 0], 0.0), H)
    shifted = prev[:, 1:] if prev.shape[1] > 1 else prev
    out = np.concatenate([shifted, np.repeat(shifted[:, -1:], max(H - shifted.shape[1], 0), axis=1)], axis=1)
    return np.maximum(out[:, :H], 0.0).ravel()
