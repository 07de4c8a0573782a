"""The default price rule (``price_rule=newton``) without node limits: a Newton step on the dual
(the DSO's answer to the EVs' linearised load, `model_direction`, or the plain damped Newton
step, `newton_direction`) with a line minimisation on the dual's monotone slope
(`line_search`), inside a box that contains an optimal price vector (`price_box`)."""

from __future__ import annotations

import numpy as np

from evsim.formulation import price_cap
from evsim.market import SlotProblem
from evsim.mechanisms.lagrangian_mpc.hessian import hessian_parts
from evsim.mechanisms.lagrangian_mpc.loop import PriceLoop
from evsim.negotiation import Exchange

__all__ = ["CUT_BACK", "MU_REL_START", "backtrack", "damping", "flat_steps",
           "line_search", "model_direction", "model_step", "newton", "newton_direction", "plain_direction", "price_box",
           "secant_span", "stalled"]

# the line search along a Newton direction stops once |phi'(t)| <= _LINE_SEARCH_C |phi'(0)|
_LINE_SEARCH_C = 0.7
_MODEL_COSINE = 1e-3  # least cosine between a model step and -r (`model_direction`)
# a step that moves no price by more than _STALL_STEP_C_PER_KWH and leaves the largest imbalance
# above _STALL of what it was: the next step is the plain Newton step
_STALL, _STALL_STEP_C_PER_KWH = 0.99, 1e-6
# the line search: at most this many evaluations; before the bracket has an upper end each
# trial goes this much further than the last
_LINE_TRIALS, _BRACKET_GROWTH = 60, 4.0
# a change of the dual over a bracket within this share of it from a straight slope's is
# rounding (`_kinked_zero`)
_KINK_ROUNDING = 1e-9
# a step the search kept below this share of the full one was cut back (`damping`, the secants)
CUT_BACK = 0.5
# the Levenberg-Marquardt damping, relative to the largest curvature: its first value, its bounds,
# and after a step: grown by this over the step (one cut back), shrunk by these (a full step; one
# stretched beyond _STRETCHED)
MU_REL_START, _MU_REL_MIN, _MU_REL_MAX = 1e-8, 1e-12, 1.0
_DAMPING_UP, _DAMPING_DOWN, _DAMPING_DOWN_STRETCHED, _STRETCHED = 10.0, 0.1, 1e-3, 2.0
_T_MIN = 1e-3  # the least step `damping` divides by
# the prices with no curvature (`flat_steps`): their gradient step goes this many times as far as
# the step taken while their imbalance keeps its sign, comes back by this after an overshoot, and
# is at least _ALPHA_MIN
_FLAT_GROWTH, _FLAT_BACK, _ALPHA_MIN = 4.0, 0.25, 1e-12
# a slot is flat where its curvature is at most this share of the largest one; where the Newton
# system is singular each slot's step divides by its curvature, at least _CURVATURE_MIN of it
_FLAT_CURVATURE, _CURVATURE_MIN = 1e-9, 1e-12
# Armijo's sufficient decrease (a share of the first-order prediction) and the interpolated
# step's bounds (shares of the last trial step) in `backtrack`
SUFFICIENT_DECREASE, _BACKTRACK_MIN, _BACKTRACK_MAX = 1e-4, 0.1, 0.5
_MODEL_DAMPING = 1e-6  # least damping of the EVs' curvature in the model step (`model_direction`)
# the EVs' secants (`secant_span`) span half the last step's largest price change, and at least
# this share of the previous span: one step cut back to almost nothing does not bring back the
# derivative's missing curvature, whose step the cut was for
SECANT_SHRINK = 0.5


