"""Typed configuration schemas (registered in Hydra's ConfigStore) and value checks.

Hydra checks types and unknown keys against these dataclasses when it composes a config;
`validate` then checks values, and raises one `ConfigError` naming the key, the value and what
is allowed. Mechanism parameters are checked by each mechanism's constructor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from evsim.errors import ConfigError

__all__ = ["EvConfig", "DsoConfig", "StorageConfig", "ScenarioConfig", "MarketConfig",
           "OutputConfig", "EvsimConfig", "register_schemas", "validate", "SCENARIO_SOURCES"]

SCENARIO_SOURCES = ("paper", "elaad", "acn", "trace")


@dataclass
class EvConfig:
    p_max_kw: float = 22.0
    p_min_kw: float = 0.0
    eta: float = 1.0
    w: float = 10.0
    # what a driver loses per kWh not delivered by departure [c/kWh]: the price of buying it at a
    # public fast charger (Fastned's standard tariff in NL, BE and DE since Nov 2021: 0.69 EUR/kWh)
    pi_c_per_kwh: float = 69.0
    # what a kWh delivered an hour sooner is worth to a driver [c/kWh per h]: charge early, in case
    # plans change (0: indifferent, the paper's model)
    time_preference_c_per_kwh_h: float = 3.0
    # optional mix of charger powers: p_max drawn from these with these weights
    p_max_choices_kw: list[float] = field(default_factory=list)
    p_max_weights: list[float] = field(default_factory=list)


@dataclass
class DsoConfig:
    # null: scaled with the station, so that its marginal cost at the limit is marginal_cost_at_limit
    a_c_per_kw2h: Optional[float] = 0.06
    b_c_per_kwh: float = 0.9
    marginal_cost_at_limit_c_per_kwh: float = 12.9  # the paper's: 2 * 0.06 * 100 + 0.9
    # real-time energy price for b_tau: null, a CSV path, or "nl_day_ahead_2023" (bundled)
    price_series: Optional[str] = None
    price_date: Optional[str] = None
    price_tz: str = "Europe/Amsterdam"
    price_scale: float = 1.0
    price_offset_c_per_kwh: float = 0.0
    p_l_min_kw: float = 0.0
    p_l_max_kw: Optional[float] = 100.0
    p_l_max_kw_per_session: Optional[float] = None
    allow_export: bool = False


@dataclass
class StorageConfig:
    enabled: bool = True
    capacity_kwh: float = 200.0
    x0_kwh: float = 100.0
    x_ref_kwh: float = 100.0
    p_min_kw: float = -100.0
    p_max_kw: float = 100.0
    delta: float = 1.0
    rho: float = 4.0  # [c/(kWh^2 h)]; the paper's 1 per 15-min slot


@dataclass
class ScenarioConfig:
    name: str = "paper"
    source: str = "paper"
    dt_h: float = 0.25
    duration_h: float = 12.0
    start_hour: float = 7.0
    n_sessions: int = 20
    n_plugs: Optional[int] = None
    on_plugs_full: str = "reject"
    # paper generator
    arrival_window_h: list[float] = field(default_factory=lambda: [0.0, 6.0])
    dwell_h: list[float] = field(default_factory=lambda: [2.0, 6.0])
    energy_kwh: list[float] = field(default_factory=lambda: [10.0, 30.0])
    # ElaadNL generator
    profile: str = "workplace"
    # real traces
    path: Optional[str] = None
    date: Optional[str] = None
    n_days: int = 1
    timezone: str = "US/Pacific"
    # what the market is told of departures: announced (the drivers' estimates; generated
    # sessions announce their real departure), actual (the real departures: an upper bound), noise
    # (generated sessions: announcements off by the ACN-Data sessions' own overruns)
    departure_info: str = "announced"
    request: str = "claimed"  # ACN: claimed (the driver's request) or delivered (ACN's delivered energy)
    ev: EvConfig = field(default_factory=EvConfig)
    dso: DsoConfig = field(default_factory=DsoConfig)
    storage: StorageConfig = field(default_factory=StorageConfig)


@dataclass
class MarketConfig:
    horizon: str = "latest_departure"  # paper method 2; "fixed" is method 1
    horizon_h: float = 24.0  # H for "fixed"; an upper bound for "latest_departure" [h]
    initial_price_c_per_kwh: float = 16.0
    on_solver_failure: str = "fallback"  # or "stop"
    # early_value: a kWh delivered sooner is worth the unmet energy it avoids should the EV leave
    # early (pi times the drop in its probability of still being plugged in, learned from the
    # sessions that ended); none: trust the announcements. Overstays are re-estimated either way.
    departure_risk: str = "early_value"


@dataclass
class OutputConfig:
    figures: bool = True
    progress: str = "auto"  # auto | always | never
    ev_slots: bool = True


@dataclass
class EvsimConfig:
    seed: int = 0
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    mechanism: Any = None
    market: MarketConfig = field(default_factory=MarketConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    experiment: Any = None  # a preset of conf/experiment/ (python -m evsim +experiment=NAME)


def register_schemas() -> None:
    """Register the schemas; conf/config.yaml pulls ``evsim_schema`` in from its defaults."""
    cs = ConfigStore.instance()
    cs.store(name="evsim_schema", node=EvsimConfig)


register_schemas()


def _fail(key: str, value: Any, allowed: str) -> ConfigError:
    return ConfigError(f"{key}={value!r} is invalid: {allowed}")


def _whole(x: float) -> bool:
    return abs(x - round(x)) <= 1e-9 * max(1.0, abs(x))


# the keys each scenario source reads; a key of another source that a user changed is an error
_SOURCE_KEYS = {
    "paper": {"n_sessions", "arrival_window_h", "dwell_h", "energy_kwh"},
    "elaad": {"n_sessions", "profile"},
    "acn": {"path", "date", "n_days", "timezone", "request"},
    "trace": {"path", "date", "timezone"},
}


def _unknown_keys(node: DictConfig, schema, prefix: str) -> None:
    """A key the schema does not know (``+scenario.n_sesions=10`` adds one past Hydra's check)."""
    import dataclasses
    import difflib
    fields = {f.name: f for f in dataclasses.fields(schema)}
    for key in node.keys():
        if key not in fields:
            near = difflib.get_close_matches(str(key), list(fields), n=1)
            hint = f" (did you mean {prefix}{near[0]}?)" if near else ""
            raise ConfigError(f"{prefix}{key} is not a known key{hint}: allowed: {', '.join(fields)}")
        sub = fields[key].default_factory if fields[key].default_factory is not dataclasses.MISSING else None
        if sub is not None and dataclasses.is_dataclass(sub) and isinstance(node[key], DictConfig):
            _unknown_keys(node[key], sub, f"{prefix}{key}.")


def _keys_of_other_sources(s: DictConfig) -> None:
    """Keys that only another scenario source reads, changed from their default: ignored, so refused."""
    defaults = ScenarioConfig()
    mine = _SOURCE_KEYS.get(s.source, set())
    for key in sorted(set().union(*_SOURCE_KEYS.values()) - mine):
        value = s.get(key)
        default = getattr(defaults, key)
        if (list(value) if isinstance(value, (list, tuple)) or OmegaConf.is_list(value) else value) != default:
            users = ", ".join(src for src, keys in _SOURCE_KEYS.items() if key in keys)
            raise _fail(f"scenario.{key}", OmegaConf.to_container(value) if OmegaConf.is_list(value) else value,
                        f"does not apply to scenario source {s.source!r} (read by: {users})")


def _timezone(key: str, value: Any) -> None:
    from zoneinfo import ZoneInfo, ZoneInfoNotFoundError
    try:
        ZoneInfo(str(value))
    except (ZoneInfoNotFoundError, ValueError):
        raise _fail(key, value, "must be an IANA time zone name, e.g. US/Pacific, Europe/Amsterdam, UTC") from None


def validate(cfg: DictConfig | dict) -> None:
    """Check the values of a composed config; raise `ConfigError` at the first bad key."""
    c = OmegaConf.create(cfg) if not isinstance(cfg, DictConfig) else cfg
    for key, schema in (("scenario", ScenarioConfig), ("market", MarketConfig), ("output", OutputConfig)):
        if isinstance(c.get(key), DictConfig):
            _unknown_keys(c[key], schema, f"{key}.")
    if not isinstance(c.seed, int) or isinstance(c.seed, bool) or c.seed < 0:
        raise _fail("seed", c.seed, "must be an integer >= 0")
    s = c.scenario

    def pos(key: str, value: Any, strict: bool = True) -> None:
        if value is None or not isinstance(value, (int, float)) or not math.isfinite(value) or (
                value <= 0 if strict else value < 0):
            raise _fail(key, value, "must be a finite number " + ("> 0" if strict else ">= 0"))

    if s.source not in SCENARIO_SOURCES:
        raise _fail("scenario.source", s.source, f"allowed: {', '.join(SCENARIO_SOURCES)}")
    pos("scenario.dt_h", s.dt_h)
    if not _whole(s.dt_h * 60):
        raise _fail("scenario.dt_h", s.dt_h, "must be a whole number of minutes (dt_h * 60 an integer)")
    pos("scenario.duration_h", s.duration_h)
    if not _whole(s.duration_h / s.dt_h):
        raise _fail("scenario.duration_h", s.duration_h, f"must be a whole number of slots of dt_h={s.dt_h}")
    if round(s.duration_h / s.dt_h) < 1:
        raise _fail("scenario.duration_h", s.duration_h, "must give a horizon of at least 1 slot")
    if s.source in ("paper", "elaad") and (not isinstance(s.n_sessions, int) or s.n_sessions < 1):
        raise _fail("scenario.n_sessions", s.n_sessions, "must be an integer >= 1 (a fleet of 0 sessions has nothing to simulate)")
    if s.n_plugs is not None and s.n_plugs < 1:
        raise _fail("scenario.n_plugs", s.n_plugs, "must be >= 1, or null for one plug per session")
    if s.on_plugs_full not in ("reject", "queue"):
        raise _fail("scenario.on_plugs_full", s.on_plugs_full, "allowed: reject, queue")
    if s.n_days < 1:
        raise _fail("scenario.n_days", s.n_days, "must be >= 1")
    for key in ("arrival_window_h", "dwell_h", "energy_kwh"):
        v = list(s[key])
        if len(v) != 2 or not (0 <= v[0] <= v[1]):
            raise _fail(f"scenario.{key}", v, "must be [low, high] with 0 <= low <= high")
    if s.source == "paper" and s.arrival_window_h[1] > s.duration_h:
        raise _fail("scenario.arrival_window_h", list(s.arrival_window_h), f"must end by duration_h={s.duration_h}")
    if s.source == "trace" and not s.path:
        raise _fail("scenario.path", s.path, "a trace scenario needs the path of a CSV file")
    if s.source == "acn" and not s.date:
        raise _fail("scenario.date", s.date, "an ACN scenario needs a date (YYYY-MM-DD)")
    _keys_of_other_sources(s)
    infos = ("announced", "actual", "noise") if s.source in ("paper", "elaad") else ("announced", "actual")
    if s.departure_info not in infos:
        raise _fail("scenario.departure_info", s.departure_info, f"allowed for source {s.source!r}: {', '.join(infos)}")
    if s.request not in ("claimed", "delivered"):
        raise _fail("scenario.request", s.request, "allowed: claimed, delivered")
    _timezone("scenario.timezone", s.timezone)

    ev = s.ev
    pos("scenario.ev.p_max_kw", ev.p_max_kw)
    pos("scenario.ev.p_min_kw", ev.p_min_kw, strict=False)
    if ev.p_min_kw > ev.p_max_kw:
        raise _fail("scenario.ev.p_min_kw", ev.p_min_kw, f"must be <= scenario.ev.p_max_kw={ev.p_max_kw}")
    if not (0 < ev.eta <= 1):
        raise _fail("scenario.ev.eta", ev.eta, "must be in (0, 1]")
    pos("scenario.ev.w", ev.w)
    pos("scenario.ev.pi_c_per_kwh", ev.pi_c_per_kwh)
    pos("scenario.ev.time_preference_c_per_kwh_h", ev.time_preference_c_per_kwh_h, strict=False)
    if len(ev.p_max_choices_kw) != len(ev.p_max_weights):
        raise _fail("scenario.ev.p_max_weights", list(ev.p_max_weights),
                    f"must have one weight per entry of p_max_choices_kw ({len(ev.p_max_choices_kw)})")
    for i, p in enumerate(ev.p_max_choices_kw):
        pos(f"scenario.ev.p_max_choices_kw[{i}]", p)
    if ev.p_max_weights and (min(ev.p_max_weights) < 0 or sum(ev.p_max_weights) <= 0):
        raise _fail("scenario.ev.p_max_weights", list(ev.p_max_weights), "must be >= 0 with a positive sum")

    d = s.dso
    if d.a_c_per_kw2h is not None:
        pos("scenario.dso.a_c_per_kw2h", d.a_c_per_kw2h)
    elif not (isinstance(d.marginal_cost_at_limit_c_per_kwh, (int, float))
              and d.marginal_cost_at_limit_c_per_kwh > d.b_c_per_kwh):
        raise _fail("scenario.dso.marginal_cost_at_limit_c_per_kwh", d.marginal_cost_at_limit_c_per_kwh,
                    f"must exceed scenario.dso.b_c_per_kwh={d.b_c_per_kwh} (it sets a_c_per_kw2h=null)")
    if d.price_series is None and not math.isfinite(d.b_c_per_kwh):
        raise _fail("scenario.dso.b_c_per_kwh", d.b_c_per_kwh, "must be finite")
    if d.price_series is not None and not d.price_date:
        raise _fail("scenario.dso.price_date", d.price_date, "a price series needs a date (YYYY-MM-DD)")
    _timezone("scenario.dso.price_tz", d.price_tz)
    pos("scenario.dso.p_l_min_kw", d.p_l_min_kw, strict=False)
    if d.p_l_max_kw is None and d.p_l_max_kw_per_session is None:
        raise _fail("scenario.dso.p_l_max_kw", None, "give p_l_max_kw or p_l_max_kw_per_session")
    if d.p_l_max_kw_per_session is not None:
        pos("scenario.dso.p_l_max_kw_per_session", d.p_l_max_kw_per_session)
    else:
        pos("scenario.dso.p_l_max_kw", d.p_l_max_kw)
        if d.p_l_min_kw > d.p_l_max_kw:
            raise _fail("scenario.dso.p_l_min_kw", d.p_l_min_kw, f"must be <= scenario.dso.p_l_max_kw={d.p_l_max_kw}")

    st = s.storage
    if st.enabled:
        pos("scenario.storage.capacity_kwh", st.capacity_kwh)
        for key in ("x0_kwh", "x_ref_kwh"):
            if not (0 <= st[key] <= st.capacity_kwh):
                raise _fail(f"scenario.storage.{key}", st[key], f"must be in [0, capacity_kwh={st.capacity_kwh}]")
        if st.p_min_kw > 0:
            raise _fail("scenario.storage.p_min_kw", st.p_min_kw, "must be <= 0 (negative charges the storage)")
        if st.p_max_kw < 0:
            raise _fail("scenario.storage.p_max_kw", st.p_max_kw, "must be >= 0 (positive discharges)")
        if not (0 < st.delta <= 1):
            raise _fail("scenario.storage.delta", st.delta, "must be in (0, 1]")
        pos("scenario.storage.rho", st.rho, strict=False)

    m = c.market
    if m.horizon not in ("latest_departure", "fixed"):
        raise _fail("market.horizon", m.horizon, "allowed: latest_departure (paper method 2), fixed (method 1)")
    if (not isinstance(m.horizon_h, (int, float)) or not math.isfinite(m.horizon_h)
            or m.horizon_h < s.dt_h * (1 - 1e-9)):
        raise _fail("market.horizon_h", m.horizon_h,
                    f"must be a number of hours >= scenario.dt_h={s.dt_h} (a horizon of 0 slots plans nothing)")
    pos("market.initial_price_c_per_kwh", m.initial_price_c_per_kwh, strict=False)
    if m.departure_risk not in ("early_value", "none"):
        raise _fail("market.departure_risk", m.departure_risk, "allowed: early_value, none")
    if m.on_solver_failure not in ("stop", "fallback"):
        raise _fail("market.on_solver_failure", m.on_solver_failure, "allowed: stop, fallback")
    if c.output.progress not in ("auto", "always", "never"):
        raise _fail("output.progress", c.output.progress, "allowed: auto, always, never")
    if c.mechanism is None or "_target_" not in c.mechanism:
        raise _fail("mechanism", None if c.mechanism is None else OmegaConf.to_container(c.mechanism),
                    "choose one with mechanism=<name> (a file in conf/mechanism/)")


def _mul(a: float, b: float) -> float:
    return a * b


if not OmegaConf.has_resolver("evsim_mul"):
    OmegaConf.register_new_resolver("evsim_mul", _mul)
