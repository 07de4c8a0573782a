"""The network of limits (issue 15): topologies against their sources, the decomposition with node
prices against the centralised optimum, a hand-solved congestion price, the baselines under node
limits against reference implementations, the world's enforcement and its records."""

from __future__ import annotations

import re

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from omegaconf import OmegaConf

from evsim.counts import RunCounts
from evsim.errors import ConfigError, DataError
from evsim.market import SlotProblem, objective
from evsim.mechanisms.baselines import EarliestDeadlineFirst, RoundRobin, allocate_in_order, equal_share
from evsim.mechanisms.centralised import Centralised
from evsim.mechanisms.lagrangian_mpc import LagrangianMPC
from evsim.network import NodeLimits, fit_to_limits
from evsim.network.acn import caltech, jpl
from evsim.network.config import build_network
from evsim.testing import random_slot_problem

V = 208.0  # the ACN sites' EVSE voltage [V]


def _kw(amps):
    return amps * V / 1000.0


def _node(net, name):
    k = net.node_names.index(name)
    return net.limit_profile_kw[k, 0], dict(zip(net.evse_ids, net.coeff[k][net.evse_group], strict=True))


# ---------------------------------------------------------------------------------------- topology
def test_caltech_matches_acnportal():
    """acnportal's CaltechACN: 54 EVSEs (AB 26 with both pods, BC 14, CA 14), pods of 80 A,
    secondary lines 150 kVA / 3 / 120 V, primary lines 150 kVA / 3 / 277 V with I_pa = (I_sa - I_sc) / 4."""
    net = caltech()
    assert len(net.evse_ids) == 54 and net.n_nodes == 8 and net.named
    pods = {"cc_pod": ["CA-322", "CA-493", "CA-496", "CA-320", "CA-495", "CA-321", "CA-323", "CA-494"],
            "av_pod": ["CA-324", "CA-325", "CA-326", "CA-327", "CA-489", "CA-490", "CA-491", "CA-492"]}
    for name, ids in pods.items():
        limit, c = _node(net, name)
        assert limit == pytest.approx(_kw(80.0))
        assert sorted(e for e, v in c.items() if v > 0) == sorted(ids) and all(c[e] == 1.0 for e in ids)
    limit, c = _node(net, "transformer_secondary_a")  # I_a = I_ab - I_ca
    assert limit == pytest.approx(_kw(150e3 / 3 / 120))
    assert c["CA-308"] == 1.0 and c["CA-307"] == 1.0 and c["CA-304"] == 0.0  # AB, CA, BC
    limit, c = _node(net, "transformer_primary_a")  # (I_a - I_c) / 4 = (I_ab + I_bc - 2 I_ca) / 4
    assert limit == pytest.approx(_kw(150e3 / 3 / 277))
    assert (c["CA-308"], c["CA-304"], c["CA-307"]) == (0.25, 0.25, 0.5)
    assert sum(1 for e in net.evse_ids if _node(net, "transformer_secondary_b")[1][e] > 0) == 26 + 14  # AB + BC


def test_jpl_matches_acnportal():
    """acnportal's jpl_acn: 52 EVSEs, sub-panels of 100 A and floor panels of 225 A per phase, a
    45 kVA and a 150 kVA delta-wye transformer (secondary cap / 3 / 120 V, primary that x sqrt 3)."""
    net = jpl()
    assert len(net.evse_ids) == 52 and net.n_nodes == 24 and net.named
    assert _node(net, "first_floor_sp1_a")[0] == pytest.approx(_kw(100.0))
    assert _node(net, "fourth_floor_panel_c")[0] == pytest.approx(_kw(225.0))
    assert _node(net, "first_floor_transformer_secondary_b")[0] == pytest.approx(_kw(45e3 / 3 / 120))
    assert _node(net, "upper_floors_transformer_primary_a")[0] == pytest.approx(_kw(150e3 / 3 / 120 * np.sqrt(3)))
    _, c = _node(net, "first_floor_sp1_b")  # I_b = I_bc - I_ab: sub-panel 1 has no BC EVSE
    assert sorted(e for e, v in c.items() if v > 0) == ["AG-1F12", "AG-1F14"]
    _, c = _node(net, "first_floor_transformer_secondary_a")  # main panel + both sub-panels, AB and CA
    assert sorted(e for e, v in c.items() if v > 0) == sorted(
        ["AG-1F12", "AG-1F14", "AG-1F11", "AG-1F13", "AG-1F03", "AG-1F06", "AG-1F02", "AG-1F05", "AG-1F10", "AG-1F08"])
    _, c = _node(net, "third_floor_panel_a")
    assert not any(e.startswith("AG-4F") for e, v in c.items() if v > 0)


