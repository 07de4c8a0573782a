"""Two pieces of the fleet's curve entries (`evsim.agents.ev.EvFleet`, the one user).

`PartialEntries`: the EVs whose last entry is partial, planned to stay a share ``f < 1`` of that
slot: the entry sees the price ``lambda / f`` and counts ``f`` of its energy, so every sum over
the entries corrects that one entry per such EV.

`limit_secants`: an entry's sensitivity at a power limit replaced by the curve's secant over a
price step either side (`EvFleet.secant_response`).
"""

from __future__ import annotations

import numpy as np

__all__ = ["PartialEntries", "limit_secants"]


class PartialEntries:
    """The active EVs (positions among ``n_active``) whose last entry, in slot ``last``, is partial
    with the share ``f`` of it, in a horizon of ``horizon`` slots."""

    def __init__(self, rows: np.ndarray, last: np.ndarray, f: np.ndarray, n_active: int, horizon: int):
        self.rows, self.last, self.f = rows, last, f
        self._n_active, self._horizon = n_active, horizon

    def among(self, cols: np.ndarray | None = None,
              evs: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Those whose partial entry lies among the slots ``cols`` (default: all) and who are among
        the active EVs ``evs`` (default: all): their rows in an array over ``evs``, the entry's
        column in an array over ``cols``, and its ``f``."""
        rows, last, f = self.rows, self.last, self.f
        if evs is not None and rows.size:
            at_row = np.full(self._n_active, -1)
            at_row[evs] = np.arange(evs.size)
            rows = at_row[rows]
            keep = rows >= 0
            rows, last, f = rows[keep], last[keep], f[keep]
        if cols is None or not rows.size:
            return rows, last, f
        at = np.full(self._horizon, -1)
        at[cols] = np.arange(cols.size)
        j = at[last]
        keep = j >= 0
        return rows[keep], j[keep], f[keep]


def limit_secants(x: np.ndarray, derivative: np.ndarray, w: np.ndarray, lo1: np.ndarray, hi1: np.ndarray,
                  half_width: float) -> np.ndarray:
    """The sensitivity of each entry of the curve ``p(x) = clip(w / x - 1, p_min, p_max)`` at the
    entry prices ``x`` (``lo1, hi1 = 1 + p_min, 1 + p_max``): ``derivative`` where it is positive
    (between the limits), else the secant ``(p(x - h) - p(x + h)) / 2h``, ``h = half_width``. An
    entry at ``p_max`` stays there as the price falls and one at ``p_min`` as it rises, so the
    secant needs the curve at ``x + h`` (``p_max``) or ``x - h`` (``p_min``) alone."""
    at_max = x <= w / hi1
    z = x + np.where(at_max, half_width, -half_width)
    R = np.divide(w, z, out=np.full_like(z, np.inf), where=z > 0)  # 1 + p(z)
    np.clip(R, lo1, hi1, out=R)
    return np.where(derivative > 0, derivative, np.where(at_max, hi1 - R, R - lo1) / (2.0 * half_width))
