"""Departure risk: how long a plugged-in EV will really stay, learned from sessions that ended.

Drivers announce a departure; they leave earlier or later than that (on the bundled ACN-Data,
107 of the 318 JPL sessions of the week of 2019-06-03 left before their announcement and 210
after). `DepartureModel` keeps the *overrun* ``D = actual - announced`` [min] of every session
that has ended before the simulated time (the sessions of the data file that ended before the
run starts, then each session of the run as it leaves), with the stay it had announced and
whose session it was, and answers, for EVs still plugged in at time ``t`` with announced
departures ``A``:

- ``survival``: the probability that each is still plugged in at ``t + offset``, given that it is
  at ``t``: ``S = Fbar(t + offset - A) / Fbar(t - A)`` with ``Fbar`` the empirical survival
  function of ``D`` (the overrun already seen conditions the estimate);
- ``stay_share``: the share of a slot each is expected to stay, given that it is there at the
  slot's start (the mean of that survival over the slot's minutes): how a planned departure
  inside a slot is planned;
- ``reestimate``: for an EV already past its announced departure, the median of its remaining
  stay under the same conditional distribution (never the real departure).

**By announced stay** (``stay_bins_h``): drivers who announce long stays leave early far more
often than those who announce short ones (ACN-Data, JPL: 9 % of stays announced up to 2 h end
more than 15 min early, 60 % of those announced over 10 h), so ``Fbar`` is that of the ended
sessions whose announced stay fell in the same bin as the EV's, where the bin holds at least
``min_history`` of them, else of all (an empty ``stay_bins_h``: always of all).

**By driver** (``driver``, an integer per session, -1: unknown): where an EV's driver has
sessions that ended, their overruns tell more than any group: ``Fbar`` is
``(n_d Fbar_d + m Fbar_g) / (n_d + m)``, the driver's own empirical ``Fbar_d`` over their
``n_d`` ended sessions, shrunk towards that of the EV's group (bin or pool) with the weight of
``m = DRIVER_PRIOR_SESSIONS`` sessions: one session moves it a little, twenty mostly decide.
On the bundled ACN files the drivers are not named; sessions that announced the same stay to
the minute stand in for them (`evsim.scenario.announcements.departure_keys`).

It never sees a session's departure before that session has left. Without history (the first
sessions of a run with no earlier data) it trusts the announcements: ``S = 1`` up to ``A``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["DEPARTURE_RISKS", "DRIVER_PRIOR_SESSIONS", "STAY_BINS_H", "DepartureModel"]

DEPARTURE_RISKS = ("early_value", "none")  # information.departure_risk
STAY_BINS_H = (2.0, 4.0, 6.0, 8.0, 10.0)  # edges of the announced-stay bins [h]
# the weight [sessions] of the group's distribution against a driver's own history: the driver's
# share of overruns above x is (n_d Fbar_d + 5 Fbar_group) / (n_d + 5) over its n_d ended sessions
DRIVER_PRIOR_SESSIONS = 5.0
_REMAINING_GRID_MIN = 24 * 60  # how far [min] a driver's remaining stay is searched


@dataclass(frozen=True, slots=True, eq=False)
class _Index:
    d: np.ndarray  # every overrun, sorted [min]
    bins: list[np.ndarray | None]  # each stay bin's, sorted (None: fewer than min_history)
    driver_d: np.ndarray  # the known drivers' overruns, driver by driver
    drivers: np.ndarray  # the known drivers, sorted
    driver_at: np.ndarray  # where each one's overruns start in driver_d
    driver_n: np.ndarray  # how many each one has


class DepartureModel:
    """Empirical distributions of departure overruns, growing as sessions end (see the module)."""

    def __init__(self, overrun_min=(), announced_stay_min=None, min_history: int = 20,
                 stay_bins_h=STAY_BINS_H, driver=None, driver_prior_sessions: float = DRIVER_PRIOR_SESSIONS):
        self.min_history = int(min_history)
        self.driver_prior_sessions = float(driver_prior_sessions)
        self._edges = np.asarray(stay_bins_h, dtype=np.float64) * 60.0
        d = np.asarray(overrun_min, dtype=np.float64).ravel()
        self._raw_d = d
        self._raw_stay = self._column(announced_stay_min, d.size, "announced_stay_min", np.nan, np.float64)
        self._raw_driver = self._column(driver, d.size, "driver", -1, np.int64)
        self._indexed: _Index | None = None  # built when first asked for after the history changed

    @staticmethod
    def _column(values, n: int, name: str, missing, dtype) -> np.ndarray:
        out = np.full(n, missing, dtype=dtype) if values is None else np.asarray(values, dtype=dtype).ravel()
        if out.shape != (n,):
            raise ValueError(f"{name} has {out.size} entries for {n} overruns")
        return out

    @property
    def _ix(self) -> _Index:
        """The history indexed: the pooled overruns sorted, each bin's (None where it holds too
        few), and the known drivers' overruns side by side (``drivers`` sorted,
        ``driver_d[driver_at[j]:][:driver_n[j]]``)."""
        if self._indexed is None:
            b = self._bin(self._raw_stay)
            bins = []
            for k in range(self._edges.size + 1):
                mine = np.sort(self._raw_d[b == k])
                bins.append(mine if mine.size >= self.min_history else None)
            known = self._raw_driver >= 0
            order = np.argsort(self._raw_driver[known], kind="stable")
            drivers, at, count = np.unique(self._raw_driver[known][order], return_index=True, return_counts=True)
            self._indexed = _Index(d=np.sort(self._raw_d), bins=bins, driver_d=self._raw_d[known][order],
                                   drivers=drivers, driver_at=at, driver_n=count)
        return self._indexed

    def _bin(self, stay_min) -> np.ndarray:
        """The bin of each announced stay (-1: unknown)."""
        s = np.asarray(stay_min, dtype=np.float64)
        return np.where(np.isfinite(s), np.searchsorted(self._edges, s, side="right"), -1)

    @property
    def n(self) -> int:
        return int(self._raw_d.size)

    def add(self, overrun_min, announced_stay_min=None, driver=None) -> None:
        """Sessions that have just ended: their overruns (with announced stays and drivers)
        join the history."""
        new = np.asarray(overrun_min, dtype=np.float64).ravel()
        if not new.size:
            return
        self._raw_d = np.concatenate([self._raw_d, new])
        self._raw_stay = np.concatenate([self._raw_stay, self._column(announced_stay_min, new.size,
                                                                      "announced_stay_min", np.nan, np.float64)])
        self._raw_driver = np.concatenate([self._raw_driver, self._column(driver, new.size, "driver", -1, np.int64)])
        self._indexed = None

    def trusted(self) -> bool:
        return self._raw_d.size >= self.min_history

    def _groups(self, stay_min, n: int):
        """(history, rows) pairs covering ``n`` EVs: each bin with enough history, and the pool."""
        b = self._bin(np.full(n, np.nan) if stay_min is None else stay_min)
        own = np.zeros(n, dtype=bool)
        for k, hist in enumerate(self._ix.bins):
            rows = np.flatnonzero(b == k)
            if hist is not None and rows.size:
                own[rows] = True
                yield hist, rows
        rest = np.flatnonzero(~own)
        if rest.size:
            yield self._ix.d, rest

    @staticmethod
    def _fbar(hist: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Share of ``hist`` (sorted) with an overrun strictly above ``x``."""
        return (hist.size - np.searchsorted(hist, x, side="right")) / hist.size

    def _known(self, driver, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The rows whose driver has ended sessions, and those drivers' places in ``drivers`` (`_Index`)."""
        ix = self._ix
        if driver is None or not ix.drivers.size:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        drv = np.asarray(driver, dtype=np.int64).ravel()
        if drv.shape != (n,):
            raise ValueError(f"driver has {drv.size} entries for {n} EVs")
        pos = np.minimum(np.searchsorted(ix.drivers, drv), ix.drivers.size - 1)
        rows = np.flatnonzero((drv >= 0) & (ix.drivers[pos] == drv))
        return rows, pos[rows]

    def _own(self, driver, n: int):
        """The rows whose driver has ended sessions, those sessions' overruns as a padded
        ``(rows, most sessions)`` matrix (``nan`` past a driver's own: never above any ``x``),
        and how many each driver has."""
        rows, j = self._known(driver, n)
        if not rows.size:
            return rows, np.zeros((0, 0)), np.zeros((0, 1))
        ix = self._ix
        count = ix.driver_n[j]
        k = np.arange(count.max())
        at = ix.driver_at[j][:, None] + np.minimum(k[None, :], count[:, None] - 1)
        return rows, np.where(k[None, :] < count[:, None], ix.driver_d[at], np.nan), count[:, None]

    def _fbar_of(self, xs: tuple[np.ndarray, ...], stay_min, driver) -> list[np.ndarray]:
        """For each ``x`` of ``xs`` (``(n, m)`` arrays of the same ``n`` EVs), each EV's share of
        overruns above it: its group's (bin or pool), and where its driver has ended sessions,
        the driver's own shrunk towards it (the module). The groups and the drivers' histories
        are looked up once for all of ``xs``."""
        n = xs[0].shape[0]
        groups = list(self._groups(stay_min, n))  # a few bins, each vectorised
        rows, own, seen = self._own(driver, n)
        m = self.driver_prior_sessions
        out = []
        for x in xs:
            f = np.empty(x.shape)
            for hist, idx in groups:
                f[idx] = self._fbar(hist, x[idx])
            if rows.size:
                above = (own[:, None, :] > x[rows][:, :, None]).sum(axis=2)
                f[rows] = (above + m * f[rows]) / (seen + m)
            out.append(f)
        return out

    def survival(self, elapsed_min: np.ndarray, offsets_min: np.ndarray, stay_min=None,
                 driver=None) -> np.ndarray:
        """``(n, H)`` probability that each EV is still plugged in ``offsets_min`` from now, given
        that it is now; ``elapsed_min = now - announced`` (negative before the announcement),
        ``stay_min`` its announced stay (None: every EV from the pooled history), ``driver``
        each EV's driver (-1 or None: unknown)."""
        e = np.asarray(elapsed_min, dtype=np.float64)[:, None]
        off = np.asarray(offsets_min, dtype=np.float64)
        if not self.trusted():
            return np.where(e + off[None, :] < 0, 1.0, 0.0) if off.size else np.zeros((e.shape[0], 0))
        now, later = self._fbar_of((e, e + off[None, :]), stay_min, driver)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(now > 0, later / now, 0.0)
        return np.clip(s, 0.0, 1.0)

    def stay_share(self, elapsed_min: np.ndarray, slot_min: int, stay_min=None, driver=None) -> np.ndarray:
        """The share of a slot of ``slot_min`` minutes each EV is expected to stay, given that it
        is plugged in at the slot's start, ``elapsed_min = start - announced``: the mean of the
        survival at the middle of each of the slot's minutes, at least one minute's share. With
        announcements trusted (no history, or every overrun 0) it is the announced share."""
        minutes = np.arange(int(slot_min)) + 0.5
        s = self.survival(elapsed_min, minutes, stay_min=stay_min, driver=driver)
        return np.clip(s.mean(axis=1), 1.0 / slot_min, 1.0)

    def remaining(self, elapsed_min: np.ndarray, stay_probability: float, floor_min: float,
                  stay_min=None, driver=None) -> np.ndarray:
        """How much longer [min] each EV stays with probability ``stay_probability``, given that it
        is still here ``elapsed_min`` after its announcement (0.5: the median remaining stay), at
        least ``floor_min``; ``nan`` where there is no history to tell. An EV whose driver has
        ended sessions: the first whole minute, up to a day, at which its survival falls to
        ``stay_probability`` (its mixed distribution has no single history to take the order
        statistic of)."""
        e = np.asarray(elapsed_min, dtype=np.float64)
        if not self.trusted():
            return np.full(e.shape, np.nan)
        rem = np.full(e.shape, np.nan)
        for hist, rows in self._groups(stay_min, e.size):
            # P(D > e + r | D > e) = q: e + r is the order statistic that leaves a share q above it
            above = hist.size - np.searchsorted(hist, e[rows], side="right")
            keep = np.floor(stay_probability * above).astype(np.int64)  # values kept above e + r
            idx = hist.size - 1 - keep
            rem[rows] = np.where(above > 0, hist[np.clip(idx, 0, hist.size - 1)] - e[rows], np.nan)
        rows, _ = self._known(driver, e.size)
        if rows.size:
            minutes = np.arange(1.0, _REMAINING_GRID_MIN + 1.0)
            s = self.survival(e[rows], minutes, stay_min=None if stay_min is None else np.asarray(stay_min)[rows],
                              driver=np.asarray(driver)[rows])
            below = s <= stay_probability
            rem[rows] = np.where(below.any(axis=1), minutes[np.argmax(below, axis=1)], _REMAINING_GRID_MIN)
        return np.maximum(rem, floor_min)

    def reestimate(self, elapsed_min: np.ndarray, floor_min: float, stay_min=None, driver=None) -> np.ndarray:
        """The median remaining stay [min] of EVs past their announced departure, at least
        ``floor_min`` (without enough history: ``floor_min``)."""
        rem = self.remaining(elapsed_min, 0.5, floor_min, stay_min, driver)
        return np.where(np.isnan(rem), float(floor_min), rem)