@pytest.mark.parametrize("site", [caltech, jpl])
def test_linear_bounds_never_let_a_phasor_current_exceed_its_limit(site):
    """The linear bound ``sum |a_j| I_j`` is at least the magnitude of the phasor sum at the EVSEs'
    phase angles (AB 30, BC -90, CA 150 degrees), for any currents: checked by computing the
    line currents as phasors from the EVSEs' phase pairs, independently of the coefficients."""
    net = site()
    rng = np.random.default_rng(0)
    ids = list(net.evse_ids)
    pair = _phase_pairs(site)
    angle = np.deg2rad(np.array([{"ab": 30.0, "bc": -90.0, "ca": 150.0}[pair[e]] for e in ids]))
    for _ in range(50):
        amps = rng.uniform(0, 32, len(ids)) * (rng.uniform(size=len(ids)) < 0.7)
        phasor = amps * np.exp(1j * angle)
        linear = net.coeff[:, net.evse_group] @ amps
        for k, name in enumerate(net.node_names):
            true = abs(_line_current(name, ids, pair, phasor))
            assert true <= linear[k] * (1 + 1e-12) + 1e-9


def _phase_pairs(site):
    if site is caltech:
        ab = [f"CA-{i}" for i in (308, 508, 303, 513, 310, 506, 316, 500, 318, 498, 322, 493, 496, 320, 495, 321, 323,
                                  494, 324, 325, 326, 327, 489, 490, 491, 492)]
        bc = [f"CA-{i}" for i in (304, 512, 305, 511, 313, 503, 311, 505, 317, 499, 148, 149, 212, 213)]
        ca = [f"CA-{i}" for i in (307, 509, 309, 507, 306, 510, 315, 501, 319, 497, 312, 504, 314, 502)]
    else:
        ab = (["AG-1F12", "AG-1F14", "AG-1F03", "AG-1F06", "AG-1F10"]
              + [f"AG-3F{i}" for i in (16, 17, 20, 23, 25, 26, 29, 33)]
              + [f"AG-4F{i}" for i in (35, 36, 39, 42, 44, 45, 48, 52)])
        bc = ["AG-1F01", "AG-1F04", "AG-1F07", "AG-1F09"] + [f"AG-3F{i}" for i in (18, 21, 27, 30, 31)] + \
             [f"AG-4F{i}" for i in (37, 40, 46, 49, 50)]
        ca = (["AG-1F11", "AG-1F13", "AG-1F02", "AG-1F05", "AG-1F08"]
              + [f"AG-3F{i}" for i in (15, 19, 22, 24, 28, 32)]
              + [f"AG-4F{i}" for i in (34, 38, 41, 43, 47, 51)])
    return {**{e: "ab" for e in ab}, **{e: "bc" for e in bc}, **{e: "ca" for e in ca}}


_JPL_PANELS = {"first_floor_sp1": ["AG-1F12", "AG-1F14", "AG-1F11", "AG-1F13"],
               "first_floor_sp2": ["AG-1F03", "AG-1F06", "AG-1F01", "AG-1F04", "AG-1F02", "AG-1F05"],
               "third_floor_panel": [f"AG-3F{i}" for i in range(15, 34)],
               "fourth_floor_panel": [f"AG-4F{i}" for i in range(34, 53)],
               "first_floor_transformer": [f"AG-1F{i:02d}" for i in range(1, 15)],
               "upper_floors_transformer": [f"AG-3F{i}" for i in range(15, 34)] + [f"AG-4F{i}" for i in range(34, 53)],
               "transformer": None, "cc_pod": None, "av_pod": None}


