"""The default price rule with node limits: projected Newton in the energy and congestion prices
(`projected_newton`), with an Armijo search along the projected arc.

Once a step has had to be cut below half, the EVs' part of the Hessian takes, for each curve
entry at a power limit, its secant over half the last step's largest price change either side
(at least half the previous span; `evsim.agents.ev.EvFleet.secant_response`) instead of its
derivative, 0. With the ACN drivers' ``w = 1`` an EV's curve goes from full power to none
within 0.87 c/kWh: most entries sit at a limit, the derivatives see no curvature there, and
the Newton step overshoots to the price box, to be cut back by Armijo probe after probe. The
secant is what such an entry moves over a step of the size just taken; near the optimum, as
the steps shrink, the derivative again (docs/network.md).
"""

from __future__ import annotations

import numpy as np

from evsim.mechanisms.lagrangian_mpc.hessian import hessian_parts
from evsim.mechanisms.lagrangian_mpc.loop import PriceLoop
from evsim.mechanisms.lagrangian_mpc.newton import (
    CUT_BACK,
    MU_REL_START,
    SUFFICIENT_DECREASE,
    backtrack,
    damping,
    flat_steps,
    model_step,
    newton_direction,
    price_box,
    secant_span,
    stalled,
)

__all__ = ["projected_newton"]

_ARMIJO_TRIALS = 40  # evaluations along one arc at most (`_armijo`)
_DUAL_ROUNDING = 1e-9  # a change of the dual below this share of it is rounding (`_armijo`)


def projected_newton(loop: PriceLoop):
    """Projected Newton on the dual in ``(lambda, mu)`` (Bertsekas 1982), for node limits.

    The prices at a bound whose gradient pushes them out (a node with slack and no price)
    stay there; on the others the damped Newton direction of `newton_direction`. The step
    follows the projected arc ``P(y + t d)`` (prices kept in `node_price_box`, ``mu >= 0``),
    from ``t = 1``, cut back by safeguarded quadratic interpolation until the dual falls by
    ``1e-4`` of its first-order prediction (Armijo): with inequality prices the active set
    changes along the arc, where the imbalance-only line search of `newton` needs a straight
    line. Once a step has had to be cut below half, the EVs' part of the Hessian takes the
    secants at their power limits (the module docstring). A price with no curvature at all gets
    the gradient step of `newton_direction`, ``alpha r``; while its slack keeps its sign, the
    next one goes 4x as far as the step it took. While no node is priced or overloaded and the
    DSO sits at a station limit in a slot it does not balance, the step is `newton`'s model step
    (`_direction`), which moves the energy prices alone."""
    problem = loop.problem
    H = problem.horizon
    lo, hi = node_price_box(loop)
    mu_rel = MU_REL_START
    alpha = np.full(loop.lam.size, 2.0 * problem.a_c_per_kw2h)
    secant = False  # a step had to be cut back: from then on the secants at the EVs' power limits
    half_step = 0.0  # half the last step's largest price change [c/kWh]
    stuck = False  # the last step moved nothing (`stalled`): the plain step next
    while not loop.converged and loop.evals < loop.max_iter:
        y, g = loop.lam, loop.r
        energy_only = bool(np.all((y[H:] <= 0) & (g[H:] > 0)))  # no node priced or overloaded
        d, flat = yield from _direction(loop, lo, hi, mu_rel, alpha, half_step if secant else 0.0,
                                        model=energy_only and not stuck)
        r_before = g
        D = loop.dual(y, loop.fleet, loop.offer)  # the dual values only where Armijo needs them
        accepted, t = yield from _armijo(loop, d, D, lo, hi)
        if accepted is None:
            # the Newton arc does not descend where the search ends (its entries need not
            # each descend, and the box cuts them unevenly): the projected gradient's arc,
            # on which every price moves against its gradient, once
            accepted, t = yield from _armijo(loop, np.clip(y - alpha * g, lo, hi) - y, D, lo, hi)
        if accepted is None:
            break
        loop.accept(*accepted, record=False)
        stuck = stalled(loop, y, g)
        half_step = secant_span(loop.lam - y, half_step)
        secant = secant or t < CUT_BACK
        alpha = flat_steps(alpha, flat, np.sign(loop.r) == np.sign(r_before), t, lo, hi)
        mu_rel = damping(mu_rel, t)



def _direction(loop: PriceLoop, lo, hi, mu_rel: float, alpha: np.ndarray, secant_c_per_kwh: float, model: bool):
    """The step's direction and its flat prices (a generator: a DSO query's exchange). With
    ``model`` (no node priced or overloaded: the EVs answer the energy prices alone) and the DSO
    at a station limit in a slot it does not balance, `newton`'s model step, the DSO's clearing
    of the EVs' linearised load, which knows the DSO's kinks (from a cold start at the station
    limit the plain step crawls: 270 rounds for 23 EVs under 110 slack nodes); else, or where
    the model step fails, the plain step of `_active_direction`, which needs no exchange with
    the DSO beyond its answer, with storage beyond its Jacobian at the current point (asked for
    here, once a step: a probe the Armijo search rejects needs none)."""
    if model and _dso_at_a_limit(loop):
        d_energy = yield from model_step(loop, float(lo[0]), float(hi[0]), mu_rel)
        if d_energy is not None:
            d = np.zeros(loop.lam.size)
            d[:loop.problem.horizon] = d_energy
            return d, np.zeros(loop.lam.size, dtype=bool)
    yield from loop.ask_dso_jacobian()  # with storage: not in the answers (`PriceLoop._evaluate_nodes`)
    return _active_direction(loop, lo, hi, mu_rel, alpha, secant_c_per_kwh)


