"""The cold-start families of issue 16 and the rolling-horizon step used to warm-start them."""

import re

import numpy as np
import pytest

from evsim.market import objective
from evsim.mechanisms.centralised import Centralised
from evsim.mechanisms.lagrangian_mpc import LagrangianMPC
from evsim.testing import cold_start_problem, next_slot


@pytest.mark.parametrize("storage", [False, True])
def test_tight_family_binds_and_loose_does_not(storage):
    for kind, binds in (("loose", False), ("tight", True)):
        pb = cold_start_problem(np.random.default_rng(0), 40, kind, storage=storage)
        plan = Centralised().clear(pb).plan
        at_limit = np.isclose(plan.p_l_kw, pb.p_l_max_kw, rtol=1e-6)
        assert at_limit.any() == binds, kind
        # tight: the limit leaves energy unmet; loose: every request is met
        assert (plan.u_kwh.sum() > 1e-3) == binds, kind


@pytest.mark.parametrize("kind", ["loose", "tight"])
@pytest.mark.parametrize("storage", [False, True])
def test_lagrangian_reaches_the_centralised_optimum_from_a_cold_start(kind, storage):
    pb = cold_start_problem(np.random.default_rng(1), 20, kind, storage=storage)
    d, c = LagrangianMPC().clear(pb), Centralised().clear(pb)
    assert d.diagnostics.converged
    wc = objective(pb, c.plan)
    assert objective(pb, d.plan) == pytest.approx(wc, rel=1e-6)


def test_next_slot_by_hand():
    pb = cold_start_problem(np.random.default_rng(2), 30, "loose", storage=True)
    d = LagrangianMPC().clear(pb)
    nx = next_slot(pb, d)
    keep = pb.window > 1
    # requests less the first slot's energy, windows one shorter, EVs whose window ended gone
    assert nx.n_ev == int(keep.sum())
    np.testing.assert_array_equal(nx.window, pb.window[keep] - 1)
    np.testing.assert_allclose(nx.e_kwh, np.maximum(pb.e_kwh - pb.eta * pb.dt_h * d.p_kw, 0)[keep])
    # the storage moved by its setpoint; prices and limits shifted with the last one held
    st = pb.storage
    assert nx.storage.x_kwh == pytest.approx(st.x_kwh - st.delta * pb.dt_h * d.p_s_kw)
    np.testing.assert_array_equal(nx.b_c_per_kwh[:-1], pb.b_c_per_kwh[1:])
    assert nx.b_c_per_kwh[-1] == pb.b_c_per_kwh[-1] and nx.horizon == pb.horizon and nx.slot == pb.slot + 1
    np.testing.assert_array_equal(nx.prev_price_c_per_kwh, d.price_c_per_kwh)
    # warm-started from the cold slot's prices, the next slot clears in a few rounds
    assert LagrangianMPC().clear(nx).diagnostics.iterations <= 5


def test_spread_prices_by_hand():
    from evsim.market import SlotProblem
    from evsim.mechanisms.lagrangian_mpc import spread_prices, warm_start_prices
    # two EVs over 4 slots of 15 min: 4 kWh over 2 slots (8 kW each), 30 kWh over 4 slots (30 kW,
    # capped at its 11 kW); DSO a = 0.05, b = 1, limit 15 kW
    pb = SlotProblem(slot=0, dt_h=0.25, horizon=4, ev_id=np.arange(2), e_kwh=np.array([4.0, 30.0]),
                     p_max_kw=np.array([22.0, 11.0]), p_min_kw=np.zeros(2), eta=np.ones(2), w=np.full(2, 10.0),
                     window=np.array([2, 4]), a_c_per_kw2h=0.05, b_c_per_kwh=np.ones(4), p_l_min_kw=0.0,
                     p_l_max_kw=15.0, storage=None)
    load = np.array([min(8 + 11, 15), min(8 + 11, 15), 11, 11])
    np.testing.assert_allclose(spread_prices(pb), 1 + 2 * 0.05 * load)
    np.testing.assert_allclose(warm_start_prices(pb, "shift", "spread"), 1 + 2 * 0.05 * load)
    np.testing.assert_allclose(warm_start_prices(pb, "shift", "flat"), np.full(4, 16.0))
    np.testing.assert_allclose(warm_start_prices(pb, "paper", "spread"), np.full(4, 16.0))


@pytest.mark.parametrize("cold_start", ["spread", "flat"])
def test_either_cold_start_reaches_the_optimum(cold_start):
    pb = cold_start_problem(np.random.default_rng(3), 100, "loose", storage=False)
    d, c = LagrangianMPC(cold_start=cold_start).clear(pb), Centralised().clear(pb)
    assert d.diagnostics.converged
    assert objective(pb, d.plan) == pytest.approx(objective(pb, c.plan), rel=1e-6)


def test_a_bad_cold_start_is_one_config_error():
    from evsim.errors import ConfigError
    with pytest.raises(ConfigError, match=re.escape("mechanism.cold_start='warm' is invalid: allowed: spread, flat")):
        LagrangianMPC(cold_start="warm")
