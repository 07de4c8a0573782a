"""Independent optimality checks of a slot-problem solution (no code shared with the solvers)."""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize


def _weights(problem):
    """Share of each slot each EV is planned for: 1 in its window, last_fraction in its last slot."""
    f = problem.mask.astype(float)
    for i in range(problem.n_ev):
        if problem.window[i] > 0:
            f[i, problem.window[i] - 1] = problem.last_fraction[i]
    return f


def check_primal(problem, plan, tol=1e-6):
    p, u = plan.p_kw, plan.u_kwh
    m = problem.mask
    assert np.all(p[~m] == 0.0), "charging outside a window"
    assert np.all(p >= problem.p_min_kw[:, None] * m - tol) and np.all(p <= problem.p_max_kw[:, None] + tol)
    assert np.all(u >= -tol)
    f = _weights(problem)
    energy = problem.eta * problem.dt_h * (f * p).sum(axis=1) + u
    assert np.allclose(energy, problem.e_kwh, atol=1e-9 * max(1, problem.e_kwh.max(initial=1)) + 1e-9)
    assert np.all(plan.p_l_kw <= problem.p_l_max_kw + tol) and np.all(plan.p_l_kw >= problem.p_l_min_kw - tol)
    g = plan.p_l_kw - plan.p_s_kw
    assert np.all(g >= problem.g_min_kw - tol)
    st = problem.storage
    if st is not None:
        x = st.x_kwh - st.delta * problem.dt_h * np.cumsum(plan.p_s_kw)
        assert np.all(x >= -tol) and np.all(x <= st.capacity_kwh + tol)
        assert np.all(plan.p_s_kw >= st.p_min_kw - tol) and np.all(plan.p_s_kw <= st.p_max_kw + tol)


def check_ev_kkt(problem, plan, lam, tol=1e-5):
    """Each EV's curve is optimal for the prices: lambda_tau / f_tau - w/(1+p_tau) is one constant
    kappa on free entries, <= kappa at p_max, >= kappa at p_min, and kappa = pi*eta when u > 0
    (f: the share of the slot the EV is planned for; docs/formulation.md, the slot problem in
    money, divided by dt)."""
    f = _weights(problem)
    for i in range(problem.n_ev):
        k = problem.window[i]
        if k == 0 or problem.e_kwh[i] == 0:
            continue
        p = plan.p_kw[i, :k]
        gap = lam[:k] / f[i, :k] - problem.w[i] / (1.0 + p)
        at_max = p >= problem.p_max_kw[i] - 1e-5
        at_min = p <= problem.p_min_kw[i] + 1e-5  # solver accuracy near a bound
        free = ~at_max & ~at_min
        cap = problem.pi_c_per_kwh * problem.eta[i]
        scale = tol * (1 + np.abs(lam[:k]).max())
        if free.any():
            kappa = float(np.median(gap[free]))
            assert np.ptp(gap[free]) <= scale, f"ev {i}: free entries not water-filled"
        else:
            lo = gap[at_max].max(initial=-np.inf)
            hi = gap[at_min].min(initial=np.inf)
            assert lo <= hi + scale, f"ev {i}: no consistent energy multiplier"
            kappa = min(hi, cap) if np.isfinite(hi) else cap
        assert np.all(gap[at_max] <= kappa + scale), f"ev {i}: at p_max but price too high"
        assert np.all(gap[at_min] >= kappa - scale), f"ev {i}: at p_min but price too low"
        assert kappa <= cap + scale, f"ev {i}: multiplier beyond the unmet-energy penalty"
        if plan.u_kwh[i] > 1e-7:
            assert abs(kappa - cap) <= scale, f"ev {i}: unmet energy but multiplier {kappa} != {cap}"


def dso_value(problem, lam, p_l, p_s):
    g = p_l - p_s
    v = lam @ p_l - np.sum(problem.a_c_per_kw2h * g * g + problem.b_c_per_kwh * g)
    st = problem.storage
    if st is not None:
        x = st.x_kwh - st.delta * problem.dt_h * np.cumsum(p_s)
        v -= st.rho * np.sum((x - st.x_ref_kwh) ** 2)
    return v


def check_dso_optimal(problem, plan, lam, rtol=1e-6):
    """The DSO's plan maximises its own objective at these prices (checked with SciPy)."""
    H = problem.horizon
    st = problem.storage
    if st is None:
        raw = (lam - problem.b_c_per_kwh) / (2 * problem.a_c_per_kw2h)
        best = np.clip(raw, np.maximum(problem.p_l_min_kw, problem.g_min_kw), problem.p_l_max_kw)
        assert np.allclose(plan.p_l_kw, best, atol=1e-5 * (1 + np.abs(best).max()))
        return
    x0 = np.concatenate([plan.p_l_kw, plan.p_s_kw])
    L = np.tril(np.ones((H, H))) * st.delta * problem.dt_h
    cons = [
        {"type": "ineq", "fun": lambda z: (z[:H] - z[H:]) - problem.g_min_kw},
        {"type": "ineq", "fun": lambda z: st.x_kwh - L @ z[H:]},
        {"type": "ineq", "fun": lambda z: st.capacity_kwh - st.x_kwh + L @ z[H:]},
    ]
    bounds = [*zip(problem.p_l_min_kw, problem.p_l_max_kw, strict=True), *[(st.p_min_kw, st.p_max_kw)] * H]
    res = minimize(lambda z: -dso_value(problem, lam, z[:H], z[H:]), x0, method="SLSQP", bounds=bounds,
                   constraints=cons, options={"ftol": 1e-12, "maxiter": 500})
    ours = dso_value(problem, lam, plan.p_l_kw, plan.p_s_kw)
    assert ours >= -res.fun - rtol * (1 + abs(res.fun)), f"DSO plan not optimal: {ours} < {-res.fun}"
