"""The decomposition reaches the centralised optimum; hand-solvable cases are exact."""

import numpy as np
import pytest
from scipy.optimize import brentq

from evsim.market import SlotProblem, StorageState, objective
from evsim.mechanisms.centralised import Centralised
from evsim.mechanisms.lagrangian_mpc import LagrangianMPC
from evsim.mechanisms.uncontrolled import Uncontrolled
from evsim.testing import random_slot_problem
from tests.kkt import check_dso_optimal, check_ev_kkt, check_primal

TOL_KW = 1e-6


def one_ev(e, H=1, b=0.9, limit=1000.0, p_max=22.0, storage=None):
    return SlotProblem(slot=0, dt_h=0.25, horizon=H, ev_id=[0], e_kwh=[e], p_max_kw=[p_max], p_min_kw=[0.0],
                       eta=[1.0], w=[10.0], window=[H], a_c_per_kw2h=0.06, b_c_per_kwh=np.broadcast_to(b, (H,)),
                       p_l_min_kw=0.0, p_l_max_kw=limit, storage=storage)


MECHS = [pytest.param(lambda: LagrangianMPC(tol_kw=TOL_KW), id="lagrangian_newton"),
         pytest.param(lambda: LagrangianMPC(tol_kw=TOL_KW, price_rule="bb", max_iter=20000), id="lagrangian_bb"),
         pytest.param(lambda: Centralised(), id="centralised")]


@pytest.mark.parametrize("make", MECHS)
class TestHandSolvable:
    def test_single_slot(self, make):
        d = make().clear(one_ev(2.5))
        # the request fixes p = 2.5 / 0.25 = 10 kW; price = marginal cost 2*0.06*10 + 0.9
        assert d.p_kw[0] == pytest.approx(10.0, abs=1e-6)
        assert d.price_c_per_kwh[0] == pytest.approx(2.1, abs=1e-5)

    def test_two_equal_slots_split_evenly(self, make):
        d = make().clear(one_ev(2.5, H=2))
        assert d.plan.p_kw[0] == pytest.approx([5.0, 5.0], abs=1e-5)
        assert d.price_c_per_kwh == pytest.approx([1.5, 1.5], abs=1e-5)

    def test_two_slots_different_costs(self, make):
        b = np.array([0.9, 2.1])
        # lambda_t = 0.12 p_t + b_t and lambda_t - 10/(1+p_t) equal over t, p_1 + p_2 = 10
        def f(p1):
            return (0.12 * p1 + b[0] - 10 / (1 + p1)) - (0.12 * (10 - p1) + b[1] - 10 / (11 - p1))
        p1 = brentq(f, 0, 10, xtol=1e-14)
        d = make().clear(one_ev(2.5, H=2, b=b))
        assert d.plan.p_kw[0] == pytest.approx([p1, 10 - p1], abs=1e-5)
        assert d.price_c_per_kwh == pytest.approx(0.12 * np.array([p1, 10 - p1]) + b, abs=1e-5)

    def test_request_beyond_the_stay_is_unmet_not_infeasible(self, make):
        d = make().clear(one_ev(10.0))  # at most 22 kW * 0.25 h = 5.5 kWh in one slot
        assert d.p_kw[0] == pytest.approx(22.0, abs=1e-6)
        assert d.plan.u_kwh[0] == pytest.approx(4.5, abs=1e-6)
        assert d.price_c_per_kwh[0] == pytest.approx(0.12 * 22 + 0.9, abs=1e-5)

    def test_binding_station_limit_price_set_by_the_penalty(self, make):
        d = make().clear(one_ev(2.5, limit=4.0))
        # the EV gets 4 kW and 1.5 kWh unmet; its price is w/(1+p) + pi*eta = 2 + 1000, whatever dt
        assert d.p_kw[0] == pytest.approx(4.0, abs=1e-6)
        assert d.plan.u_kwh[0] == pytest.approx(1.5, abs=1e-6)
        assert d.price_c_per_kwh[0] == pytest.approx(1002.0, abs=1e-4)

    def test_no_ev(self, make):
        pb = SlotProblem(slot=0, dt_h=0.25, horizon=3, ev_id=[], e_kwh=[], p_max_kw=[], p_min_kw=[], eta=[], w=[],
                         window=[], a_c_per_kw2h=0.06, b_c_per_kwh=0.9, p_l_min_kw=0.0, p_l_max_kw=100.0,
                         storage=StorageState(100, 100, 200, -100, 100))
        d = make().clear(pb)
        assert d.p_kw.shape == (0,)
        assert abs(d.p_s_kw) <= 1e-6


