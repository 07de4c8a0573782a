"""What every scenario has, and what a scenario source is.

A *scenario source* says where a run's sessions come from (a generator, a data set, a file). It
is one class, named by the scenario config's ``_target_``, with

- ``Config``: its schema, a dataclass that extends `ScenarioConfig` (the keys every scenario
  has: slots, station, DSO, storage, the EVs' parameters) with the keys the source reads;
- ``check(cfg)`` (optional): value checks of its own keys, raising `ConfigError`;
- ``sessions(cfg, rng, duration_min) -> SourceSessions``: the sessions, drawn from ``rng`` only.

`evsim.scenario.build_scenario` does the rest (departure information, the station, prices,
storage). A source of one's own is one module and one YAML file (docs/scenarios.md):
``_target_: my_module.MySource`` and its keys, with ``/scenario_schema/common@_here_`` in the
YAML's defaults for the common keys' defaults. evsim's own sources register their schemas with
Hydra (`evsim.config`), so that their keys are typed when the config is composed; a source of
one's own is typed by its ``Config`` when the run is validated.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Protocol, cast

import numpy as np
import pandas as pd

from evsim.errors import ConfigError, schema_reason
from evsim.formulation import DRIVER_PI_C_PER_KWH, MARGINAL_COST_AT_LIMIT_C_PER_KWH

__all__ = [
    "BatteryModel",
    "DepartureInfo",
    "DsoConfig",
    "EvConfig",
    "EvseConfig",
    "PilotRule",
    "PlugsFull",
    "ScenarioConfig",
    "ScenarioSource",
    "Source",
    "SourceSessions",
    "StorageConfig",
    "check_timezone",
    "source_class",
    "typed_node",
    "typed_scenario",
    "unknown_keys",
]


class BatteryModel(StrEnum):
    """``scenario.ev.battery``: the battery's charging curve (`evsim.battery`; the values:
    `EvConfig.battery`'s docstring)."""

    ideal = "ideal"
    taper = "taper"


class PilotRule(StrEnum):
    """``scenario.evse.pilot``: what currents the chargers can set (`evsim.evse.Pilot`; the
    values: `EvseConfig.pilot`'s docstring)."""

    continuous = "continuous"
    deadband = "deadband"
    steps = "steps"


class DepartureInfo(StrEnum):
    """``scenario.departure_info``: what the market is told of departures, for every source (the
    values: `ScenarioConfig.departure_info`'s docstring)."""

    announced = "announced"
    actual = "actual"


class PlugsFull(StrEnum):
    """``scenario.on_plugs_full``: a session that finds every plug taken (the values:
    `ScenarioConfig.on_plugs_full`'s docstring)."""

    reject = "reject"
    queue = "queue"


@dataclass
class EvConfig:
    """The sessions' cars and drivers (``scenario.ev.*``)."""

    p_max_kw: float = 22.0
    """> 0 [kW]: each session's charging power limit (its charger's)."""
    p_min_kw: float = 0.0
    """[kW], at most ``p_max_kw``: each session's least power while plugged in."""
    eta: float = 1.0
    """(0, 1]: the charging efficiency (kWh stored per kWh drawn)."""
    w: float = 10.0
    """> 0 [c/h]: the utility weight of ``w log(1 + p)``."""
    pi_c_per_kwh: float = DRIVER_PI_C_PER_KWH
    """> 0 [c/kWh]: what a driver loses per kWh not delivered by departure, the market's price cap
    (the paper's 1000; `evsim.formulation`)."""
    time_preference_c_per_kwh_h: float = 3.0
    """>= 0 [c/kWh per h]: what a kWh delivered an hour sooner is worth to the online planners,
    counted from now (charge early, in case plans change; 0: indifferent, the paper's model); not
    in the welfare ([departures.md](departures.md))."""
    p_max_choices_kw: list[float] = field(default_factory=list)
    """[kW]: a mix of charger powers, each session's drawn from these (``[]``: ``p_max_kw``)."""
    p_max_weights: list[float] = field(default_factory=list)
    """the weights of ``p_max_choices_kw`` (``[]``: equal)."""
    battery: BatteryModel = BatteryModel.ideal
    """the battery's charging curve (`evsim.battery`): `ideal` (full power until the request is
    met), `taper` (full power up to ``taper_soc``, then falling linearly to zero at full;
    [scenarios.md](scenarios.md))."""
    taper_soc: float = 0.8
    """(0, 1): where the taper starts."""
    battery_capacity_choices_kwh: list[float] = field(default_factory=lambda: [24.0, 40.0, 60.0, 75.0, 100.0])
    """[kWh], ``taper``: the sessions' battery capacities, drawn with ``battery_capacity_weights``;
    without weights each session's is the smallest that holds its request at ``departure_soc``."""
    battery_capacity_weights: list[float] = field(default_factory=list)
    """the weights of ``battery_capacity_choices_kwh`` (``[]``: the smallest that holds the request)."""
    departure_soc: float = 0.9
    """(0, 1]: the state of charge the request brings the battery to (it sets the state of charge at
    arrival)."""
    car_p_max_choices_kw: list[float] = field(default_factory=list)
    """[kW]: the cars' onboard chargers, a draw from these caps each session's power below its
    charger's, ``p_max = min(charger, car)`` (``[]``: the charger's alone)."""
    car_p_max_weights: list[float] = field(default_factory=list)
    """the weights of ``car_p_max_choices_kw`` (``[]``: equal)."""


