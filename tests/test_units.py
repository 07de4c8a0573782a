"""Economics in consistent units: invariance to the slot length and the fleet size, welfare in
money that adds up, partial last slots, and the stopping rule's welfare guarantee."""

import numpy as np
import pytest
from scipy.optimize import brentq

from evsim.app import run
from evsim.market import SlotProblem, objective
from evsim.mechanisms.centralised import Centralised
from evsim.mechanisms.lagrangian_mpc import LagrangianMPC
from evsim.mechanisms.uncontrolled import Uncontrolled
from evsim.testing import cold_start_problem, random_slot_problem, replicated

MECHS = [pytest.param(lambda: LagrangianMPC(tol_kw=1e-7), id="lagrangian_newton"),
         pytest.param(lambda: LagrangianMPC(tol_kw=1e-7, price_rule="bb", max_iter=20000), id="lagrangian_bb"),
         pytest.param(lambda: Centralised(), id="centralised"),
         pytest.param(lambda: Centralised(solver="sqp"), id="centralised_sqp")]


def one_ev(e, *, dt_h=0.25, H=1, frac=1.0, limit=1000.0, pi=1000.0, b=0.9):
    return SlotProblem(slot=0, dt_h=dt_h, horizon=H, ev_id=[0], e_kwh=[e], p_max_kw=[22.0], p_min_kw=[0.0],
                       eta=[1.0], w=[10.0], window=[H], a_c_per_kw2h=0.06, b_c_per_kwh=np.full(H, b),
                       p_l_min_kw=0.0, p_l_max_kw=limit, pi_c_per_kwh=pi, last_fraction=[frac])


@pytest.mark.parametrize("make", MECHS)
class TestHandSolvedUnits:
    @pytest.mark.parametrize("dt_min", [5, 15, 30, 60])
    def test_price_cap_is_pi_eta_plus_marginal_utility_at_any_slot_length(self, make, dt_min):
        dt = dt_min / 60
        # a 4 kW station limit: the EV is short whatever dt; it bids pi * eta + w / (1 + p) = 1000 + 2
        d = make().clear(one_ev(10.0 * dt, dt_h=dt, limit=4.0))
        assert d.p_kw[0] == pytest.approx(4.0, abs=1e-6)
        assert d.plan.u_kwh[0] == pytest.approx(6.0 * dt, abs=1e-6)
        assert d.price_c_per_kwh[0] == pytest.approx(1002.0, rel=1e-7)

    def test_partial_last_slot_gets_its_fraction_of_the_energy(self, make):
        # half a slot left: 2 kWh in 0.125 h takes 16 kW; the price is the DSO's marginal cost
        d = make().clear(one_ev(2.0, frac=0.5))
        assert d.p_kw[0] == pytest.approx(16.0, abs=1e-6)
        assert d.plan.u_kwh[0] == pytest.approx(0.0, abs=1e-7)
        assert d.price_c_per_kwh[0] == pytest.approx(2 * 0.06 * 16.0 + 0.9, abs=1e-5)

    def test_two_slots_the_second_partial(self, make):
        # stationarity w/(1+p_1) = lam_1 + nu, w/(1+p_2) = lam_2 / f + nu (the EV holds the station's
        # power for the whole slot, gets energy for f of it), lam = 0.12 p + 0.9, dt (p_1 + f p_2) = e
        f, e, dt = 0.4, 2.0, 0.25

        def p2_of(p1):
            return (e / dt - p1) / f

        def kkt(p1):
            p2 = p2_of(p1)
            return (10 / (1 + p1) - (0.12 * p1 + 0.9)) - (10 / (1 + p2) - (0.12 * p2 + 0.9) / f)

        p1 = brentq(kkt, 0.0, e / dt, xtol=1e-14)
        d = make().clear(one_ev(e, H=2, frac=f))
        assert d.plan.p_kw[0] == pytest.approx([p1, p2_of(p1)], abs=1e-5)
        assert d.price_c_per_kwh == pytest.approx(0.12 * np.array([p1, p2_of(p1)]) + 0.9, abs=1e-5)


def test_uncontrolled_fills_a_partial_slot_at_full_power_only_as_the_world_allows():
    d = Uncontrolled().clear(one_ev(2.0, frac=0.5))
    assert d.p_kw[0] == pytest.approx(8.0)  # fills the request over a whole slot; the world cuts it at departure


