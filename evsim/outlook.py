"""The seam between the world and what the market is told (`evsim.information`).

The world asks an `InformationModel` how the plugged-in EVs of each slot are to be planned and
builds the slot problem from its answer, an `Outlook`; it never holds a departure model of its
own. Both live here, apart from the models, so that the world imports neither the models nor the
departure statistics they learn.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from evsim.market import SlotProblem

__all__ = ["InformationModel", "Outlook"]


@dataclass(frozen=True, slots=True, eq=False)
class Outlook:
    """What the market is told about the EVs of one slot problem (an `InformationModel`'s answer):
    the fields of `SlotProblem` of the same names, row for row, and how many of the EVs had their
    departure re-estimated (they were past their announced departure)."""

    horizon: int
    window: np.ndarray  # (n_ev,) slots planned, <= horizon
    last_fraction: np.ndarray  # (n_ev,) share of the window's last slot
    early_value_c_per_kwh: np.ndarray | None = None  # (n_ev, horizon)
    unmet_weight: np.ndarray | None = None  # (n_ev,)
    overstay_reestimates: int = 0
    window_start: np.ndarray | None = None  # (n_ev,) first slot each EV may draw in; None: 0 for all


@runtime_checkable
class InformationModel(Protocol):
    """What the market is told (`evsim.information`): the world asks, it never simulates.

    ``start(scenario)`` binds it to a run before the first slot; ``departed(rows, leave_min)``
    tells it which sessions have left since the last slot and when; ``plan(k, rows)`` answers
    how the EVs of ``rows`` (session rows, plugged in with energy to charge) are planned at slot
    ``k``; ``revise(problem)`` returns the slot problem as the market is told it (the world's
    limits and prices, or a forecast's). Optionally ``arrivals(k)``: the sessions still to come
    that are to be planned at slot ``k`` too (their rows follow the plugged-in ones' in
    ``plan``'s ``rows``, and its `Outlook` gives their ``window_start``).
    """

    def start(self, scenario: Any) -> None: ...

    def departed(self, rows: np.ndarray, leave_min: np.ndarray) -> None: ...

    def plan(self, k: int, rows: np.ndarray) -> Outlook: ...

    def revise(self, problem: SlotProblem) -> SlotProblem: ...
