"""The market's books (docs/results.md, "The market's books"): settlement recomputed from the
written frames by code of its own, individual rationality and fairness on hand-made sessions."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from evsim.api import compose
from evsim.app import run
from evsim.metrics import driver_surplus_c, fairness


@pytest.fixture(scope="module")
def congested(tmp_path_factory):
    """A workplace day on three feeders (the first binds) with the DSO's storage, written."""
    out = tmp_path_factory.mktemp("books") / "run"
    cfg = compose(["scenario=workplace_day", "scenario.n_sessions=300", "network=feeders",
                   "network.nodes.0.limit_share=0.15", "scenario.storage.enabled=true", "output.figures=false",
                   "output.progress=never"])
    run(cfg, out)
    from evsim.results import load
    return load(out), cfg


def test_the_books_recomputed_from_the_frames(congested):
    res, cfg = congested
    s, dt = res.summary, float(cfg.scenario.dt_h)
    slots, nodes, ev = res.slots, res.nodes, res.ev_slots
    below = nodes[nodes["node"] != nodes["node"].cat.categories[0]]
    rent = float((below["price_c_per_kwh"].fillna(0.0) * below["load_kw"] * dt).sum())
    assert rent > 0  # the feeder binds: its congestion price is positive somewhere
    assert s["congestion_rent_eur"] == pytest.approx(rent / 100, rel=1e-9)
    # the energy part of the drivers' payments from each EV's slots, the congestion part from the
    # nodes; the DSO's cost from the station's net draw and the slot's exogenous price
    paid = float((ev["p_kw"] * dt * ev["price_c_per_kwh"]).sum()) + rent
    assert s["drivers_paid_eur"] == pytest.approx(paid / 100, rel=1e-9)
    g, b = slots["grid_kw"], slots["b_c_per_kwh"]
    # the DSO's quadratic coefficient, read back from its marginal cost 2 a g + b
    a = float(slots["dso_marginal_cost_c_per_kwh"].sub(b).div(2 * g).where(g.abs() > 1).dropna().median())
    dso = float(((a * g * g + b * g) * dt).sum())
    assert s["energy_cost_eur"] == pytest.approx(float((b * g * dt).sum()) / 100, rel=1e-9)
    assert s["budget_balance_eur"] == pytest.approx((paid - dso) / 100, rel=1e-9)
    # the storage's sales at the slot's price
    assert s["storage_revenue_eur"] == pytest.approx(
        float((slots["storage_kw"] * slots["price_c_per_kwh"] * dt).sum()) / 100, rel=1e-9, abs=1e-12)
    # each session's congestion payments sum to the nodes' rent (one per EV, the other per node)
    assert res.sessions["congestion_paid_c"].sum() == pytest.approx(rent, rel=1e-9)


def _sessions(requested, delivered, paid, utility):
    requested, delivered = np.asarray(requested, float), np.asarray(delivered, float)
    return pd.DataFrame({"requested_kwh": requested, "delivered_kwh": delivered,
                         "unmet_kwh": requested - delivered, "paid_c": paid, "utility_c": utility})


def test_a_drivers_surplus_is_its_gain_over_not_charging():
    # 10 kWh asked; 6 delivered for 300 c with a utility of 20 c, pi = 69 c/kWh: 20 + 69 * 6 - 300
    ses = _sessions([10.0, 10.0], [6.0, 0.0], [300.0, 0.0], [20.0, 0.0])
    np.testing.assert_allclose(driver_surplus_c(ses, 69.0), [134.0, 0.0])
    # at 80 c/kWh for the 6 kWh it got, the same driver would have done better staying away
    ses.loc[0, "paid_c"] = 480.0
    assert driver_surplus_c(ses, 69.0)[0] == pytest.approx(-46.0)


def test_fairness_by_hand():
    ses = _sessions([10.0, 10.0, 10.0], [10.0, 5.0, 0.0], 0.0, 0.0)
    jain, worst = fairness(ses)
    assert jain == pytest.approx(1.5 ** 2 / (3 * 1.25))  # x = 1, 0.5, 0
    assert worst == pytest.approx(10.0 / 15.0)  # the worst tenth, at least one session: the one with x = 0
    equal = fairness(_sessions([10.0, 20.0], [5.0, 10.0], 0.0, 0.0))
    assert equal[0] == pytest.approx(1.0)


def test_no_driver_of_the_paper_case_is_worse_off_under_the_market():
    """Each EV answers the prices with its own best response, at which it does at least as well as
    drawing nothing: no session pays more than its energy is worth to it."""
    res = run(compose(["output.figures=false", "output.progress=never"]), "unused", write=False)
    assert res.summary["drivers_worse_off"] == 0 and (res.sessions["surplus_c"] > 0).all()


def test_fairness_by_arrival_hour_and_request_size():
    ses = _sessions([4.0, 12.0, 12.0, 50.0], [4.0, 6.0, 12.0, 25.0], 0.0, 0.0)
    ses["arrival_min"] = [7 * 60, 7 * 60 + 59, 8 * 60, 24 * 60 + 8 * 60 + 1]  # the next day's 8 h is 8 h too
    from evsim.metrics import fairness_by
    hours = fairness_by(ses, "arrival_hour")
    assert hours["arrival_hour"].tolist() == [7, 8] and hours["sessions"].tolist() == [2, 2]
    np.testing.assert_allclose(hours["delivered_share"], [10 / 16, 37 / 62])
    np.testing.assert_allclose(hours["unmet_share"], [6 / 31, 25 / 31])
    sizes = fairness_by(ses, "request_kwh")
    assert sizes["request_kwh"].tolist() == ["0-5", "10-20", ">= 40"]
    np.testing.assert_allclose(sizes["jain_index"], [1.0, 1.5 ** 2 / (2 * 1.25), 1.0])
    with pytest.raises(ValueError, match="by='day' is invalid"):
        fairness_by(ses, "day")