@pytest.mark.parametrize("storage", [False, True])
@pytest.mark.parametrize("seed", range(4))
def test_default_stopping_rule_meets_1e6_relative_welfare_on_tight_problems(storage, seed):
    """Station limit tight, prices near the penalty, unmet energy, partial last slots."""
    pb = random_slot_problem(np.random.default_rng(100 + seed), 60, 96, storage=storage, station_limit="tight",
                             infeasible_fraction=0.2, partial_fraction=0.5)
    cen = Centralised().clear(pb)
    lag = LagrangianMPC().clear(pb)
    assert lag.diagnostics.converged
    w_c, w_l = objective(pb, cen.plan), objective(pb, lag.plan)
    assert abs(w_c - w_l) <= 1e-6 * abs(w_c)
    assert (lag.price_c_per_kwh[:5] >= 0.9 * pb.pi_c_per_kwh * pb.eta.min()).any(), "not a tight problem"


@pytest.mark.parametrize("seed", range(3))
def test_decomposition_with_partial_slots_reaches_the_centralised_optimum(seed):
    pb = random_slot_problem(np.random.default_rng(seed), 150, 48, storage=bool(seed % 2), station_limit="binding",
                             partial_fraction=1.0)
    cen = Centralised().clear(pb)
    lag = LagrangianMPC(tol_kw=1e-6).clear(pb)
    assert abs(objective(pb, cen.plan) - objective(pb, lag.plan)) <= 1e-7 * abs(objective(pb, cen.plan))
    assert np.allclose(cen.p_kw, lag.p_kw, atol=1e-3)
    f = pb.weights
    for d in (cen, lag):
        energy = pb.eta * pb.dt_h * (f * d.plan.p_kw).sum(axis=1) + d.plan.u_kwh
        assert np.abs(energy - pb.e_kwh).max() <= 1e-7


# ---------------------------------------------------------------------- runs through the CLI stack
JPL_DAY = ["scenario=acn_jpl", "scenario.date=2019-07-22", "output.figures=false", "output.progress=never"]


def _dt_runs(compose, tmp_path, mechanism):
    return {dt: run(compose(f"mechanism={mechanism}", *JPL_DAY, f"scenario.dt_h={dt / 60}"),
                    tmp_path / f"{mechanism}_{dt}", write=False) for dt in (5, 15, 30)}


@pytest.mark.long
def test_slot_length_invariance_on_a_real_day_with_a_binding_limit(compose, tmp_path):
    """The same ACN sessions at 5, 15 and 30 min: the price cap is pi (+ at most w), wherever the
    limit binds, and the energy delivered moves only by what alignment explains."""
    runs = _dt_runs(compose, tmp_path, "lagrangian_mpc")
    pi = runs[15].summary["pi_c_per_kwh"]
    for dt, r in runs.items():
        s = r.summary
        assert s["slots_over_limit"] == 0 and s["slots_not_converged"] == 0
        assert (r.slots["load_kw"] >= r.slots["station_limit_kw"] - 1e-6).sum() >= 5, f"limit never binds at {dt}"
        assert pi <= s["price_max_c_per_kwh"] <= pi * 1.05 + 10.0, dt
        assert s["slots_at_price_cap"] > 0
    pmax = {dt: r.summary["price_max_c_per_kwh"] for dt, r in runs.items()}
    assert pmax[5] == pytest.approx(pmax[15], rel=0.03) and pmax[30] == pytest.approx(pmax[15], rel=0.03)
    delivered = {dt: r.summary["energy_delivered_kwh"] for dt, r in runs.items()}
    assert delivered[5] == pytest.approx(delivered[15], rel=0.03)
    # what drivers pay per kWh on this day (docs/formulation.md gives the range over other days:
    # under congestion the MPC's price flips between the cap and the spreading price)
    paid = {dt: r.summary["drivers_paid_eur"] / r.summary["energy_delivered_kwh"] for dt, r in runs.items()}
    assert paid[5] == pytest.approx(paid[15], rel=0.10) and paid[30] == pytest.approx(paid[15], rel=0.15)