def _line_current(name, ids, pair, phasor):
    """A node's current as a phasor, from the definitions (line a = ab - ca, ...; a delta-wye
    primary (I_a - I_c) / 4; pods the plain sum)."""
    def pair_sum(members, p):
        return sum(phasor[j] for j, e in enumerate(ids) if pair[e] == p and (members is None or e in members))
    if name in ("cc_pod", "av_pod"):
        members = {"cc_pod": ["CA-322", "CA-493", "CA-496", "CA-320", "CA-495", "CA-321", "CA-323", "CA-494"],
                   "av_pod": ["CA-324", "CA-325", "CA-326", "CA-327", "CA-489", "CA-490", "CA-491", "CA-492"]}[name]
        return sum(phasor[j] for j, e in enumerate(ids) if e in members)
    base, phase = name.rsplit("_", 1)
    primary = base.endswith("_primary")
    panel = base.removesuffix("_primary").removesuffix("_secondary")
    members = _JPL_PANELS.get(panel) if panel in _JPL_PANELS else None

    def line(p):
        q = {"a": ("ab", "ca"), "b": ("bc", "ab"), "c": ("ca", "bc")}[p]
        return pair_sum(members, q[0]) - pair_sum(members, q[1])
    if primary:
        other = {"a": "c", "b": "a", "c": "b"}[phase]
        return (line(phase) - line(other)) / 4
    return line(phase)


def test_bundled_acn_stations_all_on_their_sites():
    from evsim.scenario.traces import ACN_BUNDLED
    for name, site in (("acn_caltech", caltech), ("acn_jpl", jpl)):
        ids = set(pd.read_csv(ACN_BUNDLED[name], usecols=["station_id"])["station_id"].astype(str))
        assert ids <= set(site().evse_ids), ids - set(site().evse_ids)


def _tree(nodes, root="site"):
    return OmegaConf.create({"name": "t", "root": root, "nodes": nodes})


def test_tree_carries_the_leaves_below_each_node():
    net = build_network(_tree([{"name": "trafo", "limit_kw": 90.0},
                               {"name": "f1", "parent": "trafo", "limit_share": 0.25, "evses": 2},
                               {"name": "f2", "parent": "trafo", "limit_kw": 30.0, "evses": 3}]), 200.0)
    assert net.node_names == ("trafo", "f1", "f2") and len(net.evse_ids) == 5 and not net.named
    carried = net.coeff[:, net.evse_group]
    assert carried[0].tolist() == [1, 1, 1, 1, 1]
    assert carried[1].tolist() == [1, 1, 0, 0, 0] and carried[2].tolist() == [0, 0, 1, 1, 1]
    assert net.limit_profile_kw[:, 0].tolist() == [90.0, 50.0, 30.0]  # f1: a quarter of the station's 200


def test_daily_limit_profile_takes_the_lowest_value_in_each_slot():
    net = build_network(_tree([{"name": "f", "limit_kw": [10.0, 20.0, 30.0, 40.0], "evses": 1}]), 100.0)
    # 6 h steps; a run from 03:00 with 4 h slots: 03-07 (10, 20), 07-11 (20), 11-15 (20, 30),
    # 15-19 (30, 40), 19-23 (40), 23-03 (40, then 10 of the next day)
    assert net.limits_kw(6, 240, 3.0)[0].tolist() == [10.0, 20.0, 20.0, 30.0, 40.0, 10.0]


@pytest.mark.parametrize("nodes, match", [
    ([{"name": "f", "parent": "nowhere", "limit_kw": 1.0, "evses": 1}], r"parent='nowhere' is invalid"),
    ([{"name": "f", "limit_kw": 1.0, "limit_share": 0.5, "evses": 1}], "exactly one of limit_kw, limit_share"),
    ([{"name": "a", "parent": "b", "limit_kw": 1.0, "evses": 1}, {"name": "b", "parent": "a", "limit_kw": 1.0}],
     "cycle"),
    ([{"name": "f", "limit_kw": 1.0}], "no node has evses"),
    ([{"name": "f", "limit_kw": -1.0, "evses": 1}], "must be >= 0"),
    ([{"name": "site", "limit_kw": 1.0, "evses": 1}], "differ from the root"),
    ([{"name": "f", "limit_kw": [1.0] * 7, "evses": 1}], "whole minutes"),
])
def test_bad_trees_are_one_line_errors(nodes, match):
    with pytest.raises(ConfigError, match=match) as err:
        build_network(_tree(nodes), 100.0)
    assert "\n" not in str(err.value)


