"""What the market would gain from information no online market has, on the JPL weeks where
``lagrangian_mpc`` falls below 98 % of ``offline_optimal`` (``python -m benchmarks.information_bounds``,
about 25 s on 2 cores; docs/departure_results.md shows the table).

Rows of ``lagrangian_mpc`` (defaults, announced departures) with information taken away or given:

- **without each driver's own history** (``scenario.departure_key=none``): the announced-stay
  bins alone;
- **the departure distribution**: its departure model is fitted, from the first slot and for the
  whole run, on the run's own sessions' real overruns (``departure - announced``) by announced
  stay: the best any history by announced stay could teach it about *how* this week's drivers
  leave, but not *which* of them leaves when;
- **the arrivals**: every future slot of each slot problem has its station limit lowered by what
  the EVs not yet plugged in will draw there under ``uncontrolled`` (their real arrivals,
  requests and departures): a perfect forecast of the load still to come;
- **the departures** (``scenario.departure_info=actual``): each EV's real departure.
"""

from __future__ import annotations

from evsim import limit_blas_threads

limit_blas_threads()

import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from benchmarks.departure_knobs import week_config
from evsim.departures import DepartureModel
from evsim.information import AnnouncedDepartures

# the JPL weeks of docs/departure_results.md's every-week table below 98 % of offline_optimal
WEEKS = ["2019-05-06", "2019-06-24", "2019-07-01", "2019-07-08", "2019-07-22", "2019-08-05"]
ROWS = ["offline_optimal", "lagrangian_mpc", "no_drivers", "distribution", "arrivals", "departures", "llf"]
LABELS = {
    "offline_optimal": "`offline_optimal` (knows the real departures)",
    "lagrangian_mpc": "`lagrangian_mpc`: announced departures, departure model from ended sessions (default)",
    "no_drivers": "the same without each driver's own history (`scenario.departure_key=none`)",
    "distribution": "the week's departure distribution in place of the history (fitted on its own sessions)",
    "arrivals": "default + the arrivals (future slots' limit less the load of EVs yet to arrive)",
    "departures": "default + the departures (`scenario.departure_info=actual`)",
    "llf": "`llf` (announced departures)",
}


class _FixedHistory(DepartureModel):
    """A departure model that learns nothing more during the run."""

    def add(self, overrun_min, announced_stay_min=None, driver=None) -> None:
        return None


class KnowsDistribution(AnnouncedDepartures):
    """The departure model fitted on the run's own sessions' real overruns by announced stay,
    fixed for the run (no driver's own history: with its own session in it, it would know the
    session's departure)."""

    def _departure_model(self, scenario) -> DepartureModel:
        s = scenario.sessions
        announced = s["announced_departure_min"].to_numpy(np.int64)
        return _FixedHistory(s["departure_min"].to_numpy(np.int64) - announced,
                             announced - s["arrival_min"].to_numpy(np.int64), stay_bins_h=self.stay_bins_h)


class KnowsArrivals(AnnouncedDepartures):
    """Each slot problem's future slots have their limit lowered by what the sessions that
    arrive after the slot's start draw there under ``uncontrolled``: the ``ev_slots.parquet`` of
    the ``uncontrolled_run`` directory (the same scenario under ``mechanism=uncontrolled``)."""

    def __init__(self, uncontrolled_run: str, **announced):
        super().__init__(**announced)
        self.uncontrolled_run = uncontrolled_run

    def start(self, scenario) -> None:
        super().start(scenario)
        ev = pd.read_parquet(f"{self.uncontrolled_run}/ev_slots.parquet", columns=["ev_id", "slot", "p_kw"])
        self.asap_kw = np.zeros((len(scenario.sessions), scenario.n_slots))  # sessions x slots [kW]
        self.asap_kw[ev["ev_id"].to_numpy(), ev["slot"].to_numpy()] = ev["p_kw"].to_numpy()

    def revise(self, problem):
        H, k = problem.horizon, problem.slot
        coming = self.arrival > k * self.sc.dt_min
        reserve = np.zeros(H)
        drawn = self.asap_kw[coming, k:k + H].sum(axis=0)
        reserve[1:drawn.size] = drawn[1:]  # the slot being cleared keeps its physical limit
        limit = np.maximum(problem.p_l_max_kw - reserve, problem.p_l_min_kw)
        return problem.replace(p_l_max_kw=limit)


def _delivered(job: tuple[str, str]) -> float:
    """One JPL week under one row's information: the delivered energy [kWh]."""
    from evsim.app import run

    week, row = job
    here = "benchmarks.information_bounds"
    overrides = {"offline_optimal": ["mechanism=offline_optimal"], "llf": ["mechanism=llf"],
                 "departures": ["scenario.departure_info=actual"],
                 "no_drivers": ["scenario.departure_key=none"],
                 "distribution": [f"information._target_={here}.KnowsDistribution"]}.get(row, [])
    with tempfile.TemporaryDirectory() as tmp:
        if row == "arrivals":
            run(week_config("acn_jpl", week, ["mechanism=uncontrolled", "output.ev_slots=true"]),
                Path(tmp) / "u")
            overrides = [f"information._target_={here}.KnowsArrivals", f"+information.uncontrolled_run={tmp}/u"]
        res = run(week_config("acn_jpl", week, overrides), Path(tmp) / "r", write=False)
        return float(res.summary["energy_delivered_kwh"])


def bounds_table() -> str:
    from concurrent.futures import ProcessPoolExecutor
    jobs = [(w, r) for w in WEEKS for r in ROWS]
    with ProcessPoolExecutor(max_workers=2) as pool:  # the machine's two cores; each run is independent
        got = dict(zip(jobs, pool.map(_delivered, jobs), strict=True))
    head = "| JPL week | " + " | ".join(WEEKS) + " |"
    rows = [head, "| --- |" + " --- |" * len(WEEKS)]
    for r in ROWS:
        cells = [f"{got[(w, r)]:,.1f} ({100 * got[(w, r)] / got[(w, 'offline_optimal')]:.1f})" for w in WEEKS]
        rows.append(f"| {LABELS[r]} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def main() -> int:
    print(bounds_table())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
