"""The EVs' root search (`evsim.agents.ev_kernel`, through `evsim.agents.ev.EvFleet`) against the
model: a scalar root finder per EV (scipy's brentq on its energy), the curve formula, the energy
balance, the EVs' objective and the curvature formula, computed here from the problem alone."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.optimize import brentq

from evsim.agents.curvature_kernel import rank_one_parts, subtract_rank_one, subtract_rank_one_parallel
from evsim.agents.ev import EvFleet
from evsim.agents.ev_kernel import CHUNK_EVS, roots, roots_parallel, values, values_parallel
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


def _shares(pb) -> np.ndarray:
    """Each entry's share of its slot: 1 in the window, the last fraction in its last slot."""
    f = np.zeros((pb.n_ev, pb.horizon))
    for i in range(pb.n_ev):
        f[i, :pb.window[i]] = 1.0
        if pb.window[i] > 0:
            f[i, pb.window[i] - 1] = pb.last_fraction[i]
    return f


def _reference(pb, price: np.ndarray):
    """Each EV's best response to ``price`` (one row per EV), one EV at a time: the curve
    ``clip(w / (price / f - eta v + nu) - 1, p_min, p_max)`` over its window, ``nu`` the root of
    its delivered energy less its request (brentq), or ``nu_min = -pi eta`` (times its unmet
    weight) with the energy it cannot get as unmet. Returns ``p``, ``u``, ``nu`` (inf for an EV
    with nothing to charge)."""
    f = _shares(pb)
    early = pb.early_value_c_per_kwh if pb.early_value_c_per_kwh is not None else np.zeros_like(f)
    weight = pb.unmet_weight if pb.unmet_weight is not None else np.ones(pb.n_ev)
    p, u, nu = np.zeros_like(f), np.where((pb.e_kwh > 0) & (pb.window == 0), pb.e_kwh, 0.0), np.full(pb.n_ev, np.inf)
    for i in np.flatnonzero((pb.e_kwh > 0) & (pb.window > 0)):
        n_w, fi = pb.window[i], f[i, :pb.window[i]]
        L = price[i, :n_w] / fi - pb.eta[i] * early[i, :n_w]
        lo1, hi1 = 1.0 + pb.p_min_kw[i], 1.0 + pb.p_max_kw[i]

        def curve(x, L=L, lo1=lo1, hi1=hi1, w=pb.w[i]):
            q = L + x
            return np.where(q > 0, np.clip(w / np.where(q > 0, q, 1.0), lo1, hi1), hi1) - 1.0

        def energy(x, curve=curve, fi=fi, i=i):
            return pb.eta[i] * pb.dt_h * float(fi @ curve(x))

        nu_min = -pb.pi_c_per_kwh * pb.eta[i] * weight[i]
        if energy(nu_min) <= pb.e_kwh[i]:
            nu[i], u[i] = nu_min, pb.e_kwh[i] - energy(nu_min)
        else:
            hi = max(pb.w[i] / lo1 - L.min(), nu_min) + 1.0  # every entry at p_min: at most the request
            nu[i] = brentq(lambda x, i=i, energy=energy: energy(x) - pb.e_kwh[i], nu_min, hi, xtol=1e-13, rtol=1e-15)
        p[i, :n_w] = curve(nu[i])
    return p, u, nu