def test_unknown_site_and_station_are_errors():
    with pytest.raises(ConfigError, match=re.escape("network.site='nowhere' is invalid")):
        build_network(OmegaConf.create({"name": "x", "root": "site", "site": "nowhere", "nodes": []}), 1.0)
    net = caltech()
    sessions = pd.DataFrame({"session_id": ["a", "b"], "station_id": ["CA-308", "AG-1F01"]})
    with pytest.raises(DataError, match=r"station_id 'AG-1F01', which is not an EVSE of network 'acn_caltech'"):
        net.place(sessions, np.random.default_rng(0), {})


# ------------------------------------------------------------------------ decomposition and optimum
def _problem(n=2, H=1, e=100.0, limit=4.0, pi=1.0, dt=1.0, coeff=((1.0,),), group=None, station=1000.0, w=10.0):
    nodes = NodeLimits(names=tuple(f"n{k}" for k in range(len(coeff))), coeff=np.array(coeff),
                       group=np.zeros(n, dtype=int) if group is None else group,
                       limit_kw=np.full((len(coeff), H), limit))
    return SlotProblem(slot=0, dt_h=dt, horizon=H, ev_id=np.arange(n), e_kwh=np.full(n, e), p_max_kw=np.full(n, 10.0),
                       p_min_kw=np.zeros(n), eta=np.ones(n), w=np.full(n, w), window=np.full(n, H),
                       a_c_per_kw2h=0.06, b_c_per_kwh=np.full(H, 0.9), p_l_min_kw=np.zeros(H),
                       p_l_max_kw=np.full(H, station), pi_c_per_kwh=pi, nodes=nodes)


@pytest.mark.parametrize("mech", [LagrangianMPC(), Centralised(), LagrangianMPC(price_rule="bb")])
def test_congestion_price_by_hand(mech):
    """Two EVs that cannot get their requests share a 4 kW feeder: 2 kW each. The energy price is
    the DSO's marginal cost 2 a 4 + b = 1.38 c/kWh; each EV bids w / (1 + p) + pi eta = 10/3 + 1
    for its last kW, so the feeder's congestion price is the difference, 2.9533 c/kWh."""
    pb = _problem()
    d = mech.clear(pb)
    # to the price loop's tolerance (1e-3 kW; an EV's curve moves 1 kW per 1.1 c/kWh here)
    assert d.p_kw == pytest.approx([2.0, 2.0], abs=1e-3)
    assert d.price_c_per_kwh[0] == pytest.approx(2 * 0.06 * 4 + 0.9, abs=2e-3)
    assert d.node_price_c_per_kwh[0, 0] == pytest.approx(10 / 3 + 1 - 1.38, abs=2e-3)


def _random_nodes(rng, pb, kind):
    n, H = pb.n_ev, pb.horizon
    peak = float(pb.p_max_kw.sum())
    if kind == "tree":  # a transformer over two feeders, and EVs on each
        coeff = np.array([[1.0, 1.0], [1.0, 0.0], [0.0, 1.0]])
        share = rng.uniform(0.2, 0.6, 3)
    else:  # phase-like: overlapping rows with fractional coefficients
        coeff = rng.choice([0.0, 0.25, 0.5, 1.0], size=(3, 4))
        coeff[:, coeff.sum(axis=0) == 0] = 1.0
        share = rng.uniform(0.2, 0.6, 3)
    limit = np.outer(share * peak * coeff.max(axis=1), np.ones(H)) * rng.uniform(0.8, 1.2, (3, H))
    return NodeLimits(names=("n0", "n1", "n2"), coeff=coeff, group=rng.integers(0, coeff.shape[1], n), limit_kw=limit)


@settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), n=st.integers(1, 40), H=st.integers(1, 12),
       kind=st.sampled_from(["tree", "phases"]), storage=st.booleans(), partial=st.sampled_from([0.0, 0.5]),
       w_one=st.booleans())
