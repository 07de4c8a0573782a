"""What the market is told: the information model.

The world simulates; at each slot boundary it asks its information model how each plugged-in EV
is to be planned (an `Outlook`): over how many slots (the horizon rule), up to which slot
and with what share of the last one (its departure as the market believes it), and what a kWh
delivered in each slot is worth on top of the energy it charges (departure risk and the
drivers' time preference). The model never sees a session's real departure before that session
has left, unless it is a model made to: `Revealed` (``information=actual_departures``,
``actual_requests``, ``known_arrivals``) hands the planner the real departures, the energy each
session really takes or the sessions still to come (the value-of-information study's variants).

`AnnouncedDepartures` (``information=announced``, the default) plans each EV up to its
announced departure, corrects the announcements with a departure model learned from the
sessions that ended (`evsim.departures`) and re-estimates the departure of an EV that stays past
its announcement. A model of one's own is named by ``information._target_`` like a mechanism,
and implements `InformationModel` (both defined in `evsim.outlook`, the seam the world sees, and
exported here).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from evsim.departures import DEPARTURE_RISKS, STAY_BINS_H, DepartureModel
from evsim.errors import invalid
from evsim.formulation import horizon_slots, in_window, stay_slots, time_preference_from_now
from evsim.market import SlotProblem
from evsim.outlook import InformationModel, Outlook
from evsim.scenario import Scenario

__all__ = ["HORIZONS", "REVEALABLE", "AnnouncedDepartures", "InformationModel", "Outlook", "Revealed"]

HORIZONS = ("latest_departure", "fixed")  # information.horizon: paper method 2, method 1


class AnnouncedDepartures:
    """The announced departures, corrected by what the sessions that ended teach, and the
    announced requests.

    Parameters (``conf/information/announced.yaml``)
    ----------
    horizon : ``latest_departure`` (the paper's method 2: H is the latest planned departure among
        the active EVs, at most ``horizon_h``) or ``fixed`` (method 1: H is ``horizon_h``, windows
        clipped to it).
    horizon_h : the horizon in hours, at least one slot.
    departure_risk : ``early_value``: a kWh delivered sooner is worth the unmet energy it avoids
        should the EV leave before its planned departure, and a planned departure inside a slot
        counts the share of it the EV is expected to stay; ``none``: trust the announcements.
        Overstays are re-estimated either way.
    departure_stay_bins_h : the departure model's announced-stay bins [h] (`evsim.departures`);
        ``[]``: one pooled history.
    """

    def __init__(self, horizon: str = "latest_departure", horizon_h: float = 24.0,
                 departure_risk: str = "early_value", departure_stay_bins_h=STAY_BINS_H):
        if horizon not in HORIZONS:
            raise invalid("information.horizon", horizon,
                          "allowed: latest_departure (paper method 2), fixed (method 1)")
        if isinstance(horizon_h, bool) or not isinstance(horizon_h, (int, float)) or not math.isfinite(horizon_h):
            raise invalid("information.horizon_h", horizon_h, "must be a number of hours")
        if departure_risk not in DEPARTURE_RISKS:
            raise invalid("information.departure_risk", departure_risk, "allowed: " + ", ".join(DEPARTURE_RISKS))
        bins = list(departure_stay_bins_h)
        if any(not (isinstance(b, (int, float)) and b > 0) for b in bins) or bins != sorted(set(bins)):
            raise invalid("information.departure_stay_bins_h", bins,
                          "increasing positive hours, or [] for one pooled history")
        self.horizon = horizon
        self.horizon_h = float(horizon_h)
        self.departure_risk = departure_risk
        self.stay_bins_h = tuple(float(b) for b in bins)

    # ---------------------------------------------------------------- the run's sessions
    def start(self, scenario: Scenario) -> None:
        """Bind the model to a run's scenario (its sessions and the history before it)."""
        if self.horizon_h < scenario.dt_h * (1 - 1e-9):
            raise invalid("information.horizon_h", self.horizon_h,
                          f"must be a number of hours >= scenario.dt_h={scenario.dt_h} "
                          "(a horizon of 0 slots plans nothing)")
        self.sc = scenario
        s = scenario.sessions
        self.arrival = s["arrival_min"].to_numpy(np.int64)
        self.join_slot = -(-self.arrival // scenario.dt_min)  # the slot boundary each session joins at
        self.announced = s["announced_departure_min"].to_numpy(np.int64)
        # whose session it is (-1: unknown): the departure model's per-driver histories
        self.driver = (s["driver"].to_numpy(np.int64) if "driver" in s.columns
                       else np.full(len(s), -1, dtype=np.int64))
        # planned up to the announced departure: its last, partial slot with its fraction
        self.end_slot, self.end_fraction = stay_slots(self.announced, scenario.dt_min, scenario.n_slots)
        self.horizon_slots = horizon_slots(self.horizon_h, scenario.dt_min)
        self.departures = self._departure_model(scenario)
        # what each session takes, and what its driver announced it would
        self.need_kwh = s["energy_kwh"].to_numpy(float)
        self.announced_kwh = s["announced_kwh"].to_numpy(float) if "announced_kwh" in s.columns else self.need_kwh
        self.tells_announced_requests = bool(np.any(self.announced_kwh != self.need_kwh))

    def _departure_model(self, scenario: Scenario) -> DepartureModel:
        """The departure model at the start of the run: the sessions that ended before it."""
        return DepartureModel(scenario.history_overrun_min, scenario.history_announced_stay_min,
                              stay_bins_h=self.stay_bins_h, driver=scenario.history_driver)

    def departed(self, rows: np.ndarray, leave_min: np.ndarray) -> None:
        """Sessions that have left (plugged in, at ``leave_min``) join the departure model."""
        if rows.size:
            self.departures.add(leave_min - self.announced[rows], self.announced[rows] - self.arrival[rows],
                                self.driver[rows])

    # ---------------------------------------------------------------- the plan of a slot
    def plan(self, k: int, rows: np.ndarray) -> Outlook:
        """How the EVs of ``rows`` (plugged in, with energy to charge, then any still to come of
        `arrivals`) are planned at slot ``k``."""
        end_slot, end_fraction, reestimated = self._planned_ends(k, rows)
        # the run's end is a hard horizon: nothing can be planned past the last slot
        rel = end_slot - k
        # fixed: paper method 1; latest_departure: method 2, the latest planned end, capped
        H = self.horizon_slots if self.horizon == "fixed" else int(min(max(1, rel.max(initial=1)), self.horizon_slots))
        window = np.minimum(np.maximum(rel, 0), H)
        frac = np.where(rel <= H, end_fraction, 1.0)  # a horizon cut ends on a whole slot
        # 0 for a plugged-in EV; for one still to come, the slot boundary it joins at
        start = np.maximum(self.join_slot[rows] - k, 0)
        early_value, unmet_weight = self._departure_risk(k, rows, H, window, start)
        return Outlook(horizon=H, window=window, last_fraction=frac, early_value_c_per_kwh=early_value,
                       unmet_weight=unmet_weight, overstay_reestimates=reestimated,
                       window_start=start if (start > 0).any() else None)

    def arrivals(self, k: int) -> np.ndarray:
        """The sessions still to come planned at slot ``k``: none (`Revealed` with ``arrivals``
        plans those that join within the horizon)."""
        return np.zeros(0, dtype=np.int64)

    def _planned_ends(self, k: int, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        """Each EV's planned window end and last fraction: its announcement, or, for an EV
        already past it, the median remaining stay of sessions that overran as long; with
        departure risk, a last slot it leaves inside counts the share it is expected to stay.
        Also the number of EVs re-estimated."""
        sc = self.sc
        end, frac = self.end_slot[rows], self.end_fraction[rows]
        now = k * sc.dt_min
        over = self.announced[rows] <= now
        if over.any():
            r = rows[over]
            until = now + np.ceil(self.departures.reestimate(now - self.announced[r], floor_min=sc.dt_min,
                                                             stay_min=self.announced[r] - self.arrival[r],
                                                             driver=self.driver[r])).astype(np.int64)
            e2, f2 = stay_slots(until, sc.dt_min, sc.n_slots)
            end, frac = end.copy(), frac.copy()
            end[over], frac[over] = e2, f2
        if self.departure_risk == "early_value" and self.departures.trusted():
            # a planned departure inside a slot: the share of it the EV is expected to stay. On the
            # announced share, one who announced 17:01 would be planned on one minute of the slot
            # from 17:00, pay the slot's power for that minute's energy and decline it, while most
            # drivers stay well past their announcement (docs/departures.md)
            part = np.flatnonzero(frac < 1.0)
            if part.size:
                r = rows[part]
                frac = frac.copy()
                frac[part] = self.departures.stay_share((end[part] - 1) * sc.dt_min - self.announced[r],
                                                        sc.dt_min, stay_min=self.announced[r] - self.arrival[r],
                                                        driver=self.driver[r])
        return end, frac, int(over.sum())

    def _departure_risk(self, k: int, rows: np.ndarray, H: int, window: np.ndarray,
                        start: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
        """What a kWh delivered in each slot of the horizon is worth on top of the unmet energy it
        avoids [c/kWh] (``early_value_c_per_kwh``) and what share of ``pi`` a kWh unmet at the end
        costs (``unmet_weight``). With ``S_tau`` the probability that the EV is still plugged in
        at slot tau (`evsim.departures`), the expected unmet energy falls by ``S_tau`` per kWh
        delivered at tau: ``early_value = pi (S_tau - S_last)`` and ``unmet_weight = S_last``, so
        that a kWh at tau is worth ``pi S_tau`` to an EV that falls short. The drivers' time
        preference takes its value per hour from now off every later slot
        (`evsim.formulation.time_preference_from_now`), so the price cap stays ``pi eta + U'``.
        An EV still to come (``start > 0``) has no departure risk. None where a term is zero for
        every EV."""
        if not rows.size:
            return None, None
        sc = self.sc
        unmet_weight = None
        here = start == 0
        risk = self.departure_risk == "early_value" and self.departures.trusted() and here.any()
        if not risk and sc.time_preference_c_per_kwh_h == 0:
            return None, None  # no term: every entry would be 0
        value = time_preference_from_now(float(sc.time_preference_c_per_kwh_h), window, H, sc.dt_h)
        if risk:
            last = np.clip(window - 1, 0, H - 1)
            now, r = k * sc.dt_min, rows[here]
            s = np.ones((rows.size, H))
            s[here] = self.departures.survival(now - self.announced[r], np.arange(H) * sc.dt_min,
                                               stay_min=self.announced[r] - self.arrival[r], driver=self.driver[r])
            s_last = np.clip(s[np.arange(rows.size), last], 1e-3, 1.0)
            value += np.maximum(float(sc.pi_c_per_kwh) * (s - s_last[:, None]), 0.0)
            if np.any(s_last < 1.0):
                unmet_weight = s_last
        value *= in_window(start, window, np.arange(H))
        return (value if np.any(value != 0) else None), unmet_weight

    def revise(self, problem: SlotProblem) -> SlotProblem:
        """The slot problem as the market is told it: each EV's remaining request is what its
        driver announced less what it has been delivered, where the announcement is not what
        the session takes (``announced_kwh``: a request of ACN-Data with
        ``scenario.request=delivered``, a trace's column); the world's limits and prices as they
        are (a forecast of its own would change them here)."""
        if not self.tells_announced_requests or not problem.n_ev:
            return problem
        rows = problem.ev_id
        delivered = self.need_kwh[rows] - problem.e_kwh
        told = np.maximum(self.announced_kwh[rows] - delivered, 0.0)
        # p_min cannot force more than the market believes is requested
        planned = np.maximum(problem.eta * problem.dt_h * problem.planned_slots, 1e-300)
        return dataclasses.replace(problem, e_kwh=told, p_min_kw=np.minimum(problem.p_min_kw, told / planned))


REVEALABLE = ("departures", "requests", "arrivals")  # information.reveal


class Revealed(AnnouncedDepartures):
    """The announced model with pieces of what no online market knows revealed to it (the
    value-of-information study, `evsim.studies.value_of_information`).

    Parameters (``conf/information/actual_departures.yaml``, ``actual_requests.yaml``,
    ``known_arrivals.yaml``): those of `AnnouncedDepartures`, and

    reveal : what the planner is told as it is, a list of
        ``departures``: each session's real departure as its announcement (no departure risk,
        no overstay: the departure model is not used);
        ``requests``: the energy each session really takes as its request (``energy_kwh``),
        where the driver announced another (``announced_kwh``);
        ``arrivals``: the sessions still to come enter the slot problems from the start of the
        horizon, each with its window from the slot boundary it will join at (`arrivals`), as
        it will announce its departure and request (a clairvoyant online planner: it plans for
        them, it does not hold plugs for them).
    """

    def __init__(self, reveal=("departures",), **announced):
        super().__init__(**announced)
        got = list(reveal) if not isinstance(reveal, str) else [reveal]
        bad = [r for r in got if r not in REVEALABLE]
        if bad or not got or len(set(got)) != len(got):
            raise invalid("information.reveal", got, "a non-empty list of distinct: " + ", ".join(REVEALABLE))
        self.reveal = tuple(got)
        if "departures" in self.reveal:
            self.departure_risk = "none"

    def start(self, scenario: Scenario) -> None:
        super().start(scenario)
        if "departures" in self.reveal:
            self.announced = scenario.sessions["departure_min"].to_numpy(np.int64)
            self.end_slot, self.end_fraction = stay_slots(self.announced, scenario.dt_min, scenario.n_slots)
        if "requests" in self.reveal:
            self.tells_announced_requests = False

    def arrivals(self, k: int) -> np.ndarray:
        """With ``arrivals`` revealed, the sessions that join after slot ``k`` and inside the
        horizon, with a slot to draw in before their planned departure."""
        if "arrivals" not in self.reveal:
            return super().arrivals(k)
        j = self.join_slot
        return np.flatnonzero((j > k) & (j - k < self.horizon_slots) & (self.end_slot > j))

    def _departure_model(self, scenario: Scenario) -> DepartureModel:
        if "departures" in self.reveal:  # nothing to learn: every announcement is exact
            return DepartureModel(np.zeros(0), None, stay_bins_h=self.stay_bins_h)
        return super()._departure_model(scenario)
