"""``scenario=city`` and ``network=city`` (evsim.network.city): the layout, and a small city run end to end."""

from __future__ import annotations

import numpy as np
import pytest

from evsim.errors import ConfigError
from evsim.network.city import SIZES, city
from tests.conftest import assert_energy_physical, evsim_cli

SMALL = ["scenario=city", "scenario.n_sessions=1500", "network.site_options.districts=2",
         "network.site_options.stations_per_district=4", "output.figures=false", "output.progress=never"]


def test_the_city_layout_by_hand():
    """Two districts of three stations under 1,200 kW: ratings and EVSEs counted by hand."""
    net = city(1200.0, districts=2, stations_per_district=3, evses_per_station=10, district_overbooking=1.25,
               station_overbooking=1.5)
    assert net.root == "grid" and net.node_names == ("d01", "d01-s01", "d01-s02", "d01-s03",
                                                     "d02", "d02-s01", "d02-s02", "d02-s03")
    assert net.node_parents == ("grid", "d01", "d01", "d01", "grid", "d02", "d02", "d02")
    district_kw, station_kw = 1.25 * 1200 / 2, 1.5 * (1.25 * 1200 / 2) / 3  # 750 and 375 kW
    np.testing.assert_allclose(net.limit_profile_kw[:, 0], [district_kw, *[station_kw] * 3] * 2)
    sizes = [round(SIZES[i % 4] * 10) for i in range(6)]  # 4, 8, 12, 16, then 4, 8
    assert len(net.evse_ids) == sum(sizes) == 52
    # each EVSE's load counts once on its station and once on its district, on nothing else
    per_evse = net.coeff[:, net.evse_group]  # (K, E)
    assert (per_evse.sum(axis=0) == 2).all()
    station_rows = [k for k, n in enumerate(net.node_names) if "-s" in n]
    np.testing.assert_array_equal(per_evse[station_rows].sum(axis=1), sizes)
    np.testing.assert_array_equal(per_evse[[0, 4]].sum(axis=1), [sum(sizes[:3]), sum(sizes[3:])])


def test_bad_city_options_are_one_line():
    with pytest.raises(ConfigError, match=r"network.site_options.districts=2.5 is invalid: a whole number >= 1"):
        city(100.0, districts=2.5)
    with pytest.raises(ConfigError, match=r"station_overbooking=0 is invalid: must be > 0"):
        city(100.0, station_overbooking=0)
    r = evsim_cli(*SMALL, "+network.site_options.district=3")
    assert r.returncode != 0 and r.stderr.strip().splitlines() == [
        "evsim: error: network.site_options.district is invalid for network.site='city': allowed keys: districts, "
        "stations_per_district, evses_per_station, district_overbooking, station_overbooking"]


@pytest.mark.long
def test_a_small_city_day_end_to_end(compose, tmp_path):
    """One market over the city: the stations that bind are priced, no node or the supply over its
    limit, every session's energy physical, the nodes' loads the sum of their EVs'."""
    from evsim.app import run
    res = run(compose(*SMALL), tmp_path)
    assert res.summary["scenario"] == "city" and len(res.sessions) == 1500
    nodes = res.nodes
    assert set(nodes["node"]) == {"grid", "d01", "d02", *(f"d0{d}-s0{s}" for d in (1, 2) for s in range(1, 5))}
    assert (nodes["load_kw"] <= nodes["limit_kw"] * (1 + 1e-9) + 1e-6).all()
    assert res.summary["node_slots_over_limit"] == 0 and not res.slots["over_limit"].any()
    binding = nodes[(nodes["node"].str.contains("-s")) & (nodes["setpoint_load_kw"] >= nodes["limit_kw"] - 1e-3)]
    assert len(binding) > 0 and (binding["price_c_per_kwh"] > 0).mean() > 0.5  # congestion priced where it binds
    assert_energy_physical(res.sessions, run_end_min=24 * 60)
    # each station's mean load, summed from its EVs' rows of ev_slots by the EVSE each session sits on
    ev = res.ev_slots.merge(res.sessions[["ev_id", "evse"]], on="ev_id")
    ev["station"] = ev["evse"].str.rsplit("-", n=1).str[0]
    by_hand = ev.groupby(["station", "slot"])["p_kw"].sum()
    recorded = nodes.set_index(["node", "slot"])["load_kw"]
    np.testing.assert_allclose(by_hand.to_numpy(), recorded.loc[by_hand.index].to_numpy(), rtol=1e-9, atol=1e-9)
    assert res.summary["slots_not_converged"] == 0
