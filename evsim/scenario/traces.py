"""Real session traces: ACN-Data exports and the user's own CSV files.

Both loaders check every row and raise `DataError` naming the file, the row (as a line number
of the file, header = line 1) and the column. Real data sets contain known oddities; those are
kept and counted in ``treatments`` (reported in the run's summary), never repaired in silence.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import numpy as np
import pandas as pd

from evsim.errors import ConfigError, DataError, invalid
from evsim.scenario.announcements import (
    DepartureKey,
    announced_stays_min,
    claimed_sessions,
    departure_keys,
    driver_codes,
)
from evsim.scenario.base import ScenarioConfig, ScenarioSource, SourceSessions, check_timezone
from evsim.scenario.columns import check_order, floats, minutes, read_csv, require, times
from evsim.scenario.synthetic import draw_p_max

__all__ = [
    "ACN_BUNDLED",
    "ACN_COLUMNS",
    "TRACE_COLUMNS",
    "AcnRequest",
    "AcnScenarioConfig",
    "AcnSource",
    "TraceScenarioConfig",
    "TraceSource",
    "acn_overruns_min",
    "load_acn",
    "load_trace",
]

_DATA = Path(__file__).resolve().parent.parent / "data"
ACN_BUNDLED = {
    "acn_caltech": _DATA / "caltech_2019-05-01_2019-08-31.csv.gz",
    "acn_jpl": _DATA / "jpl_2019-05-01_2019-08-31.csv.gz",
}
ACN_COLUMNS = ("arrival", "departure", "requested_energy (kWh)", "estimated_departure", "station_id")
TRACE_COLUMNS = ("arrival", "departure", "energy_kwh")  # optional columns: load_trace


def _energies(df: pd.DataFrame, request: str, path: Path) -> dict[str, np.ndarray]:
    """The energy columns the file has [kWh], by what they are (``claimed``, ``delivered``);
    `DataError` if the one ``scenario.request`` names is missing."""
    cols = {"claimed": "requested_energy (kWh)", "delivered": "delivered_energy (kWh)"}
    got = {k: floats(df, c, path, min_value=0.0) for k, c in cols.items() if c in df.columns}
    if request not in got:
        raise DataError(f"{path}: scenario.request={request!r} needs the column {cols[request]!r}; "
                        f"found {list(df.columns)}")
    return got


def _run_window(arrival: pd.Series, date: str, start_hour: float, tz: str, duration_min: int,
                path: Path) -> tuple[pd.Timestamp, np.ndarray]:
    """The run's local start, and the rows of the sessions that arrive in its ``duration_min``;
    `DataError` if none does, `ConfigError` if the run goes past the file's last day."""
    try:
        day = pd.Timestamp(date)
    except ValueError as exc:
        raise DataError(f"scenario.date={date!r} is not a date (YYYY-MM-DD)") from exc
    start = (day + pd.Timedelta(hours=start_hour)).tz_localize(tz, nonexistent="shift_forward", ambiguous=True)
    end = start + pd.Timedelta(minutes=duration_min)
    local_arrival = arrival.dt.tz_convert(tz)
    first, last = local_arrival.min(), local_arrival.max()
    sel = (local_arrival >= start) & (local_arrival < end)
    if not sel.any():
        raise DataError(f"{path}: no session arrives between {start} and {end} "
                        f"(the file covers {first.date()} to {last.date()}); choose another scenario.date")
    covered_until = last.normalize() + pd.Timedelta(days=1)
    if end > covered_until:
        days = max((covered_until - start) // pd.Timedelta(days=1), 0)
        n_days = duration_min // 1440 if duration_min % 1440 == 0 else duration_min / 1440
        raise ConfigError(f"scenario.n_days={n_days:g} is invalid: the run ({start.date()} to "
                          f"{(end - pd.Timedelta(minutes=1)).date()}) goes past the file's last day ({last.date()}, "
                          f"{path.name}): at most {days} day(s) from {start.date()}")
    return start, np.flatnonzero(sel.to_numpy())


def load_acn(path: str | Path, date: str, start_hour: float, tz: str, duration_min: int,
             p_max_kw: np.ndarray | float, request: str = "claimed", departure_key: str = "auto"
             ) -> tuple[pd.DataFrame, dict[str, int], pd.Timestamp, int]:
    """Sessions of an ACN-Data export that arrive in the run's window (``duration_min`` from
    ``date`` at ``start_hour`` local time; the ACN scenarios set it to 24 h x ``n_days``).

    Announced departure = ``estimated_departure`` where the driver claimed the session (else the
    median announced stay before it, `announced_stays_min`), actual departure = ``departure``;
    what a session takes = ``requested_energy`` (``request="claimed"``) or ``delivered_energy``
    (``"delivered"``, as peers evaluate on), the market told ``announced_kwh``, the request;
    ``delivered_kwh`` = ``delivered_energy`` (`evsim.scenario.chargers`). Returns (sessions,
    treatments, local start time, plugs at the site); ``sessions.attrs["history_overrun_min"]``
    holds ``departure - estimated_departure`` [min] of the file's sessions that ended before the
    run starts (the departure model's history, `evsim.departures`), ``["history_announced_stay_min"]``
    their ``estimated_departure - arrival`` and ``["history_driver"]`` whose they were (`departure_keys`).
    """
    path = Path(path)
    df = read_csv(path)
    require(df, ACN_COLUMNS, path)
    arrival, departure, estimate = (times(df, c, path) for c in ("arrival", "departure", "estimated_departure"))
    got = _energies(df, request, path)
    energy, claim = got[request], got["claimed"]
    check_order(arrival.to_numpy(), departure.to_numpy(), path, "departure")
    start, sub = _run_window(arrival, date, start_hour, tz, duration_min, path)
    n_plugs = int(df["station_id"].nunique())
    claimed = claimed_sessions(df)
    stay_min, none = announced_stays_min(arrival, estimate, claimed)
    driver = departure_keys(df, ~none, stay_min, departure_key, path)
    arr_min = minutes(arrival.iloc[sub], start)
    dep_min = minutes(departure.iloc[sub], start)
    sub_minute = dep_min < arr_min + 1
    dep_min = np.maximum(dep_min, arr_min + 1)  # sub-minute stays: at least one minute (counted)
    # the driver's estimate, or the arrival plus the median stay; at least a minute after the arrival
    planned = estimate.mask(none, arrival + pd.to_timedelta(stay_min, unit="min"))
    announced = np.maximum(minutes(planned.iloc[sub], start), arr_min + 1)
    e = energy[sub]
    p_max = np.broadcast_to(np.asarray(p_max_kw, dtype=float), e.shape)
    treatments = {
        "acn_no_announcement_planned_on_earlier_median": int(none[sub].sum()),
        "acn_departed_before_estimate": int(np.sum(dep_min < announced)),
        "acn_departed_after_estimate": int(np.sum(dep_min > announced)),
        "acn_stays_under_a_minute_set_to_one_minute": int(sub_minute.sum()),
        "acn_request_exceeds_announced_stay": int(np.sum(e > p_max * (announced - arr_min) / 60.0)),
        "acn_request_unclaimed": int(np.sum(~claimed[sub])),
    }
    ids = df["session_id"].iloc[sub].to_numpy() if "session_id" in df.columns else [f"acn{i}" for i in sub]
    sessions = pd.DataFrame({
        "session_id": np.asarray(ids, dtype=str),
        "arrival_min": arr_min, "departure_min": dep_min, "announced_departure_min": announced,
        "energy_kwh": e, "announced_kwh": claim[sub], "p_max_kw": p_max.copy(),
        "station_id": df["station_id"].iloc[sub].astype(str).to_numpy(),  # the EVSE (network=acn_*)
        "driver": driver[sub], **({"delivered_kwh": got["delivered"][sub]} if "delivered" in got else {}),
    }).sort_values(["arrival_min", "session_id"], kind="stable").reset_index(drop=True)
    ended = (departure < start).to_numpy()  # announced as in the run: a median where none
    sessions.attrs["history_overrun_min"] = (departure[ended] - planned[ended]).dt.total_seconds().to_numpy() / 60.0
    sessions.attrs["history_announced_stay_min"] = stay_min[ended]
    sessions.attrs["history_driver"] = driver[ended]
    return sessions, treatments, start, n_plugs


@functools.lru_cache(maxsize=1)
def acn_overruns_min() -> np.ndarray:
    """``departure - estimated_departure`` [min] of every session of the bundled ACN-Data files
    (both sites) whose driver announced a departure after the arrival (claimed sessions: the
    others' estimate is their real departure): the calibration of ``departure_info=noise``."""
    parts = []
    for path in ACN_BUNDLED.values():
        df = read_csv(Path(path))
        arrival, departure, estimate = (times(df, c, Path(path))
                                        for c in ("arrival", "departure", "estimated_departure"))
        ok = (estimate > arrival).to_numpy() & claimed_sessions(df)
        parts.append((departure[ok] - estimate[ok]).dt.total_seconds().to_numpy() / 60.0)
    out = np.concatenate(parts)
    out.setflags(write=False)
    return out


def _optional(df: pd.DataFrame, path: Path) -> dict[str, np.ndarray]:
    """A trace's optional columns, checked (`load_trace`, and ``delivered_kwh``: `evsim.scenario.chargers`)."""
    out = {}
    for col in ("announced_kwh", "delivered_kwh", "capacity_kwh", "soc_arrival"):
        if col in df.columns:  # a battery holds more than 0 kWh
            out[col] = floats(df, col, path, min_value=0.0, strict=col == "capacity_kwh")
    bad = np.flatnonzero(out.get("soc_arrival", np.zeros(0)) > 1.0)
    if bad.size:
        raise DataError(f"{path}: row {int(bad[0]) + 2}, column 'soc_arrival': {float(out['soc_arrival'][bad[0]])!r} "
                        "is above 1 (a state of charge, 0..1)")
    if "station_id" in df.columns:
        out["station_id"] = df["station_id"].astype(str).to_numpy()
    if "driver_id" in df.columns:
        out["driver"] = driver_codes(df["driver_id"])
    return out


def load_trace(path: str | Path, start: pd.Timestamp | None, default_p_max_kw: np.ndarray | float
               ) -> tuple[pd.DataFrame, pd.Timestamp | None]:
    """A user trace: columns ``arrival``, ``departure``, ``energy_kwh`` (+ optional ``session_id``,
    ``announced_departure``, ``announced_kwh`` (the driver's request, where ``energy_kwh``, what the
    session takes, differs), ``p_max_kw``, ``station_id`` (the EVSE, for a network whose EVSEs are
    named), ``driver_id`` (whose session it is, for the departure model's per-driver histories;
    empty: unknown), and for ``scenario.ev.battery=taper`` ``capacity_kwh`` and ``soc_arrival``,
    the battery and its state of charge at arrival, 0..1).

    Times are either numbers (minutes from the start of the run) or ISO 8601 timestamps (then
    counted from ``start``, or from midnight of the first arrival's day when ``start`` is None).
    ``sessions.attrs["p_max_kw_from_file"]`` tells whether the charger powers came from the file.
    """
    path = Path(path).expanduser()
    df = read_csv(path)
    require(df, TRACE_COLUMNS, path)
    if len(df) == 0:
        raise DataError(f"{path}: the trace has no sessions")
    numeric = pd.to_numeric(df["arrival"], errors="coerce").notna().all()
    cols = ["arrival", "departure"] + (["announced_departure"] if "announced_departure" in df.columns else [])
    mins: dict[str, np.ndarray] = {}
    if numeric:
        for col in cols:
            mins[col] = np.floor(floats(df, col, path, min_value=0.0)).astype(np.int64)
    else:
        ts = {col: times(df, col, path) for col in cols}
        if start is None:
            start = ts["arrival"].min().floor("D")
        elif start.tzinfo is None:
            start = start.tz_localize("UTC")
        for col in cols:
            mins[col] = minutes(ts[col], start)
        bad = np.flatnonzero(mins["arrival"] < 0)
        if bad.size:
            raise DataError(f"{path}: row {int(bad[0]) + 2}, column 'arrival': arrives before the start of the run "
                            f"({start})")
    check_order(mins["arrival"], mins["departure"], path, "departure")
    announced = mins.get("announced_departure", mins["departure"])
    if "announced_departure" in mins:
        check_order(mins["arrival"], announced, path, "announced_departure")
    energy = floats(df, "energy_kwh", path, min_value=0.0)
    p_max = (floats(df, "p_max_kw", path, min_value=0.0, strict=True) if "p_max_kw" in df.columns
             else np.broadcast_to(np.asarray(default_p_max_kw, dtype=float), energy.shape).copy())
    ids = df["session_id"].astype(str).to_numpy() if "session_id" in df.columns else \
        np.array([f"t{i:06d}" for i in range(len(df))])
    if pd.Index(ids).has_duplicates:
        r = int(np.flatnonzero(pd.Index(ids).duplicated())[0])
        raise DataError(f"{path}: row {r + 2}, column 'session_id': duplicate id {ids[r]!r}")
    sessions = pd.DataFrame({
        "session_id": ids, "arrival_min": mins["arrival"], "departure_min": mins["departure"],
        "announced_departure_min": announced, "energy_kwh": energy, "p_max_kw": p_max, **_optional(df, path),
    }).sort_values(["arrival_min", "session_id"], kind="stable").reset_index(drop=True)
    sessions.attrs["p_max_kw_from_file"] = "p_max_kw" in df.columns
    return sessions, start


class AcnRequest(StrEnum):
    """``scenario.request``: what energy an ACN session takes (the values:
    `AcnScenarioConfig.request`'s docstring)."""

    claimed = "claimed"
    delivered = "delivered"


@dataclass
class AcnScenarioConfig(ScenarioConfig):
    _target_: str = "evsim.scenario.traces.AcnSource"
    name: str = "acn_caltech"
    path: str | None = None
    """an ACN-Data CSV (null: the bundled file of `acn_caltech` / `acn_jpl`)."""
    date: str | None = None
    """YYYY-MM-DD: the first local day of the run (needed)."""
    n_days: int = 1
    """>= 1: the days of the run (``duration_h`` = 24 ``n_days``)."""
    timezone: str = "US/Pacific"
    """an IANA time zone: the site's."""
    request: AcnRequest = AcnRequest.claimed
    """what each session takes: `claimed` (its driver's request) or `delivered` (what it really
    took; the market is still told the driver's request unless ``information=actual_requests``)."""
    departure_key: DepartureKey = DepartureKey.auto
    """whose session each is, for the departure model's per-driver histories: `auto` (the file's
    ``userID`` column, else a claimed session's announced stay to the minute), `user`,
    `announced_stay`, `none` ([departures.md](departures.md))."""


class AcnSource(ScenarioSource):
    """Real sessions of an ACN-Data export (`load_acn`); the announced departure is the driver's
    estimate, the site's plugs its distinct ``station_id``."""

    Config = AcnScenarioConfig

    @classmethod
    def check(cls, cfg) -> None:
        if not cfg.date:
            raise invalid("scenario.date", cfg.date, "an ACN scenario needs a date (YYYY-MM-DD)")
        if cfg.n_days < 1:
            raise invalid("scenario.n_days", cfg.n_days, "must be >= 1")
        check_timezone("scenario.timezone", cfg.timezone)

    def sessions(self, cfg, rng: np.random.Generator, duration_min: int) -> SourceSessions:
        path = cfg.path or ACN_BUNDLED.get(cfg.name)
        if path is None:
            raise ConfigError(f"scenario.path=None is invalid: give the path of an ACN-Data CSV "
                              f"(bundled: {', '.join(ACN_BUNDLED)})")
        # p_max per session is drawn after loading, so the draw count is known
        sessions, treatments, start, n_plugs = load_acn(path, cfg.date, cfg.start_hour, cfg.timezone, duration_min,
                                                        float(cfg.ev.p_max_kw), str(cfg.request),
                                                        str(cfg.departure_key))
        history = np.asarray(sessions.attrs.get("history_overrun_min", np.zeros(0)), dtype=float)
        stays = np.asarray(sessions.attrs.get("history_announced_stay_min", np.zeros(0)), dtype=float)
        drivers = np.asarray(sessions.attrs.get("history_driver", np.full(history.size, -1)), dtype=np.int64)
        if cfg.ev.p_max_choices_kw:
            sessions["p_max_kw"] = draw_p_max(rng, len(sessions), cfg.ev)
        return SourceSessions(sessions, n_plugs=n_plugs, start=start, history_overrun_min=history,
                              history_announced_stay_min=stays, history_driver=drivers, treatments=treatments)


@dataclass
class TraceScenarioConfig(ScenarioConfig):
    _target_: str = "evsim.scenario.traces.TraceSource"
    name: str = "trace"
    path: str | None = None
    """the CSV: columns ``arrival``, ``departure``, ``energy_kwh`` ([scenarios.md](scenarios.md))."""
    date: str | None = None
    """YYYY-MM-DD, with timestamps: the local day the run starts (null: the first arrival's)."""
    timezone: str = "UTC"
    """an IANA time zone: the trace's timestamps'."""


class TraceSource(ScenarioSource):
    """A CSV of the user's own sessions (`load_trace`)."""

    Config = TraceScenarioConfig

    @classmethod
    def check(cls, cfg) -> None:
        if not cfg.path:
            raise invalid("scenario.path", cfg.path, "a trace scenario needs the path of a CSV file")
        check_timezone("scenario.timezone", cfg.timezone)

    def sessions(self, cfg, rng: np.random.Generator, duration_min: int) -> SourceSessions:
        start = None
        if cfg.date:
            start = (pd.Timestamp(cfg.date) + pd.Timedelta(hours=cfg.start_hour)).tz_localize(cfg.timezone)
        sessions, start = load_trace(cfg.path, start, float(cfg.ev.p_max_kw))
        if cfg.ev.p_max_choices_kw and not sessions.attrs.get("p_max_kw_from_file", False):
            sessions["p_max_kw"] = draw_p_max(rng, len(sessions), cfg.ev)
        return SourceSessions(sessions, n_plugs=len(sessions), start=start)
