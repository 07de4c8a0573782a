"""Scale tests (``-m slow``; ``make test-all`` runs them): large fleets, same physics and optimum."""

import numpy as np
import pytest

from evsim.app import run
from evsim.market import objective
from evsim.mechanisms.centralised import Centralised
from evsim.mechanisms.lagrangian_mpc import LagrangianMPC
from evsim.testing import cold_start_problem, random_slot_problem
from tests.conftest import assert_energy_physical

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("storage", [False, True])
def test_decomposition_matches_centralised_at_1000_evs(storage):
    pb = random_slot_problem(np.random.default_rng(11), 1000, 96, storage=storage, station_limit="binding")
    lag = LagrangianMPC(tol_kw=1e-5).clear(pb)
    cen = Centralised().clear(pb)
    assert lag.diagnostics.converged
    w_c, w_l = objective(pb, cen.plan), objective(pb, lag.plan)
    assert abs(w_c - w_l) <= 1e-6 * abs(w_c)
    assert np.allclose(lag.p_kw, cen.p_kw, atol=1e-2)


@pytest.mark.parametrize("kind", ["loose", "tight"])
def test_decomposition_matches_centralised_at_10000_evs(kind):
    """A cold-start family of 10,000 EVs (tight: the station limit binds, prices near the value of
    unmet energy) cleared from a cold start: the welfare centralised finds, within 1e-6."""
    pb = cold_start_problem(np.random.default_rng(0), 10000, kind)
    lag = LagrangianMPC().clear(pb)
    cen = Centralised().clear(pb)
    assert lag.diagnostics.converged
    w_c, w_l = objective(pb, cen.plan), objective(pb, lag.plan)
    assert abs(w_c - w_l) <= 1e-6 * abs(w_c)


def test_newton_rule_at_10000_evs():
    pb = random_slot_problem(np.random.default_rng(12), 10000, 96, storage=False)
    d = LagrangianMPC().clear(pb)
    assert d.diagnostics.converged and d.diagnostics.iterations <= 100
    delivered = pb.eta * pb.dt_h * d.plan.p_kw.sum(axis=1)
    assert np.abs(delivered + d.plan.u_kwh - pb.e_kwh).max() <= 1e-9


def test_a_10000_session_day(compose, tmp_path):
    res = run(compose("scenario=workplace_day", "scenario.n_sessions=10000", "output.figures=false",
                      "output.progress=never"), tmp_path, write=False)
    s = res.summary
    assert s["sessions_arrived"] == 10000
    assert s["slots_not_converged"] == 0 and s["slots_over_limit"] == 0
    assert_energy_physical(res.sessions)
    assert res.ev_slots["energy_kwh"].sum() == pytest.approx(s["energy_delivered_kwh"])