def test_node_prices_meet_the_centralised_optimum(seed, n, H, kind, storage, partial, w_one):
    """Against centralised on random trees and phase-like networks, with the paper's storage
    (200 kWh, +-100 kW) also behind a station of a few EVs, where it must discharge far more than
    they can take (docs/network.md). ``w_one``: the ACN drivers' w = 1, whose curves go from full
    power to none within 1 c/kWh (`lagrangian_mpc.node_prices.projected_newton`'s secants)."""
    rng = np.random.default_rng(seed)
    pb = random_slot_problem(rng, n, H, storage=storage, station_limit="binding", partial_fraction=partial)
    pb = pb.replace(nodes=_random_nodes(rng, pb, kind), **({"w": np.ones(n)} if w_one else {}))
    d = LagrangianMPC().clear(pb)
    c = Centralised().clear(pb)
    assert d.diagnostics.converged
    wd, wc = objective(pb, d.plan), objective(pb, c.plan)
    assert abs(wd - wc) <= 1e-6 * max(1.0, abs(wc)) + 1e-4  # + the loop's dual-gap floor (1e-4 c/h)
    loads = pb.nodes.loads(d.plan.p_kw)
    assert np.all(loads <= pb.nodes.limit_kw + 2e-3)  # within the price loop's tolerance
    assert np.all(pb.nodes.loads(c.plan.p_kw) <= pb.nodes.limit_kw * (1 + 1e-9) + 1e-7)
    assert np.all(d.node_price_c_per_kwh >= 0) and np.all(c.node_price_c_per_kwh >= -1e-7)
    # the setpoints a mechanism hands the world already respect every node
    assert np.all(pb.nodes.row_coeff @ d.p_kw <= pb.nodes.limit_kw[:, 0] + 1e-9)


def test_nodes_that_never_bind_change_nothing():
    """Limits far above any load: the same plan as without them, and no congestion price."""
    rng = np.random.default_rng(3)
    pb = random_slot_problem(rng, 60, 24, storage=False, station_limit="binding")
    loose = NodeLimits(names=("a",), coeff=np.ones((1, 1)), group=np.zeros(60, dtype=int),
                       limit_kw=np.full((1, 24), 1e6))
    d0, d1 = LagrangianMPC().clear(pb), LagrangianMPC().clear(pb.replace(nodes=loose))
    assert np.allclose(d0.plan.p_kw, d1.plan.p_kw, atol=1e-6)
    assert np.all(d1.node_price_c_per_kwh == 0)


def _limits(coeff, limit_kw):
    coeff = np.asarray(coeff, dtype=float)
    return NodeLimits(names=tuple(f"n{k}" for k in range(coeff.shape[0])), coeff=coeff,
                      group=np.arange(coeff.shape[1]), limit_kw=np.asarray(limit_kw, dtype=float))


def test_a_transformer_rated_above_its_feeders_is_implied_by_them():
    tree = [[1, 1], [1, 0], [0, 1]]
    implied = _limits(tree, [[100.0, 50.0], [30.0, 30.0], [40.0, 40.0]]).implied()
    assert implied.tolist() == [[True, False], [False, False], [False, False]]  # 100 >= 70, 50 < 70
    at_the_sum = _limits(tree, [[70.0], [30.0], [40.0]])
    assert at_the_sum.implied()[0, 0] and not at_the_sum.implied(margin_kw=1e-3)[0, 0]
    # a feeder's limit cannot follow from a node that covers only part of its EVs
    assert not _limits([[1, 1], [1, 0]], [[100.0], [10.0]]).implied().any()
    # phase-like rows: no row inside another
    assert not _limits([[1, 0, 1], [1, 1, 0], [0, 1, 1]], [[1e3], [1e3], [1e3]]).implied().any()
    # a coefficient above what the nodes inside carry (a line that carries a group twice)
    assert not _limits([[2, 1], [1, 0], [0, 1]], [[100.0], [30.0], [40.0]]).implied().any()


