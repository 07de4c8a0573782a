"""The structured interior-point method: same optimum as SQP + PIQP, exact on small cases,
and a clean fallback where it does not apply."""

import re

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from evsim.errors import ConfigError, ProblemError
from evsim.market import SlotProblem
from evsim.mechanisms.centralised import Centralised
from evsim.solvers.central import from_slot_problem, solve_welfare
from evsim.solvers.ipm import IpmNotApplicable, solve_welfare_ipm
from evsim.testing import random_slot_problem


def _occupied(pb, sol):
    """Slots where some EV draws: where none does, the price is not unique (every EV at p = 0)."""
    return pb.mask.any(axis=0) & (sol.p_l_kw > 1e-6)


@pytest.mark.parametrize("limit", ["loose", "binding", "tight"])
@pytest.mark.parametrize("n,H,seed", [(1, 4, 0), (7, 24, 1), (60, 96, 2), (250, 96, 3)])
def test_ipm_matches_sqp(n, H, seed, limit):
    pb = random_slot_problem(np.random.default_rng(seed), n, H, storage=False, station_limit=limit,
                             infeasible_fraction=0.2)
    wp = from_slot_problem(pb)
    ipm = solve_welfare(wp, method="ipm")
    sqp = solve_welfare(wp, method="sqp")
    assert ipm.method == "ipm" and sqp.method == "sqp"
    assert abs(ipm.objective - sqp.objective) <= 1e-9 * abs(sqp.objective)
    occ = _occupied(pb, sqp)  # where no EV can draw the price is not unique for SQP
    scale = 1.0 + np.abs(sqp.price[occ]).max(initial=0.0)
    assert np.allclose(ipm.price[occ], sqp.price[occ], atol=1e-5 * scale)
    assert np.allclose(ipm.p_kw, sqp.p_kw, atol=1e-3)
    energy = pb.eta * pb.dt_h * ipm.p_kw.sum(axis=1) + ipm.u_kwh
    assert np.abs(energy - pb.e_kwh).max() <= 1e-8
    assert ipm.balance_residual_kw <= 1e-8
    assert np.all(ipm.p_kw >= -1e-9) and np.all(ipm.p_kw <= pb.p_max_kw[:, None] + 1e-9)
    assert np.all(ipm.p_kw[~pb.mask] == 0.0)


def test_two_equal_slots_by_hand():
    # one EV, 10 kWh over two identical slots: 20 kW each, price = 2 a 20 + b
    pb = SlotProblem(slot=0, dt_h=0.25, horizon=2, ev_id=[0], e_kwh=[10.0], p_max_kw=[22.0], p_min_kw=[0.0],
                     eta=[1.0], w=[10.0], window=[2], a_c_per_kw2h=0.06, b_c_per_kwh=0.9, p_l_min_kw=0.0,
                     p_l_max_kw=1000.0)
    sol = solve_welfare_ipm(from_slot_problem(pb))
    assert np.allclose(sol.p_kw, 20.0, atol=1e-8)
    assert np.allclose(sol.price, 2 * 0.06 * 20.0 + 0.9, atol=1e-7)
    assert sol.u_kwh[0] == pytest.approx(0.0, abs=1e-9)


def test_empty_slot_price_is_the_marginal_cost_and_idle_evs_are_exact():
    # slot 2 has no EV; EV 1 has nothing to charge, EV 2 no window left
    pb = SlotProblem(slot=0, dt_h=0.25, horizon=3, ev_id=[0, 1, 2], e_kwh=[5.0, 0.0, 3.0],
                     p_max_kw=[11.0, 11.0, 11.0], p_min_kw=[0.0, 0.0, 0.0], eta=[1.0, 1.0, 1.0],
                     w=[10.0, 10.0, 10.0], window=[2, 2, 0], a_c_per_kw2h=0.06,
                     b_c_per_kwh=[0.9, 2.0, 3.5], p_l_min_kw=0.0, p_l_max_kw=1000.0)
    sol = solve_welfare_ipm(from_slot_problem(pb))
    assert sol.price[2] == pytest.approx(3.5, abs=1e-7)  # nothing drawn: 2 a 0 + b
    assert np.all(sol.p_kw[1] == 0.0) and sol.u_kwh[1] == 0.0
    assert np.all(sol.p_kw[2] == 0.0) and sol.u_kwh[2] == 3.0
    assert 0.25 * sol.p_kw[0].sum() == pytest.approx(5.0, abs=1e-9)


