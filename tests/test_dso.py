"""The DSO agent: its best response by hand without storage, with storage against the same QP in
the other variables (`[P_l; P_s]`, a dense PIQP solve), its Jacobian against finite
differences; its clearing prices against its own offer; the model step on a hand-solved price."""

import dataclasses

import numpy as np
import pytest

from evsim.agents.dso import DsoAgent
from evsim.formulation import storage_qp_blocks
from evsim.mechanisms.lagrangian_mpc import LagrangianMPC
from evsim.solvers.piqp_qp import QP, ParametricQP, SolverStatus
from evsim.testing import cold_start_problem


def _storage_problem(seed, export=False, rho=1.0):
    pb = cold_start_problem(np.random.default_rng(seed), 20, "tight", storage=True)
    st = dataclasses.replace(pb.storage, rho=rho, x_kwh=float(np.random.default_rng(seed).uniform(0, 200)))
    return dataclasses.replace(pb, storage=st, g_min_kw=-np.inf if export else 0.0)


def _dense_reference(pb, lam):
    """The DSO's QP in ``[P_l; P_s]`` with the state of charge as ``K P_s`` rows (a different
    formulation of the same problem), solved dense."""
    st, H = pb.storage, pb.horizon
    blk = storage_qp_blocks(st, pb.a_c_per_kw2h, pb.b_c_per_kwh, pb.dt_h)
    I = np.eye(H)
    G = np.block([[I, -I], [np.zeros((H, H)), blk.K]])
    h_l = np.concatenate([np.full(H, pb.g_min_kw), np.full(H, st.x_kwh - st.capacity_kwh)])
    h_u = np.concatenate([np.full(H, np.inf), np.full(H, st.x_kwh)])
    keep = np.isfinite(h_l) | np.isfinite(h_u)
    qp = QP(P=blk.P, c=np.concatenate([blk.c_l - lam, blk.c_s]), G=G[keep], h_l=h_l[keep], h_u=h_u[keep],
            x_l=np.concatenate([pb.p_l_min_kw, np.full(H, st.p_min_kw)]),
            x_u=np.concatenate([pb.p_l_max_kw, np.full(H, st.p_max_kw)]))
    res = ParametricQP(qp, eps_abs=1e-11, eps_rel=1e-12, dense=True).solve()
    assert res.status is SolverStatus.SOLVED
    return res.x[:H], res.x[H:]


def test_without_storage_the_offer_is_the_clipped_marginal_cost_by_hand():
    pb = dataclasses.replace(cold_start_problem(np.random.default_rng(0), 20, "loose"), storage=None)
    a, b = pb.a_c_per_kw2h, pb.b_c_per_kwh
    lam = b + np.linspace(-1.0, 20.0, pb.horizon)
    r = DsoAgent(pb).respond(lam, jacobian=True)
    for tau in (0, 40, 95):  # marginal cost 2 a P + b = lambda, inside [0, limit]
        want = min(max((lam[tau] - b[tau]) / (2 * a), 0.0), pb.p_l_max_kw[tau])
        assert r.p_l_kw[tau] == pytest.approx(want, rel=1e-12)
        assert r.jacobian[tau] == (1 / (2 * a) if 0 < want < pb.p_l_max_kw[tau] else 0.0)