def test_payments_per_kwh_are_slot_length_invariant_with_full_information(compose, tmp_path):
    """With perfect foresight (offline_optimal) the drivers pay the same per kWh at 5, 15 and 30 min."""
    runs = _dt_runs(compose, tmp_path, "offline_optimal")
    paid = {dt: r.summary["drivers_paid_eur"] / r.summary["energy_delivered_kwh"] for dt, r in runs.items()}
    assert paid[5] == pytest.approx(paid[15], rel=0.03) and paid[30] == pytest.approx(paid[15], rel=0.03)
    assert paid[15] * 100 > 30.0  # the limit binds: prices near the cap are part of what drivers pay


def _workplace(compose, tmp_path, n, mechanism, seed=0):
    return run(compose(f"mechanism={mechanism}", "scenario=workplace_day", f"scenario.n_sessions={n}", f"seed={seed}",
                       "output.figures=false", "output.progress=never", "output.ev_slots=false"),
               tmp_path / f"{mechanism}_{n}_{seed}", write=False).summary


def test_fleet_size_invariance_of_generated_scenarios(compose, tmp_path):
    """workplace_day scales the station limit with the fleet and the DSO cost with it: a fleet six
    times larger delivers the same share of its requests (the slow suite runs 1,000 vs 10,000).
    The small fleet is averaged over three seeds (one seed at 500 sessions varies by +-3 points)."""
    small = np.mean([_workplace(compose, tmp_path, 500, "lagrangian_mpc", seed)["delivered_fraction"]
                     for seed in range(3)])
    large = _workplace(compose, tmp_path, 3000, "lagrangian_mpc")
    assert abs(small - large["delivered_fraction"]) <= 0.02
    unc = _workplace(compose, tmp_path, 3000, "uncontrolled")
    assert large["delivered_fraction"] >= 0.97 * unc["delivered_fraction"]
    # the marginal cost at the limit is the paper's 12.9 c/kWh at every size
    assert large["price_max_c_per_kwh"] <= 12.9 + 1e-6


@pytest.mark.slow
def test_fleet_size_invariance_at_1000_and_10000(compose, tmp_path):
    small, large = (_workplace(compose, tmp_path, n, "lagrangian_mpc") for n in (1000, 10000))
    assert abs(small["delivered_fraction"] - large["delivered_fraction"]) <= 0.02
    for n, s in ((1000, small), (10000, large)):
        assert s["delivered_fraction"] >= 0.97 * _workplace(compose, tmp_path, n, "uncontrolled")["delivered_fraction"]


@pytest.mark.parametrize("kind", ["loose", "tight", "random"])
@pytest.mark.parametrize("storage", [False, True])
def test_the_same_market_ten_times_over_clears_in_the_same_rounds(kind, storage):
    """A slot problem replicated ten times (`evsim.testing.replicated`: every EV ten times, the
    limits, the storage and the DSO's load ten times as large) has the same optimum per copy:
    lagrangian_mpc reaches it in the rounds it takes on the original (one more at most: its
    stopping rule's imbalance tolerance is in kW, ten times tighter for a ten times larger load),
    at the welfare per copy the stopping rule guarantees (its dual-gap bound, 1e-7 of welfare,
    against centralised on the original)."""
    rng = np.random.default_rng(3)
    pb = (random_slot_problem(rng, 200, 96, storage=storage, station_limit="binding") if kind == "random"
          else cold_start_problem(rng, 200, kind, storage=storage))
    big = replicated(pb, 10)
    mech = LagrangianMPC()
    one, ten = mech.clear(pb), mech.clear(big)
    assert one.diagnostics.converged and ten.diagnostics.converged
    assert 0 <= ten.diagnostics.iterations - one.diagnostics.iterations <= 1
    w_one = objective(pb, Centralised().clear(pb).plan)
    for w in (objective(pb, one.plan), objective(big, ten.plan) / 10):
        assert abs(w - w_one) <= 2e-7 * abs(w_one)


def test_a_replica_needs_a_whole_factor_and_no_node_limits():
    from evsim.testing import with_feeders
    pb = random_slot_problem(np.random.default_rng(0), 10, 8, storage=False)
    for k in (0, 2.5):
        with pytest.raises(ValueError, match=f"k={k!r} is invalid: allowed: a whole number >= 1"):
            replicated(pb, k)
    with pytest.raises(ValueError, match=r"problem\.nodes is invalid"):
        replicated(with_feeders(pb, np.random.default_rng(1)), 2)