def test_a_deeper_tree_compares_each_node_with_the_largest_nodes_inside_it():
    # root over two panels, the first panel over two leaves (groups 0, 1), the second over groups 2, 3
    coeff = [[1, 1, 1, 1], [1, 1, 0, 0], [0, 0, 1, 1], [1, 0, 0, 0], [0, 1, 0, 0]]
    limits = [[90.0], [50.0], [35.0], [20.0], [20.0]]
    implied = _limits(coeff, limits).implied()[:, 0]
    # the root against its panels (50 + 35 <= 90), not against panels and leaves together; the
    # first panel against its leaves (40 <= 50); the second has no node inside it
    assert implied.tolist() == [True, True, False, False, False]


def test_an_implied_node_holds_in_the_optimum_without_it():
    """Independent of the rule: the optimum with the implied transformer's limit dropped keeps
    its load within that limit in every slot."""
    from benchmarks.node_limits import node_problem
    pb = node_problem(0, 20, "tree", storage=False)
    implied = pb.nodes.implied(margin_kw=1e-3)
    assert implied[0].all() and not implied[1:].any()  # the transformer, rated above its feeders
    rest = NodeLimits(names=pb.nodes.names[1:], coeff=pb.nodes.coeff[1:], group=pb.nodes.group,
                      limit_kw=pb.nodes.limit_kw[1:])
    plan = Centralised().clear(pb.replace(nodes=rest)).plan
    assert np.all(pb.nodes.loads(plan.p_kw)[0] <= pb.nodes.limit_kw[0] + 1e-6)
    d = LagrangianMPC().clear(pb)
    assert d.diagnostics.converged and np.all(d.node_price_c_per_kwh[0] == 0)
    best = objective(pb, Centralised().clear(pb).plan)
    assert abs(objective(pb, d.plan) - best) <= 1e-6 * abs(best)


# ------------------------------------------------------------------------------------- baselines
def _greedy_reference(need, order, A, L):
    """The sorted rule one EV at a time: each takes what every row it is on leaves it."""
    p = np.zeros_like(need)
    used = np.zeros(A.shape[0])
    for i in order:
        room = min([(L[r] - used[r]) / A[r, i] for r in range(A.shape[0]) if A[r, i] > 0] + [need[i]])
        p[i] = max(room, 0.0)
        used += A[:, i] * p[i]
    return p


def _fair_reference(need, A, L, step=1e-4):
    """Max-min fairness by raising a level in small steps (freezing the EVs of a full row)."""
    p = np.zeros_like(need)
    frozen = need <= 0
    while not frozen.all():
        trial = np.where(frozen, p, np.minimum(p + step, need))
        full = A @ trial > L + 1e-12
        if full.any():
            frozen |= (A[full] > 0).any(axis=0)
            continue
        p = trial
        frozen |= p >= need
    return p


@pytest.mark.parametrize("seed", range(6))
def test_baselines_under_node_limits_match_references(seed):
    rng = np.random.default_rng(seed)
    n = 12
    need = rng.uniform(0.0, 11.0, n)
    A = np.vstack([np.ones(n), (rng.uniform(size=(3, n)) < 0.5) * rng.choice([0.5, 1.0], size=(3, n))])
    L = np.concatenate([[rng.uniform(20, 60)], rng.uniform(3, 25, 3)])
    order = rng.permutation(n)
    assert allocate_in_order(need, order, L[0], A, L) == pytest.approx(_greedy_reference(need, order, A, L), abs=1e-12)
    fair = equal_share(need, L[0], A, L)
    assert fair == pytest.approx(_fair_reference(need, A, L), abs=2e-4)
    assert np.all(A @ fair <= L + 1e-9) and np.all(fair <= need + 1e-12)


def test_baselines_respect_nodes_in_a_slot():
    rng = np.random.default_rng(5)
    pb = random_slot_problem(rng, 80, 8, storage=False, station_limit="loose")
    pb = pb.replace(nodes=_random_nodes(rng, pb, "tree"))
    for mech in (EarliestDeadlineFirst(), RoundRobin()):
        p = mech.clear(pb).p_kw
        assert np.all(pb.nodes.row_coeff @ p <= pb.nodes.limit_kw[:, 0] * (1 + 1e-12) + 1e-9)


