"""Typed configuration schemas (registered in Hydra's ConfigStore) and value checks.

Hydra checks types and unknown keys against these dataclasses when it composes a config;
`validate` then checks values, and raises one `ConfigError` naming the key, the value and what
is allowed. Mechanism parameters are checked by each mechanism's constructor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, cast

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf, open_dict

from evsim.comms.config import CommsConfig
from evsim.errors import invalid
from evsim.formulation import INITIAL_PRICE_C_PER_KWH
from evsim.scenario.base import ScenarioConfig, check_timezone, typed_node, typed_scenario, unknown_keys
from evsim.scenario.synthetic import ElaadScenarioConfig, PaperScenarioConfig
from evsim.scenario.traces import AcnScenarioConfig, TraceScenarioConfig

__all__ = [
    "PLUGIN_GROUPS",
    "SCENARIO_SCHEMAS",
    "EvsimConfig",
    "MarketConfig",
    "NetworkConfig",
    "OutputConfig",
    "ProgressMode",
    "SolverFailure",
    "register_schemas",
    "validate",
]

# evsim's scenario sources' schemas, as the scenario YAMLs name them in their defaults
# (``/scenario_schema/<name>@_here_``); ``common`` is the keys every scenario has, untyped, for a
# source of one's own (typed by its Config when the run is validated)
# the config groups whose options name a class by ``_target_``, with its parameters (no schema)
PLUGIN_GROUPS = ("mechanism", "information")

SCENARIO_SCHEMAS = {"paper": PaperScenarioConfig, "elaad": ElaadScenarioConfig, "acn": AcnScenarioConfig,
                    "trace": TraceScenarioConfig}


class SolverFailure(StrEnum):
    """``market.on_solver_failure``: what the world does when the mechanism fails in a slot (the
    values: `MarketConfig.on_solver_failure`'s docstring)."""

    stop = "stop"
    fallback = "fallback"


class ProgressMode(StrEnum):
    """``output.progress``: the progress bar (the values: `OutputConfig.progress`'s docstring)."""

    auto = "auto"
    always = "always"
    never = "never"


@dataclass
class MarketConfig:
    """How the world runs the market (``market.*``)."""

    initial_price_c_per_kwh: float = INITIAL_PRICE_C_PER_KWH
    """>= 0 [c/kWh]: the price before the first slot."""
    on_solver_failure: SolverFailure = SolverFailure.fallback
    """`fallback`: a slot whose mechanism fails is cleared by the fallback rule (every EV at what
    it can take, scaled to the station limit, storage idle) and counted; `stop`: the run stops with
    an error naming the slot (what was computed is kept)."""


@dataclass
class OutputConfig:
    """What a run writes (``output.*``)."""

    figures: bool = True
    """write ``figures/*.png``."""
    progress: ProgressMode = ProgressMode.auto
    """the progress bar: `auto` (on a terminal), `always`, `never`."""
    ev_slots: bool = True
    """write ``ev_slots.parquet`` (a row per EV and slot)."""
    checkpoint_s: float = 60.0
    """>= 0 [s]: every this many seconds of wall time, write the frames of the slots computed so
    far (a run killed outright keeps them); 0: never."""


@dataclass
class NodeConfig:
    """One node of a tree (`evsim.network.config.tree_network`)."""

    name: str = "node"
    """its name in ``nodes.parquet``"""
    parent: str | None = None
    """the node above it (null: the root, the station limit)"""
    limit_kw: Any = None
    """[kW]: its rating, a number or a daily profile of equal steps from local midnight"""
    limit_share: float | None = None
    """or its rating as a share of the station limit"""
    evses: Any = None
    """on a leaf: a count of EVSEs, or a list of station ids."""


@dataclass
class NetworkConfig:
    """The limits below the station limit (`evsim.network`; conf/network/ has the presets)."""

    name: str = "single"
    """the preset's name."""
    root: str = "site"
    """the station limit's name in ``nodes.parquet``."""
    source: str | None = None
    """where the topology and its ratings come from (a citation, for the results)."""
    site: str | None = None
    """a generated site: a published one's topology (`evsim.network.acn`), `acn_caltech` or
    `acn_jpl`, or `city` (`evsim.network.city`); null: the tree of ``nodes``."""
    site_options: dict[str, float] = field(default_factory=dict)
    """the site's ratings: ``transformer_kw``, ``voltage_v``, ``pod_a`` (Caltech);
    ``first_transformer_kw``, ``third_fourth_transformer_kw``, ``voltage_v`` (JPL); ``districts``,
    ``stations_per_district``, ``evses_per_station``, ``district_overbooking``,
    ``station_overbooking`` (city)."""
    nodes: list[NodeConfig] = field(default_factory=list)
    """a tree of nodes under the root (overrides such as ``network.nodes.0.limit_share=0.2``)."""


@dataclass
class EvsimConfig:
    seed: int = 0
    """>= 0: seeds every random draw (the scenario's and the mechanism's streams are spawned from it)."""
    scenario: Any = None
    """the scenario (``scenario=NAME``), typed by its source's schema (`evsim.scenario.base`)."""
    mechanism: Any = None
    """the market mechanism (``mechanism=NAME``), a class and its parameters."""
    information: Any = None
    """what the market is told (``information=NAME``, `evsim.information`), a class and its parameters."""
    market: MarketConfig = field(default_factory=MarketConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    comms: CommsConfig = field(default_factory=CommsConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    experiment: Any = None
    """a study preset (``+experiment=NAME``)."""


def register_schemas() -> None:
    """Register the schemas; conf/config.yaml pulls ``evsim_schema`` in from its defaults."""
    cs = ConfigStore.instance()
    cs.store(name="evsim_schema", node=EvsimConfig)
    for name, schema in SCENARIO_SCHEMAS.items():
        cs.store(group="scenario_schema", name=name, node=schema)
    common = cast("dict[str, Any]", OmegaConf.to_container(OmegaConf.structured(ScenarioConfig), enum_to_str=True))
    del common["_target_"]
    cs.store(group="scenario_schema", name="common", node=common)


register_schemas()


def _whole(x: float) -> bool:
    return abs(x - round(x)) <= 1e-9 * max(1.0, abs(x))


def _positive(key: str, value: Any, strict: bool = True) -> None:
    if value is None or not isinstance(value, (int, float)) or not math.isfinite(value) or (
            value <= 0 if strict else value < 0):
        raise invalid(key, value, "must be a finite number " + ("> 0" if strict else ">= 0"))


def validate(cfg: DictConfig | dict) -> DictConfig:
    """Check the values of a composed config; raise `ConfigError` at the first bad key. Returns
    the config with its scenario typed by its source's schema (`evsim.scenario.base`)."""
    c = OmegaConf.create(cfg) if not isinstance(cfg, DictConfig) else cfg
    for key, schema in (("market", MarketConfig), ("output", OutputConfig), ("network", NetworkConfig),
                        ("comms", CommsConfig)):
        if isinstance(c.get(key), DictConfig):
            unknown_keys(c[key], schema, f"{key}.")
    typed = {key: typed_node(c[key], schema, f"{key}.") for key, schema in (("market", MarketConfig),
                                                                            ("output", OutputConfig))}
    if any(node is not c[key] for key, node in typed.items()):
        c = c.copy()
        with open_dict(c):
            for key, node in typed.items():
                c[key] = node
    if not isinstance(c.seed, int) or isinstance(c.seed, bool) or c.seed < 0:
        raise invalid("seed", c.seed, "must be an integer >= 0")
    if not isinstance(c.get("scenario"), DictConfig):
        raise invalid("scenario", c.get("scenario"), "choose one with scenario=<name> (a file in conf/scenario/)")
    s, source = typed_scenario(c.scenario)
    if OmegaConf.get_type(c.scenario) is not source.Config:
        c = c.copy()
        with open_dict(c):
            c.scenario = s
    _check_time_and_plugs(s)
    source.check(s)
    _check_ev(s.ev)
    _check_evse(s.evse)
    _check_dso(s.dso)
    if s.storage.enabled:
        _check_storage(s.storage)
    _check_market(c.market)
    _check_comms(c.comms, round(s.dt_h * 60))
    _positive("output.checkpoint_s", c.output.checkpoint_s, strict=False)
    for group in PLUGIN_GROUPS:
        node = c.get(group)
        if node is None or "_target_" not in node:
            raise invalid(group, None if node is None else OmegaConf.to_container(node),
                          f"choose one with {group}=<name> (a file in conf/{group}/)")
    return c


def _check_time_and_plugs(s) -> None:
    _positive("scenario.dt_h", s.dt_h)
    if not _whole(s.dt_h * 60):
        raise invalid("scenario.dt_h", s.dt_h, "must be a whole number of minutes (dt_h * 60 an integer)")
    _positive("scenario.duration_h", s.duration_h)
    if not _whole(s.duration_h / s.dt_h):
        raise invalid("scenario.duration_h", s.duration_h, f"must be a whole number of slots of dt_h={s.dt_h}")
    if round(s.duration_h / s.dt_h) < 1:
        raise invalid("scenario.duration_h", s.duration_h, "must give a horizon of at least 1 slot")
    if s.n_plugs is not None and s.n_plugs < 1:
        raise invalid("scenario.n_plugs", s.n_plugs, "must be >= 1, or null for one plug per session")


def _check_ev(ev) -> None:
    _positive("scenario.ev.p_max_kw", ev.p_max_kw)
    _positive("scenario.ev.p_min_kw", ev.p_min_kw, strict=False)
    if ev.p_min_kw > ev.p_max_kw:
        raise invalid("scenario.ev.p_min_kw", ev.p_min_kw, f"must be <= scenario.ev.p_max_kw={ev.p_max_kw}")
    if not (0 < ev.eta <= 1):
        raise invalid("scenario.ev.eta", ev.eta, "must be in (0, 1]")
    _positive("scenario.ev.w", ev.w)
    _positive("scenario.ev.pi_c_per_kwh", ev.pi_c_per_kwh)
    _positive("scenario.ev.time_preference_c_per_kwh_h", ev.time_preference_c_per_kwh_h, strict=False)
    if len(ev.p_max_choices_kw) != len(ev.p_max_weights):
        raise invalid("scenario.ev.p_max_weights", list(ev.p_max_weights),
                    f"must have one weight per entry of p_max_choices_kw ({len(ev.p_max_choices_kw)})")
    for i, p in enumerate(ev.p_max_choices_kw):
        _positive(f"scenario.ev.p_max_choices_kw[{i}]", p)
    if ev.p_max_weights and (min(ev.p_max_weights) < 0 or sum(ev.p_max_weights) <= 0):
        raise invalid("scenario.ev.p_max_weights", list(ev.p_max_weights), "must be >= 0 with a positive sum")
    if not (isinstance(ev.taper_soc, (int, float)) and 0 < ev.taper_soc < 1):
        raise invalid("scenario.ev.taper_soc", ev.taper_soc, "must be in (0, 1)")
    if not ev.battery_capacity_choices_kwh:
        raise invalid("scenario.ev.battery_capacity_choices_kwh", [], "must list at least one capacity [kWh]")
    for i, c in enumerate(ev.battery_capacity_choices_kwh):
        _positive(f"scenario.ev.battery_capacity_choices_kwh[{i}]", c)
    if ev.battery_capacity_weights and (len(ev.battery_capacity_weights) != len(ev.battery_capacity_choices_kwh)
                                        or min(ev.battery_capacity_weights) < 0
                                        or sum(ev.battery_capacity_weights) <= 0):
        raise invalid("scenario.ev.battery_capacity_weights", list(ev.battery_capacity_weights),
                      "must be [] or one weight >= 0 per capacity choice, with a positive sum")
    for i, c in enumerate(ev.car_p_max_choices_kw):
        _positive(f"scenario.ev.car_p_max_choices_kw[{i}]", c)
    if ev.car_p_max_weights and (len(ev.car_p_max_weights) != len(ev.car_p_max_choices_kw)
                                 or min(ev.car_p_max_weights) < 0 or sum(ev.car_p_max_weights) <= 0):
        raise invalid("scenario.ev.car_p_max_weights", list(ev.car_p_max_weights),
                      "must be [] (equal weights) or one weight >= 0 per car_p_max_choices_kw entry, "
                      "with a positive sum")
    if not (isinstance(ev.departure_soc, (int, float)) and 0 < ev.departure_soc <= 1):
        raise invalid("scenario.ev.departure_soc", ev.departure_soc, "must be in (0, 1]")


def _check_evse(e) -> None:
    _positive("scenario.evse.voltage_v", e.voltage_v)
    _positive("scenario.evse.min_current_a", e.min_current_a, strict=False)
    if e.pilot == "steps" and not e.currents_a:
        raise invalid("scenario.evse.currents_a", [], "must list at least one current [A] for pilot=steps")
    for i, c in enumerate(e.currents_a):
        _positive(f"scenario.evse.currents_a[{i}]", c)


def _check_dso(d) -> None:
    if d.a_c_per_kw2h is not None:
        _positive("scenario.dso.a_c_per_kw2h", d.a_c_per_kw2h)
    elif not (isinstance(d.marginal_cost_at_limit_c_per_kwh, (int, float))
              and d.marginal_cost_at_limit_c_per_kwh > d.b_c_per_kwh):
        raise invalid("scenario.dso.marginal_cost_at_limit_c_per_kwh", d.marginal_cost_at_limit_c_per_kwh,
                    f"must exceed scenario.dso.b_c_per_kwh={d.b_c_per_kwh} (it sets a_c_per_kw2h=null)")
    if d.price_series is None and not math.isfinite(d.b_c_per_kwh):
        raise invalid("scenario.dso.b_c_per_kwh", d.b_c_per_kwh, "must be finite")
    if d.price_series is not None and not d.price_date:
        raise invalid("scenario.dso.price_date", d.price_date, "a price series needs a date (YYYY-MM-DD)")
    check_timezone("scenario.dso.price_tz", d.price_tz)
    _positive("scenario.dso.p_l_min_kw", d.p_l_min_kw, strict=False)
    if d.p_l_max_kw is None and d.p_l_max_kw_per_session is None:
        raise invalid("scenario.dso.p_l_max_kw", None, "give p_l_max_kw or p_l_max_kw_per_session")
    if d.p_l_max_kw_per_session is not None:
        _positive("scenario.dso.p_l_max_kw_per_session", d.p_l_max_kw_per_session)
    else:
        _positive("scenario.dso.p_l_max_kw", d.p_l_max_kw)
        if d.p_l_min_kw > d.p_l_max_kw:
            raise invalid("scenario.dso.p_l_min_kw", d.p_l_min_kw, f"must be <= scenario.dso.p_l_max_kw={d.p_l_max_kw}")


def _check_storage(st) -> None:
    _positive("scenario.storage.capacity_kwh", st.capacity_kwh)
    for key in ("x0_kwh", "x_ref_kwh"):
        if not (0 <= st[key] <= st.capacity_kwh):
            raise invalid(f"scenario.storage.{key}", st[key], f"must be in [0, capacity_kwh={st.capacity_kwh}]")
    if st.p_min_kw > 0:
        raise invalid("scenario.storage.p_min_kw", st.p_min_kw, "must be <= 0 (negative charges the storage)")
    if st.p_max_kw < 0:
        raise invalid("scenario.storage.p_max_kw", st.p_max_kw, "must be >= 0 (positive discharges)")
    if not (0 < st.delta <= 1):
        raise invalid("scenario.storage.delta", st.delta, "must be in (0, 1]")
    _positive("scenario.storage.rho", st.rho, strict=False)


def _check_market(m) -> None:
    _positive("market.initial_price_c_per_kwh", m.initial_price_c_per_kwh, strict=False)


def _check_comms(c, slot_min: int) -> None:
    for key in ("latency_ms", "latency_sigma", "ev_compute_ms", "dso_compute_ms", "aggregator_compute_ms"):
        _positive(f"comms.{key}", c[key], strict=False)
    _positive("comms.timeout_ms", c.timeout_ms)
    _positive("comms.deadline_s", c.deadline_s)
    if c.deadline_s > slot_min * 60:
        raise invalid("comms.deadline_s", c.deadline_s, f"must be at most the slot's length, {slot_min * 60} s")
    _positive("comms.loss", c.loss, strict=False)
    if c.loss > 1:
        raise invalid("comms.loss", c.loss, "must be in [0, 1]")
    _positive("comms.quorum", c.quorum)
    if c.quorum > 1:
        raise invalid("comms.quorum", c.quorum, "must be in (0, 1]")
    if not isinstance(c.retries, int) or isinstance(c.retries, bool) or c.retries < 0:
        raise invalid("comms.retries", c.retries, "must be an integer >= 0")


def _mul(a: float, b: float) -> float:
    return a * b


if not OmegaConf.has_resolver("evsim_mul"):
    OmegaConf.register_new_resolver("evsim_mul", _mul)