@pytest.mark.parametrize("storage", [True, False])
def test_welfare_parts_add_up_to_welfare_from_the_frames(compose, tmp_path, storage):
    """The summary's money, recomputed from the parquet frames and the config alone."""
    cfg = compose("scenario.storage.enabled=" + str(storage).lower(), "output.figures=false", "output.progress=never")
    res = run(cfg, tmp_path)
    s, sc = res.summary, cfg.scenario
    dt = sc.dt_h
    slots, ses, ev = res.slots, res.sessions.set_index("ev_id"), res.ev_slots
    # utility: each EV's w log(1 + p) at its setpoint p, for the share of the slot it charged at it
    # (p_kw is the slot's average power: the share is p_kw / setpoint_kw)
    share = ev["p_kw"].to_numpy() / ev["setpoint_kw"].to_numpy()
    assert np.all((share > 0) & (share <= 1 + 1e-12))
    w = ses.loc[ev["ev_id"], "w"].to_numpy()
    utility_c = dt * float(np.sum(share * w * np.log1p(ev["setpoint_kw"].to_numpy())))
    assert s["utility_eur"] == pytest.approx(utility_c / 100, rel=1e-9)
    g = slots["grid_kw"].to_numpy()
    dso_c = dt * np.sum(sc.dso.a_c_per_kw2h * g ** 2 + slots["b_c_per_kwh"].to_numpy() * g)
    assert s["dso_cost_eur"] == pytest.approx(dso_c / 100, rel=1e-9)
    unmet_c = sc.ev.pi_c_per_kwh * float((ses["requested_kwh"] - ses["delivered_kwh"]).clip(lower=0).sum())
    assert s["unmet_penalty_eur"] == pytest.approx(unmet_c / 100, rel=1e-9, abs=1e-12)
    if storage:
        x = slots["storage_soc_kwh"].to_numpy()
        pen_c = dt * np.sum(sc.storage.rho * (x - sc.storage.x_ref_kwh) ** 2)
        assert s["storage_penalty_eur"] == pytest.approx(pen_c / 100, rel=1e-9)
    else:
        assert s["storage_penalty_eur"] == 0.0
    paid_c = float((ev["energy_kwh"] / ses.loc[ev["ev_id"], "eta"].to_numpy() * ev["price_c_per_kwh"]).sum())
    assert s["drivers_paid_eur"] == pytest.approx(paid_c / 100, rel=1e-9)
    assert s["social_welfare_eur"] == pytest.approx(
        s["utility_eur"] - s["dso_cost_eur"] - s["storage_penalty_eur"] - s["unmet_penalty_eur"], rel=1e-12)


@pytest.mark.parametrize("n", [100, 2000])
def test_generated_station_prices_its_limit_like_the_papers(compose, n):
    from evsim.scenario import build_scenario
    day = ("scenario=workplace_day", f"scenario.n_sessions={n}")
    sc = build_scenario(compose(*day).scenario, np.random.default_rng(0))
    assert sc.p_l_max_kw == pytest.approx(2.0 * n)
    assert 2 * sc.a_c_per_kw2h * sc.p_l_max_kw + 0.9 == pytest.approx(12.9)  # the paper's 2 * 0.06 * 100 + 0.9
    mine = build_scenario(compose(*day, "scenario.dso.a_c_per_kw2h=0.06").scenario, np.random.default_rng(0))
    assert mine.a_c_per_kw2h == 0.06  # the user's explicit a wins


def test_a_null_needs_a_marginal_cost_above_b(compose):
    from evsim.config import validate
    from evsim.errors import ConfigError
    with pytest.raises(ConfigError, match="marginal_cost_at_limit_c_per_kwh"):
        validate(compose("scenario=workplace_day", "scenario.dso.marginal_cost_at_limit_c_per_kwh=0.5"))


def test_fully_served_sessions_report_no_unmet_energy(compose, tmp_path):
    """Solver rounding (1e-12 kWh) is not unmet energy: a run that serves everyone reports 0."""
    for mech in ("lagrangian_mpc", "centralised"):
        res = run(compose(f"mechanism={mech}", "output.figures=false", "output.progress=never"),
                  tmp_path / mech, write=False)
        assert res.summary["sessions_fully_charged"] == res.summary["sessions_arrived"]
        assert (res.sessions["unmet_kwh"] == 0.0).all() and res.summary["energy_unmet_kwh"] == 0.0