@dataclass
class EvseConfig:
    """The chargers' pilot signal: what currents the hardware can set (``scenario.evse.*``,
    `evsim.world.physics`); the world rounds each setpoint down to it."""

    pilot: PilotRule = PilotRule.continuous
    """`continuous` (any power up to ``p_max``), `deadband` (nothing between 0 and
    ``min_current_a``, J1772's 6 A), `steps` (only the currents of ``currents_a``, and 0)."""
    voltage_v: float = 230.0
    """> 0 [V]: ``P [kW] = voltage_v I / 1000`` (three-phase: 3 x 230)."""
    min_current_a: float = 6.0
    """> 0 [A], ``deadband``: the least current but 0."""
    currents_a: list[float] = field(default_factory=lambda: [8.0, 16.0, 24.0, 32.0])
    """[A], ``steps``: the currents the charger can set (and 0)."""


@dataclass
class DsoConfig:
    """The DSO's cost ``C(g) = a g^2 + b g`` and the station's limits (``scenario.dso.*``)."""

    a_c_per_kw2h: float | None = 0.06
    """>= 0 [c/(kW^2 h)]: ``a``; null: set so that the marginal cost at the station limit,
    ``2 a p_l_max + b``, is ``marginal_cost_at_limit_c_per_kwh`` (a station of any size as
    congested at its limit as the paper's)."""
    b_c_per_kwh: float = 0.9
    """[c/kWh]: ``b``, the energy price (replaced by ``price_series`` where one is given)."""
    marginal_cost_at_limit_c_per_kwh: float = MARGINAL_COST_AT_LIMIT_C_PER_KWH
    """> ``b_c_per_kwh`` [c/kWh], with ``a_c_per_kw2h: null``: the DSO's marginal cost at the
    station limit (the paper's: 2 x 0.06 x 100 + 0.9)."""
    price_series: str | None = None
    """a real-time price for ``b``: `nl_day_ahead_2023` (bundled) or a CSV (``utc_start``,
    ``eur_per_mwh``); null: the constant ``b_c_per_kwh``."""
    price_date: str | None = None
    """YYYY-MM-DD: the day of ``price_series`` the run starts on (needed with a price series)."""
    price_tz: str = "Europe/Amsterdam"
    """an IANA time zone: the price series' local time."""
    price_scale: float = 1.0
    """``b_tau = price_scale * price + price_offset_c_per_kwh``."""
    price_offset_c_per_kwh: float = 0.0
    """[c/kWh]: added to the scaled price series."""
    p_l_min_kw: float = 0.0
    """[kW]: the station's least load."""
    p_l_max_kw: float | None = 100.0
    """> 0 [kW]: the station limit (null: ``p_l_max_kw_per_session`` times the sessions)."""
    p_l_max_kw_per_session: float | None = None
    """> 0 [kW]: if set, the station limit is this times the number of sessions."""
    allow_export: bool = False
    """false: the grid's load ``g = P_l - P_s >= 0`` (the storage does not sell to the grid)."""