def test_fit_to_limits_cuts_only_the_overloaded_nodes():
    nodes = NodeLimits(names=("a", "b"), coeff=np.eye(2), group=np.array([0, 0, 1, 1]), limit_kw=np.array([[5.0],
                                                                                                        [50.0]]))
    counts = RunCounts()
    p = fit_to_limits(np.array([4.0, 6.0, 3.0, 3.0]), nodes, counts)
    assert p.tolist() == [2.0, 3.0, 3.0, 3.0] and counts.slots_node_limit_enforced_by_world == 1


def test_feeders_preset_is_its_yaml(compose):
    """conf/network/feeders.yaml: three feeders of 40 EVSEs at 25, 35 and 40 % of the station limit,
    under the transformer (the station limit, the root)."""
    cfg = compose("scenario=workplace_day", "network=feeders")
    net = build_network(cfg.network, 600.0)
    assert net.root == "transformer" and net.node_names == ("feeder_a", "feeder_b", "feeder_c")
    assert net.limit_profile_kw[:, 0].tolist() == pytest.approx([150.0, 210.0, 240.0])
    carried = net.coeff[:, net.evse_group]
    assert carried.sum(axis=1).tolist() == [40, 40, 40] and (carried.sum(axis=0) == 1).all()
    assert build_network(compose().network, 600.0) is None  # single: the station limit alone


def test_the_node_price_loop_converges_where_the_dual_s_rounding_hides_a_step(monkeypatch):
    """Near the optimum a step's predicted change of the dual can be below the rounding of the
    dual itself (the EVs' and the DSO's answers to nearly the same prices differ by 5e-13 to
    1e-11 of D): the Armijo test cannot confirm it. With the dual made to round at 1e-10 of
    itself, every slot still converges to the centralised optimum (without the rule, 2 of
    these 40 stalled)."""
    from evsim.mechanisms.lagrangian_mpc.loop import PriceLoop
    exact = PriceLoop.dual

    def rounded(self, y, fleet, offer):
        D = exact(self, y, fleet, offer)
        return D + 1e-10 * abs(D) * np.sin(1e7 * float(np.sum(y * np.arange(1, y.size + 1))))

    monkeypatch.setattr(PriceLoop, "dual", rounded)
    for seed in range(40):
        rng = np.random.default_rng(seed)
        n, H = int(rng.integers(5, 40)), int(rng.integers(2, 12))
        pb = random_slot_problem(rng, n, H, storage=False, station_limit="binding")
        pb = pb.replace(nodes=_random_nodes(rng, pb, "tree"), w=np.ones(n))
        d = LagrangianMPC().clear(pb)
        assert d.diagnostics.converged, seed
        wc = objective(pb, Centralised().clear(pb).plan)
        assert abs(objective(pb, d.plan) - wc) <= 1e-6 * max(1.0, abs(wc)) + 1e-4


@pytest.mark.long
def test_drivers_whose_curves_are_nearly_steps_clear_under_node_limits():
    """The ACN drivers' w = 1: an EV's curve goes from full power to none within 1 c/kWh, most
    entries sit at a power limit with no curvature, and the Newton step on the derivatives
    overshoots (`lagrangian_mpc.node_prices.projected_newton` then takes the secants of the entries at a
    limit). 60 random problems of up to 150 EVs and 48 slots, trees and phase-like networks,
    storage, partial slots and departure risk: every one converges to the centralised optimum."""
    for seed in range(1000, 1060):
        rng = np.random.default_rng(seed)
        n, H = int(rng.integers(1, 150)), int(rng.integers(1, 49))
        storage = bool(rng.integers(0, 2)) and n >= 20
        pb = random_slot_problem(rng, n, H, storage=storage, station_limit="binding",
                                 partial_fraction=(0.0, 0.5)[(seed // 2) % 2], departure_risk=seed % 3 == 0)
        pb = pb.replace(nodes=_random_nodes(rng, pb, ("tree", "phases")[seed % 2]), w=np.ones(n))
        d = LagrangianMPC().clear(pb)
        assert d.diagnostics.converged, seed
        wd, wc = objective(pb, d.plan), objective(pb, Centralised().clear(pb).plan)
        assert abs(wd - wc) <= 1e-6 * max(1.0, abs(wc)) + 1e-4, seed
