"""The asynchronous price loop (``comms.update_mode=asynchronous``, `evsim.comms`): the aggregator does
not wait for every reply; it steps the prices with the replies it has, each agent counting with
its latest one, which may answer an older broadcast.

The step is the paper's projected gradient, ``y <- max(y - step_size * g, floor)`` with ``g`` the
imbalance (and, with node limits, the nodes' slacks) of the held replies: a gradient method
converges on delayed gradients when its step is small enough for the delays (Bertsekas &
Tsitsiklis, *Parallel and Distributed Computation*, 1989, Section 7.5), where Newton's line search
needs every agent's answer to the same trial price, which is synchronous mode. Once the held
replies meet the stopping rule's imbalance, the aggregator broadcasts the prices once more and
waits for every reply (``Exchange(confirm=True)``): the slot is converged only on a consistent
round, every agent's reply to the same prices, by the loop's own stopping rule
(`PriceLoop.done`); where some reply is lost even so, it goes on with the replies it holds.
"""

from __future__ import annotations

import numpy as np

from evsim.agents.dso import DsoResponse
from evsim.agents.fleet_response import FleetResponse
from evsim.mechanisms.lagrangian_mpc.gradient import gradient_step
from evsim.mechanisms.lagrangian_mpc.loop import PriceLoop
from evsim.negotiation import Exchange, Heard

__all__ = ["asynchronous_gradient", "held_replies"]


def asynchronous_gradient(loop: PriceLoop, start: np.ndarray, step_size: float):
    """The loop from the prices ``start`` (a generator of the broadcasts' exchanges; resumed with
    `Heard`, or None where every reply arrived)."""
    y, generation = start, 0
    answers: dict[int, tuple[FleetResponse, DsoResponse]] = {}
    confirm = False
    while True:
        heard = yield Exchange(confirm=confirm)
        # every agent answers broadcast `generation` as it would at once; `heard` says which of
        # those answers (and of the earlier ones) the aggregator holds
        fleet, offer, r, D = loop.evaluate(y)
        answers[generation] = fleet, offer
        loop.note_change(y)
        if heard is None or _all_heard(heard, generation):
            loop.accept(y, fleet, offer, r, D)  # a consistent round: the stopping rule decides
            if loop.converged:
                return
            confirm = False
        else:
            fleet_h, offer_h = held_replies(loop, heard, answers)
            loop.accept(y, fleet_h, offer_h, _gradient(loop, fleet_h, offer_h), np.nan)
            # the held replies meet the imbalance: confirm on a round that every agent answers
            confirm = loop.residuals[-1] <= loop.tol_kw
            loop.converged = False
            # the answers still needed: those held, and those whose replies may still arrive
            held = {int(g) for g in np.unique(heard.ev)} | {heard.dso}
            for g in [g for g in answers if g < heard.pending and g not in held]:
                del answers[g]
        if loop.evals >= loop.max_iter:
            return
        if not confirm:
            y = gradient_step(loop, step_size)
        generation += 1


def _all_heard(heard: Heard, generation: int) -> bool:
    return heard.dso == generation and bool(np.all(heard.ev == generation))


def held_replies(loop: PriceLoop, heard: Heard,
                 answers: dict[int, tuple[FleetResponse, DsoResponse]]) -> tuple[FleetResponse, DsoResponse]:
    """Each agent's latest reply the aggregator holds (`Heard`), as one fleet response and one
    DSO offer: an EV not heard from yet draws nothing and leaves its request unmet, a DSO not
    heard from yet offers nothing."""
    problem = loop.problem
    n, H = problem.n_ev, problem.horizon
    p = np.zeros((n, H))
    u = problem.e_kwh.astype(float).copy()
    nu = np.full(n, np.inf)
    for g in np.unique(heard.ev[heard.ev >= 0]):
        rows = heard.ev == g
        fleet = answers[int(g)][0]
        p[rows], u[rows], nu[rows] = fleet.p_kw[rows], fleet.u_kwh[rows], fleet.nu[rows]
    fleet_h = FleetResponse(p_kw=p, load_kw=p.sum(axis=0), u_kwh=u, nu=nu, value=np.nan, root_iterations=0)
    if heard.dso >= 0:
        offer_h = answers[heard.dso][1]
    else:
        offer_h = DsoResponse(p_l_kw=np.zeros(H), p_s_kw=np.zeros(H), value=np.nan)
    return fleet_h, offer_h


def _gradient(loop: PriceLoop, fleet: FleetResponse, offer: DsoResponse) -> np.ndarray:
    """The dual gradient of the held replies: the imbalance, then the nodes' slacks."""
    r = offer.p_l_kw - fleet.load_kw
    if not loop.K:
        return r
    return np.concatenate([r, (loop.nodes.limit_kw - loop.nodes.loads(fleet.p_kw)).ravel()])
