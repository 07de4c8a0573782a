"""The cold-start families of issue 16 and the rolling-horizon step used to warm-start them."""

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