@dataclass
class StorageConfig:
    """The station's storage unit (``scenario.storage.*``)."""

    enabled: bool = True
    """false: no storage unit."""
    capacity_kwh: float = 200.0
    """> 0 [kWh]."""
    x0_kwh: float = 100.0
    """[kWh], in [0, ``capacity_kwh``]: the energy stored at the start."""
    x_ref_kwh: float = 100.0
    """[kWh], in [0, ``capacity_kwh``]: the level the storage is held towards."""
    p_min_kw: float = -100.0
    """<= 0 [kW]: the largest charging power (negative)."""
    p_max_kw: float = 100.0
    """>= 0 [kW]: the largest discharging power (> 0 discharges)."""
    delta: float = 1.0
    """(0, 1]: the storage's efficiency."""
    rho: float = 4.0
    """>= 0 [c/(kWh^2 h)]: the weight of ``(x - x_ref)^2`` (the paper's 1 per 15-min slot)."""


@dataclass
class ReportConfig:
    """One driver's report changed, everything else as it is (``scenario.report.*``; the
    misreport audit's re-runs, `evsim.studies.misreport`)."""

    session: int | None = None
    """the session whose report changes, by its row in ``sessions.parquet`` (``ev_id``); null:
    every driver reports as the data say."""
    departure_shift_h: float = 0.0
    """[h]: its announced departure moved by this (kept at least a minute after its arrival);
    its real departure stays."""
    request_factor: float = 1.0
    """> 0: its request times this: what it asks the market for, and what its charger takes."""


@dataclass
class ScenarioConfig:
    """The keys every scenario has, whatever its source."""

    _target_: str = "???"
    """the scenario source, a class (`evsim.scenario.synthetic.PaperSource`, `...ElaadSource`,
    `evsim.scenario.traces.AcnSource`, `...TraceSource`, or one of your own:
    [scenarios.md](scenarios.md))."""
    name: str = "scenario"
    """the run's label."""
    dt_h: float = 0.25
    """> 0 [h], a whole number of minutes: the slot length."""
    duration_h: float = 12.0
    """> 0 [h], a whole number of slots: the run's length."""
    start_hour: float = 7.0
    """[h]: the clock time of the first slot (prices, an ACN day's window)."""
    n_plugs: int | None = None
    """>= 1: the plugs at the site; null: one per session (ACN: the site's real number)."""
    on_plugs_full: PlugsFull = PlugsFull.reject
    """a session that finds every plug taken: `reject` (leaves) or `queue` (waits for a plug until
    its departure)."""
    departure_info: DepartureInfo = DepartureInfo.announced
    """what the market is told of departures: `announced` (the drivers' estimates), `actual` (the
    real departures: an upper bound) ([departures.md](departures.md))."""
    ev: EvConfig = field(default_factory=EvConfig)
    evse: EvseConfig = field(default_factory=EvseConfig)
    dso: DsoConfig = field(default_factory=DsoConfig)
    storage: StorageConfig = field(default_factory=StorageConfig)
    report: ReportConfig = field(default_factory=ReportConfig)


@dataclass
class SourceSessions:
    """What a source gives: the sessions (integer minutes from the start of the run; columns
    ``arrival_min``, ``departure_min``, ``announced_departure_min``, ``energy_kwh``, ``p_max_kw``,
    optionally ``session_id``, ``driver``, an integer per driver, -1: unknown, and
    ``announced_kwh``, the energy the driver announced when ``energy_kwh``, what the session
    takes, differs from it; absent: the announcement is what it takes), the plugs at
    the site (when the config leaves ``n_plugs`` null),
    the local start time, the departure model's history and the data treatments counted."""

    sessions: pd.DataFrame
    n_plugs: int
    start: pd.Timestamp | None = None
    history_overrun_min: np.ndarray = field(default_factory=lambda: np.zeros(0))
    treatments: dict[str, int] = field(default_factory=dict)
    history_announced_stay_min: np.ndarray | None = None  # the history's announced stays; None: unknown
    history_driver: np.ndarray | None = None  # whose sessions they were (-1: unknown); None: none known


