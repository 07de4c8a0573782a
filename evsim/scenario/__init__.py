"""Scenarios: the sessions table, the station, the DSO and its storage, and the price series.

`build_scenario(cfg, rng)` turns the ``scenario`` config group into a frozen `Scenario`; every
random draw comes from the one `numpy.random.Generator` it is given. The sessions come from the
scenario source that ``scenario._target_`` names (`evsim.scenario.base`): evsim's are
`synthetic.PaperSource`, `synthetic.ElaadSource`, `traces.AcnSource` and `traces.TraceSource`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from evsim.battery import Batteries, battery_of_sessions
from evsim.errors import ConfigError, DataError, invalid
from evsim.evse import Pilot
from evsim.formulation import DRIVER_PI_C_PER_KWH, scale_dso_cost
from evsim.market import StorageState
from evsim.network import Network, NodeLimits
from evsim.network.config import build_network
from evsim.scenario.base import typed_scenario
from evsim.scenario.chargers import rate_stations
from evsim.scenario.prices import load_price_file, slot_prices
from evsim.scenario.synthetic import draw_choices
from evsim.scenario.traces import acn_overruns_min

__all__ = ["SESSION_COLUMNS", "Scenario", "Site", "build_scenario"]

SESSION_COLUMNS = ("session_id", "arrival_min", "departure_min", "announced_departure_min",
                   "energy_kwh", "announced_kwh", "p_max_kw", "p_min_kw", "eta", "w", "driver")
_PRICE_PAD_H = 48  # hours of price entries kept past the end of the run, for long MPC horizons


@dataclass(frozen=True, eq=False)
class Site:
    """The network of limits of a run and where its sessions are: each session's EVSE (an index
    into ``network.evse_ids``) and group, each node's limit per slot (``(K, slots)``, the run's
    and a margin past it)."""

    network: Network
    evse: np.ndarray
    group: np.ndarray
    limit_kw: np.ndarray


@dataclass(frozen=True, eq=False)
class Scenario:
    """Everything the world needs to run, fixed before the first event.

    ``sessions`` has one row per session (`SESSION_COLUMNS`), times in integer minutes from the
    start of the run, sorted by arrival. ``b_c_per_kwh`` covers the run and a margin past it.
    """

    name: str
    dt_min: int
    n_slots: int
    sessions: pd.DataFrame
    n_plugs: int
    on_plugs_full: str
    a_c_per_kw2h: float
    b_c_per_kwh: np.ndarray
    p_l_min_kw: float
    p_l_max_kw: float
    g_min_kw: float
    storage: StorageState | None
    pi_c_per_kwh: float = DRIVER_PI_C_PER_KWH
    time_preference_c_per_kwh_h: float = 0.0
    # departure overruns (actual - announced) [min] of sessions that ended before the run: the
    # departure model's history (evsim.departures)
    history_overrun_min: np.ndarray = field(default_factory=lambda: np.zeros(0))
    history_announced_stay_min: np.ndarray | None = None  # their announced stays [min]; None: unknown
    history_driver: np.ndarray | None = None  # whose they were (as the sessions' driver); None: unknown
    start: pd.Timestamp | None = None
    start_hour: float = 0.0  # the local time of day the run starts at [h]
    treatments: dict[str, int] = field(default_factory=dict)
    battery: Batteries | None = None  # the sessions' batteries when scenario.ev.battery=taper
    pilot: Pilot | None = None  # what the chargers can set (scenario.evse); None: any power
    site: Site | None = None  # the network of limits below the station (network group); None: none

    def node_limits(self, rows: np.ndarray, slot: int, horizon: int, prev_price=None) -> NodeLimits | None:
        """The node limits of the EVs ``rows`` over slots ``slot .. slot + horizon - 1``."""
        if self.site is None:
            return None
        s = self.site
        idx = np.minimum(np.arange(slot, slot + horizon), s.limit_kw.shape[1] - 1)
        return NodeLimits(names=s.network.node_names, coeff=s.network.coeff, group=s.group[rows],
                          limit_kw=s.limit_kw[:, idx], prev_price_c_per_kwh=prev_price)

    @property
    def dt_h(self) -> float:
        return self.dt_min / 60.0

    @property
    def n_sessions(self) -> int:
        return len(self.sessions)

    def b_over(self, slot: int, horizon: int) -> np.ndarray:
        """``b_tau`` for slots ``slot .. slot + horizon - 1`` (the last entry held past the data)."""
        idx = np.minimum(np.arange(slot, slot + horizon), self.b_c_per_kwh.size - 1)
        return self.b_c_per_kwh[idx]


def _complete(sessions: pd.DataFrame, ev_cfg, treatments: dict[str, int]) -> pd.DataFrame:
    """The sessions as the world needs them: the EVs' parameters, each station at the power its
    sessions show (`evsim.scenario.chargers`, unless the powers are drawn), `SESSION_COLUMNS`."""
    s = sessions if ev_cfg.p_max_choices_kw else rate_stations(sessions, float(ev_cfg.p_max_kw), treatments)
    s = s.copy()
    s["p_min_kw"] = float(ev_cfg.p_min_kw)
    s["eta"] = float(ev_cfg.eta)
    s["w"] = float(ev_cfg.w)
    if "driver" not in s.columns:
        s["driver"] = np.int64(-1)
    if "announced_kwh" not in s.columns:  # the driver announced what the session takes
        s["announced_kwh"] = s["energy_kwh"]
    s = s[list(SESSION_COLUMNS)]
    return s.reset_index(drop=True)


def _departure_info(sessions: pd.DataFrame, history: np.ndarray, info: str, rng: np.random.Generator,
                    treatments: dict[str, int], stays: np.ndarray | None = None, drivers: np.ndarray | None = None
                    ) -> tuple[pd.DataFrame, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """What the market is told of departures (``scenario.departure_info``): the announcements as
    they are; ``actual``, the real departures (an upper bound: no information is that good); or,
    for generated sessions, ``noise``: announcements off by overruns drawn from the ACN-Data
    sessions' own (the departure model then starts from that calibration). Returns the sessions
    and the departure model's history: overruns, announced stays and drivers."""
    s = sessions.copy()
    if info == "actual":
        s["announced_departure_min"] = s["departure_min"]
        return s, np.zeros(0), None, None
    if info == "noise":
        d = acn_overruns_min()
        draw = d[rng.integers(0, d.size, size=len(s))]
        announced = np.rint(s["departure_min"].to_numpy() - draw).astype(np.int64)
        low = s["arrival_min"].to_numpy() + 1
        treatments["noise_announcement_moved_after_arrival"] = int(np.sum(announced < low))
        s["announced_departure_min"] = np.maximum(announced, low)
        return s, d.copy(), None, None  # drawn whatever the stay: the pooled history is theirs
    return s, history, stays, drivers


