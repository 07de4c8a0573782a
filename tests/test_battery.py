"""The battery's two-stage charging curve (scenario.ev.battery=taper): by hand, against a fine
numerical integration, and in runs, where no EV ever draws more than its curve allows."""

import math
import re

import numpy as np
import pandas as pd
import pytest

from evsim.battery import battery_of_sessions, energy_kwh, power_limit_kw


def test_one_ev_charge_curve_by_hand():
    # 40 kWh battery at 70%, 10 kW charger, transition at 80%: 10 kW for 0.4 h (4 kWh) up to 80%,
    # then d soc/dt = 10 (1 - soc) / (0.2 * 40): 1 - soc falls as exp(-1.25 t) for the other 0.6 h
    by_hand = 40 * (1 - 0.2 * math.exp(-1.25 * 0.6) - 0.7)
    assert energy_kwh(0.7, 10.0, 10.0, 1.0, 40.0, 0.8, 1.0) == pytest.approx(by_hand, rel=1e-12)
    assert by_hand == pytest.approx(8.2211, abs=1e-4)
    # a 5 kW setpoint stays below the curve until it falls to 5 kW, at soc 0.9 (after 0.4 h here)
    by_hand = 40 * (1 - 0.1 * math.exp(-1.25 * 0.6) - 0.85)
    assert energy_kwh(0.85, 5.0, 10.0, 1.0, 40.0, 0.8, 1.0) == pytest.approx(by_hand, rel=1e-12)
    # below the transition and short of it: constant power; a full battery takes nothing
    assert energy_kwh(0.2, 7.0, 10.0, 0.9, 40.0, 0.8, 0.5) == pytest.approx(0.9 * 7 * 0.5)
    assert energy_kwh(1.0, 7.0, 10.0, 1.0, 40.0, 0.8, 0.5) == 0.0
    np.testing.assert_allclose(power_limit_kw([10, 10, 10, 10], [0.5, 0.8, 0.9, 1.0], 0.8), [10, 10, 5, 0])


def _euler(soc, p, p_max, eta, cap, th, hours, steps=200_000):
    s = soc
    h = hours / steps
    for _ in range(steps):
        s += h * eta * min(p, p_max * min(1.0, (1 - s) / (1 - th))) / cap
    return cap * (s - soc)


@pytest.mark.parametrize("soc,p,eta,th", [(0.6, 11.0, 0.95, 0.8), (0.78, 3.0, 1.0, 0.7), (0.3, 22.0, 0.9, 0.85)])
def test_curve_against_a_fine_integration_and_any_slot_length(soc, p, eta, th):
    cap, p_max, hours = 30.0, 22.0, 2.0
    whole = energy_kwh(soc, p, p_max, eta, cap, th, hours)
    assert whole == pytest.approx(_euler(soc, p, p_max, eta, cap, th, hours), rel=1e-4)
    s = soc
    for _ in range(8):  # the same two hours in slots of 15 minutes
        s += energy_kwh(s, p, p_max, eta, cap, th, hours / 8) / cap
    assert cap * (s - soc) == pytest.approx(whole, rel=1e-12)


def test_batteries_where_the_data_give_none():
    b = battery_of_sessions([10.0, 50.0, 95.0], [40, 24, 100, 60, 75], 0.9, 0.8)
    np.testing.assert_array_equal(b.capacity_kwh, [24, 60, 100])  # the smallest holding the request at 90%
    np.testing.assert_allclose(b.soc_arrival, [0.9 - 10 / 24, 0.9 - 50 / 60, 0.0])
    d = battery_of_sessions(np.full(2000, 10.0), [24, 60], 0.9, 0.8, weights=[0.25, 0.75],
                            rng=np.random.default_rng(0))
    assert np.mean(d.capacity_kwh == 60) == pytest.approx(0.75, abs=0.03)


@pytest.mark.parametrize("mechanism", ["lagrangian_mpc", "centralised", "offline_optimal", "uncontrolled", "edf",
                                       "llf", "round_robin"])
