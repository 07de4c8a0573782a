"""Runs with a network of limits (issue 15's done-when): the feeders preset on a workplace day,
the ACN sites with every mechanism, and what the results record."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from evsim.app import run
from evsim.errors import DataError
from evsim.scenario.traces import ACN_BUNDLED
from tests.conftest import evsim_cli

QUIET = ["output.figures=false", "output.progress=never"]
MECHANISMS = ["lagrangian_mpc", "centralised", "offline_optimal", "uncontrolled", "edf", "llf", "round_robin"]


def _over(nodes: pd.DataFrame) -> np.ndarray:
    """Node-slots over the limit, from nodes.parquet itself (the root excluded)."""
    below = nodes[nodes["node"] != nodes["node"].cat.categories[0]]
    return (below["setpoint_load_kw"] > below["limit_kw"] * (1 + 1e-9) + 1e-9).to_numpy()


@pytest.mark.long
def test_feeders_on_a_workplace_day(compose, tmp_path):
    """lagrangian_mpc and centralised deliver the same energy (0.1 %) and welfare (1e-6); no node
    is ever above its limit; some feeder binds, and the transformer never does."""
    res = {m: run(compose("scenario=workplace_day", "scenario.n_sessions=300", "network=feeders", f"mechanism={m}",
                          *QUIET), tmp_path / m) for m in ("lagrangian_mpc", "centralised")}
    a, b = res["lagrangian_mpc"].summary, res["centralised"].summary
    assert a["energy_delivered_kwh"] == pytest.approx(b["energy_delivered_kwh"], rel=1e-3)
    assert a["social_welfare_eur"] == pytest.approx(b["social_welfare_eur"], rel=1e-6)
    for r in res.values():
        nodes = pd.read_parquet(r.run_dir / "nodes.parquet")
        assert not _over(nodes).any() and r.summary["node_slots_over_limit"] == 0
        feeders = nodes[nodes["node"].astype(str).str.startswith("feeder")]
        at = feeders["setpoint_load_kw"] >= feeders["limit_kw"] * (1 - 1e-6)
        assert at.any() and (feeders.loc[at, "price_c_per_kwh"] > 0).any()
        root = nodes[nodes["node"] == "transformer"]
        assert (root["setpoint_load_kw"] < root["limit_kw"] * 0.95).all()
        assert r.summary["slots_over_limit"] == 0


@pytest.mark.parametrize("mechanism", MECHANISMS)
def test_acn_jpl_network_with_every_mechanism(compose, tmp_path, mechanism):
    r = run(compose("scenario=acn_jpl", "network=acn_jpl", f"mechanism={mechanism}", *QUIET), tmp_path)
    nodes = pd.read_parquet(tmp_path / "nodes.parquet")
    over = _over(nodes)
    assert r.summary["node_slots_over_limit"] == int(over.sum())  # the summary counts what the frame shows
    if mechanism == "uncontrolled":
        assert over.sum() > 0
    else:
        assert over.sum() == 0 and r.summary["slots_over_limit"] == 0
    # the price loop clears every slot of the day (its w = 1 drivers' curves are nearly steps:
    # before the secant curvature and the dual's rounding rule, slots stalled, docs/network.md)
    assert r.summary["slots_not_converged"] == 0
    # every session sits on its real station
    data = pd.read_csv(ACN_BUNDLED["acn_jpl"], usecols=["session_id", "station_id"])
    placed = r.sessions.merge(data, on="session_id")
    assert len(placed) == len(r.sessions) and (placed["evse"] == placed["station_id"].astype(str)).all()


@pytest.mark.slow
@pytest.mark.parametrize("mechanism", MECHANISMS)
def test_acn_caltech_network_with_every_mechanism(compose, tmp_path, mechanism):
    run(compose("scenario=acn_caltech", "network=acn_caltech", f"mechanism={mechanism}", *QUIET), tmp_path)
    over = _over(pd.read_parquet(tmp_path / "nodes.parquet"))
    assert (over.sum() > 0) if mechanism == "uncontrolled" else (over.sum() == 0)


def test_acn_caltech_network_through_the_cli(tmp_path):
    """The preset composes from the installed package, and uncontrolled overloads a pod."""
    out = tmp_path / "run"
    proc = evsim_cli("scenario=acn_caltech", "network=acn_caltech", "mechanism=uncontrolled", f"hydra.run.dir={out}",
                     "output.progress=never", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    nodes = pd.read_parquet(out / "nodes.parquet")
    assert set(nodes.columns) == {"node", "slot", "load_kw", "setpoint_load_kw", "limit_kw", "price_c_per_kwh",
                                  "congestion_rent_c"}
    assert nodes["node"].nunique() == 9 and _over(nodes).any()
    assert (out / "figures" / "nodes.png").is_file()


def test_single_network_records_the_station_only(compose, tmp_path):
    r = run(compose("scenario=workplace_day", "scenario.n_sessions=40", *QUIET), tmp_path)
    nodes = pd.read_parquet(tmp_path / "nodes.parquet")
    assert list(nodes["node"].unique()) == ["site"] and len(nodes) == len(r.slots)
    assert np.allclose(nodes["load_kw"], r.slots["load_kw"]) and np.allclose(nodes["limit_kw"],
                                                                            r.slots["station_limit_kw"])
    assert "evse" not in r.sessions.columns and "node_slots_over_limit" not in r.summary


def test_placement_leaves_the_sessions_as_they_are(compose, tmp_path):
    """The network draws its placements from a stream of its own: the same sessions as without
    it, each on an EVSE of the preset, reproducibly."""
    base = ["scenario=workplace_day", "scenario.n_sessions=120", "mechanism=uncontrolled", *QUIET]
    single = run(compose(*base), tmp_path / "single", write=False).sessions
    runs = [run(compose(*base, "network=feeders"), tmp_path / f"f{i}", write=False).sessions for i in range(2)]
    cols = ["arrival_min", "departure_min", "requested_kwh", "p_max_kw"]
    assert single[cols].equals(runs[0][cols])
    assert runs[0]["evse"].equals(runs[1]["evse"])
    leaves = runs[0]["evse"].str.rsplit("-", n=1).str[0]
    assert set(leaves) == {"feeder_a", "feeder_b", "feeder_c"}
    assert leaves.value_counts().min() > 25  # uniform over 3 x 40 EVSEs: about 40 each


def test_a_bad_network_override_is_one_line(tmp_path):
    proc = evsim_cli("network=feeders", "network.nodes.0.parent=nowhere", f"hydra.run.dir={tmp_path / 'r'}")
    assert proc.returncode != 0
    err = [x for x in proc.stderr.strip().splitlines() if x]
    assert len(err) == 1 and "network.nodes[0].parent='nowhere' is invalid" in err[0], proc.stderr
    assert not (tmp_path / "r" / "slots.parquet").exists()


@pytest.mark.parametrize("pilot", ["deadband", "steps"])
def test_pilot_rules_keep_the_node_limits(compose, tmp_path, pilot):
    """Rounding setpoints to the pilot's currents, and lifting an EV that the lowest current
    finishes, never overloads a node."""
    r = run(compose("scenario=acn_jpl", "network=acn_jpl", f"scenario.evse.pilot={pilot}", "scenario.ev.battery=taper",
                    *QUIET), tmp_path)
    assert not _over(pd.read_parquet(tmp_path / "nodes.parquet")).any()
    assert r.summary["counts"].get("setpoints_rounded_down_by_pilot", 0) > 0


def test_a_trace_sits_on_its_stations(compose, tmp_path):
    """A user's trace with a station_id column on the Caltech network: each session on its EVSE;
    a station the network lacks is one error naming it."""
    csv = tmp_path / "t.csv"
    pd.DataFrame({"arrival": [0, 10, 20], "departure": [300, 400, 500], "energy_kwh": [10.0, 12.0, 8.0],
                  "station_id": ["CA-322", "CA-304", "CA-307"]}).to_csv(csv, index=False)
    r = run(compose("scenario=trace", f"scenario.path={csv}", "scenario.duration_h=10", "network=acn_caltech",
                    *QUIET), tmp_path / "r", write=False)
    assert r.sessions["evse"].tolist() == ["CA-322", "CA-304", "CA-307"]
    pd.DataFrame({"arrival": [0], "departure": [300], "energy_kwh": [10.0], "station_id": ["X-1"]}).to_csv(
        csv, index=False)
    with pytest.raises(DataError, match="station_id 'X-1'"):
        run(compose("scenario=trace", f"scenario.path={csv}", "scenario.duration_h=10", "network=acn_caltech",
                    *QUIET), tmp_path / "r2", write=False)