@pytest.mark.parametrize("seed", range(4))
def test_decomposition_with_departure_risk_reaches_the_centralised_optimum(seed):
    """Early values and unmet weights (evsim.departures) are a per-entry price shift and a
    per-EV penalty: the water-filling and the centralised solvers optimise the same objective."""
    pb = random_slot_problem(np.random.default_rng(40 + seed), 100, 48, storage=bool(seed % 2),
                             station_limit=("loose", "binding", "tight", "binding")[seed], infeasible_fraction=0.2,
                             partial_fraction=0.5, departure_risk=True)
    cen, sqp = Centralised().clear(pb), Centralised(solver="sqp").clear(pb)
    lag = LagrangianMPC().clear(pb)
    assert lag.diagnostics.converged
    w_c = objective(pb, cen.plan)
    assert abs(w_c - objective(pb, lag.plan)) <= 1e-6 * abs(w_c)
    assert abs(w_c - objective(pb, sqp.plan)) <= 1e-7 * abs(w_c)
    assert np.allclose(cen.p_kw, lag.p_kw, atol=1e-3)
    # an EV short of energy values a kWh now at pi eta: the price never exceeds pi eta + w
    assert lag.price_c_per_kwh[0] <= pb.pi_c_per_kwh * pb.eta.max() + pb.w.max() + 1e-6


def test_early_value_front_loads_an_evs_charging():
    """One EV, flat prices: with the drivers' time preference its charging moves to the first slots."""
    pb = one_ev(5.0, H=4)
    flat = LagrangianMPC(tol_kw=1e-8).clear(pb).plan.p_kw[0]
    early = pb.replace(early_value_c_per_kwh=np.array([[3.0, 2.0, 1.0, 0.0]]))
    d = LagrangianMPC(tol_kw=1e-8).clear(early)
    assert np.allclose(flat, flat.mean(), atol=1e-5)  # equal slots: an even split
    assert np.all(np.diff(d.plan.p_kw[0]) < 0) and d.plan.p_kw[0].sum() == pytest.approx(flat.sum(), rel=1e-9)
    # stationarity by hand: w / (1 + p_tau) = lambda_tau - v_tau + nu, lambda_tau = 0.12 p_tau + 0.9
    p = d.plan.p_kw[0]
    nu = 10 / (1 + p) - (0.12 * p + 0.9) + np.array([3.0, 2.0, 1.0, 0.0])
    assert np.ptp(nu) <= 1e-6


@pytest.mark.parametrize("make", MECHS)
def test_time_preference_from_now_lets_no_long_stay_outbid_a_short_one(make):
    """Two EVs short of energy, windows of 2 and 8 slots, a 6.6 kW station limit: counted from
    now, the time preference is the same for both in every slot, so they split the current slot
    evenly and its price is what an EV short of energy bids, pi + w / (1 + 3.3) (hand-solved:
    ``w / (1 + p) = lambda - pi`` for each). Counted from each EV's departure (the form of
    `offline_optimal`), the long stay values a kWh now 6 slots' worth of time preference more
    and takes the whole slot."""
    from evsim.formulation import time_preference_from_now
    H, dt, tp = 8, 0.25, 9.0
    window = np.array([2, 8])
    pb = SlotProblem(slot=0, dt_h=dt, horizon=H, ev_id=[0, 1], e_kwh=[20.0, 40.0], p_max_kw=[6.6, 6.6],
                     p_min_kw=[0.0, 0.0], eta=[1.0, 1.0], w=[10.0, 10.0], window=window, a_c_per_kw2h=0.06,
                     b_c_per_kwh=np.full(H, 0.9), p_l_min_kw=0.0, p_l_max_kw=6.6, pi_c_per_kwh=69.0,
                     early_value_c_per_kwh=time_preference_from_now(tp, window, H, dt))
    d = make().clear(pb)
    assert d.p_kw == pytest.approx([3.3, 3.3], abs=1e-5)
    assert d.price_c_per_kwh[0] == pytest.approx(69.0 + 10.0 / 4.3, rel=1e-6)
    assert d.price_c_per_kwh.max() <= 69.0 + 10.0 + 1e-6  # no bid above pi eta + U'(0)
    tau = np.arange(H)[None, :]
    from_departure = np.where(tau < window[:, None], tp * (window[:, None] - 1 - tau) * dt, 0.0)
    old = make().clear(pb.replace(early_value_c_per_kwh=from_departure))
    assert old.p_kw == pytest.approx([0.0, 6.6], abs=1e-4)