def _check_against_the_model(pb, price: np.ndarray, r) -> None:
    """``r`` (a response with sensitivities to ``price``, one row per EV) against `_reference`:
    curves to 1e-7 kW, unmet energy to 1e-8 kWh, each binding EV's multiplier to 1e-7 of its
    scale; its sensitivities the formula's on its own free entries; energy balanced to 1e-9 kWh."""
    p, u, nu = _reference(pb, price)
    assert np.abs(r.p_kw - p).max(initial=0.0) <= 1e-7
    assert np.abs(r.u_kwh - u).max(initial=0.0) <= 1e-8
    assert np.array_equal(np.isfinite(r.nu), np.isfinite(nu))
    free = pb.mask & (r.p_kw > pb.p_min_kw[:, None] + 1e-6) & (r.p_kw < pb.p_max_kw[:, None] - 1e-6)
    moves = free.any(axis=1) & (u == 0)
    assert np.all(np.abs(r.nu - nu)[moves] <= 1e-7 * np.maximum(1.0, np.abs(nu[moves])))
    f = _shares(pb)
    # the sensitivities: w / (lambda / f - eta v + nu)^2 at the reference's nu on the free entries,
    # 0 on those clearly at a power limit and outside the windows
    early = pb.early_value_c_per_kwh if pb.early_value_c_per_kwh is not None else np.zeros_like(f)
    with np.errstate(divide="ignore", invalid="ignore"):
        q = price / np.where(f > 0, f, 1.0) - pb.eta[:, None] * early + nu[:, None]
        unclipped = np.where(q > 0, pb.w[:, None] / q, np.inf)
    s_ref = np.where(free, unclipped ** 2 / pb.w[:, None], 0.0)
    assert np.allclose(r.sens[free & moves[:, None]], s_ref[free & moves[:, None]], rtol=1e-6)
    lo1, hi1 = 1.0 + pb.p_min_kw[:, None], 1.0 + pb.p_max_kw[:, None]
    at_limit = pb.mask & ((unclipped < lo1 - 1e-6) | (unclipped > hi1 + 1e-6))
    assert np.all(r.sens[at_limit] == 0.0)
    assert np.all(r.sens[~pb.mask] == 0.0)
    assert np.allclose(r.sens_energy, (f * r.sens).sum(axis=1), rtol=1e-12, atol=1e-15)
    assert np.allclose(r.sens_price, (r.sens / np.where(f > 0, f, 1.0)).sum(axis=0), rtol=1e-12, atol=1e-15)
    active = (pb.e_kwh > 0) & (pb.window > 0)
    balance = pb.eta * pb.dt_h * (f * r.p_kw).sum(axis=1) + r.u_kwh - pb.e_kwh
    assert np.abs(balance[active]).max(initial=0.0) <= 1e-9 * max(1.0, pb.e_kwh.max(initial=1.0))
    assert np.all(r.u_kwh >= 0.0)


def _value(pb, price: np.ndarray, p: np.ndarray, u: np.ndarray) -> float:
    """The EVs' summed local objective, rate form: ``f w log(1 + p) + eta v f p - price p`` over
    the entries, less ``pi / dt`` (times the unmet weight) a kWh unmet."""
    f = _shares(pb)
    early = pb.early_value_c_per_kwh if pb.early_value_c_per_kwh is not None else np.zeros_like(f)
    weight = pb.unmet_weight if pb.unmet_weight is not None else np.ones(pb.n_ev)
    per_entry = f * pb.w[:, None] * np.log1p(p) + pb.eta[:, None] * early * f * p - price * p
    return float(per_entry.sum() - pb.pi_c_per_kwh / pb.dt_h * np.sum(weight * u))


@pytest.mark.parametrize("seed", range(24))
def test_the_search_answers_what_the_model_says_round_after_round(seed):
    """One fleet answering five rounds of prices (warm-started from each answer; a price row per
    EV; the caller's multipliers found at other prices): each answer is `_reference`'s, its
    objective (and `EvFleet.value` of its curves) the model's."""
    rng, pb = _problem(seed)
    fleet = EvFleet(pb)
    lam = rng.uniform(-5.0, 200.0, size=pb.horizon)
    first = None
    for round_ in range(5):
        kw, rows = {}, np.zeros((pb.n_ev, pb.horizon))
        if round_ == 3:  # a price row per EV (node congestion prices)
            rows = rng.uniform(0.0, 30.0, size=(pb.n_ev, pb.horizon))
            kw["row_price"] = rows
        if round_ == 4:  # the caller's multipliers, found at other prices
            kw.update(nu0=first.nu, lam0=lam * 0.8)
        r = fleet.respond(lam, sensitivities=True, value=True, **kw)
        first = first or r
        price = lam[None, :] + rows
        _check_against_the_model(pb, price, r)
        want = _value(pb, price, r.p_kw, r.u_kwh)
        assert abs(r.value - want) <= 1e-9 * max(1.0, abs(want))
        # the objective of given curves (the dual's EV part): the same sums, one vector or a row per EV
        given_prices = price if round_ == 3 else lam
        assert abs(fleet.value(given_prices, r.p_kw, r.u_kwh) - want) <= 1e-9 * max(1.0, abs(want))
        lam = lam + rng.normal(0.0, 25.0, size=pb.horizon)