@pytest.mark.parametrize("export", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_storage_response_equals_the_other_formulation(seed, export):
    pb = _storage_problem(seed, export)
    dso = DsoAgent(pb)
    rng = np.random.default_rng(10 + seed)
    for lam in (np.full(pb.horizon, 16.0), pb.b_c_per_kwh + rng.uniform(-3, 30, pb.horizon),
                np.linspace(1.0, 900.0, pb.horizon)):
        r = dso.respond(lam)
        p_l, p_s = _dense_reference(pb, lam)
        np.testing.assert_allclose(r.p_l_kw, p_l, atol=1e-6)
        np.testing.assert_allclose(r.p_s_kw, p_s, atol=1e-6)
        assert r.value == pytest.approx(dso.value(lam, p_l, p_s), rel=1e-9, abs=1e-6)


def test_a_large_units_response_meets_its_marginal_cost_and_the_other_formulation():
    """A city-sized market (the 20-EV problem's DSO and storage 5,000 times as large: a 1,000 MWh
    unit at half charge under a 300 MW station): where the station draws between its limits the
    grid power is the marginal cost's, ``P_l - P_s = (lambda - b) / 2a`` (by hand), and the offer
    is the dense QP's in the other variables, to 0.01 kW (the QP in the state of charge itself,
    whose penalty's terms of 1e11 cancel, is off the condition by 7,000 kW)."""
    pb = cold_start_problem(np.random.default_rng(0), 20, "tight", storage=True)
    k, st = 5000.0, pb.storage
    big_st = dataclasses.replace(st, capacity_kwh=k * st.capacity_kwh, x_kwh=k * st.x_kwh, x_ref_kwh=k * st.x_ref_kwh,
                                 p_min_kw=k * st.p_min_kw, p_max_kw=k * st.p_max_kw)
    big = dataclasses.replace(pb, storage=big_st, a_c_per_kw2h=pb.a_c_per_kw2h / k, p_l_max_kw=k * pb.p_l_max_kw,
                              g_min_kw=0.0)
    rng = np.random.default_rng(3)
    for lam in (big.b_c_per_kwh + rng.uniform(0.0, 8.0, big.horizon), big.b_c_per_kwh + np.linspace(0.5, 9.0, 96)):
        r = DsoAgent(big).respond(lam)
        inner = (r.p_l_kw < big.p_l_max_kw - 1e-3) & (r.p_l_kw > 1e-3)
        assert inner.sum() >= 50
        grid_kw = (lam - big.b_c_per_kwh) / (2 * big.a_c_per_kw2h)
        np.testing.assert_allclose((r.p_l_kw - r.p_s_kw)[inner], grid_kw[inner], rtol=0, atol=1e-2)
        p_l, p_s = _dense_reference(big, lam)
        np.testing.assert_allclose(r.p_l_kw, p_l, rtol=0, atol=1e-2)
        np.testing.assert_allclose(r.p_s_kw, p_s, rtol=0, atol=1e-2)


def test_the_banded_solve_is_a_dense_solve_of_the_same_system():
    """The compiled solve on LAPACK's banded LU against numpy's dense solve, with small diagonals
    (so that the LU pivots) and several right-hand sides."""
    from scipy.linalg import lapack

    from evsim.agents.storage_kkt import _lu_solve
    rng = np.random.default_rng(0)
    n, kl, ku = 40, 3, 3
    dense = np.zeros((n, n))
    for k in range(-kl, ku + 1):
        dense += np.diag(rng.standard_normal(n - abs(k)), k)
    dense[np.arange(0, n, 3), np.arange(0, n, 3)] = 1e-9
    ab = np.zeros((2 * kl + ku + 1, n))
    for j in range(n):
        for i in range(max(0, j - ku), min(n, j + kl + 1)):
            ab[kl + ku + i - j, j] = dense[i, j]
    lu, piv, info = lapack.dgbtrf(ab, kl, ku)
    assert info == 0 and np.any(piv != np.arange(n))
    rhs = rng.standard_normal((n, 5))
    x = rhs.copy()
    _lu_solve(lu, piv, kl, ku, x)
    np.testing.assert_allclose(x, np.linalg.solve(dense, rhs), rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("export", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_active_set_answer_is_the_qps_solution_or_none(seed, export, monkeypatch):
    """The active-set search (`evsim.agents.storage_kkt.StorageKKT.answer`) from nothing held, and
    from a wrong set (every storage power held at its upper bound): where it answers, the answer
    is the dense QP's in the other variables (`_dense_reference`); from nothing held it answers
    prices that rise evenly over the horizon (the search may also end on a singular set, or not
    in time: PIQP answers then), and from the wrong set a search of one step does not take it."""
    from evsim.agents import storage_kkt
    pb = _storage_problem(seed, export)
    kkt, H = DsoAgent(pb)._storage.kkt, pb.horizon
    none_held = storage_kkt.ActiveSet(lower=np.zeros(3 * H, dtype=bool), upper=np.zeros(3 * H, dtype=bool),
                                      g=np.zeros(H, dtype=bool))
    upper = np.zeros(3 * H, dtype=bool)
    upper[H:2 * H] = True
    wrong = dataclasses.replace(none_held, upper=upper)
    rng = np.random.default_rng(20 + seed)
    answered = []
    for lam in (pb.b_c_per_kwh + rng.uniform(0.0, 30.0, H), pb.b_c_per_kwh + np.linspace(0.0, 12.0, H)):
        p_l, p_s = _dense_reference(pb, lam)
        for start in (none_held, wrong):
            z = kkt.answer(lam, start)
            answered.append(z is not None)
            if z is not None:
                np.testing.assert_allclose(z[:H], p_l, atol=1e-6)
                np.testing.assert_allclose(z[H:2 * H], p_s, atol=1e-6)
    assert answered[2]  # the station loaded partly, from nothing held
    monkeypatch.setattr(storage_kkt, "_SEARCH_STEPS", 1)
    assert kkt.answer(pb.b_c_per_kwh + np.linspace(0.0, 12.0, H), wrong) is None


def test_a_degenerate_active_set_takes_least_squares_and_the_same_jacobian():
    """Holding a slot's ``g`` row where both its variables are held already makes the KKT system
    singular (the row's equation is left with no unknown): the set is not factorised, and the
    Jacobian by least squares is the one of the same set without that row (the same constraints)."""
    from evsim.agents import storage_kkt
    pb = _storage_problem(0)
    kkt, H = DsoAgent(pb)._storage.kkt, pb.horizon
    lower = np.zeros(3 * H, dtype=bool)
    lower[[0, H]] = True  # P_l and P_s of the first slot held
    plain = storage_kkt.ActiveSet(lower=lower, upper=np.zeros(3 * H, dtype=bool), g=np.zeros(H, dtype=bool))
    g = np.zeros(H, dtype=bool)
    g[0] = True
    degenerate = dataclasses.replace(plain, g=g)
    assert kkt.factor(plain)
    want = kkt.jacobian()
    assert not kkt.factor(degenerate)
    got = kkt.jacobian()
    assert np.abs(want).max() > 0 and np.all(want[0] == 0) and np.all(want[:, 0] == 0)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9 * np.abs(want).max())


def test_prices_near_the_last_answer_are_answered_without_piqp(monkeypatch):
    """After PIQP's first answer of a slot, prices near it are answered on its active set, checked
    against the KKT conditions (no PIQP solve), and equal a fresh PIQP solve of the same QP."""
    pb = _storage_problem(1)
    dso, H = DsoAgent(pb), pb.horizon
    rng = np.random.default_rng(4)
    lam = pb.b_c_per_kwh + rng.uniform(0.0, 30.0, H)
    dso.respond(lam)
    solves = []
    real = dso._storage.qp.solve
    monkeypatch.setattr(dso._storage.qp, "solve", lambda *a: solves.append(1) or real(*a))
    near = lam + rng.uniform(-1e-3, 1e-3, H)
    z = dso.respond(near).qp_solution
    assert not solves
    fresh = DsoAgent(pb).respond(near).qp_solution  # (a new agent's first answer: PIQP's)
    np.testing.assert_allclose(z, fresh, atol=1e-6)


@pytest.mark.parametrize("rho", [1.0, 0.05])
@pytest.mark.parametrize("seed", [0, 1])
def test_storage_jacobian_matches_finite_differences(seed, rho):
    pb = _storage_problem(seed, rho=rho)
    dso, H = DsoAgent(pb), pb.horizon
    lam = pb.b_c_per_kwh + np.random.default_rng(seed).uniform(0.0, 40.0, H)
    J = dso.respond(lam, jacobian=True).jacobian
    eps = 1e-4
    fd = np.empty((H, H))
    for j in range(H):
        e = np.zeros(H)
        e[j] = eps
        fd[:, j] = (dso.respond(lam + e).p_l_kw - dso.respond(lam - e).p_l_kw) / (2 * eps)
    assert np.abs(J - fd).max() <= 1e-5 * max(1.0, np.abs(fd).max())


def test_the_jacobian_asked_for_after_the_answer_is_the_answers_own():
    """`DsoAgent.jacobian` on an answer given without it: the Jacobian at that answer's QP solution,
    the answer unchanged (no second solve), as asking for it with an answer at the same prices,
    and finite differences agree; without storage an answer must carry it."""
    pb = _storage_problem(2)
    dso, H = DsoAgent(pb), pb.horizon
    lam = pb.b_c_per_kwh + np.random.default_rng(2).uniform(0.0, 40.0, H)
    with_it = dso.respond(lam, jacobian=True)
    answer = dso.respond(lam)  # (warm-started from the first: equal to the solver's precision)
    later = dso.jacobian(answer)
    assert np.array_equal(later.p_l_kw, answer.p_l_kw) and later.value == answer.value
    assert np.abs(later.jacobian - with_it.jacobian).max() <= 1e-8 * np.abs(with_it.jacobian).max()
    eps = 1e-4
    e = np.zeros(H)
    e[3] = eps
    fd = (dso.respond(lam + e).p_l_kw - dso.respond(lam - e).p_l_kw) / (2 * eps)
    assert np.abs(later.jacobian[:, 3] - fd).max() <= 1e-5 * max(1.0, np.abs(fd).max())
    with pytest.raises(ValueError, match="no QP solution"):
        dso.jacobian(dataclasses.replace(answer, qp_solution=None))


def test_the_jacobian_without_storage_is_the_slope_at_the_answer():
    """Without storage `DsoAgent.jacobian` gives ``1/2a`` where the answer lies inside its bounds and
    0 where it is clipped: the same floats as asking with the answer, on prices that clip some
    slots at each bound, and the finite difference of the closed form."""
    pb = _storage_problem(3).replace(storage=None)
    dso, H = DsoAgent(pb), pb.horizon
    rng = np.random.default_rng(3)
    lam = pb.b_c_per_kwh + rng.uniform(-20.0, 2.0 * pb.a_c_per_kw2h * pb.p_l_max_kw + 20.0, H)
    later = dso.jacobian(dso.respond(lam))
    assert np.array_equal(later.jacobian, dso.respond(lam, jacobian=True).jacobian)
    eps = 1e-6
    fd = (dso.respond(lam + eps).p_l_kw - dso.respond(lam - eps).p_l_kw) / (2 * eps)
    assert np.abs(later.jacobian - fd).max() <= 1e-6 / pb.a_c_per_kw2h
    inside = later.jacobian > 0
    assert inside.any() and not inside.all()


def test_model_step_lands_on_the_marginal_cost_of_a_load_that_does_not_respond():
    """One slot, one EV that takes its full 5 kW at any price it may pay (no curvature); the DSO
    at its limit at the start. The clearing price is the DSO's marginal cost at 5 kW, 2 a 5 + b,
    which the model step reaches at once (the plain Newton step has no curvature to use)."""
    pb = cold_start_problem(np.random.default_rng(0), 1, "loose")
    pb = dataclasses.replace(pb, horizon=1, e_kwh=np.array([100.0]), window=np.array([1]), p_max_kw=np.array([5.0]),
                             b_c_per_kwh=np.array([3.0]), p_l_min_kw=np.array([0.0]), p_l_max_kw=np.array([100.0]),
                             a_c_per_kw2h=0.06)
    d = LagrangianMPC().clear(pb)
    assert d.diagnostics.converged
    # within what the loop's tol_kw (1e-3 kW of imbalance) allows: 2 a x 1e-3 kW
    assert d.price_c_per_kwh[0] == pytest.approx(2 * 0.06 * 5.0 + 3.0, abs=2 * 0.06 * 1e-3)
    assert d.diagnostics.iterations <= 3
    assert d.p_kw[0] == pytest.approx(5.0)


def _linear_fleet(pb, seed):
    """A load ``q`` and a positive definite curvature ``M`` like the EVs' (diagonal less rank-one
    terms)."""
    rng = np.random.default_rng(seed)
    H = pb.horizon
    s = rng.uniform(0.0, 3.0, (5, H)) * (rng.uniform(size=(5, H)) < 0.7)
    M = np.diag(s.sum(axis=0)) - sum(np.outer(r, r) / max(r.sum(), 1e-9) for r in s[:3])
    M += 1e-6 * max(float(np.diag(M).max()), 1.0) * np.eye(H)
    return rng.uniform(0.2, 1.5, H) * float(np.max(pb.p_l_max_kw)), 0.5 * (M + M.T)


@pytest.mark.parametrize("storage", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_clearing_prices_clear_the_modelled_load(seed, storage):
    """At the DSO's clearing prices its own offer (`respond`, a separate solve) meets the load
    ``q - M (x - lam)`` on every slot whose price is inside the box; at the box's upper end the
    load is at least the offer, at its lower end at most."""
    pb = _storage_problem(seed)
    if not storage:
        pb = dataclasses.replace(pb, storage=None)
    dso, H = DsoAgent(pb), pb.horizon
    lam = pb.b_c_per_kwh + np.random.default_rng(seed).uniform(0.0, 20.0, H)
    q, M = _linear_fleet(pb, seed)
    lo, hi = -50.0, 1200.0
    x = dso.clearing_prices(lam, q, M, lo, hi)
    assert x is not None and np.all((x >= lo) & (x <= hi))
    gap = dso.respond(x).p_l_kw - (q - M @ (x - lam))  # offer less modelled load
    inside = (x > lo + 1e-9) & (x < hi - 1e-9)
    assert inside.any()
    assert np.abs(gap[inside]).max() <= 1e-5 * max(1.0, float(np.abs(q).max()))
    assert np.all(gap[x >= hi - 1e-9] <= 1e-5) and np.all(gap[x <= lo + 1e-9] >= -1e-5)


@pytest.mark.parametrize("storage", [False, True])
def test_the_plain_newton_step_still_clears_where_the_dso_gives_no_clearing_prices(monkeypatch, storage):
    """Where the DSO's answer fails (`clearing_prices` None), the loop takes the plain Newton step
    with the DSO's Jacobian asked for then, and still reaches the centralised optimum."""
    from evsim.market import objective
    from evsim.mechanisms.centralised import Centralised
    from evsim.testing import random_slot_problem

    pb = random_slot_problem(np.random.default_rng(4), 30, 24, storage=storage)
    monkeypatch.setattr(DsoAgent, "clearing_prices", lambda self, *args: None)
    d = LagrangianMPC().clear(pb)
    assert d.diagnostics.converged
    ref = objective(pb, Centralised().clear(pb).plan)
    assert objective(pb, d.plan) == pytest.approx(ref, rel=1e-6)


@pytest.mark.parametrize("storage", [False, True])
def test_a_model_step_that_moves_no_price_is_followed_by_the_plain_step(monkeypatch, storage):
    """A DSO whose clearing prices are its current ones nudged by 1e-9 c/kWh against the
    imbalance (a descent step that moves nothing, as a solver at its tolerance gives): each such
    step is followed by the plain Newton step, and the loop still reaches the optimum (taking
    the nudges alone, it does not converge in 2,000 rounds)."""
    from evsim.market import objective
    from evsim.mechanisms.centralised import Centralised
    from evsim.testing import random_slot_problem

    pb = random_slot_problem(np.random.default_rng(5), 30, 24, storage=storage)

    def nudge(self, lam, load, M, lo, hi):
        r = self.respond(lam).p_l_kw - load
        return lam - 1e-9 * r / max(float(np.abs(r).max()), 1e-300)
    monkeypatch.setattr(DsoAgent, "clearing_prices", nudge)
    d = LagrangianMPC(max_iter=2000).clear(pb)
    assert d.diagnostics.converged
    ref = objective(pb, Centralised().clear(pb).plan)
    assert objective(pb, d.plan) == pytest.approx(ref, rel=1e-6)
