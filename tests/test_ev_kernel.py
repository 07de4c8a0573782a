"""The compiled root search (`evsim.agents.ev_kernel`) against the numpy one, and on its own."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import evsim.agents.ev as ev_module
from evsim.agents.ev import EvFleet
from evsim.market import objective
from evsim.mechanisms.centralised import Centralised
from evsim.mechanisms.lagrangian_mpc import LagrangianMPC
from evsim.testing import random_slot_problem


def _problem(seed: int):
    """A random fleet with every feature the search handles: partial last slots, early values and
    unmet weights, EVs that fall short, and (odd seeds) a power floor."""
    rng = np.random.default_rng(seed)
    n, H = int(rng.integers(1, 300)), int(rng.integers(1, 97))
    pb = random_slot_problem(rng, n, H, storage=False, partial_fraction=0.4 * (seed % 2),
                             departure_risk=seed % 3 == 0, station_limit=("loose", "binding", "tight")[seed % 3],
                             infeasible_fraction=0.25)
    if seed % 2:  # a floor of up to a third of p_max, with requests at least what the floor delivers
        p_min = pb.p_max_kw * rng.uniform(0, 0.33, size=n) * (rng.uniform(size=n) < 0.5)
        f = pb.mask.astype(float)
        last = np.maximum(pb.window - 1, 0)
        f[np.arange(n), last] *= np.where(pb.window > 0, pb.last_fraction, 1.0)
        floor = pb.eta * pb.dt_h * p_min * f.sum(axis=1)
        pb = dataclasses.replace(pb, p_min_kw=p_min, e_kwh=np.maximum(pb.e_kwh, 1.01 * floor))
    return rng, pb


def _close(a, b, scale):
    return np.abs(a - b).max(initial=0.0) <= 1e-9 * max(1.0, scale)


@pytest.mark.parametrize("seed", range(24))
def test_compiled_and_numpy_search_give_the_same_answers(seed):
    rng, pb = _problem(seed)
    numpy_fleet, compiled_fleet = EvFleet(pb, compiled=False), EvFleet(pb, compiled=True)
    lam = rng.uniform(-5.0, 200.0, size=pb.horizon)
    first = None
    for round_ in range(5):
        kw = {}
        if round_ == 3:  # a price row per EV (node congestion prices)
            kw["row_price"] = rng.uniform(0.0, 30.0, size=(pb.n_ev, pb.horizon))
        if round_ == 4:  # the caller's multipliers, found at other prices
            kw.update(nu0=first.nu, lam0=lam * 0.8)
        a = numpy_fleet.respond(lam, sensitivities=True, value=True, **kw)
        b = compiled_fleet.respond(lam, sensitivities=True, value=True, **kw)
        first = first or a
        assert _close(a.p_kw, b.p_kw, pb.p_max_kw.max(initial=1.0))
        assert _close(a.u_kwh, b.u_kwh, pb.e_kwh.max(initial=1.0))
        finite = np.isfinite(a.nu)
        assert np.array_equal(finite, np.isfinite(b.nu))
        assert _close(a.nu[finite], b.nu[finite], np.abs(a.nu[finite]).max(initial=1.0))
        assert _close(a.sens, b.sens, a.sens.max(initial=1.0))
        assert _close(a.sens_energy, b.sens_energy, a.sens_energy.max(initial=1.0))
        assert _close(a.sens_price, b.sens_price, a.sens_price.max(initial=1.0))
        assert np.array_equal(a.binding, b.binding)
        assert abs(a.value - b.value) <= 1e-9 * max(1.0, abs(a.value))
        lam = lam + rng.normal(0.0, 25.0, size=pb.horizon)


@pytest.mark.parametrize("seed", range(6))
def test_compiled_search_meets_every_request_and_the_curve_formula(seed):
    """Checked against the model, not the numpy search: energy balance to 1e-9 kWh, power limits,
    and each free entry on ``w / (lambda / f - eta v + nu) - 1``; an EV short exactly at nu_min."""
    rng, pb = _problem(seed)
    lam = rng.uniform(0.0, 300.0, size=pb.horizon)
    r = EvFleet(pb, compiled=True).respond(lam, sensitivities=True)
    m = pb.mask
    f = m.astype(float)
    has = pb.window > 0
    f[np.flatnonzero(has), pb.window[has] - 1] = pb.last_fraction[has]
    active = (pb.e_kwh > 0) & has
    delivered = pb.eta * pb.dt_h * (f * r.p_kw).sum(axis=1)
    assert np.abs(delivered + r.u_kwh - pb.e_kwh)[active].max(initial=0.0) <= 1e-9
    assert np.all(r.p_kw[~m] == 0.0)
    assert np.all(r.p_kw >= pb.p_min_kw[:, None] * m - 1e-12) and np.all(r.p_kw <= pb.p_max_kw[:, None] + 1e-12)
    early = pb.early_value_c_per_kwh if pb.early_value_c_per_kwh is not None else np.zeros_like(r.p_kw)
    with np.errstate(divide="ignore", invalid="ignore"):
        curve = pb.w[:, None] / (lam[None, :] / np.where(f > 0, f, 1.0) - pb.eta[:, None] * early
                                 + r.nu[:, None]) - 1.0
    free = m & (r.p_kw > pb.p_min_kw[:, None] + 1e-9) & (r.p_kw < pb.p_max_kw[:, None] - 1e-9)
    assert np.allclose(r.p_kw[free], curve[free], rtol=1e-9, atol=1e-9)
    short = r.u_kwh > 0
    weight = pb.unmet_weight if pb.unmet_weight is not None else np.ones(pb.n_ev)
    assert np.allclose(r.nu[short], -pb.pi_c_per_kwh * pb.eta[short] * weight[short])


@pytest.mark.parametrize("n,H,storage,limit", [(5, 8, False, "binding"), (60, 96, True, "tight"),
                                               (120, 96, False, "binding"), (40, 48, False, "loose")])
def test_decomposition_on_the_compiled_search_reaches_the_centralised_optimum(n, H, storage, limit, monkeypatch):
    monkeypatch.setattr(ev_module, "KERNEL_MIN_ENTRIES", 0)
    pb = random_slot_problem(np.random.default_rng(n + H), n, H, storage=storage, station_limit=limit,
                             infeasible_fraction=0.2, partial_fraction=0.3)
    lag = LagrangianMPC().clear(pb)
    cen = Centralised().clear(pb)
    assert lag.diagnostics.converged
    w_c, w_l = objective(pb, cen.plan), objective(pb, lag.plan)
    assert abs(w_c - w_l) <= 1e-6 * abs(w_c) + 1e-3 * pb.horizon * (1.0 + np.abs(cen.price_c_per_kwh).max())


def test_large_fleets_take_the_compiled_search_small_ones_numpy():
    small = random_slot_problem(np.random.default_rng(0), 10, 96, storage=False)
    large = random_slot_problem(np.random.default_rng(0), ev_module.KERNEL_MIN_ENTRIES // 96 + 1, 96, storage=False)
    assert not EvFleet(small)._compiled and EvFleet(large)._compiled


@pytest.mark.parametrize("seed", range(8))
def test_compiled_and_numpy_curvature_agree(seed):
    """`EvFleet.add_curvature` adds the same matrix either way, onto a matrix that is not
    symmetric (as the DSO's Jacobian with storage need not be exactly)."""
    rng, pb = _problem(seed)
    lam = rng.uniform(0.0, 300.0, size=pb.horizon)
    base = rng.normal(size=(pb.horizon, pb.horizon))
    out = []
    for compiled in (False, True):
        fleet = EvFleet(pb, compiled=compiled)
        out.append(fleet.add_curvature(base.copy(), fleet.respond(lam, sensitivities=True)))
    scale = np.abs(out[0]).max()
    assert np.abs(out[0] - out[1]).max() <= 1e-12 * scale
    assert np.abs((out[1] - base) - (out[1] - base).T).max() <= 1e-12 * scale


@pytest.mark.parametrize("seed", range(4))
def test_compiled_and_numpy_group_curvature_agree_with_the_station_sum(seed):
    """Per group of the node limits' EVs, `EvFleet.group_curvature` either way, and its groups
    summed are the station's curvature (every EV in exactly one group)."""
    from evsim.testing import with_feeders
    rng, pb = _problem(seed)
    pb = with_feeders(pb, rng)
    lam = rng.uniform(0.0, 300.0, size=pb.horizon)
    rows = rng.uniform(0.0, 20.0, size=(pb.n_ev, pb.horizon))
    got = []
    for compiled in (False, True):
        fleet = EvFleet(pb, compiled=compiled)
        r = fleet.respond(lam, sensitivities=True, row_price=rows)
        got.append((fleet.group_curvature(r), fleet.add_curvature(np.zeros((pb.horizon, pb.horizon)), r)))
    scale = np.abs(got[0][1]).max(initial=1.0)
    assert np.abs(got[0][0] - got[1][0]).max() <= 1e-12 * scale
    for J, M in got:
        assert np.abs(J.sum(axis=0) - M).max() <= 1e-12 * scale


def _searches_made(monkeypatch) -> list:
    """Which root search (compiled or not) each `EvFleet` made from now on takes, in order."""
    made = []
    original = EvFleet.__init__

    def spy(self, *args, **kw):
        original(self, *args, **kw)
        made.append(self.compiled)
    monkeypatch.setattr(EvFleet, "__init__", spy)
    return made


@pytest.mark.parametrize("ev_search", ["numpy", "compiled"])
def test_the_mechanism_s_ev_search_switch_picks_the_search_and_both_clear_alike(ev_search, monkeypatch):
    """``mechanism.ev_search`` overrides the size rule; the two searches clear a slot to the same
    prices (within the loop's tolerance)."""
    made = _searches_made(monkeypatch)
    pb = random_slot_problem(np.random.default_rng(3), 40, 48, storage=False, station_limit="binding")
    d = LagrangianMPC(ev_search=ev_search).clear(pb)
    ref = LagrangianMPC().clear(pb)  # 40 x 48 entries: below KERNEL_MIN_ENTRIES, numpy
    assert made == [ev_search == "compiled", False]
    assert d.diagnostics.converged
    assert np.allclose(d.price_c_per_kwh, ref.price_c_per_kwh, rtol=1e-6, atol=1e-6)


@settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31), n=st.integers(1, 30), H=st.integers(1, 24),
       level=st.floats(-50.0, 2000.0), spread=st.floats(0.0, 500.0), partial=st.booleans(), risk=st.booleans())