def test_no_ev_draws_more_than_its_curve_allows(compose, tmp_path, mechanism):
    from evsim.app import run
    from evsim.results import load
    cfg = compose("scenario=workplace_day", "scenario.n_sessions=60", "scenario.ev.battery=taper",
                  "scenario.ev.taper_soc=0.6", f"mechanism={mechanism}", "output.figures=false",
                  "output.progress=never")
    run(cfg, tmp_path / "run")
    res = load(tmp_path / "run")
    ses, ev = res.sessions.set_index("ev_id"), res.ev_slots
    assert {"capacity_kwh", "soc_arrival", "soc_departure"} <= set(ses.columns) and "soc" in ev.columns
    p_max = ses.loc[ev["ev_id"], "p_max_kw"].to_numpy()
    # the average power of a slot is at most what the curve allows at the slot's start
    assert (ev["p_kw"].to_numpy() <= power_limit_kw(p_max, ev["soc"].to_numpy(), 0.6) * (1 + 1e-12) + 1e-9).all()
    assert ((ev["soc"] >= 0) & (ev["soc"] <= 1)).all() and (ses["soc_departure"] <= 1 + 1e-12).all()
    # a slot's energy is at most what a full slot at full power along the curve gives (fine integration)
    sample = ev.sort_values("energy_kwh").tail(5)
    for r in sample.itertuples():
        s = ses.loc[r.ev_id]
        assert r.energy_kwh <= _euler(r.soc, s.p_max_kw, s.p_max_kw, s.eta, s.capacity_kwh, 0.6, 0.25,
                                      steps=20_000) + 1e-6
    # no session gains more than its battery can hold
    assert (ses["delivered_kwh"] <= ses["capacity_kwh"] * (1 - ses["soc_arrival"]) + 1e-9).all()
    assert res.summary["battery_curve_shortfall_kwh"] >= 0.0
    assert isinstance(ev, pd.DataFrame) and len(ev) > 0


def test_the_curve_costs_energy_the_ideal_battery_gets(compose):
    from evsim.app import run
    base = ["scenario=workplace_day", "scenario.n_sessions=60", "mechanism=uncontrolled", "output.figures=false",
            "output.progress=never"]
    ideal = run(compose(*base), "unused", write=False)
    taper = run(compose(*base, "scenario.ev.battery=taper", "scenario.ev.taper_soc=0.5"), "unused", write=False)
    assert taper.summary["energy_delivered_kwh"] < ideal.summary["energy_delivered_kwh"]
    assert "soc" not in ideal.ev_slots.columns and ideal.summary["battery_curve_shortfall_kwh"] == 0.0


def test_a_trace_gives_its_own_batteries(compose, tmp_path):
    from evsim.app import run
    from evsim.errors import DataError
    trace = tmp_path / "t.csv"
    trace.write_text("arrival,departure,energy_kwh,capacity_kwh,soc_arrival\n"
                     "0,240,20,50,0.3\n30,300,10,80,0.85\n")
    over = ["scenario=trace", f"scenario.path={trace}", "scenario.duration_h=6", "scenario.ev.battery=taper",
            "mechanism=uncontrolled", "output.figures=false", "output.progress=never"]
    res = run(compose(*over), "unused", write=False)
    ses = res.sessions.sort_values("session_id")
    np.testing.assert_allclose(ses["capacity_kwh"], [50, 80])
    np.testing.assert_allclose(ses["soc_arrival"], [0.3, 0.85])
    # the second car starts in its taper (0.85 > 0.8): 11 kW at most 11 (1 - 0.85) / 0.2 = 8.25 kW
    first = res.ev_slots[res.ev_slots["ev_id"] == 1].sort_values("slot").iloc[0]
    assert first["p_kw"] <= 8.25 + 1e-9 and first["soc"] == pytest.approx(0.85)
    assert res.summary["data_treatments"]["batteries_from_the_data"] == 2
    trace.write_text("arrival,departure,energy_kwh,capacity_kwh,soc_arrival\n0,240,20,50,1.5\n")
    with pytest.raises(DataError, match=re.escape("row 2, column 'soc_arrival': 1.5 is above 1")):
        run(compose(*over), "unused", write=False)