@pytest.mark.parametrize("seed", range(6))
def test_each_free_entry_is_on_its_curve_and_a_short_ev_at_nu_min(seed):
    """Energy balance to 1e-9 kWh, power limits, each free entry on ``w / (lambda / f - eta v +
    nu) - 1`` at the EV's own ``nu``; an EV short exactly at nu_min."""
    rng, pb = _problem(seed)
    lam = rng.uniform(0.0, 300.0, size=pb.horizon)
    r = EvFleet(pb).respond(lam, sensitivities=True)
    m = pb.mask
    f = _shares(pb)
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


def _sum_in_chunks(rows: np.ndarray) -> np.ndarray:
    """The rows' sum in `roots`'s order: numpy's sum of each ``CHUNK_EVS`` rows (row after row),
    then those sums in order."""
    total = np.zeros(rows.shape[1])
    for first in range(0, rows.shape[0], CHUNK_EVS):
        total = total + rows[first:first + CHUNK_EVS].sum(axis=0)
    return total


@pytest.mark.parametrize("seed,n_ev", [(0, None), (1, None), (2, None), (3, None), (4, 5 * CHUNK_EVS + 17)])
def test_the_fleets_draw_and_price_sensitivity_are_the_sums_of_its_rows(seed, n_ev):
    """`FleetResponse.load_kw`, the kernel's sums, is numpy's sum of the active EVs' curves in
    chunks of ``CHUNK_EVS`` to the last bit, and ``sens_price`` the sum of ``s / f``, with EVs that
    take no part (nothing to charge) among them, round after round."""
    rng, pb = _problem(seed)
    if n_ev is not None:
        pb = random_slot_problem(rng, n_ev, 96, storage=False, partial_fraction=0.3)
    idle = rng.uniform(size=pb.n_ev) < 0.3
    pb = dataclasses.replace(pb, e_kwh=np.where(idle, 0.0, pb.e_kwh), p_min_kw=np.where(idle, 0.0, pb.p_min_kw))
    active = (pb.e_kwh > 0) & (pb.window > 0)
    f = _shares(pb)
    fleet = EvFleet(pb)
    for _ in range(3):
        r = fleet.respond(rng.uniform(0.0, 300.0, size=pb.horizon), sensitivities=True)
        assert np.array_equal(r.load_kw, _sum_in_chunks(r.p_kw[active]))
        assert np.allclose(r.load_kw, r.p_kw.sum(axis=0), rtol=1e-12, atol=1e-12)
        want = (r.sens / np.where(f > 0, f, 1.0)).sum(axis=0)
        assert np.allclose(r.sens_price, want, rtol=1e-12, atol=0.0)