CASES = [(1, 1, False, "loose"), (1, 1, True, "binding"), (3, 2, True, "tight"), (5, 8, False, "binding"),
         (5, 8, True, "loose"), (20, 48, True, "binding"), (50, 24, False, "tight"), (120, 96, False, "binding"),
         (200, 96, True, "loose"), (200, 96, False, "binding"), (60, 96, True, "tight")]


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("n,H,storage,limit", CASES)
def test_decomposition_reaches_the_centralised_optimum(n, H, storage, limit, seed):
    rng = np.random.default_rng(1000 * seed + n * 7 + H)
    pb = random_slot_problem(rng, n, H, storage=storage, station_limit=limit, infeasible_fraction=0.2)
    cen = Centralised().clear(pb)
    lag = LagrangianMPC(tol_kw=TOL_KW).clear(pb)
    assert lag.diagnostics.converged, lag.diagnostics
    assert lag.diagnostics.residual_kw <= TOL_KW
    for d in (cen, lag):
        check_primal(pb, d.plan if d is cen else d.plan.__class__(
            p_kw=d.plan.p_kw, p_l_kw=d.plan.p_kw.sum(axis=0), p_s_kw=d.plan.p_s_kw, u_kwh=d.plan.u_kwh))
    w_c, w_l = objective(pb, cen.plan), objective(pb, lag.plan)
    # 1e-6 relative, plus what an imbalance within tol_kw can move the objective by
    slack = TOL_KW * pb.horizon * (1.0 + np.abs(cen.price_c_per_kwh).max())
    assert abs(w_c - w_l) <= 1e-6 * abs(w_c) + slack
    # the same optimum: same first-slot setpoints wherever the optimum is unique (strictly concave)
    assert np.allclose(cen.p_kw, lag.p_kw, atol=1e-3)


@pytest.mark.parametrize("n,H,storage,limit", CASES[:8])
def test_centralised_satisfies_kkt(n, H, storage, limit):
    pb = random_slot_problem(np.random.default_rng(n + H), n, H, storage=storage, station_limit=limit)
    d = Centralised().clear(pb)
    check_primal(pb, d.plan)
    assert np.abs(d.plan.p_kw.sum(axis=0) - d.plan.p_l_kw).max() <= 1e-6
    check_ev_kkt(pb, d.plan, d.price_c_per_kwh)
    check_dso_optimal(pb, d.plan, d.price_c_per_kwh)


@pytest.mark.parametrize("warm_start", ["shift", "paper"])
@pytest.mark.parametrize("rule", ["newton", "bb", "fixed"])
def test_price_rules_and_warm_starts_converge(rule, warm_start):
    pb = random_slot_problem(np.random.default_rng(3), 20, 24, storage=True, station_limit="loose",
                             infeasible_fraction=0.0)
    m = LagrangianMPC(price_rule=rule, warm_start=warm_start, tol_kw=1e-3, step_size=0.002, max_iter=20000)
    d = m.clear(pb)
    assert d.diagnostics.converged
    ref = Centralised().clear(pb)
    assert abs(objective(pb, d.plan) - objective(pb, ref.plan)) <= 1e-4 * abs(objective(pb, ref.plan))


def test_unconverged_slot_is_flagged_and_within_the_station_limit():
    pb = random_slot_problem(np.random.default_rng(5), 40, 24, storage=False, station_limit="tight")
    d = LagrangianMPC(price_rule="fixed", step_size=1e-4, max_iter=3).clear(pb)
    assert not d.diagnostics.converged
    assert d.diagnostics.iterations == 3
    assert d.p_kw.sum() <= pb.p_l_max_kw[0] + 1e-9


def test_diagnostics_count_the_exchange():
    pb = random_slot_problem(np.random.default_rng(6), 10, 12, storage=False)
    d = LagrangianMPC(price_rule="bb").clear(pb)
    k = d.diagnostics.iterations
    assert d.diagnostics.messages == k * 2 * (pb.n_ev + 1)
    assert d.diagnostics.floats >= k * pb.horizon * (pb.n_ev + 1)
    assert len(d.diagnostics.residual_trace_kw) == k


def test_uncontrolled_fills_at_full_power():
    pb = random_slot_problem(np.random.default_rng(7), 30, 10, storage=False)
    d = Uncontrolled().clear(pb)
    expected = np.minimum(pb.p_max_kw, pb.e_kwh / (pb.eta * pb.dt_h))
    assert np.allclose(d.p_kw, expected)
    assert d.price_c_per_kwh[0] == pytest.approx(2 * 0.06 * expected.sum() + pb.b_c_per_kwh[0])
    assert not d.enforce_station_limit


@pytest.mark.parametrize("kwargs,key", [({"price_rule": "magic"}, "price_rule"), ({"tol_kw": 0}, "tol_kw"),
                                        ({"warm_start": "x"}, "warm_start"), ({"max_iter": 0}, "max_iter"),
                                        ({"step_size": -1}, "step_size"), ({"cold_start": "hot"}, "cold_start")])
def test_bad_mechanism_parameters(kwargs, key):
    from evsim.errors import ConfigError
    with pytest.raises(ConfigError, match=key):
        LagrangianMPC(**kwargs)


@pytest.mark.parametrize("seed", range(4))
def test_fleet_energy_is_exact_to_1e9_kwh(seed):
    from evsim.agents.ev import fleet_best_response
    rng = np.random.default_rng(seed)
    pb = random_slot_problem(rng, 500, 96, storage=False, infeasible_fraction=0.3)
    first = fleet_best_response(pb, rng.uniform(0, 40, 96))
    for lam in (rng.uniform(0, 40, 96), rng.uniform(200, 300, 96), np.full(96, 16.0)):
        r = fleet_best_response(pb, lam, nu0=first.nu, lam0=lam * 0.9)
        delivered = pb.eta * pb.dt_h * r.p_kw.sum(axis=1)
        assert np.abs(delivered + r.u_kwh - pb.e_kwh).max() <= 1e-9
        assert (r.u_kwh >= 0).all()
        short = r.u_kwh > 0  # an EV with unmet energy is at its highest willingness to pay
        assert np.allclose(r.nu[short], -pb.pi_c_per_kwh * pb.eta[short])  # the price cap, pi * eta
