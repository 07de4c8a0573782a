"""How a mechanism negotiates step by step: the protocol between a negotiating mechanism and the
clock that delivers its messages (`evsim.comms`).

A mechanism that clears its slot by a negotiation among agents (`LagrangianMPC`) hands it over as
a `Negotiation`: a generator of the `Exchange` s the aggregator waits for, resumed once each is
answered, and the decision at any point. `negotiate_instantly` answers every exchange at once
(``comms=ideal``: the mechanism's ``clear``); `evsim.comms.SimulatedComms` delivers them on a
clock of simulated time. Like `evsim.market`, nothing here sees SimPy.
"""

from __future__ import annotations

from collections.abc import Generator
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from evsim.market import SlotDecision, SlotProblem

__all__ = ["Exchange", "Heard", "Negotiating", "Negotiation", "negotiate_instantly", "round_traffic"]


def round_traffic(problem: SlotProblem) -> tuple[int, int]:
    """One market round's messages and floats: the price vector (``H`` floats) to each of the ``n``
    EVs and to the DSO, and back each EV's curve over its window and the DSO's offer (``H``)."""
    n, H = problem.n_ev, problem.horizon
    return 2 * (n + 1), H * (n + 1) + int(problem.window.sum()) + H


@dataclass(frozen=True, slots=True)
class Exchange:
    """One exchange of messages that a negotiating aggregator waits for (`Negotiation.steps`).

    Parameters
    ----------
    evs : the message goes to every EV and to the DSO (a price broadcast: each answers its
        response); False: to the DSO alone (a query about its offer)
    confirm : asynchronous mode only: wait for every reply to this message, not for a quorum
        (the round that confirms convergence)
    """

    evs: bool = True
    confirm: bool = False


@dataclass(frozen=True, slots=True, eq=False)
class Heard:
    """Asynchronous mode: the broadcast each agent's latest reply answered, counted from 0 in the
    order of the negotiation's broadcasts (``-1``: nothing heard from it yet).

    Parameters
    ----------
    ev : ``(n_ev,)`` int, in the problem's row order
    dso : the DSO's
    pending : the oldest broadcast a reply to which is still on its way (the last broadcast + 1
        where none is): the replies to older ones that are not held will never be needed
    """

    ev: np.ndarray
    dso: int
    pending: int


class Negotiation(Protocol):
    """One slot's negotiation, step by step, for a clock that delivers its messages
    (`evsim.comms`).

    ``steps()`` is a generator: it yields each `Exchange` the aggregator waits for and resumes
    once it is answered, with ``None`` in synchronous mode (every recipient answered) or a
    `Heard` in asynchronous mode; it returns when the aggregator stops. `decision` is what the
    world applies at any point: the last iterate the aggregator accepted (``converged`` in its
    diagnostics only if it stopped converged), or None before the first one."""

    def steps(self) -> Generator[Exchange, Heard | None, None]: ...

    def decision(self) -> SlotDecision | None: ...


@runtime_checkable
class Negotiating(Protocol):
    """A mechanism whose clearing is a negotiation among agents: besides ``clear`` (the whole
    negotiation at once), ``negotiation(problem, asynchronous)`` returns it step by step."""

    name: str

    def clear(self, problem: SlotProblem) -> SlotDecision: ...

    def negotiation(self, problem: SlotProblem, asynchronous: bool = False) -> Negotiation: ...


def negotiate_instantly(negotiation: Negotiation) -> SlotDecision:
    """Every exchange answered at once (``comms=ideal``): the negotiation's decision."""
    for _ in negotiation.steps():
        pass
    decision = negotiation.decision()
    if decision is None:
        raise RuntimeError("a negotiation answered at once ended without an iterate")
    return decision
