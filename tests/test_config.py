"""Bad configuration values: one clear error naming the key, the value and what is allowed."""

import pytest

from evsim.app import run
from evsim.errors import ConfigError

BAD = [
    (["scenario.ev.p_max_kw=0"], "scenario.ev.p_max_kw=0"),
    (["scenario.ev.p_max_kw=-3"], "scenario.ev.p_max_kw=-3"),
    (["scenario.dso.p_l_max_kw=-1"], "scenario.dso.p_l_max_kw"),
    (["scenario.dt_h=0.3333"], "whole number of minutes"),
    (["scenario.dt_h=0"], "scenario.dt_h=0"),
    (["scenario.dso.p_l_min_kw=200"], "scenario.dso.p_l_min_kw=200"),
    (["scenario.ev.eta=1.5"], "scenario.ev.eta=1.5.*\\(0, 1\\]"),
    (["scenario.ev.eta=0"], "scenario.ev.eta=0"),
    (["scenario.storage.x0_kwh=300"], "scenario.storage.x0_kwh=300"),
    (["scenario.storage.x0_kwh=-1"], "scenario.storage.x0_kwh=-1"),
    (["scenario.n_sessions=0"], "scenario.n_sessions=0.*0 sessions"),
    (["information.horizon_h=0"], "information.horizon_h=0"),
    (["information.horizon_h=0.1"], "information.horizon_h=0.1"),
    (["scenario.duration_h=0.1"], "scenario.duration_h"),
    (["scenario._target_=nowhere.Source"], "scenario._target_='nowhere.Source' is invalid"),
    (["scenario._target_=evsim.market.SlotProblem"],
     "scenario._target_='evsim.market.SlotProblem' is invalid: a scenario source"),
    (["mechanism.price_rule=magic"], "mechanism.price_rule='magic'"),
    (["mechanism.tol_kw=-1"], "mechanism.tol_kw=-1"),
    (["seed=-1"], "seed=-1 is invalid: must be an integer >= 0"),
    (["+scenario.n_sesions=10"], "scenario.n_sesions is not a known key \\(did you mean scenario.n_sessions\\?\\)"),
    (["+scenario.ev.wwww=1"], "scenario.ev.wwww is not a known key"),
    (["+market.pi_c_per_kwh=50"], "market.pi_c_per_kwh is not a known key"),
    (["scenario=acn_jpl", "+scenario.n_sessions=500"], "scenario.n_sessions is not a known key"),
    (["+scenario.date=2019-07-01"], "scenario.date is not a known key"),
    (["scenario=acn_jpl", "scenario.timezone=Mars/Olympus"],
     "scenario.timezone='Mars/Olympus' is invalid: must be an IANA"),
    (["scenario.dso.price_tz=Nowhere/Else"], "scenario.dso.price_tz='Nowhere/Else'"),
    (["scenario=acn_caltech", "scenario.n_days=200"], "scenario.n_days=200 is invalid: .* at most 62 day"),
    (["scenario.ev.taper_soc=1.2"], "scenario.ev.taper_soc=1.2 is invalid: must be in \\(0, 1\\)"),
    (["scenario.ev.battery_capacity_weights=[1,2]"], "scenario.ev.battery_capacity_weights=\\[1.0, 2.0\\] is invalid"),
    (["scenario.evse.voltage_v=0"], "scenario.evse.voltage_v=0"),
    (["scenario.ev.car_p_max_weights=[1]"], "scenario.ev.car_p_max_weights=\\[1.0\\] is invalid"),
    (["information.departure_stay_bins_h=[4,2]"],
     "information.departure_stay_bins_h=\\[4, 2\\] is invalid: increasing"),
    (["network=feeders", "network.nodes.0.limit_share=-1"], "network.nodes\\[0\\].limit_share=-1.0 is invalid"),
]


@pytest.mark.parametrize("overrides,match", BAD)
def test_bad_values_raise_config_error_and_write_nothing(compose, tmp_path, overrides, match):
    cfg = compose(*overrides)
    out = tmp_path / "run"
    with pytest.raises(ConfigError, match=match):
        run(cfg, out)
    assert not out.exists() or not any(out.iterdir())


@pytest.mark.parametrize("scenario,key,value,allowed", [
    ("paper", "scenario.on_plugs_full", "wait", "reject, queue"),
    ("paper", "market.on_solver_failure", "retry", "stop, fallback"),
    ("paper", "scenario.ev.battery", "magic", "ideal, taper"),
    ("paper", "scenario.evse.pilot", "magic", "continuous, deadband, steps"),
    ("paper", "output.progress", "sometimes", "auto, always, never"),
    ("acn_jpl", "scenario.request", "guessed", "claimed, delivered"),
    ("acn_jpl", "scenario.departure_key", "plate", "auto, user, announced_stay, none"),
    ("workplace_day", "scenario.departure_info", "psychic", "announced, actual, noise"),
    ("acn_jpl", "scenario.departure_info", "noise", "announced, actual"),  # generated scenarios only
])
def test_a_choice_outside_its_enum_is_refused_by_the_schema(compose, tmp_path, scenario, key, value, allowed):
    """Composed (Hydra checks the Enum fields of the registered schemas), and given as a plain
    config that no schema typed (`evsim.config.validate` types it by its source's): one line either way."""
    from hydra.errors import ConfigCompositionException
    from omegaconf import OmegaConf

    from evsim.hydra_errors import composition_error

    over = [f"scenario={scenario}", f"{key}={value}"]
    with pytest.raises(ConfigCompositionException) as exc:
        compose(*over)
    assert str(composition_error(exc.value, over)) == f"{key}={value!r} is invalid: allowed: {allowed}"
    plain = OmegaConf.to_container(compose(f"scenario={scenario}"), enum_to_str=True)
    node = plain
    *parents, name = key.split(".")
    for part in parents:
        node = node[part]
    node[name] = value
    with pytest.raises(ConfigError, match=f"^{key}={value!r} is invalid: allowed: {allowed}$"):
        run(OmegaConf.create(plain), tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_unknown_group_option_is_a_composition_error(compose):
    from hydra.errors import ConfigCompositionException, MissingConfigException
    with pytest.raises((ConfigCompositionException, MissingConfigException)):
        compose("mechanism=nope")
    with pytest.raises((ConfigCompositionException, MissingConfigException)):
        compose("scenario=nope")


def test_typo_in_a_key_is_rejected_by_the_schema(compose):
    from hydra.errors import ConfigCompositionException
    with pytest.raises(ConfigCompositionException):
        compose("scenario.ev.p_maxx_kw=3")
