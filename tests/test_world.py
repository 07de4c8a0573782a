"""Physics of the SimPy world: energy conservation, bounds, stays, plugs, phases, determinism."""

import hashlib

import numpy as np
import pandas as pd
import pytest

from evsim.app import run
from evsim.information import AnnouncedDepartures
from evsim.market import SlotDecision, SlotDiagnostics
from evsim.recorder import Recorder
from evsim.scenario import SESSION_COLUMNS, Scenario
from evsim.world import World
from tests.conftest import TINY


def make_scenario(sessions, n_slots=8, dt_min=15, n_plugs=None, on_full="reject", limit=100.0):
    df = pd.DataFrame(sessions)
    for col, val in (("p_min_kw", 0.0), ("eta", 1.0), ("w", 10.0), ("p_max_kw", 10.0), ("driver", -1)):
        if col not in df:
            df[col] = val
    if "announced_departure_min" not in df:
        df["announced_departure_min"] = df["departure_min"]
    if "announced_kwh" not in df:
        df["announced_kwh"] = df["energy_kwh"]
    df["session_id"] = [f"s{i}" for i in range(len(df))]
    return Scenario(name="t", dt_min=dt_min, n_slots=n_slots, sessions=df[list(SESSION_COLUMNS)],
                    n_plugs=n_plugs or len(df),
                    on_plugs_full=on_full, a_c_per_kw2h=0.06, b_c_per_kwh=np.full(n_slots + 10, 0.9), p_l_min_kw=0.0,
                    p_l_max_kw=limit, g_min_kw=0.0, storage=None)


class FullPower:
    """Every active EV at p_max; records the problems it saw."""
    name = "full"

    def __init__(self):
        self.seen = []

    def clear(self, problem):
        self.seen.append(problem)
        return SlotDecision(p_kw=problem.p_max_kw, p_s_kw=0.0, price_c_per_kwh=np.ones(problem.horizon),
                            enforce_station_limit=False, diagnostics=SlotDiagnostics())


def simulate(sc, mech=None):
    mech = mech or FullPower()
    rec = Recorder(sc)
    World(sc, mech, rec, information=AnnouncedDepartures()).run()
    return rec, mech


def test_energy_is_integrated_exactly_and_pro_rata():
    # arrives at 0, leaves at 20 min: one full slot at 10 kW, then 5 of 15 minutes
    sc = make_scenario({"arrival_min": [0], "departure_min": [20], "energy_kwh": [100.0]})
    rec, _ = simulate(sc)
    assert rec.sessions["delivered_kwh"][0] == pytest.approx(10 * 0.25 + 10 * 5 / 60)
    ev = rec.ev_slots_frame()
    assert ev["energy_kwh"].sum() == pytest.approx(rec.sessions["delivered_kwh"].sum())


def test_joins_at_the_next_boundary_and_stops_when_full():
    sc = make_scenario({"arrival_min": [7], "departure_min": [120], "energy_kwh": [3.0]})
    rec, mech = simulate(sc)
    assert mech.seen[0].n_ev == 0  # not yet plugged at slot 0 (arrives at minute 7)
    assert mech.seen[1].n_ev == 1
    assert rec.sessions["delivered_kwh"][0] == pytest.approx(3.0)  # never beyond the request
    ev = rec.ev_slots_frame()
    assert ev["slot"].min() == 1


def test_a_setpoint_above_the_fill_stands_for_an_ev_that_leaves_early_in_the_slot():
    """Announced to stay until 60 min, the EV leaves at 24 min with 1.5 kWh still wanted after
    its first slot: at 10 kW it is full 9 minutes into the second slot, before it leaves. The
    charger runs at the setpoint until the request is met; spread over the slot it was planned
    to stay (1.5 kWh / 0.25 h = 6 kW), it would get only 6 kW x 9 min = 0.9 kWh."""
    sc = make_scenario({"arrival_min": [0], "departure_min": [24], "announced_departure_min": [60],
                        "energy_kwh": [2.5 + 1.5]})
    rec, _ = simulate(sc)
    assert rec.sessions["delivered_kwh"][0] == pytest.approx(4.0)
    ev = rec.ev_slots_frame().set_index("slot")
    assert ev.loc[1, "energy_kwh"] == pytest.approx(1.5) and ev.loc[1, "setpoint_kw"] == pytest.approx(10.0)