_SOURCE_COLUMNS = ("arrival_min", "departure_min", "announced_departure_min", "energy_kwh", "p_max_kw")


def _source_frame(sessions, source) -> pd.DataFrame:
    """A source's sessions as the world needs them, or one `DataError` naming what is wrong:
    the columns of `SourceSessions`, integer minutes, departures after arrivals, requests >= 0;
    ``session_id`` numbered if the source gives none; sorted by arrival (stable)."""
    where = f"scenario source {source.__module__}.{source.__qualname__}"
    if not isinstance(sessions, pd.DataFrame):
        raise DataError(f"{where}: sessions must be a pandas DataFrame, got {type(sessions).__name__}")
    missing = [c for c in _SOURCE_COLUMNS if c not in sessions.columns]
    if missing:
        raise DataError(f"{where}: the sessions lack the column(s) {', '.join(missing)}; "
                        f"needed: {', '.join(_SOURCE_COLUMNS)} (+ optional session_id)")
    for col in ("arrival_min", "departure_min", "announced_departure_min"):
        if not pd.api.types.is_integer_dtype(sessions[col]):
            raise DataError(f"{where}: column {col!r} must hold integer minutes, got {sessions[col].dtype}")
    bad = np.flatnonzero(sessions["departure_min"].to_numpy() <= sessions["arrival_min"].to_numpy())
    if bad.size:
        raise DataError(f"{where}: session row {bad[0]} departs at or before it arrives "
                        "(departure_min must be > arrival_min)")
    for col, low in (("energy_kwh", 0.0), ("p_max_kw", 0.0), ("announced_kwh", 0.0)):
        if col not in sessions.columns:  # announced_kwh is optional
            continue
        v = sessions[col].to_numpy(dtype=float)
        if not (np.isfinite(v).all() and (v >= low).all()):
            raise DataError(f"{where}: column {col!r} must be finite and >= {low:g}")
    if "driver" in sessions.columns and not (pd.api.types.is_integer_dtype(sessions["driver"])
                                             and (sessions["driver"].to_numpy() >= -1).all()):
        raise DataError(f"{where}: column 'driver' must hold integers >= 0 (a driver) or -1 (unknown)")
    s = sessions
    if "session_id" not in s.columns:
        s = s.assign(session_id=[f"s{i:06d}" for i in range(len(s))])
    if not s["arrival_min"].is_monotonic_increasing:
        s = s.sort_values("arrival_min", kind="stable").reset_index(drop=True)
    return s


