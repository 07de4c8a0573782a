"""The chargers' pilot signal (``scenario.evse``): the currents real hardware can set.

J1772 chargers cannot pilot less than 6 A when on, and some models only a few currents (e.g.
8, 16, 24, 32 A). evsim's world rounds each setpoint down to what the charger can set, after every
other check, so that the station limit and the requests still hold, and counts what it costs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Pilot"]


@dataclass(frozen=True)
class Pilot:
    """What the chargers can set (``scenario.evse``): ``continuous``, any power; ``deadband``,
    nothing between 0 and ``min_kw`` (J1772's minimum current when on); ``steps``, only the powers
    of ``steps_kw`` and 0. The world rounds each setpoint *down* to what the charger can set (never
    more than the mechanism asked: station limit and requests hold), except that an EV whose
    request the lowest current finishes this slot is set to it where the station has room (the
    car stops when full; rounding it to 0 would leave the rest of its request undelivered)."""

    kind: str = "continuous"
    min_kw: float = 0.0
    steps_kw: tuple[float, ...] = ()

    @property
    def lowest_kw(self) -> float:
        """The least a charger can set when on."""
        if self.kind == "deadband":
            return self.min_kw
        if self.kind == "steps":
            return float(min(self.steps_kw))
        return 0.0

    def round_down(self, p_kw: np.ndarray) -> np.ndarray:
        if self.kind == "deadband":
            return np.where(p_kw < self.min_kw * (1 - 1e-12), 0.0, p_kw)
        if self.kind == "steps":
            allowed = np.concatenate([[0.0], np.sort(np.asarray(self.steps_kw, dtype=float))])
            return allowed[np.searchsorted(allowed, p_kw * (1 + 1e-12), side="right") - 1]
        return p_kw
