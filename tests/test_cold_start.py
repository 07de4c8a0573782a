"""The cold-start families of issue 16, the rolling-horizon step used to warm-start them, and the
price box a cold start searches in."""

import re

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from evsim.formulation import price_cap
from evsim.market import StorageState, objective
from evsim.mechanisms.centralised import Centralised
from evsim.mechanisms.lagrangian_mpc import LagrangianMPC, price_box
from evsim.testing import cold_start_problem, next_slot, random_slot_problem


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


def _held_at_least_power(pb, window, **changes):
    """``pb`` (H = 6) with each EV's window ``window``, a least power of 3 kW and a request of
    exactly what that power delivers over its full-slot window, the DSO's ``b`` 5 c/kWh, and
    ``changes``: each EV draws 3 kW over its window at any price."""
    window = np.asarray(window)
    p_min = np.full(window.size, 3.0)
    return pb.replace(window=window, p_min_kw=p_min, e_kwh=pb.eta * pb.dt_h * p_min * window,
                      b_c_per_kwh=np.full(6, 5.0), last_fraction=np.ones(window.size), **changes)


def test_the_price_box_holds_a_price_above_the_evs_caps_by_hand():
    """Two EVs whose requests are exactly their least power over their windows (3 kW each) under a
    loose station, with the DSO's cost 100 kW^-2: they draw 3 kW each at any price, so a slot with
    both costs ``2 * 100 * 6 + 5 = 1,205`` c/kWh, above every EV's cap (at most 1,015). The box's
    upper end is that marginal cost plus 1, and the slot clears there."""
    pb = _held_at_least_power(random_slot_problem(np.random.default_rng(3), 2, 6, storage=False), [6, 3],
                              a_c_per_kw2h=100.0)
    assert np.max(price_cap(pb.pi_c_per_kwh, pb.eta, pb.w)) < 1016.0
    _, hi = price_box(pb, -np.inf)
    assert hi == pytest.approx(1206.0)
    d = LagrangianMPC().clear(pb)
    assert d.diagnostics.converged
    np.testing.assert_allclose(d.price_c_per_kwh[:3], 1205.0, rtol=1e-6)  # both EVs
    np.testing.assert_allclose(d.price_c_per_kwh[3:], 605.0, rtol=1e-6)  # the first alone
    np.testing.assert_allclose(d.plan.p_kw, [[3.0] * 6, [3.0] * 3 + [0.0] * 3], atol=1e-6)


def test_the_price_box_holds_the_price_of_a_storage_charging_at_full_power_by_hand():
    """One EV held at 3 kW (as above) and the storage empty, 100 kWh below its reference with a
    penalty of 40 c/(kWh^2 h): in the first two slots it charges at its full 100 kW, and the DSO
    (6 c/kW^2h) draws 103 kW at ``2 * 6 * 103 + 5 = 1,241`` c/kWh, above the EV's cap (892): the
    box's upper end counts the storage's power range (2,442 c/kWh)."""
    storage = StorageState(x_kwh=0.0, x_ref_kwh=100.0, capacity_kwh=200.0, p_min_kw=-100.0, p_max_kw=100.0,
                           delta=1.0, rho=40.0)
    pb = _held_at_least_power(random_slot_problem(np.random.default_rng(3), 1, 6, storage=True), [6],
                              a_c_per_kw2h=6.0, storage=storage)
    assert np.max(price_cap(pb.pi_c_per_kwh, pb.eta, pb.w)) < 900.0
    _, hi = price_box(pb, -np.inf)
    assert hi == pytest.approx(2 * 6.0 * 203.0 + 5.0 + 1.0)
    d, c = LagrangianMPC().clear(pb), Centralised().clear(pb)
    assert d.diagnostics.converged
    np.testing.assert_allclose(c.plan.p_s_kw[:2], -100.0, rtol=1e-6)  # charging at full power
    np.testing.assert_allclose(d.price_c_per_kwh[:2], 2 * 6.0 * 103.0 + 5.0, rtol=1e-6)
    np.testing.assert_allclose(d.price_c_per_kwh, c.price_c_per_kwh, rtol=1e-5)


@settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31), n=st.integers(1, 20), storage=st.booleans(),
       limit=st.sampled_from(["loose", "binding", "tight"]), a_scale=st.sampled_from([1.0, 10.0, 100.0]),
       forced=st.floats(0.0, 1.0))
def test_the_price_box_holds_the_optimal_price_where_the_station_is_between_its_limits(seed, n, storage, limit,
                                                                                        a_scale, forced):
    """Where the station draws strictly between its limits the optimal price is unique, the DSO's
    marginal cost: `centralised`'s price there lies in the box, and `lagrangian_mpc` meets its
    welfare from a cold start. A share ``forced`` of the EVs has a least power (their request at
    least what it delivers) and the DSO's cost is up to 100 times the random problem's, so that the
    optimum prices some slots above every EV's cap (their least power at most half the station
    limit: the problem stays feasible)."""
    rng = np.random.default_rng(seed)
    pb = random_slot_problem(rng, n, 12, storage=storage, station_limit=limit)
    p_min = np.where(rng.uniform(size=n) < forced, np.minimum(pb.p_max_kw, rng.uniform(0.5, 3.0, size=n)), 0.0)
    p_min *= min(1.0, 0.5 * float(pb.p_l_max_kw.min()) / max(float(p_min.sum()), 1e-9))  # the station can take it
    e_floor = pb.eta * pb.dt_h * p_min * (pb.window - 1 + pb.last_fraction)
    pb = pb.replace(p_min_kw=p_min, e_kwh=np.maximum(pb.e_kwh, e_floor), a_c_per_kw2h=pb.a_c_per_kw2h * a_scale)
    c = Centralised().clear(pb)
    lo, hi = price_box(pb, -np.inf)
    margin = 1e-3 * np.maximum(1.0, pb.p_l_max_kw)
    between = (c.plan.p_l_kw > pb.p_l_min_kw + margin) & (c.plan.p_l_kw < pb.p_l_max_kw - margin)
    price = c.price_c_per_kwh[between]
    tol = 1e-6 * max(1.0, hi - lo)
    assert np.all((price >= lo - tol) & (price <= hi + tol)), (price.min(initial=0.0), price.max(initial=0.0), lo, hi)
    d = LagrangianMPC().clear(pb)
    assert d.diagnostics.converged
    wc = objective(pb, c.plan)
    assert objective(pb, d.plan) == pytest.approx(wc, rel=1e-6, abs=1e-6)


def test_a_market_short_of_power_clears_in_fewer_rounds_in_the_tighter_box():
    """1,000 EVs whose DSO costs 100 times the random problem's (6 c/kW^2h): at the EVs' caps it
    supplies about 85 kW of the thousands they ask for, and the prices settle just below the caps,
    as at 100,000 EVs on the plain random problem (`benchmarks.run`'s slot clearing). The first
    model step overshoots to where the DSO would supply the EVs' request; the box's upper end, just
    above the caps, stops it there. A box up to the station limit's marginal cost: 56 rounds."""
    pb = random_slot_problem(np.random.default_rng(0), 1000, 96, storage=False)
    pb = pb.replace(a_c_per_kw2h=pb.a_c_per_kw2h * 100)
    d, c = LagrangianMPC().clear(pb), Centralised().clear(pb)
    assert d.diagnostics.converged and d.diagnostics.iterations <= 35  # 27
    wc = objective(pb, c.plan)
    assert objective(pb, d.plan) == pytest.approx(wc, rel=1e-6)
