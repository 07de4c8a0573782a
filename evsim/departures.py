"""Departure risk: how long a plugged-in EV will really stay, learned from sessions that ended.

Drivers announce a departure; they leave earlier or later than that (on ACN-Data weeks, 88 of
318 JPL sessions left before their estimate and 195 after). `DepartureModel` keeps the
*overrun* ``D = actual - announced`` [min] of every session that has ended before the simulated
time (the sessions of the data file that ended before the run starts, then each session of the
run as it leaves) and answers, for EVs still plugged in at time ``t`` with announced departures
``A``:

- ``survival``: the probability that each is still plugged in at ``t + offset``, given that it is
  at ``t``: ``S = Fbar(t + offset - A) / Fbar(t - A)`` with ``Fbar`` the empirical survival
  function of ``D`` (the overrun already seen conditions the estimate);
- ``reestimate``: for an EV already past its announced departure, the median of its remaining
  stay under the same conditional distribution (never the real departure).

It never sees a session's departure before that session has left. Without history (the first
sessions of a run with no earlier data) it trusts the announcements: ``S = 1`` up to ``A``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["DepartureModel", "DEPARTURE_RISKS"]

DEPARTURE_RISKS = ("survival", "none")


class DepartureModel:
    """Empirical distribution of departure overruns, growing as sessions end (see the module)."""

    def __init__(self, overrun_min=(), min_history: int = 20):
        self._d = np.sort(np.asarray(overrun_min, dtype=np.float64))
        self.min_history = int(min_history)

    @property
    def n(self) -> int:
        return int(self._d.size)

    def add(self, overrun_min) -> None:
        """Sessions that have just ended: their overruns join the history."""
        new = np.asarray(overrun_min, dtype=np.float64).ravel()
        if new.size:
            self._d = np.sort(np.concatenate([self._d, new]))

    def _fbar(self, x: np.ndarray) -> np.ndarray:
        """Share of the history with an overrun strictly above ``x``."""
        return (self._d.size - np.searchsorted(self._d, x, side="right")) / self._d.size

    def trusted(self) -> bool:
        return self._d.size >= self.min_history

    def survival(self, elapsed_min: np.ndarray, offsets_min: np.ndarray) -> np.ndarray:
        """``(n, H)`` probability that each EV is still plugged in ``offsets_min`` from now, given
        that it is now; ``elapsed_min = now - announced`` (negative before the announcement)."""
        e = np.asarray(elapsed_min, dtype=np.float64)[:, None]
        off = np.asarray(offsets_min, dtype=np.float64)
        if not self.trusted():
            return np.where(e + off[None, :] < 0, 1.0, 0.0) if off.size else np.zeros((e.shape[0], 0))
        now = self._fbar(e)
        later = self._fbar(e + off[None, :])
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(now > 0, later / now, 0.0)
        return np.clip(s, 0.0, 1.0)

    def remaining(self, elapsed_min: np.ndarray, stay_probability: float, floor_min: float) -> np.ndarray:
        """How much longer [min] each EV stays with probability ``stay_probability``, given that it
        is still here ``elapsed_min`` after its announcement (0.5: the median remaining stay), at
        least ``floor_min``; ``nan`` where there is no history to tell."""
        e = np.asarray(elapsed_min, dtype=np.float64)
        if not self.trusted():
            return np.full(e.shape, np.nan)
        # P(D > e + r | D > e) = q: e + r is the order statistic that leaves a share q above it
        above = self._d.size - np.searchsorted(self._d, e, side="right")
        keep = np.floor(stay_probability * above).astype(np.int64)  # values kept above e + r
        idx = self._d.size - 1 - keep
        rem = np.where(above > 0, self._d[np.clip(idx, 0, self._d.size - 1)] - e, np.nan)
        return np.maximum(rem, floor_min)

    def reestimate(self, elapsed_min: np.ndarray, floor_min: float) -> np.ndarray:
        """The median remaining stay [min] of EVs past their announced departure, at least
        ``floor_min`` (without enough history: ``floor_min``)."""
        rem = self.remaining(elapsed_min, 0.5, floor_min)
        return np.where(np.isnan(rem), float(floor_min), rem)