def price_box(problem: SlotProblem, floor: float) -> tuple[float, float]:
    """A box that contains an optimal price vector. At a price above every EV's price cap
    (`evsim.formulation.price_cap`, plus its early value) no EV draws more than its least
    power, so the station takes at most ``G = max(p_l_min, sum_i p_min_i)`` from the DSO, and
    the storage moves the DSO's draw ``g`` by at most its power range: where the station draws
    between its limits the price is the DSO's marginal cost ``2 a g + b``, at most ``2 a (G +
    storage range) + b`` above the caps; where it is at its upper limit the price is what the
    EVs bid for the last kW, at most their cap. At its lower limit any price up to the
    marginal cost clears the slot, bounded on the range of ``g``; and where the storage must
    discharge through the station (no export) more than the EVs can take, the price falls to
    what its penalty makes that power worth, at most ``2 rho capacity delta dt H`` per kW below."""
    st = problem.storage
    storage_span = abs(st.p_min_kw) + abs(st.p_max_kw) if st else 0.0
    g_span = float(np.max(problem.p_l_max_kw)) + storage_span
    g_priced_out = max(float(np.max(problem.p_l_min_kw)), float(np.sum(problem.p_min_kw))) + storage_span
    ev_max = float(np.max(price_cap(problem.pi_c_per_kwh, problem.eta, problem.w), initial=0.0))
    if problem.early_value_c_per_kwh is not None:  # an EV pays up to its early value more
        ev_max += float(np.max(problem.early_value_c_per_kwh * problem.eta[:, None], initial=0.0))
    pi_eta = problem.pi_c_per_kwh * float(np.max(problem.eta, initial=1.0))
    b_max = float(np.max(problem.b_c_per_kwh))
    hi = max(ev_max, 2 * problem.a_c_per_kw2h * g_priced_out + b_max) + 1.0
    dump = 2.0 * st.rho * st.capacity_kwh * st.delta * problem.dt_h * problem.horizon if st else 0.0
    lo = floor if np.isfinite(floor) else (float(np.min(problem.b_c_per_kwh)) - 2 * problem.a_c_per_kw2h * g_span
                                           - pi_eta - dump - 1.0)
    return lo, hi


def newton(loop: PriceLoop):
    """Projected Newton on the dual, with a line minimisation along the Newton direction.

    The line search keeps a step by the imbalance (the dual gradient): ``phi'(t) = r(lambda + t d)
    . d`` is non-decreasing in t, so the minimiser along d is bracketed by expansion from the
    full step and found by interpolation (`_kinked_zero`) until ``|phi'(t)| <= 0.7 |phi'(0)|``.
    Near the optimum the full step passes at once. The direction is the DSO's answer to the EVs'
    linearised load (`model_direction`); where that fails, the plain Newton step, in which slots where no
    agent responds to its price (every EV at a power limit, the DSO at a station limit) have
    no curvature and get the gradient, scaled by the expansion. Once a step has had to be cut
    below half, a slot in which every EV's entry sits at a power limit takes the EVs' secants
    over the last step's span (`secant_span`) in the model. Prices stay in `price_box`, which
    contains an optimal price vector.
    """
    problem = loop.problem
    lo, hi = price_box(problem, loop.floor)
    mu_rel = MU_REL_START  # Levenberg-Marquardt damping, relative to the largest curvature
    alpha = np.full(problem.horizon, 2.0 * problem.a_c_per_kw2h)  # gradient steps of flat slots
    stuck = False
    secant, span = False, 0.0  # a step was cut back: the secants in the slots with no curvature
    while not loop.converged and loop.evals < loop.max_iter:
        d, flat = yield from model_direction(loop, lo, hi, mu_rel, alpha, plain=stuck,
                                             secant_c_per_kwh=span if secant else 0.0)
        r_before, lam_before = loop.r, loop.lam
        slope0 = float(loop.r @ d)
        if not slope0 < 0:
            break
        best, t = yield from line_search(loop, d, slope0, lo, hi)
        loop.accept(*best, record=False)  # the line search recorded its points
        stuck = stalled(loop, lam_before, r_before)  # a model step that moved nothing
        span = secant_span(loop.lam - lam_before, span)
        secant = secant or t < CUT_BACK
        alpha = flat_steps(alpha, flat, np.sign(loop.r) == np.sign(r_before), t, lo, hi)
        mu_rel = damping(mu_rel, t)


def secant_span(step: np.ndarray, span: float) -> float:
    """The half width [c/kWh] of the EVs' secants after a price step ``step``: half its largest
    price change, at least ``SECANT_SHRINK`` of the last ``span``."""
    return max(0.5 * float(np.abs(step).max(initial=0.0)), span * SECANT_SHRINK)