def test_compiled_search_property_same_answers_and_every_request_accounted(seed, n, H, level, spread, partial, risk):
    """Any fleet and any prices (negative, at the price cap, far above it): both searches agree and
    each EV's delivered plus unmet energy is its request, with the unmet energy never negative."""
    rng = np.random.default_rng(seed)
    pb = random_slot_problem(rng, n, H, storage=False, partial_fraction=0.5 * partial, departure_risk=risk,
                             infeasible_fraction=0.3)
    lam = level + spread * rng.uniform(-1.0, 1.0, size=H)
    a = EvFleet(pb, compiled=False).respond(lam, sensitivities=True)
    b = EvFleet(pb, compiled=True).respond(lam, sensitivities=True)
    assert _close(a.p_kw, b.p_kw, pb.p_max_kw.max())
    assert _close(a.u_kwh, b.u_kwh, pb.e_kwh.max(initial=1.0))
    f = pb.weights
    active = (pb.e_kwh > 0) & (pb.window > 0)
    balance = pb.eta * pb.dt_h * (f * b.p_kw).sum(axis=1) + b.u_kwh - pb.e_kwh
    assert np.abs(balance[active]).max(initial=0.0) <= 1e-9 * max(1.0, pb.e_kwh.max(initial=1.0))
    assert np.all(b.u_kwh >= 0.0)