@pytest.mark.parametrize("seed", range(3))
def test_ipm_with_storage_agrees_or_falls_back(seed):
    pb = random_slot_problem(np.random.default_rng(seed), 40, 48, storage=True, station_limit="binding")
    wp = from_slot_problem(pb)
    sol = solve_welfare(wp, method="ipm")
    ref = solve_welfare(wp, method="sqp")
    assert abs(sol.objective - ref.objective) <= 1e-9 * abs(ref.objective)
    assert (sol.method == "ipm") != bool(sol.note)  # a fallback always says why
    if sol.method == "sqp":
        assert "interior point not used" in sol.note


def test_fixed_ev_power_is_not_applicable_and_falls_back():
    # p_min = p_max = 10 kW: 5 kWh delivered in two slots, 1 kWh unmet
    pb = SlotProblem(slot=0, dt_h=0.25, horizon=2, ev_id=[0], e_kwh=[6.0], p_max_kw=[10.0], p_min_kw=[10.0],
                     eta=[1.0], w=[10.0], window=[2], a_c_per_kw2h=0.06, b_c_per_kwh=0.9, p_l_min_kw=0.0,
                     p_l_max_kw=1000.0)
    wp = from_slot_problem(pb)
    with pytest.raises(IpmNotApplicable, match="p_min = p_max"):
        solve_welfare_ipm(wp)
    sol = solve_welfare(wp)
    assert sol.method == "sqp" and "p_min = p_max" in sol.note
    assert np.allclose(sol.p_kw, 10.0)
    assert sol.u_kwh[0] == pytest.approx(1.0, abs=1e-6)
    # a request exactly equal to what p_min delivers leaves no freedom: solved without a search
    exact = solve_welfare_ipm(from_slot_problem(pb.replace(e_kwh=np.array([5.0]))))
    assert np.allclose(exact.p_kw, 10.0) and exact.u_kwh[0] == 0.0


def test_bad_solver_names():
    with pytest.raises(ConfigError, match=re.escape("mechanism.solver='simplex'")):
        Centralised(solver="simplex")
    pb = random_slot_problem(np.random.default_rng(0), 3, 4, storage=False)
    with pytest.raises(ProblemError, match="method='x'"):
        solve_welfare(from_slot_problem(pb), method="x")


@settings(max_examples=30, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(0, 30), H=st.integers(1, 24), seed=st.integers(0, 2**31), storage=st.booleans(),
       limit=st.sampled_from(["loose", "binding", "tight"]), infeasible=st.sampled_from([0.0, 0.3, 1.0]),
       p_min=st.sampled_from([0.0, 0.5]))
def test_ipm_equals_sqp_on_random_problems(n, H, seed, storage, limit, infeasible, p_min):
    pb = random_slot_problem(np.random.default_rng(seed), n, H, storage=storage, station_limit=limit,
                             infeasible_fraction=infeasible)
    if p_min:  # a positive minimum power where the request allows it
        ok = p_min * pb.eta * pb.dt_h * pb.window <= pb.e_kwh
        pb = pb.replace(p_min_kw=np.where(ok, p_min, 0.0))
    wp = from_slot_problem(pb)
    ref = solve_welfare(wp, method="sqp")
    sol = solve_welfare(wp, method="ipm")  # falls back to SQP, saying why, if it cannot
    assert abs(sol.objective - ref.objective) <= 1e-8 * max(1.0, abs(ref.objective))
    assert (sol.method == "ipm") != bool(sol.note)
    energy = pb.eta * pb.dt_h * sol.p_kw.sum(axis=1) + sol.u_kwh
    assert np.abs(energy - pb.e_kwh).max(initial=0.0) <= 1e-8
    assert np.all(sol.u_kwh >= -1e-9)
    assert np.all(sol.p_kw >= pb.p_min_kw[:, None] * pb.mask - 1e-9)
    assert np.all(sol.p_kw <= pb.p_max_kw[:, None] + 1e-9)


def test_the_interior_point_method_itself_solves_storage_problems():
    """The storage comparisons above mean something only if the interior point solved them:
    on the parametrised storage cases it must not fall back to SQP."""
    methods = []
    for seed, limit in [(0, "loose"), (1, "binding"), (2, "tight"), (3, "binding"), (4, "loose"), (5, "tight")]:
        pb = random_slot_problem(np.random.default_rng(seed), 40, 48, storage=True, station_limit=limit,
                                 infeasible_fraction=0.2, partial_fraction=0.5)
        methods.append(solve_welfare(from_slot_problem(pb), method="ipm").method)
    assert methods.count("ipm") == len(methods), methods
