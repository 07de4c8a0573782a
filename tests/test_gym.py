"""The Gymnasium environment and ``mechanism=policy`` (evsim.gym, docs/gym.md)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import TINY

gymnasium = pytest.importorskip("gymnasium")

from evsim.errors import ConfigError  # noqa: E402
from evsim.gym.env import EvsimEnv  # noqa: E402
from evsim.gym.policy import MechanismPrices  # noqa: E402

# the physical and economic columns of the slots frame: every one but the mechanism's own
# diagnostics (rounds, messages, floats, residual, status), which differ by construction
PHYSICS = ["load_kw", "storage_kw", "grid_kw", "price_c_per_kwh", "storage_soc_kwh", "energy_delivered_kwh",
           "utility_c", "dso_cost_c", "storage_penalty_c", "drivers_paid_c", "n_active", "n_plugged",
           "horizon_slots", "over_limit"]
TOL_KW = 1e-3  # lagrangian_mpc's stopping tolerance (mechanism.tol_kw): two runs differ by its iterates


def _episode(env, actions, seed=None):
    obs, _ = env.reset(seed=seed)
    seen, rewards, done, t = [obs], [], False, 0
    while not done:
        obs, r, done, truncated, _ = env.step(actions(t, obs))
        assert not truncated
        seen.append(obs)
        rewards.append(r)
        t += 1
    return seen, rewards


@pytest.mark.parametrize("kwargs", [dict(action="prices"), dict(action="prices", price_slots="next"),
                                    dict(action="price_offset"), dict(action="setpoints"),
                                    dict(action="setpoints", per_ev=True)],
                         ids=["prices", "prices-next", "price_offset", "setpoints", "setpoints-per_ev"])
def test_check_env_passes_for_every_action_mode(kwargs):
    from gymnasium.utils.env_checker import check_env
    env = EvsimEnv(TINY, **kwargs)
    check_env(env, skip_render_check=True)
    assert env.action_space.shape[0] >= 1


def test_seeds_reproduce_episodes_and_differ_between_seeds():
    def policy(t, obs):
        return np.full(7, 0.25 + 0.05 * (t % 5), dtype=np.float32)  # 6 EVs and the storage

    a, b = EvsimEnv(TINY, action="setpoints"), EvsimEnv(TINY, action="setpoints")
    obs_a, rew_a = _episode(a, policy, seed=3)
    obs_b, rew_b = _episode(b, policy, seed=3)
    assert rew_a == rew_b and all(np.array_equal(x, y) for x, y in zip(obs_a, obs_b, strict=True))
    # the following episodes without a seed follow from the first one's
    assert _episode(a, policy)[1] == _episode(b, policy)[1]
    assert _episode(a, policy, seed=4)[1] != rew_a
    # the first episode without a seed is the config's (seed=0) run
    c = EvsimEnv([*TINY, "seed=5"], action="setpoints")
    assert _episode(c, policy)[1] == _episode(a, policy, seed=5)[1]


def test_rewards_add_up_to_the_summary_welfare():
    """Per slot the reward settles the unmet energy of the sessions that ended; the summary counts
    it from the sessions frame at the end: the two sums are computed apart."""
    env = EvsimEnv([*TINY, "scenario.n_sessions=10"], action="setpoints")
    rng = np.random.default_rng(0)
    _, rewards = _episode(env, lambda t, obs: rng.uniform(env.action_space.low, env.action_space.high))
    res = env.results()
    assert res.summary["energy_unmet_kwh"] > 0  # some unmet energy settled on the way
    assert sum(rewards) == pytest.approx(res.summary["social_welfare_eur"], rel=1e-12, abs=1e-9)
    assert len(res.slots) == len(rewards) and "incomplete" not in res.summary


def test_observation_reads_the_slot(compose):
    """The observation's entries against the scenario's own numbers: nothing charged (every
    setpoint 0), the EVs there at a slot boundary have their whole request left."""
    from evsim.app import make_world
    from evsim.config import validate
    env = EvsimEnv(TINY, action="setpoints")
    obs, _ = env.reset()
    sc = make_world(validate(compose(*TINY))).sc  # the same config and seed: the same scenario
    names = env.observer.names
    arrival, departure = sc.sessions["arrival_min"].to_numpy(), sc.sessions["departure_min"].to_numpy()
    checked = 0
    for k in range(sc.n_slots):
        v = dict(zip(names, obs, strict=True))
        t = k * sc.dt_min
        here = sc.sessions[(arrival <= t) & (departure > t)]
        assert v["n_evs"] == len(here)
        assert v["requested_kwh"] == pytest.approx(here["energy_kwh"].sum(), rel=1e-6)
        assert v["max_draw_kw"] == pytest.approx(here["p_max_kw"].sum(), rel=1e-6)
        assert v["run_share"] == pytest.approx(k / sc.n_slots)
        hour = 2 * np.pi * (7 + t / 60) / 24  # the paper's day starts at 7:00
        assert (v["hour_sin"], v["hour_cos"]) == pytest.approx((np.sin(hour), np.cos(hour)), abs=1e-6)
        assert sum(v[n] for n in names if n.startswith("laxity_")) == len(here)
        prices = np.array([v[n] for n in names if n.startswith("b_c_per_kwh[")])
        np.testing.assert_allclose(prices, sc.b_over(k, prices.size), rtol=1e-6)
        assert v["station_limit_kw"] == sc.p_l_max_kw and v["storage_soc_share"] == pytest.approx(0.5)
        checked += len(here) > 0
        obs, _, done, _, _ = env.step(np.zeros(7, dtype=np.float32))
        if done:
            break
    assert checked > 5
    assert env.action_space.shape == (7,) and len([n for n in names if n.startswith("b_c")]) == sc.n_slots


def test_expert_prices_reproduce_lagrangian_mpc(compose, tmp_path):
    """The agents' answers to lagrangian_mpc's own prices are its run: in the env step by step and
    through ``mechanism=policy`` (the paper case, with storage)."""
    from evsim.app import run
    base = ["output.figures=false", "output.progress=never"]
    lmpc = run(compose(*base), tmp_path / "lmpc")
    env = EvsimEnv(base, action="prices")
    expert = MechanismPrices()

    def act(t, obs):
        expert.see(env.unwrapped.problem)
        return expert(obs)

    _, rewards = _episode(env, act)
    for res, total in ((env.results(), sum(rewards)), (run(compose("mechanism=policy", *base), tmp_path / "pol"),
                                                        None)):
        assert res.summary["mechanism"] == "policy"
        s, w = res.summary, lmpc.summary
        assert s["energy_delivered_kwh"] == pytest.approx(w["energy_delivered_kwh"], rel=1e-6)
        assert s["social_welfare_eur"] == pytest.approx(w["social_welfare_eur"], rel=1e-6)
        if total is not None:
            assert total == pytest.approx(w["social_welfare_eur"], rel=1e-6)
        for col in PHYSICS:
            np.testing.assert_allclose(res.slots[col].to_numpy(float), lmpc.slots[col].to_numpy(float),
                                       rtol=1e-6, atol=TOL_KW, err_msg=col)
        np.testing.assert_allclose(res.sessions["delivered_kwh"], lmpc.sessions["delivered_kwh"], rtol=1e-6,
                                   atol=1e-6)
        assert len(res.ev_slots) == len(lmpc.ev_slots)
        assert (res.slots["iterations"] == 1).all()  # one round a slot: the prices, the answers


def test_price_offset_zero_is_lagrangian_mpc_and_a_positive_one_lowers_the_load(compose, tmp_path):
    from evsim.app import run
    lmpc = run(compose(*TINY), tmp_path / "lmpc")
    out = {}
    for offset in (0.0, 5.0):
        env = EvsimEnv(TINY, action="price_offset", price_slots="next")
        _episode(env, lambda t, obs, o=offset: np.array([o], dtype=np.float32))
        out[offset] = env.results()
    zero = out[0.0]
    assert zero.summary["social_welfare_eur"] == pytest.approx(lmpc.summary["social_welfare_eur"], rel=1e-6)
    np.testing.assert_allclose(zero.slots["load_kw"], lmpc.slots["load_kw"], atol=TOL_KW)
    np.testing.assert_allclose(zero.slots["price_c_per_kwh"], lmpc.slots["price_c_per_kwh"], rtol=1e-6, atol=1e-6)
    assert (zero.slots["iterations"] > 1).all()  # lagrangian_mpc's rounds and the round at the offset prices
    # energy dearer in the slot cleared than later: less of it now, the same in all
    first = int(np.flatnonzero(zero.slots["load_kw"].to_numpy() > 1)[0])
    assert out[5.0].slots["load_kw"].iloc[first] < zero.slots["load_kw"].iloc[first] - 1.0
    assert out[5.0].summary["energy_delivered_kwh"] == pytest.approx(zero.summary["energy_delivered_kwh"], rel=1e-6)


def test_full_setpoints_with_room_are_uncontrolled_charging(compose, tmp_path):
    """Every EV at its charger's power with the station limit out of reach and the storage idle:
    the world's integration gives uncontrolled charging's energy, slot by slot."""
    from evsim.app import run
    roomy = [*TINY, "scenario.dso.p_l_max_kw=1000", "scenario.storage.enabled=false"]
    unc = run(compose("mechanism=uncontrolled", *roomy), tmp_path / "unc")
    env = EvsimEnv(roomy, action="setpoints")
    assert env.action_space.shape == (6,)  # no storage entry
    _episode(env, lambda t, obs: np.ones(6, dtype=np.float32))
    res = env.results()
    np.testing.assert_allclose(res.slots["energy_delivered_kwh"], unc.slots["energy_delivered_kwh"], atol=1e-9)
    np.testing.assert_allclose(res.slots["load_kw"], unc.slots["load_kw"], atol=1e-9)
    np.testing.assert_allclose(res.slots["dso_cost_c"], unc.slots["dso_cost_c"], atol=1e-9)
    # (the utility differs: full power for part of a slot is worth less than its mean power all slot)
    assert res.summary["energy_unmet_kwh"] == pytest.approx(unc.summary["energy_unmet_kwh"], abs=1e-9)


def test_the_world_holds_the_limits_whatever_the_prices():
    """At a price of 0 over the horizon every EV asks for all it can take: the station limit of
    20 kW holds in every slot, the clip counted."""
    env = EvsimEnv([*TINY, "scenario.dso.p_l_max_kw=20"], action="prices", price_slots="next")
    _episode(env, lambda t, obs: np.zeros(1, dtype=np.float32))
    res = env.results()
    assert (res.slots["load_kw"] <= 20 * (1 + 1e-9)).all() and not res.slots["over_limit"].any()
    assert res.summary["counts"]["slots_station_limit_enforced_by_world"] > 0
    assert res.slots["load_kw"].max() == pytest.approx(20.0)


def test_vector_envs_sync_and_async_match_single_envs():
    from gymnasium.vector import AsyncVectorEnv, SyncVectorEnv

    def make():
        return EvsimEnv(TINY, action="setpoints")

    single = []
    for seed in (1, 2):
        env = make()
        env.reset(seed=seed)
        single.append([env.step(np.full(7, 0.5, dtype=np.float32))[1] for _ in range(3)])
    for cls in (SyncVectorEnv, AsyncVectorEnv):
        vec = cls([make, make])
        try:
            vec.reset(seed=[1, 2])
            got = [vec.step(np.full((2, 7), 0.5, dtype=np.float32))[1] for _ in range(3)]
        finally:
            vec.close()
        np.testing.assert_array_equal(np.array(got).T, np.array(single), err_msg=cls.__name__)


def test_gymnasium_make_and_clear_errors(compose, tmp_path):
    import evsim.gym  # noqa: F401  (registers the id)
    from evsim.app import run
    env = gymnasium.make("evsim/Evsim-v0", overrides=TINY, action="setpoints")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action has 3 entries, expected 7 \(setpoints\)"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="non-finite entry at \\[2\\]"):
        env.step(np.array([0, 0, np.nan, 0, 0, 0, 0]))
    with pytest.raises(RuntimeError, match="call reset"):
        EvsimEnv(TINY, action="setpoints").step(np.zeros(7))
    with pytest.raises(ConfigError, match="action='bad' is invalid: allowed: prices, price_offset, setpoints"):
        EvsimEnv(TINY, action="bad")
    with pytest.raises(ConfigError, match=r"mechanism.policy='no_such_module:f' is invalid"):
        run(compose("mechanism=policy", "mechanism.policy=no_such_module:f", *TINY), tmp_path / "a")
    # the expert's prices where setpoints are asked for: named, not a silent fallback
    with pytest.raises(ConfigError, match=r"mechanism.policy: slot 0: action has \d+ entries, expected 7"):
        run(compose("mechanism=policy", "mechanism.action=setpoints", *TINY), tmp_path / "b")


def test_a_saved_stable_baselines3_model_runs_as_a_mechanism(compose, tmp_path):
    sb3 = pytest.importorskip("stable_baselines3")
    from evsim.app import run
    env = EvsimEnv(TINY, action="price_offset", price_slots="next")
    model = sb3.PPO("MlpPolicy", env, n_steps=16, batch_size=16, n_epochs=1, seed=0, device="cpu")
    model.learn(16)
    model.save(tmp_path / "m.zip")
    res = run(compose("mechanism=policy", f"mechanism.policy={tmp_path / 'm.zip'}", "mechanism.action=price_offset",
                      "mechanism.price_slots=next", *TINY), tmp_path / "run")
    assert res.summary["mechanism"] == "policy" and len(res.slots) == env.unwrapped.world.sc.n_slots
    with pytest.raises(ConfigError, match="the model acts with shape \\(1,\\), the action prices here has"):
        run(compose("mechanism=policy", f"mechanism.policy={tmp_path / 'm.zip'}", *TINY), tmp_path / "bad")


def test_the_ppo_example_runs(tmp_path):
    """examples/train_ppo.py end to end, with a short training: its table has the three rows."""
    pytest.importorskip("stable_baselines3")
    import runpy
    import sys

    from conftest import ROOT
    argv = sys.argv
    sys.argv = ["train_ppo.py", "--timesteps", "256", "--eval-seeds", "1", "--out", str(tmp_path / "t.md"),
                "--model", str(tmp_path / "m.zip")]
    try:
        with pytest.raises(SystemExit) as done:
            runpy.run_path(str(ROOT / "examples" / "train_ppo.py"), run_name="__main__")
    finally:
        sys.argv = argv
    assert done.value.code == 0 and (tmp_path / "m.zip").is_file()
    table = (tmp_path / "t.md").read_text()
    assert all(f"| {name} |" in table for name in ("lagrangian_mpc", "uncontrolled")) and "| PPO" in table
