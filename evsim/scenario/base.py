"""What every scenario has, and what a scenario source is.

A *scenario source* says where a run's sessions come from (a generator, a data set, a file). It
is one class, named by the scenario config's ``_target_``, with

- ``Config``: its schema, a dataclass that extends `ScenarioConfig` (the keys every scenario
  has: slots, station, DSO, storage, the EVs' parameters) with the keys the source reads;
- ``check(cfg)`` (optional): value checks of its own keys, raising `ConfigError`;
- ``departure_infos``: the values of ``scenario.departure_info`` it supports;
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
    """``scenario.ev.battery``: the battery's charging curve (`evsim.battery`)."""

    ideal = "ideal"  # full power until the request is met
    taper = "taper"  # full power up to taper_soc, then falling linearly to zero at full


class PilotRule(StrEnum):
    """``scenario.evse.pilot``: what currents the chargers can set (`evsim.evse.Pilot`)."""

    continuous = "continuous"  # any power up to p_max
    deadband = "deadband"  # nothing between 0 and min_current_a
    steps = "steps"  # only the currents of currents_a, and 0


class PlugsFull(StrEnum):
    """``scenario.on_plugs_full``: a session that finds every plug taken."""

    reject = "reject"  # leaves
    queue = "queue"  # waits for a plug until its departure


@dataclass
class EvConfig:
    p_max_kw: float = 22.0
    p_min_kw: float = 0.0
    eta: float = 1.0
    w: float = 10.0
    # what a driver loses per kWh not delivered by departure [c/kWh] (evsim.formulation)
    pi_c_per_kwh: float = DRIVER_PI_C_PER_KWH
    # what a kWh delivered an hour sooner is worth to a driver [c/kWh per h], counted from now:
    # charge early, in case plans change (0: indifferent, the paper's model; the ACN scenarios: 9)
    time_preference_c_per_kwh_h: float = 3.0
    # optional mix of charger powers: p_max drawn from these with these weights
    p_max_choices_kw: list[float] = field(default_factory=list)
    p_max_weights: list[float] = field(default_factory=list)
    # the battery's charging curve (evsim.battery): ideal (full power until the request is met) or
    # taper (full power up to taper_soc, then falling linearly to zero at full)
    battery: BatteryModel = BatteryModel.ideal
    taper_soc: float = 0.8
    # the sessions' batteries (evsim.battery.battery_of_sessions): capacities drawn from these with
    # these weights, or without weights the smallest that holds the request at departure_soc; the
    # state of charge at arrival is what the request brings to departure_soc
    battery_capacity_choices_kwh: list[float] = field(default_factory=lambda: [24.0, 40.0, 60.0, 75.0, 100.0])
    battery_capacity_weights: list[float] = field(default_factory=list)
    departure_soc: float = 0.9
    # the cars' onboard chargers: a draw from these (with these weights) caps each session's power
    # below its charger's (p_max = min(EVSE, car)); [] : the charger's power alone
    car_p_max_choices_kw: list[float] = field(default_factory=list)
    car_p_max_weights: list[float] = field(default_factory=list)


@dataclass
class EvseConfig:
    """The chargers' pilot signal: what currents the hardware can set (evsim.world.physics)."""

    # continuous: any power up to p_max; deadband: nothing between 0 and min_current_a (J1772's
    # 6 A); steps: only the currents of currents_a (and 0)
    pilot: PilotRule = PilotRule.continuous
    voltage_v: float = 230.0  # P [kW] = voltage_v * I / 1000 (three-phase: give 3 x 230)
    min_current_a: float = 6.0
    currents_a: list[float] = field(default_factory=lambda: [8.0, 16.0, 24.0, 32.0])


@dataclass
class DsoConfig:
    # null: scaled with the station, so that its marginal cost at the limit is marginal_cost_at_limit
    a_c_per_kw2h: float | None = 0.06
    b_c_per_kwh: float = 0.9
    marginal_cost_at_limit_c_per_kwh: float = MARGINAL_COST_AT_LIMIT_C_PER_KWH  # the paper's: 2 * 0.06 * 100 + 0.9
    # real-time energy price for b_tau: null, a CSV path, or "nl_day_ahead_2023" (bundled)
    price_series: str | None = None
    price_date: str | None = None
    price_tz: str = "Europe/Amsterdam"
    price_scale: float = 1.0
    price_offset_c_per_kwh: float = 0.0
    p_l_min_kw: float = 0.0
    p_l_max_kw: float | None = 100.0
    p_l_max_kw_per_session: float | None = None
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
    """The keys every scenario has, whatever its source."""

    _target_: str = "???"  # the scenario source: a ScenarioSource class
    name: str = "scenario"
    dt_h: float = 0.25
    duration_h: float = 12.0
    start_hour: float = 7.0
    n_plugs: int | None = None
    on_plugs_full: PlugsFull = PlugsFull.reject  # a session that finds every plug taken leaves, or queues
    # what the market is told of departures: announced (the drivers' estimates; generated
    # sessions announce their real departure), actual (the real departures: an upper bound), noise
    # (generated sessions: announcements off by the ACN-Data sessions' own overruns)
    departure_info: str = "announced"
    ev: EvConfig = field(default_factory=EvConfig)
    evse: EvseConfig = field(default_factory=EvseConfig)
    dso: DsoConfig = field(default_factory=DsoConfig)
    storage: StorageConfig = field(default_factory=StorageConfig)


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
    """Base of the scenario sources (subclassing it is optional: the four members are the contract)."""

    Config: type = ScenarioConfig
    departure_infos: tuple[str, ...] = ("announced", "actual")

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
    """What `source_class` returns: the four members of the contract (module docstring)."""

    Config: type[ScenarioConfig]
    departure_infos: tuple[str, ...]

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