def build_scenario(cfg, rng: np.random.Generator, network=None,
                   placement_rng: np.random.Generator | None = None) -> Scenario:
    """Build the `Scenario` described by the (validated) ``scenario`` config node; with a
    ``network`` config node of nodes below the station, its `Site`, the sessions placed on EVSEs
    with draws from ``placement_rng`` (a stream of its own: the sessions stay those of the
    station alone)."""
    cfg, source = typed_scenario(cfg)
    dt_min = round(cfg.dt_h * 60)
    n_slots = round(cfg.duration_h / cfg.dt_h)
    duration_min = n_slots * dt_min
    got = source().sessions(cfg, rng, duration_min)
    sessions, start, treatments = _source_frame(got.sessions, source), got.start, dict(got.treatments)
    history, n_plugs_default = got.history_overrun_min, got.n_plugs
    stays = getattr(got, "history_announced_stay_min", None)
    if stays is not None and np.asarray(stays).size != np.asarray(history).size:
        stays = None  # a source of one's own that gives them for some sessions only: pooled
    drivers = getattr(got, "history_driver", None)
    if drivers is not None and np.asarray(drivers).size != np.asarray(history).size:
        drivers = None  # as for the stays: no driver known
    sessions, history, stays, drivers = _departure_info(sessions, history, str(cfg.departure_info), rng,
                                                        treatments, stays, drivers)

    late = sessions["arrival_min"].to_numpy() >= duration_min
    if late.any():
        treatments["sessions_arriving_after_end_dropped"] = int(late.sum())
        sessions = sessions.loc[~late].reset_index(drop=True)
    if len(sessions) == 0:
        raise ConfigError(f"scenario {cfg.name!r}: no session arrives during the run "
                          f"({cfg.duration_h} h); check scenario.date / duration_h")
    sessions = _report(sessions, cfg.report)
    treatments["sessions_still_plugged_at_end"] = int(np.sum(sessions["departure_min"].to_numpy() > duration_min))
    given = {c: sessions[c].to_numpy(float) for c in ("capacity_kwh", "soc_arrival") if c in sessions.columns}
    located = sessions[["session_id", "station_id"] if "station_id" in sessions.columns else ["session_id"]]
    sessions = _complete(sessions, cfg.ev, treatments)

    d = cfg.dso
    n_b = n_slots + int(_PRICE_PAD_H * 60 // dt_min)
    b = _dso_prices(d, float(cfg.start_hour), dt_min, n_b, treatments)
    p_l_max = (float(d.p_l_max_kw_per_session) * len(sessions) if d.p_l_max_kw_per_session is not None
               else float(d.p_l_max_kw))
    if d.p_l_min_kw > p_l_max:
        raise ConfigError(f"scenario.dso.p_l_min_kw={d.p_l_min_kw} is invalid: must be <= the station limit {p_l_max}")
    n_plugs = int(cfg.n_plugs) if cfg.n_plugs is not None else int(n_plugs_default)
    # a station of any size as congested at its limit as the paper's, unless a is given
    a = (float(d.a_c_per_kw2h) if d.a_c_per_kw2h is not None
         else scale_dso_cost(p_l_max, float(d.b_c_per_kwh), float(d.marginal_cost_at_limit_c_per_kwh)))
    battery = _cars_and_batteries(cfg.ev, sessions, rng, given, treatments)
    site = _site(network, located, p_l_max, dt_min, n_b, float(cfg.start_hour), placement_rng, treatments)
    return Scenario(
        name=str(cfg.name), dt_min=dt_min, n_slots=n_slots, sessions=sessions, n_plugs=n_plugs,
        on_plugs_full=str(cfg.on_plugs_full), a_c_per_kw2h=a, b_c_per_kwh=b,
        p_l_min_kw=float(d.p_l_min_kw), p_l_max_kw=p_l_max, g_min_kw=-np.inf if d.allow_export else 0.0,
        storage=_storage(cfg.storage), pi_c_per_kwh=float(cfg.ev.pi_c_per_kwh),
        history_overrun_min=history, history_announced_stay_min=stays, history_driver=drivers,
        time_preference_c_per_kwh_h=float(cfg.ev.time_preference_c_per_kwh_h),
        start=start, start_hour=float(cfg.start_hour), treatments=treatments, battery=battery,
        pilot=_pilot(cfg.evse), site=site,
    )


def _report(sessions: pd.DataFrame, report) -> pd.DataFrame:
    """The sessions with one driver's report changed (``scenario.report``): its announced departure
    moved (at least a minute after its arrival), its request scaled."""
    if report.session is None:
        return sessions
    row = int(report.session)
    if not 0 <= row < len(sessions):
        raise invalid("scenario.report.session", report.session, f"must be a session's row, 0-{len(sessions) - 1}")
    shift, factor = float(report.departure_shift_h), float(report.request_factor)
    if not np.isfinite(shift):
        raise invalid("scenario.report.departure_shift_h", shift, "must be a finite number [h]")
    if not (np.isfinite(factor) and factor > 0):
        raise invalid("scenario.report.request_factor", factor, "must be a finite number > 0")
    s = sessions.copy()
    announced = round(float(s.at[row, "announced_departure_min"]) + 60.0 * shift)
    s.at[row, "announced_departure_min"] = max(announced, int(s.at[row, "arrival_min"]) + 1)
    s.at[row, "energy_kwh"] = float(s.at[row, "energy_kwh"]) * factor
    return s


def _dso_prices(d, start_hour: float, dt_min: int, n_b: int, treatments: dict) -> np.ndarray:
    """The DSO's linear cost ``b`` over ``n_b`` slots [c/kWh]: the price series of the day, scaled
    and shifted, or the flat ``b_c_per_kwh``."""
    if not d.price_series:
        return np.full(n_b, float(d.b_c_per_kwh))
    series = load_price_file(d.price_series)
    b, filled = slot_prices(series, d.price_date, d.price_tz, start_hour, dt_min, n_b)
    treatments["price_hours_filled_from_previous"] = filled
    return b * float(d.price_scale) + float(d.price_offset_c_per_kwh)


def _storage(st) -> StorageState | None:
    """The storage unit of ``scenario.storage``; None when it is not enabled."""
    if not st.enabled:
        return None
    return StorageState(x_kwh=float(st.x0_kwh), x_ref_kwh=float(st.x_ref_kwh), capacity_kwh=float(st.capacity_kwh),
                        p_min_kw=float(st.p_min_kw), p_max_kw=float(st.p_max_kw), delta=float(st.delta),
                        rho=float(st.rho))


def _cars_and_batteries(ev, sessions: pd.DataFrame, rng: np.random.Generator, given: dict,
                        treatments: dict) -> Batteries | None:
    """The cars' onboard chargers (they cap ``sessions.p_max_kw``, in place) and, with
    ``ev.battery=taper``, the batteries (from the data where ``given`` has them)."""
    if ev.car_p_max_choices_kw:
        car = draw_choices(rng, len(sessions), list(ev.car_p_max_choices_kw), list(ev.car_p_max_weights))
        treatments["sessions_limited_by_their_car"] = int(np.sum(car < sessions["p_max_kw"].to_numpy()))
        sessions["p_max_kw"] = np.minimum(sessions["p_max_kw"].to_numpy(), car)
    if ev.battery != "taper":
        return None
    battery = battery_of_sessions(sessions["energy_kwh"].to_numpy(), list(ev.battery_capacity_choices_kwh),
                                  float(ev.departure_soc), float(ev.taper_soc),
                                  weights=list(ev.battery_capacity_weights), rng=rng, **given)
    if given:
        treatments["batteries_from_the_data"] = len(sessions)
    treatments["battery_requests_above_what_the_battery_holds"] = int(np.sum(
        sessions["energy_kwh"].to_numpy() > battery.capacity_kwh * (1.0 - battery.soc_arrival) + 1e-9))
    return battery


def _site(network_cfg, located: pd.DataFrame, station_limit_kw: float, dt_min: int, n_limit_slots: int,
          start_hour: float, rng: np.random.Generator | None, treatments: dict) -> Site | None:
    """The network of limits (``network`` config group) with every session placed on an EVSE."""
    network = build_network(network_cfg, station_limit_kw)
    if network is None:
        return None
    if rng is None:
        raise ConfigError("a network of limits needs the run's placement stream (build_scenario(placement_rng=...))")
    evse = network.place(located, rng, treatments)
    return Site(network=network, evse=evse, group=network.evse_group[evse],
                limit_kw=network.limits_kw(n_limit_slots, dt_min, start_hour))


def _pilot(evse) -> Pilot | None:
    if evse.pilot == "continuous":
        return None
    v = float(evse.voltage_v) / 1000.0
    return Pilot(kind=str(evse.pilot), min_kw=float(evse.min_current_a) * v,
                 steps_kw=tuple(float(i) * v for i in evse.currents_a))