def model_direction(loop: PriceLoop, lo: float, hi: float, mu_rel: float,
                     alpha: np.ndarray, plain: bool = False, secant_c_per_kwh: float = 0.0):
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
    `newton_direction` (and with ``plain``: the last model step did not move the imbalance).
    ``secant_c_per_kwh``: `model_step`'s. Returns (as a generator: the DSO queries' exchanges)
    the step and the flat slots (none for a model step)."""
    if not plain:
        d = yield from model_step(loop, lo, hi, mu_rel, secant_c_per_kwh)
        if d is not None:
            return d, np.zeros(loop.problem.horizon, dtype=bool)
    return (yield from plain_direction(loop, lo, hi, mu_rel, alpha))


def model_step(loop: PriceLoop, lo, hi, mu_rel: float, secant_c_per_kwh: float = 0.0):
    """`model_direction`'s step on the energy prices (the first H entries of the loop's prices;
    with node limits, while no node is priced: the EVs answer the energy prices alone), or None
    where the DSO's solve fails or the step does not descend (a generator: the DSO query's
    exchange). ``lo``, ``hi``: the energy prices' box. ``secant_c_per_kwh`` > 0: in the slots
    where the EVs report no curvature (every entry at a power limit, at most ``_FLAT_CURVATURE``
    of the largest), their secants over that many c/kWh either side
    (`evsim.agents.ev.EvFleet.secant_response`). With the DSO at a station limit there too the
    model is flat in such a slot and its step goes to the price box's end; the secant is what
    the EVs' entries move over a step of the size just taken."""
    problem, fleet, offer = loop.problem, loop.fleet, loop.offer
    H = problem.horizon
    lam, r = loop.lam[:H], loop.r[:H]
    scale = max(float(fleet.sens_price.max(initial=0.0)), 1.0 / (2.0 * problem.a_c_per_kw2h))
    if secant_c_per_kwh > 0:
        no_curvature = fleet.sens_price <= _FLAT_CURVATURE * scale
        if no_curvature.any():
            loop.secant_rounds += 1
            fleet = loop.agents.secant_response(fleet, lam, secant_c_per_kwh, slots=no_curvature)
    M = loop.agents.add_curvature(np.zeros((H, H)), fleet)
    M = 0.5 * (M + M.T)
    M.flat[::H + 1] += max(mu_rel, _MODEL_DAMPING) * scale
    yield Exchange(evs=False)  # the EVs' load and curvature to the DSO, its clearing prices back
    x = loop.dso.clearing_prices(lam, offer.p_l_kw - r, M, lo, hi)
    if x is None:
        return None
    d = x - lam
    # near the optimum the DSO's answer is only as accurate as its solver: a step at right
    # angles to the imbalance is noise
    if float(r @ d) < -_MODEL_COSINE * float(np.linalg.norm(r) * np.linalg.norm(d)):
        return d
    return None


def stalled(loop: PriceLoop, lam_before: np.ndarray, r_before: np.ndarray) -> bool:
    """The step just taken moved no price by more than 1e-6 c/kWh and left the largest imbalance
    above 0.99 of what it was: the DSO's clearing solve is only as accurate as its tolerance, and
    the next step is the plain one."""
    return (float(np.abs(loop.lam - lam_before).max()) <= _STALL_STEP_C_PER_KWH
            and float(np.abs(loop.r).max()) > _STALL * float(np.abs(r_before).max()))


def plain_direction(loop: PriceLoop, lo: float, hi: float, mu_rel: float, alpha: np.ndarray):
    """The plain Newton step of `newton_direction`, the DSO's Jacobian asked for first (a generator:
    that query's exchange)."""
    yield from loop.ask_dso_jacobian()
    return newton_direction(loop, lo, hi, mu_rel, alpha)


def newton_direction(loop: PriceLoop, lo: float, hi: float, mu_rel: float,
                      alpha: np.ndarray, to_bound: np.ndarray | None = None,
                      parts=None) -> tuple[np.ndarray, np.ndarray]:
    """The damped Newton direction on the slots with curvature, a scaled gradient step on the
    flat ones (none on slots held at the price box; ``to_bound``: entries that go to their
    bound); and which slots were flat. ``parts``: the Hessian's (`hessian_parts`), when the
    caller has them."""
    problem, lam, r = loop.problem, loop.lam, loop.r
    diag, block, solve = parts if parts is not None else hessian_parts(loop)
    scale = max(float(diag.max(initial=0.0)), 1.0 / (2.0 * problem.a_c_per_kw2h))
    held = ((lam <= lo) & (r > 0)) | ((lam >= hi) & (r < 0))
    if to_bound is not None:
        held = held | to_bound
    flat = (diag <= _FLAT_CURVATURE * scale) & ~held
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
        x = solve(idx, rhs[idx], mu_rel * scale) if solve is not None else None
        if x is not None:
            d[idx] = -x
        else:
            try:
                d[idx] = -np.linalg.solve(block(idx) + mu_rel * scale * np.eye(idx.size), rhs[idx])
            except np.linalg.LinAlgError:
                d[idx] = -rhs[idx] / np.maximum(diag[idx], _CURVATURE_MIN * scale)
    d[flat] = -alpha[flat] * r[flat]
    return d, flat