@pytest.mark.parametrize("seed", range(12))
def test_secants_at_the_power_limits_are_the_curves_own_differences(seed):
    """`EvFleet.secant_response`: for an EV whose request its window cannot meet (its multiplier
    stays at its floor whatever the prices) an entry at a power limit gets the secant over
    +-h, which is what the root search itself answers at the prices moved by -h and +h,
    divided by 2h (on its full-slot entries, where a price is the entry's ``lambda / f``); an
    entry between its limits keeps its derivative. Node prices per EV row; both searches."""
    from evsim.testing import with_feeders
    rng, pb = _problem(seed)
    pb = with_feeders(pb, rng)
    lam = rng.uniform(0.0, 150.0, size=pb.horizon)
    rows = rng.uniform(0.0, 20.0, size=(pb.n_ev, pb.horizon))
    price = lam[None, :] + rows
    f = pb.mask.astype(float)
    last = np.maximum(pb.window - 1, 0)
    f[np.arange(pb.n_ev), last] *= np.where(pb.window > 0, pb.last_fraction, 1.0)
    short = pb.e_kwh > 1.001 * pb.eta * pb.dt_h * (pb.p_max_kw[:, None] * f).sum(axis=1)
    # the short EVs' rows put their entries around their kinks (their multiplier is their floor,
    # -pi eta times the unmet weight, whatever the prices): price = w / (1 + p_max) + eta v - nu
    nu_min = -pb.pi_c_per_kwh * pb.eta * (1.0 if pb.unmet_weight is None else pb.unmet_weight)
    early = 0.0 if pb.early_value_c_per_kwh is None else pb.early_value_c_per_kwh * pb.eta[:, None]
    kink = (pb.w / (1.0 + pb.p_max_kw) - nu_min)[:, None] + early
    rows = np.where(short[:, None], kink - lam[None, :] + rng.uniform(-3.0, 3.0, size=rows.shape), rows)
    price = lam[None, :] + rows
    for compiled in (False, True):
        fleet = EvFleet(pb, compiled=compiled)
        r = fleet.respond(lam, sensitivities=True, row_price=rows)
        assert np.allclose(r.nu[short], nu_min[short])
        at_limit = pb.mask & (r.sens == 0)
        sel = short[:, None] & (f == 1.0) & at_limit
        assert sel.any() and (pb.mask & (r.sens > 0)).any()
        moved = 0
        for h in (0.05, 0.8, 7.0):
            sec = fleet.secant_response(r, price, h)
            down = EvFleet(pb, compiled=compiled).respond(lam - h, row_price=rows)
            up = EvFleet(pb, compiled=compiled).respond(lam + h, row_price=rows)
            want = (down.p_kw - up.p_kw) / (2 * h)
            assert np.allclose(sec.sens[sel], want[sel], rtol=1e-9, atol=1e-9)
            moved += int((want[sel] > 1e-9).sum())
            assert np.array_equal(sec.sens[~at_limit], r.sens[~at_limit])
            assert np.all(sec.sens >= 0)
            # the energy sums and the fleet's sums are the secants', as for the derivatives
            assert np.allclose(sec.sens_energy, (f * sec.sens).sum(axis=1))
            assert np.allclose(sec.sens_price, (sec.sens / np.where(f > 0, f, 1.0)).sum(axis=0))
        assert moved > 0  # some entries at a limit lie within h of their kink
        assert fleet.secant_response(r, price, 0.0) is r


