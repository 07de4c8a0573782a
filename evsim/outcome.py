"""One slot as the world integrated it: what the recorder records and `evsim.metrics` values."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from evsim.comms import CommsSlot
    from evsim.market import SlotDecision, SlotProblem

__all__ = ["SlotOutcome"]


@dataclass(frozen=True)
class SlotOutcome:
    """Slot ``k``: the problem the market was given, its decision, and what happened (raw
    quantities, before any valuation)."""

    k: int
    problem: SlotProblem
    decision: SlotDecision
    rows: np.ndarray  # the session of each of the problem's EVs
    p_kw: np.ndarray  # the setpoints the world applied [kW]
    present: np.ndarray  # the share of the slot each EV charged at its setpoint
    energy_kwh: np.ndarray  # what each EV took [kWh]
    load_kw: float  # the station's mean load over the slot [kW]
    p_s_kw: float  # the storage's power [kW], discharge positive
    x_kwh: float  # the storage's state of charge after the slot [kWh]
    price_c_per_kwh: float  # the slot's energy price, as reported
    wall_s: float  # the mechanism's wall time for the slot, as the world measured it [s]
    n_plugged: int  # EVs plugged in at the slot's start, charging or not
    soc: np.ndarray | None = None  # the EVs' states of charge at the slot's start (battery curves)
    comms: CommsSlot | None = None  # the negotiation in simulated time (comms.clock=simulated)

    @property
    def mean_kw(self) -> np.ndarray:
        """Each EV's mean power over the slot [kW]."""
        return self.p_kw * self.present