def line_search(loop: PriceLoop, d: np.ndarray, slope0: float, lo: float, hi: float):
    """Minimise the dual along ``d`` (inside the price box) from the full step, by bracketing
    and interpolation on its monotone slope; returns (as a generator) the last point evaluated
    (prices and responses) and its step. Once the minimum is bracketed, the next trial is
    `_kinked_zero`'s, from the slopes and the dual values at the bracket's ends (which the
    search asks for only then)."""
    lam = loop.lam
    t = 1.0
    ends = _Bracket(loop, slope0)
    best: tuple = ()
    side = 0  # the end the last evaluation moved (-1 low, +1 high)
    for _ in range(_LINE_TRIALS):
        trial = np.clip(lam + t * d, lo, hi)
        f_t, o_t, r_t, D_t = yield from loop.probe(trial)
        slope = float(r_t @ d)
        best = (trial, f_t, o_t, r_t, D_t)
        if (abs(slope) <= _LINE_SEARCH_C * abs(slope0) or loop.residuals[-1] <= loop.tol_kw
                or loop.evals >= loop.max_iter):
            break
        again = side == (-1 if slope < 0 else 1)  # the same end moves as the last time
        side = -1 if slope < 0 else 1
        # the slope of the dual along the path the box makes of the line (a clipped price stays)
        ends.move(side, t, float(r_t @ np.where(trial == lam + t * d, d, 0.0)), [trial, f_t, o_t, D_t])
        if side < 0 and np.array_equal(trial, np.clip(lam + 2 * t * d, lo, hi)):
            break  # against the price box: no further to go along d
        if ends.t_hi is None:
            t *= _BRACKET_GROWTH
            continue
        t = ends.next_trial(toward=side if again else 0)
    return best, t


class _Bracket:
    """The ends of `line_search`'s bracket: their steps, the dual's slopes there and the points
    ``[prices, fleet, offer, D]``, whose dual values are computed when asked (the EVs' values
    cost a pass over their curves where the round did not report them)."""

    def __init__(self, loop: PriceLoop, slope0: float):
        self.loop = loop
        self.t_lo, self.s_lo, self.lo = 0.0, slope0, [loop.lam, loop.fleet, loop.offer, loop.D]
        self.t_hi: float | None = None
        self.s_hi, self.hi = 0.0, [loop.lam, loop.fleet, loop.offer, loop.D]  # (set with t_hi)

    def move(self, side: int, t: float, slope: float, point: list) -> None:
        if side < 0:
            self.t_lo, self.s_lo, self.lo = t, slope, point
        else:
            self.t_hi, self.s_hi, self.hi = t, slope, point

    def _phi(self, point: list) -> float:
        if not np.isfinite(point[3]):  # every agent's objective at that round's prices (`PriceLoop.value_reports`)
            self.loop.value_reports += 1
            point[3] = self.loop.dual(*point[:3])
        return point[3]

    def next_trial(self, toward: int) -> float:
        """`_kinked_zero`'s step, where the dual's change says more than rounding; else regula
        falsi's; the middle of the bracket where either falls outside it."""
        t_lo, s_lo, s_hi = self.t_lo, self.s_lo, self.s_hi
        if self.t_hi is None:
            raise RuntimeError("the bracket has no upper end yet")
        t_hi = self.t_hi
        t = None
        if s_lo < 0 < s_hi:
            t = _kinked_zero(t_lo, s_lo, self._phi(self.lo), t_hi, s_hi, self._phi(self.hi), toward)
            if t is None:
                t = t_lo + (t_hi - t_lo) * (-s_lo) / (s_hi - s_lo)
        return t if t is not None and t_lo < t < t_hi else 0.5 * (t_lo + t_hi)