def test_the_search_answers_alike_on_one_thread_and_on_the_cores():
    """A fleet large enough for numba's threads: the chunks on the threads (`roots_parallel`) or one
    after another give the same answer to the last bit, round after round (no race between chunks);
    so do the runs of the curvature's rank-one terms (`subtract_rank_one_parallel`)."""
    import numba

    from evsim.agents.ev import _PARALLEL_EVS
    rng = np.random.default_rng(7)
    pb = random_slot_problem(rng, _PARALLEL_EVS + 600, 96, storage=False, partial_fraction=0.3, departure_risk=True)
    assert np.sum((pb.e_kwh > 0) & (pb.window > 0)) >= _PARALLEL_EVS  # enough active EVs for the threads
    prices = [10.0 + rng.normal(0.0, 3.0, 96) for _ in range(3)]
    threads = numba.get_num_threads()
    answers, curvatures = [], []
    try:
        for n_threads in (1, max(threads, 2)):
            numba.set_num_threads(min(n_threads, numba.config.NUMBA_NUM_THREADS))
            fleet = EvFleet(pb)
            answers.append([fleet.respond(lam, sensitivities=True, value=True) for lam in prices])
            curvatures.append([fleet.add_curvature(np.zeros((96, 96)), r) for r in answers[-1]])
    finally:
        numba.set_num_threads(threads)
    for one, many in zip(*answers, strict=True):
        for field in ("p_kw", "u_kwh", "nu", "sens", "load_kw", "sens_price", "sens_energy"):
            assert np.array_equal(getattr(one, field), getattr(many, field)), field
        assert one.value == many.value
    # the curvature's rank-one terms in runs of rows (`rank_one_parts`), on the threads or not: alike,
    # and the formula's to rounding
    f = _shares(pb)
    for one, many, r in zip(*curvatures, answers[0], strict=True):
        assert np.array_equal(one, many)
        want = _curvature(r, f, np.arange(pb.n_ev), mask=pb.mask)
        assert np.abs(one - want).max() <= 1e-12 * np.abs(want).max()
    # the kernels themselves, whatever the machine's cores
    fleet = EvFleet(pb)
    args = (np.ascontiguousarray(prices[0][None, :]), False, *fleet._price_args, *fleet._search_args,
            np.full(fleet._price_args[4].size, np.nan), 200, True)  # no restart value: the search's own guess
    for a, b in zip(roots(*args), roots_parallel(*args), strict=True):
        assert np.array_equal(a, b)
    # and so do the EVs' values from their curves (`EvFleet.value`: one float per EV, summed after)
    p = np.ascontiguousarray(answers[0][0].p_kw[fleet._idx])
    value_args = (np.ascontiguousarray(prices[1][None, :]), False, *fleet._price_args, p)
    assert np.array_equal(values(*value_args), values_parallel(*value_args))
    r = answers[0][0]
    S = r.sens_energy
    weight = np.where(r.binding & (S > 0), 1.0 / np.where(S > 0, S, 1.0), 0.0)
    rank_args = (np.ascontiguousarray(r.p_kw), *fleet._curve_limits, np.full(pb.n_ev, -1, dtype=np.int64),
                 np.zeros(0, dtype=np.int64), np.zeros((0, 0)), weight, fleet._all_win, fleet._kernel_groups[0])
    parts = rank_one_parts(pb.n_ev, 1)
    assert parts > 1
    serial, spread = np.zeros((1, 96, 96)), np.zeros((1, 96, 96))
    subtract_rank_one(serial, *rank_args, parts)
    subtract_rank_one_parallel(spread, *rank_args, parts)
    assert np.array_equal(serial, spread)
    assert fleet.value(prices[0], answers[0][0].p_kw, answers[0][0].u_kwh) == pytest.approx(answers[0][0].value,
                                                                                            rel=1e-12)


@pytest.mark.parametrize("n,H,storage,limit", [(5, 8, False, "binding"), (60, 96, True, "tight"),
                                               (120, 96, False, "binding"), (40, 48, False, "loose")])
def test_decomposition_reaches_the_centralised_optimum(n, H, storage, limit):
    pb = random_slot_problem(np.random.default_rng(n + H), n, H, storage=storage, station_limit=limit,
                             infeasible_fraction=0.2, partial_fraction=0.3)
    lag = LagrangianMPC().clear(pb)
    cen = Centralised().clear(pb)
    assert lag.diagnostics.converged
    w_c, w_l = objective(pb, cen.plan), objective(pb, lag.plan)
    assert abs(w_c - w_l) <= 1e-6 * abs(w_c) + 1e-3 * pb.horizon * (1.0 + np.abs(cen.price_c_per_kwh).max())