def test_arrival_at_a_boundary_is_seen_by_that_slot_and_takes_a_freed_plug():
    # one plug; the first EV leaves at minute 15 exactly when the second arrives
    sc = make_scenario({"arrival_min": [0, 15], "departure_min": [15, 60], "energy_kwh": [50.0, 50.0]}, n_plugs=1)
    rec, mech = simulate(sc)
    assert list(rec.sessions["status"]) == ["served", "served"]
    assert list(mech.seen[1].ev_id) == [1]


def test_plug_capacity_rejects_or_queues():
    sessions = {"arrival_min": [0, 0, 5], "departure_min": [30, 60, 90], "energy_kwh": [50.0, 50.0, 50.0]}
    rec, mech = simulate(make_scenario(sessions, n_plugs=1))
    assert list(rec.sessions["status"]) == ["served", "rejected", "rejected"]
    assert max(p.n_ev for p in mech.seen) <= 1
    rec, mech = simulate(make_scenario(sessions, n_plugs=1, on_full="queue"))
    assert list(rec.sessions["status"]) == ["served", "served", "served"]
    assert rec.sessions["plug_in_min"].tolist() == [0, 30, 60]
    assert max(p.n_ev for p in mech.seen) <= 1


def test_no_charging_outside_the_stay_and_within_limits(compose, tmp_path):
    res = run(compose("mechanism=uncontrolled", *TINY), tmp_path, write=False)
    ev, ses = res.ev_slots, res.sessions
    dt = 15
    merged = ev.merge(ses, on="ev_id")
    start = merged["slot"] * dt
    assert np.all(start + dt > merged["plug_in_min"])  # slot overlaps the stay
    assert np.all(start < merged["departure_min"])
    assert np.all(merged["p_kw"] <= merged["p_max_kw"] + 1e-9)
    assert np.all(ses["delivered_kwh"] <= ses["requested_kwh"] + 1e-9)
    by_ev = ev.groupby("ev_id")["energy_kwh"].sum()
    assert np.allclose(by_ev.to_numpy(), ses.loc[by_ev.index, "delivered_kwh"].to_numpy())
    assert ev.groupby("slot")["p_kw"].sum().to_numpy() == pytest.approx(
        res.slots.set_index("slot").loc[ev["slot"].unique(), "load_kw"].to_numpy())


def test_storage_stays_within_bounds_and_balance_holds(compose, tmp_path):
    res = run(compose("mechanism=lagrangian_mpc", *TINY, "scenario.storage.x0_kwh=5"), tmp_path, write=False)
    s = res.slots
    assert s["storage_soc_kwh"].between(-1e-9, 200 + 1e-9).all()
    assert s["storage_kw"].between(-100 - 1e-9, 100 + 1e-9).all()
    assert (s["grid_kw"] >= -1e-6).all()
    x = 5 - np.cumsum(s["storage_kw"].to_numpy()) * 0.25
    assert np.allclose(s["storage_soc_kwh"], np.clip(x, 0, 200))
    assert (s["load_kw"] <= s["station_limit_kw"] + 1e-6).all()


def _digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_same_seed_same_files(compose, tmp_path):
    cfg = compose("mechanism=lagrangian_mpc", *TINY)
    run(cfg, tmp_path / "a")
    run(cfg, tmp_path / "b")
    for name in ("slots", "sessions", "iterations", "ev_slots"):
        assert _digest(tmp_path / "a" / f"{name}.parquet") == _digest(tmp_path / "b" / f"{name}.parquet"), name
    import json
    sa = json.loads((tmp_path / "a" / "summary.json").read_text())
    sb = json.loads((tmp_path / "b" / "summary.json").read_text())
    from evsim.metrics import WALL_TIME_KEYS
    for k in WALL_TIME_KEYS:
        sa.pop(k), sb.pop(k)
    assert sa == sb
    other = run(compose("mechanism=lagrangian_mpc", *TINY, "seed=1"), tmp_path / "c", write=False)
    assert not other.sessions["arrival_min"].equals(pd.read_parquet(tmp_path / "a" / "sessions.parquet")["arrival_min"])