def _kinked_zero(t_lo: float, s_lo: float, phi_lo: float, t_hi: float, s_hi: float, phi_hi: float,
                 toward: int = 0) -> float | None:
    """The next trial step inside a bracket of the dual's minimum along a line, from the slopes
    ``s_lo < 0 < s_hi`` and the dual values at its ends: the zero of the slope phi' that is
    constant at one end and straight over the rest, with the integral ``phi_hi - phi_lo`` (one
    kink; exact for a quadratic phi, where it is regula falsi's point). With the EVs' curves at
    their power limits up to a price and steep beyond it, phi' is flat and then a wall, along
    whose flat part regula falsi creeps (on a tight station limit, the first search of a cold
    start took 10 rounds that way and takes 2 this way). The trial is kept in
    `_minimum_bounds`; ``toward`` (+1 / -1: the same end moved twice in a row): at least the
    middle of those bounds, towards the end that did not move. None where the integral is
    rounding (`_KINK_ROUNDING` of the dual): the caller's regula falsi then."""
    L, delta = t_hi - t_lo, phi_hi - phi_lo
    straight = 0.5 * (s_lo + s_hi) * L  # the integral of a straight phi'
    if abs(delta - straight) <= _KINK_ROUNDING * max(abs(phi_lo), abs(phi_hi), 1.0):
        return None
    share = -s_lo / (s_hi - s_lo)  # where a straight phi' crosses 0, as a share of its span
    if delta < straight:  # flat at s_lo up to the kink, then straight
        kink = t_lo + min(max((straight - delta) / (0.5 * (s_hi - s_lo)), 0.0), L)
        t = kink + (t_hi - kink) * share
    else:  # straight up to the kink, then flat at s_hi
        t = t_lo + min(max((delta - s_hi * L) / (0.5 * (s_lo - s_hi)), 0.0), L) * share
    lo_t, hi_t = _minimum_bounds(t_lo, s_lo, t_hi, s_hi, delta)
    if not lo_t < hi_t:
        return t
    t = min(max(t, lo_t), hi_t)
    middle = 0.5 * (lo_t + hi_t)
    return max(t, middle) if toward < 0 else min(t, middle) if toward > 0 else t


def _minimum_bounds(t_lo: float, s_lo: float, t_hi: float, s_hi: float, delta: float) -> tuple[float, float]:
    """Where the minimum of a convex phi lies within the bracket ``[t_lo, t_hi]``, given its slopes
    ``s_lo < 0 < s_hi`` at the ends and its change ``delta`` over it: phi' is at least ``s_lo``
    before the minimum and at most ``s_hi`` after it, so the minimum lies beyond ``t_lo + delta /
    s_lo`` where phi fell, and short of ``t_hi - delta / s_hi`` where it rose."""
    lo_t = t_lo + delta / s_lo if delta < 0 else t_lo
    hi_t = t_hi - delta / s_hi if delta > 0 else t_hi
    return max(lo_t, t_lo), min(hi_t, t_hi)


def flat_steps(alpha: np.ndarray, flat: np.ndarray, same: np.ndarray, t: float, lo, hi) -> np.ndarray:
    """The next gradient steps ``alpha`` of the prices with no curvature (``flat``, whose Newton
    step is ``-alpha r``) after a step ``t`` along the direction: one whose imbalance (or slack)
    kept its sign (``same``) is still short of the next kink and goes 4x as far as the step it
    took, ``4 min(t, 1) alpha``; one that overshot comes back with a quarter; each kept in
    ``[1e-12, hi - lo]``."""
    grow = _FLAT_GROWTH * min(t, 1.0)
    return np.clip(np.where(flat & same, alpha * grow, np.where(flat, alpha * _FLAT_BACK, alpha)), _ALPHA_MIN, hi - lo)


def damping(mu_rel: float, t: float) -> float:
    """The next Levenberg-Marquardt damping from the step the line search kept: long steps that
    had to be cut back mean the local model is poor (kinks ahead), full steps that it is good,
    and steps that had to be stretched that it is too damped."""
    if t < CUT_BACK:
        return min(mu_rel * _DAMPING_UP / max(t, _T_MIN), _MU_REL_MAX)
    return max(mu_rel * (_DAMPING_DOWN if t <= _STRETCHED else _DAMPING_DOWN_STRETCHED), _MU_REL_MIN)


def backtrack(t: float, pred: float, D_t: float, D: float) -> float:
    """Armijo's next trial step after ``t`` failed: the minimiser of the quadratic through the
    dual ``D`` at 0, its first-order change ``pred`` over the step (a descent: < 0) and ``D_t`` at
    ``t``, kept within [0.1, 0.5] of ``t`` (half of ``t`` where the quadratic has no minimum)."""
    denom = 2.0 * (D_t - D - pred)
    t_new = -pred * t / denom if denom > 0 else _BACKTRACK_MAX * t
    return float(np.clip(t_new, _BACKTRACK_MIN * t, _BACKTRACK_MAX * t))
