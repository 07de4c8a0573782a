"""Chargers as the data show them (`evsim.scenario.chargers`): a station rated from what its
sessions delivered, the sessions that delivered more than their modelled charger could."""

import logging

import numpy as np
import pandas as pd
import pytest

from evsim.scenario.chargers import rate_stations

# ACN-Data's columns: a DC station whose sessions averaged 40 and 20 kW, two 6.6 kW EVSEs, one
# of them with a session at 7.0 kW on average (within 10 % of the model: not rated, counted)
ACN_FILE = """session_id,arrival,departure,estimated_departure,requested_energy (kWh),delivered_energy (kWh),\
station_id,claimed
dc1,2019-06-03 16:00:00+00:00,2019-06-03 17:00:00+00:00,2019-06-03 17:00:00+00:00,40.0,40.0,DC-1,True
dc2,2019-06-03 18:00:00+00:00,2019-06-03 19:00:00+00:00,2019-06-03 19:00:00+00:00,20.0,20.0,DC-1,True
ac1,2019-06-03 16:00:00+00:00,2019-06-03 18:00:00+00:00,2019-06-03 18:00:00+00:00,6.0,6.0,AC-1,True
ac2,2019-06-03 16:30:00+00:00,2019-06-03 18:30:00+00:00,2019-06-03 18:30:00+00:00,14.0,14.0,AC-2,True
"""


def test_the_rule_by_hand():
    s = pd.DataFrame({"arrival_min": [0, 0, 0, 0], "departure_min": [60, 120, 60, 60],
                      "delivered_kwh": [400.0, 8.0, 7.2, 6.7], "p_max_kw": [6.6, 6.6, 6.6, 11.0],
                      "station_id": ["hpc", "ac", "ac7", "own"]})
    treatments: dict[str, int] = {}
    out = rate_stations(s, 6.6, treatments)
    # 400 kW: above every standard rating, to a kW; 7.2 kW: within 10 % of 6.6, kept and counted;
    # 6.7 kW on an 11 kW charger of the source's own: kept, not counted
    np.testing.assert_allclose(out["p_max_kw"], [400.0, 6.6, 6.6, 11.0])
    assert treatments == {"stations_rated_from_their_sessions": 1,
                          "sessions_delivered_more_than_their_charger_could": 1}
    faster = s.assign(delivered_kwh=[40.0, 8.0, 8.0, 6.7])  # 40 kW -> 50, 8 kW (21 % above) -> 11
    np.testing.assert_allclose(rate_stations(faster, 6.6, {})["p_max_kw"], [50.0, 6.6, 11.0, 11.0])
    # a station on the source's own 11 kW chargers whose session averaged 40 kW: not rated, counted
    own = s.assign(delivered_kwh=[6.0, 6.0, 6.0, 40.0])
    counts: dict[str, int] = {}
    np.testing.assert_allclose(rate_stations(own, 6.6, counts)["p_max_kw"], [6.6, 6.6, 6.6, 11.0])
    assert counts == {"stations_rated_from_their_sessions": 0, "sessions_delivered_more_than_their_charger_could": 1}


def test_a_fast_station_in_a_file_is_rated_and_said(compose, tmp_path, caplog):
    from evsim.app import run

    path = tmp_path / "acn.csv"
    path.write_text(ACN_FILE)
    over = ["scenario=acn_jpl", f"scenario.path={path}", "scenario.date=2019-06-03", "scenario.timezone=UTC",
            "output.figures=false", "output.progress=never"]
    with caplog.at_level(logging.WARNING, logger="evsim.scenario.chargers"):
        res = run(compose(*over), "unused", write=False)
    lines = [r.getMessage() for r in caplog.records if r.name == "evsim.scenario.chargers"]
    assert len(lines) == 1 and "1 station(s) rated" in lines[0] and "DC-1 50 kW" in lines[0]
    assert "1 session(s) delivered more than their modelled charger could" in lines[0]
    s = res.sessions.set_index("session_id")
    assert s.loc["dc1", "p_max_kw"] == s.loc["dc2", "p_max_kw"] == 50.0
    assert s.loc["ac1", "p_max_kw"] == s.loc["ac2", "p_max_kw"] == 6.6
    # the DC sessions get what they took (a 6.6 kW model would deliver 6.6 kWh in their hour)
    assert s.loc["dc1", "delivered_kwh"] == pytest.approx(40.0, abs=1e-3)
    assert res.summary["data_treatments"]["stations_rated_from_their_sessions"] == 1


def test_a_bundled_file_keeps_its_chargers(compose):
    """No bundled JPL station averages more than 10 % above 6.6 kW: every session stays on a
    6.6 kW charger, as before the rule."""
    from evsim.scenario import build_scenario

    cfg = compose("scenario=acn_jpl", "scenario.date=2019-06-03", "scenario.n_days=7").scenario
    sc = build_scenario(cfg, np.random.default_rng(0))
    assert (sc.sessions["p_max_kw"] == 6.6).all()
    assert sc.treatments["stations_rated_from_their_sessions"] == 0


def test_a_trace_of_ones_own_rates_its_stations_too(compose, tmp_path):
    from evsim.app import run

    path = tmp_path / "trace.csv"
    path.write_text("arrival,departure,energy_kwh,delivered_kwh,station_id\n0,60,45,45,fast\n0,120,10,10,slow\n")
    res = run(compose("scenario=trace", f"scenario.path={path}", "scenario.duration_h=2", "scenario.dso.p_l_max_kw=100",
                      "output.figures=false", "output.progress=never"), "unused", write=False)
    s = res.sessions.set_index("session_id")
    np.testing.assert_allclose(s["p_max_kw"], [50.0, 11.0])  # the trace's chargers are 11 kW
    assert s["delivered_kwh"].iloc[0] == pytest.approx(45.0, abs=1e-3)
