"""Chargers as the data show them: each station's power from what its sessions delivered.

Every session of a data source is modelled on a charger of ``scenario.ev.p_max_kw`` (the ACN
sites' 32 A EVSEs at 208 V: 6.6 kW) unless the source says otherwise. Later ACN-Data files hold
stations far above that (DC fast chargers), where such a model would deliver a fraction of what
the site delivered. Where a source gives each session's real delivered energy
(``delivered_kwh``, ACN-Data's ``delivered_energy``) and its station (``station_id``), a
session's *average power* is that energy over its whole stay: the least its charger must have
delivered. The rule (`rate_stations`):

- a station whose sessions never averaged more than ``INFER_ABOVE`` (10 %) above the modelled
  power keeps it (the bundled files: JPL's highest is 6.68 kW, Caltech's 6.96 kW: the sites'
  EVSEs at a higher line voltage than the 208 V of the model, not other chargers);
- a station one of whose sessions averaged more is rated at the smallest of
  ``STANDARD_RATINGS_KW`` at or above its highest average (above the largest: that average,
  rounded up to a kW).

Counted in the run's ``data_treatments``: the stations rated from their sessions
(``stations_rated_from_their_sessions``) and the sessions that delivered more in their stay than
their modelled charger could, by more than ``OVER_TOLERANCE`` (1 %,
``sessions_delivered_more_than_their_charger_could``), with one warning line when either is not 0
(once a process for the same sessions: a study's runs of one week say it once).
"""

from __future__ import annotations

import logging
import math

import numpy as np
import pandas as pd

__all__ = ["INFER_ABOVE", "OVER_TOLERANCE", "STANDARD_RATINGS_KW", "rate_stations"]

log = logging.getLogger(__name__)
_SAID: set[str] = set()  # the warnings said in this process

INFER_ABOVE = 0.10  # a station's sessions may average this share above the modelled power
# a session counts as delivering more than its charger could above this share (the data's
# minutes and the modelled power's rounding: 6.6 kW for 6.656)
OVER_TOLERANCE = 0.01
# AC single-phase 16 and 32 A, three-phase 16 and 32 A at 230/400 V; DC 50, 150 and 350 kW
STANDARD_RATINGS_KW = (3.7, 7.4, 11.0, 22.0, 50.0, 150.0, 350.0)


def _rating_kw(average_kw: float) -> float:
    """The smallest standard rating at or above ``average_kw`` (above them all: it, to a kW)."""
    return next((r for r in STANDARD_RATINGS_KW if r >= average_kw), float(math.ceil(average_kw)))


def rate_stations(sessions: pd.DataFrame, modelled_kw: float, treatments: dict[str, int]) -> pd.DataFrame:
    """The sessions with each station's charger power from what its sessions delivered (the
    module's rule) where a session's ``p_max_kw`` is the modelled one, and the counts in
    ``treatments``. Sessions without ``delivered_kwh`` or ``station_id`` are returned as they are."""
    if "delivered_kwh" not in sessions.columns or "station_id" not in sessions.columns or not len(sessions):
        return sessions
    stay_h = (sessions["departure_min"].to_numpy() - sessions["arrival_min"].to_numpy()) / 60.0
    average = sessions["delivered_kwh"].to_numpy(float) / stay_h
    highest = pd.Series(average).groupby(sessions["station_id"].to_numpy()).max()
    faster = {str(st): _rating_kw(kw) for st, kw in highest.items() if kw > modelled_kw * (1 + INFER_ABOVE)}
    out = sessions.copy()
    station = out["station_id"].astype(str)
    station_kw = station.map(faster).to_numpy(float)
    rerate = np.isclose(out["p_max_kw"].to_numpy(float), modelled_kw) & np.isfinite(station_kw)
    out["p_max_kw"] = np.where(rerate, station_kw, out["p_max_kw"].to_numpy(float))
    # the stations rated: those with a session on the modelled charger (the source's own powers stand)
    rated = {st: faster[st] for st in dict.fromkeys(station[rerate])}
    over = average > out["p_max_kw"].to_numpy(float) * (1 + OVER_TOLERANCE)
    treatments["stations_rated_from_their_sessions"] = len(rated)
    treatments["sessions_delivered_more_than_their_charger_could"] = int(over.sum())
    if rated or over.any():
        named = ", ".join(f"{st} {kw:g} kW" for st, kw in sorted(rated.items())[:5]) + (", ..." * (len(rated) > 5))
        message = (f"{len(rated)} station(s) rated from the average power of their sessions ({named or 'none'}); "
                   f"{int(over.sum())} session(s) delivered more than their modelled charger could in their stay "
                   f"(up to {float(average.max()):.2f} kW on average; evsim.scenario.chargers)")
        if message not in _SAID:  # once a process: a study's runs of one week would repeat it
            _SAID.add(message)
            log.warning(message)
    return out