def _curvature(r, f: np.ndarray, rows: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """``diag(sum_i s_i / f_i) - sum_{i binding} s_i s_i' / sum(f_i s_i)`` over the EVs ``rows``,
    from the response's sensitivities (within their windows ``mask``, where given)."""
    sens = r.sens if mask is None else r.sens * mask
    s = sens[rows]
    M = np.diag((s / np.where(f[rows] > 0, f[rows], 1.0)).sum(axis=0))
    for i, si in zip(rows, s, strict=True):
        S = float(f[i] @ sens[i])
        if r.binding[i] and S > 0:
            M -= np.outer(si, si) / S
    return M


@pytest.mark.parametrize("seed", range(8))
def test_curvature_is_the_formula(seed):
    """`EvFleet.add_curvature` adds the formula's matrix (`_curvature`) onto one that is not
    symmetric (as the DSO's Jacobian with storage need not be exactly), whether the sensitivities
    are made from the curves or given as rows."""
    rng, pb = _problem(seed)
    lam = rng.uniform(0.0, 300.0, size=pb.horizon)
    base = rng.normal(size=(pb.horizon, pb.horizon))
    fleet = EvFleet(pb)
    r = fleet.respond(lam, sensitivities=True)
    got = fleet.add_curvature(base.copy(), r)
    want = base + _curvature(r, _shares(pb), np.arange(pb.n_ev))
    assert np.abs(got - want).max() <= 1e-12 * np.abs(want).max()
    # with entries patched in (as `EvFleet.secant_response` leaves them), not the curves'
    evs = np.flatnonzero(pb.window > 0)[::2]
    slots = np.arange(0, pb.horizon, 3)
    patched = dataclasses.replace(r, sens_patch=(evs, slots, rng.uniform(0.0, 2.0, size=(evs.size, slots.size))))
    sens = patched.sens
    assert np.array_equal(sens[np.ix_(evs, slots)], patched.sens_patch[2])
    others = np.ones(sens.shape, dtype=bool)
    others[np.ix_(evs, slots)] = False
    assert np.array_equal(sens[others], r.sens[others])
    # (the formula from the patched rows: their sums too, as the secant step updates them)
    f = _shares(pb)
    patched = dataclasses.replace(patched, sens_price=(sens * pb.mask / np.where(f > 0, f, 1.0)).sum(axis=0),
                                  sens_energy=(f * sens * pb.mask).sum(axis=1))
    want = base + _curvature(patched, f, np.arange(pb.n_ev), mask=pb.mask)
    got = fleet.add_curvature(base.copy(), patched)
    assert np.abs(got - want).max() <= 1e-12 * np.abs(want).max()


@pytest.mark.parametrize("seed", range(4))
def test_group_curvature_is_the_formula_per_group(seed):
    """Per group of the node limits' EVs, `EvFleet.group_curvature` is the formula over the
    group's EVs alone."""
    from evsim.testing import with_feeders
    rng, pb = _problem(seed)
    pb = with_feeders(pb, rng)
    lam = rng.uniform(0.0, 300.0, size=pb.horizon)
    rows = rng.uniform(0.0, 20.0, size=(pb.n_ev, pb.horizon))
    fleet = EvFleet(pb)
    r = fleet.respond(lam, sensitivities=True, row_price=rows)
    J, f = fleet.group_curvature(r), _shares(pb)
    scale = max(np.abs(J).max(initial=0.0), 1.0)
    for g in range(J.shape[0]):
        want = _curvature(r, f, np.flatnonzero(pb.nodes.group == g))
        assert np.abs(J[g] - want).max() <= 1e-12 * scale


@settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31), n=st.integers(1, 30), H=st.integers(1, 24),
       level=st.floats(-50.0, 2000.0), spread=st.floats(0.0, 500.0), partial=st.booleans(), risk=st.booleans())
def test_property_any_fleet_any_prices_the_model_s_answer(seed, n, H, level, spread, partial, risk):
    """Any fleet and any prices (negative, at the price cap, far above it): `_reference`'s answer,
    each EV's delivered plus unmet energy its request, the unmet energy never negative."""
    rng = np.random.default_rng(seed)
    pb = random_slot_problem(rng, n, H, storage=False, partial_fraction=0.5 * partial, departure_risk=risk,
                             infeasible_fraction=0.3)
    lam = level + spread * rng.uniform(-1.0, 1.0, size=H)
    r = EvFleet(pb).respond(lam, sensitivities=True)
    _check_against_the_model(pb, np.broadcast_to(lam, (pb.n_ev, H)), r)