class ScenarioSource:
    """Base of the scenario sources (subclassing it is optional: the three members are the contract)."""

    Config: type = ScenarioConfig

    @classmethod
    def check(cls, cfg) -> None:
        """Value checks of the source's own keys; raise `ConfigError` naming the key."""

    def sessions(self, cfg, rng: np.random.Generator, duration_min: int) -> SourceSessions:
        raise NotImplementedError


def check_timezone(key: str, value) -> None:
    """An IANA time zone name, or one `ConfigError` naming the key."""
    from zoneinfo import ZoneInfo, ZoneInfoNotFoundError
    try:
        ZoneInfo(str(value))
    except (ZoneInfoNotFoundError, ValueError):
        raise ConfigError(f"{key}={value!r} is invalid: must be an IANA time zone name, e.g. US/Pacific, "
                          "Europe/Amsterdam, UTC") from None


class Source(Protocol):
    """What `source_class` returns: the three members of the contract (module docstring)."""

    Config: type[ScenarioConfig]

    @classmethod
    def check(cls, cfg) -> None: ...

    def sessions(self, cfg, rng: np.random.Generator, duration_min: int) -> SourceSessions: ...


def source_class(cfg) -> type[Source]:
    """The source class that ``scenario._target_`` names; a bad name is one `ConfigError`."""
    from hydra.utils import get_class
    target = cfg.get("_target_") if hasattr(cfg, "get") else None
    if not isinstance(target, str) or target in ("", "???"):
        raise ConfigError(f"scenario._target_={target!r} is invalid: name a scenario source class, "
                          "e.g. evsim.scenario.synthetic.PaperSource (docs/scenarios.md)")
    try:
        cls = get_class(target)
    except Exception as exc:
        raise ConfigError(f"scenario._target_={target!r} is invalid: {str(exc).splitlines()[0]}") from None
    config = getattr(cls, "Config", None)
    if not (isinstance(config, type) and dataclasses.is_dataclass(config) and issubclass(config, ScenarioConfig)
            and callable(getattr(cls, "sessions", None))):
        raise ConfigError(f"scenario._target_={target!r} is invalid: a scenario source has a Config (a dataclass "
                          "extending evsim.scenario.base.ScenarioConfig) and sessions(cfg, rng, duration_min)")
    return cast("type[Source]", cls)


def unknown_keys(node, schema, prefix: str) -> None:
    """A key the schema does not know (``+scenario.n_sesions=10`` adds one past Hydra's check)."""
    import difflib

    from omegaconf import DictConfig
    fields = {f.name: f for f in dataclasses.fields(schema)}
    for key in node:
        if key not in fields:
            near = difflib.get_close_matches(str(key), list(fields), n=1)
            hint = f" (did you mean {prefix}{near[0]}?)" if near else ""
            raise ConfigError(f"{prefix}{key} is not a known key{hint}: allowed: {', '.join(fields)}")
        sub = fields[key].default_factory if fields[key].default_factory is not dataclasses.MISSING else None
        if sub is not None and dataclasses.is_dataclass(sub) and isinstance(node[key], DictConfig):
            unknown_keys(node[key], sub, f"{prefix}{key}.")


def typed_scenario(cfg) -> tuple[Any, type[Source]]:
    """The scenario node typed by its source's ``Config`` (defaults filled, types checked, an
    unknown key refused with the key's name), and the source class."""
    from omegaconf import OmegaConf
    cls = source_class(cfg)
    node = cfg if OmegaConf.is_config(cfg) else OmegaConf.create(cfg)
    unknown_keys(node, cls.Config, "scenario.")
    return typed_node(node, cls.Config, "scenario."), cls


def typed_node(node, schema: type, prefix: str):
    """``node`` typed by the dataclass ``schema``: defaults filled, types and an Enum field's
    allowed values checked; a bad value is one `ConfigError` naming ``prefix`` and the key."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException
    if OmegaConf.get_type(node) is schema:
        return node
    try:
        return OmegaConf.merge(OmegaConf.structured(schema), node)
    except OmegaConfBaseException as exc:
        key = getattr(exc, "full_key", None)
        raise ConfigError(f"{prefix}{key}={getattr(exc, 'value', None)!r} is invalid: {schema_reason(str(exc))}"
                          if key else f"{prefix.rstrip('.')} is invalid: {schema_reason(str(exc))}") from None