def test_auto_search_turns_compiled_once_the_run_has_made_its_passes_in_numpy(monkeypatch):
    """``ev_search=auto``: small fleets take the numpy search until the mechanism's slots have made
    `COMPILED_AFTER_NUMPY_PASSES` passes of it, the compiled one from the next slot on; the same
    sequence of slots switches at the same slot in a new mechanism, and clears to the prices of
    the numpy search (within the loop's tolerance)."""
    import evsim.mechanisms.lagrangian_mpc as lmpc
    monkeypatch.setattr(lmpc, "COMPILED_AFTER_NUMPY_PASSES", 40)
    made = _searches_made(monkeypatch)
    problems = [random_slot_problem(np.random.default_rng(s), 20, 12, storage=False, station_limit="binding")
                for s in range(12)]
    runs = []
    for _ in range(2):
        made.clear()
        mech, passes, decisions = LagrangianMPC(), [], []
        for pb in problems:
            passes.append(mech._numpy_passes)
            decisions.append(mech.clear(pb))
        runs.append((list(made), passes, decisions))
    flags, passes, decisions = runs[0]
    assert flags == [p >= 40 for p in passes]  # compiled exactly from the slot after the count
    assert not flags[0] and flags[-1]
    assert runs[1][0] == flags
    made.clear()
    numpy_only = [LagrangianMPC(ev_search="numpy").clear(pb) for pb in problems]
    for d, ref in zip(decisions, numpy_only, strict=True):
        assert np.allclose(d.price_c_per_kwh, ref.price_c_per_kwh, rtol=1e-6, atol=1e-6)