@pytest.mark.parametrize("seed", range(12))
def test_secants_at_the_power_limits_are_the_curves_own_differences(seed):
    """`EvFleet.secant_response`: for an EV whose request its window cannot meet (its multiplier
    stays at its floor whatever the prices) an entry at a power limit gets the secant over
    +-h, which is what the model answers (`_reference`) at the prices moved by -h and +h,
    divided by 2h (on its full-slot entries, where a price is the entry's ``lambda / f``); an
    entry between its limits keeps its derivative. Node prices per EV row."""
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
    fleet = EvFleet(pb)
    r = fleet.respond(lam, sensitivities=True, row_price=rows)
    assert np.allclose(r.nu[short], nu_min[short])
    at_limit = pb.mask & (r.sens == 0)
    sel = short[:, None] & (f == 1.0) & at_limit
    assert sel.any() and (pb.mask & (r.sens > 0)).any()
    moved = 0
    for h in (0.05, 0.8, 7.0):
        sec = fleet.secant_response(r, price, h)
        want = (_reference(pb, price - h)[0] - _reference(pb, price + h)[0]) / (2 * h)
        assert np.allclose(sec.sens[sel], want[sel], rtol=1e-9, atol=1e-9)
        moved += int((want[sel] > 1e-9).sum())
        assert np.array_equal(sec.sens[~at_limit], r.sens[~at_limit])
        assert np.all(sec.sens >= 0)
        # the energy sums and the fleet's sums are the secants', as for the derivatives
        assert np.allclose(sec.sens_energy, (f * sec.sens).sum(axis=1))
        assert np.allclose(sec.sens_price, (sec.sens / np.where(f > 0, f, 1.0)).sum(axis=0))
        # in some slots only: the secants there, the derivatives elsewhere, and the sums of those
        # (and the horizon's last slots alone, which the EVs with shorter windows do not reach)
        tail = np.arange(pb.horizon) >= pb.horizon - max(2, pb.horizon // 4)
        for slots in (rng.uniform(size=pb.horizon) < 0.5, tail):
            part = fleet.secant_response(r, price, h, slots=slots)
            assert np.array_equal(part.sens[:, slots], sec.sens[:, slots])
            assert np.array_equal(part.sens[:, ~slots], r.sens[:, ~slots])
            assert np.allclose(part.sens_energy, (f * part.sens).sum(axis=1))
            assert np.allclose(part.sens_price, (part.sens / np.where(f > 0, f, 1.0)).sum(axis=0))
    assert moved > 0  # some entries at a limit lie within h of their kink
    assert fleet.secant_response(r, price, 0.0) is r
    assert fleet.secant_response(r, price, 1.0, slots=np.zeros(pb.horizon, dtype=bool)) is r


_ANSWERS = """
import sys
import numpy as np
from evsim.agents.ev import EvFleet
from evsim.testing import random_slot_problem
rng = np.random.default_rng(3)
# enough EVs for numba's threads (`evsim.agents.ev._PARALLEL_EVS`): both kernels compiled or loaded
fleet = EvFleet(random_slot_problem(rng, 5000, 96, storage=False, partial_fraction=0.3, departure_risk=True))
answers = []
for _ in range(4):
    r = fleet.respond(10.0 + rng.normal(0.0, 3.0, 96), sensitivities=True, value=True)
    answers += [r.p_kw, r.u_kwh, r.sens]
np.savez(sys.argv[1], *answers)
"""


def test_the_compiled_search_answers_alike_compiled_here_or_loaded_from_its_cache(tmp_path):
    """The same answers whether the process compiled the kernel or loaded it from numba's cache: a
    run's files must not depend on a warm cache (vectorised reductions can differ between the two)."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    for name in ("compiled", "cached"):
        subprocess.run([sys.executable, "-c", _ANSWERS, str(tmp_path / f"{name}.npz")], env=env, check=True,
                       timeout=600)
    compiled, cached = np.load(tmp_path / "compiled.npz"), np.load(tmp_path / "cached.npz")
    assert any((tmp_path / "cache").rglob("*.nbi")), "the second process had no cache to load"
    for key in compiled.files:
        assert np.array_equal(compiled[key], cached[key]), key