def _dso_at_a_limit(loop: PriceLoop) -> bool:
    """The DSO's offer at the station's upper or lower limit (within ``tol_kw``) in a slot it
    does not balance: a kink of the dual on the way, where the plain Newton step overshoots (a
    balanced slot at a limit, such as one without EVs at no power, is not)."""
    pb, p_l, tol = loop.problem, loop.offer.p_l_kw, loop.tol_kw
    at = (p_l >= pb.p_l_max_kw - tol) | (p_l <= pb.p_l_min_kw + tol)
    return bool(np.any(at & (np.abs(loop.r[:pb.horizon]) > tol)))


def node_price_box(loop: PriceLoop) -> tuple[np.ndarray, np.ndarray]:
    """The box of ``(lambda, mu)``: the energy prices in `price_box`; a node's congestion price
    between 0 and the span of the energy price over its smallest coefficient (an EV under node
    k pays ``c_k mu_k`` of its price, at most its price cap); 0 for a node that carries every
    EV with coefficient 1 and is no tighter than the station, which is the station limit again
    (its price and the energy price would be perfect substitutes: a flat dual along
    ``lambda + t, mu - t``), and 0 where a node's limit follows from those of the nodes inside
    it (`evsim.network.NodeLimits.implied`: it cannot bind, and its price would trade against
    theirs along a flat dual; the 20-EV tree of `benchmarks.node_limits` whose transformer is
    rated above its two feeders takes 92 rounds with that price free, 32 with it at 0)."""
    problem = loop.problem
    H, KH = problem.horizon, loop.K * problem.horizon
    lo_e, hi_e = price_box(problem, loop.floor)
    c = loop.nodes.coeff
    c_min = np.where(c > 0, c, np.inf).min(axis=1, initial=np.inf)
    span = np.where(np.isfinite(c_min), (hi_e - lo_e) / np.where(np.isfinite(c_min), c_min, 1.0), 0.0)
    every = np.all(loop.nodes.row_coeff == 1.0, axis=1) if problem.n_ev else np.ones(loop.K, dtype=bool)
    same = every[:, None] & (loop.nodes.limit_kw >= problem.p_l_max_kw[None, :])
    same |= loop.nodes.implied(loop.tol_kw)
    lo = np.concatenate([np.full(H, lo_e), np.zeros(KH)])
    hi = np.concatenate([np.full(H, hi_e), np.where(same, 0.0, span[:, None]).ravel()])
    return lo, hi


def _armijo(loop: PriceLoop, d: np.ndarray, D: float, lo: np.ndarray, hi: np.ndarray):
    """Backtracking along the projected arc ``P(y + t d)`` from ``t = 1`` (`backtrack`) until the
    dual falls by ``SUFFICIENT_DECREASE`` of its first-order prediction; returns (as a generator)
    the accepted point (prices and responses) and its step, or None where the arc stops descending."""
    y, g = loop.lam, loop.r
    t = 1.0
    residual = loop.residual(y, g)
    rounding = _DUAL_ROUNDING * max(abs(D), 1.0)
    for _ in range(_ARMIJO_TRIALS):
        trial = np.clip(y + t * d, lo, hi)
        pred = float(g @ (trial - y))  # first-order change of D along the arc
        if not pred < 0:
            return None, t
        f_t, o_t, r_t, _ = yield from loop.probe(trial)
        D_t = loop.dual(trial, f_t, o_t)
        # a predicted change within D's rounding cannot be checked on D (the EVs' and the
        # DSO's answers to nearly the same prices differ in D's last digits): there the trial
        # is taken if it cuts the largest violation
        unseen = -pred <= rounding and loop.residuals[-1] < residual
        if (D_t <= D + SUFFICIENT_DECREASE * pred or unseen or loop.evals >= loop.max_iter
                or loop.residuals[-1] <= loop.tol_kw):
            return (trial, f_t, o_t, r_t, D_t), t
        t = backtrack(t, pred, D_t, D)
    return None, t


def _active_direction(loop: PriceLoop, lo, hi, mu_rel: float, alpha: np.ndarray,
                      secant_c_per_kwh: float = 0.0):
    """The Newton direction with Bertsekas's active set: prices that the step would push
    through their bound while their gradient points there too (a node whose slack says its
    price should fall to 0) go to the bound instead, and the others' step is solved again
    without them, so that the projected arc descends (where it still does not, `_armijo` finds
    so at its first trial and `projected_newton` takes the projected gradient's arc).
    ``secant_c_per_kwh``: the curvature of the EVs' entries at a power limit from their secants
    over that many c/kWh either side (`evsim.agents.ev.EvFleet.secant_response`); 0: the
    derivatives."""
    y, g = loop.lam, loop.r
    to_bound = np.zeros(y.size, dtype=bool)
    parts = hessian_parts(loop, secant_c_per_kwh)  # one Hessian for the re-solves
    for _ in range(4):
        d, flat = newton_direction(loop, lo, hi, mu_rel, alpha, to_bound, parts)
        cross = ~to_bound & (((y + d < lo) & (g > 0)) | ((y + d > hi) & (g < 0)))
        if not cross.any():
            break
        to_bound |= cross
    return d, flat
