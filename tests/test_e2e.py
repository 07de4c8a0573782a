"""End-to-end: every mechanism config through Hydra's compose API, and the CLI itself."""

import json

import numpy as np
import pandas as pd
import pytest

from evsim.app import run
from evsim.market import Mechanism
from evsim.results import load
from tests.conftest import CONF, TINY, assert_energy_physical, evsim_cli

MECHANISMS = sorted(p.stem for p in (CONF / "mechanism").glob("*.yaml"))


def test_all_known_mechanisms_have_configs():
    assert {"uncontrolled", "lagrangian_mpc", "centralised", "offline_optimal"} <= set(MECHANISMS)


@pytest.mark.parametrize("mechanism", MECHANISMS)
@pytest.mark.parametrize("storage", [True, False])
def test_every_mechanism_runs_end_to_end(compose, tmp_path, mechanism, storage):
    """Every mechanism with and without storage; the figures with storage (they draw every
    frame the other case has, and the storage's)."""
    cfg = compose(f"mechanism={mechanism}", *TINY, f"scenario.storage.enabled={storage}",
                  f"output.figures={storage}")
    res = run(cfg, tmp_path)
    for name in ("slots", "sessions", "iterations", "ev_slots", "timings"):
        assert (tmp_path / f"{name}.parquet").is_file()
    assert (tmp_path / "summary.json").is_file() and not (tmp_path / "INCOMPLETE").exists()
    if storage:
        figures = {p.name for p in (tmp_path / "figures").glob("*.png")}
        assert {"load.png", "price.png", "storage.png", "sessions.png"} <= figures, figures
    back = load(tmp_path)
    pd.testing.assert_frame_equal(back.slots, res.slots)
    s = res.summary
    assert_energy_physical(res.sessions, run_end_min=16 * 15)
    assert s["energy_delivered_kwh"] == pytest.approx(res.ev_slots["energy_kwh"].sum())
    assert len(res.slots) == 16
    if mechanism != "uncontrolled":
        assert s["slots_over_limit"] == 0
        assert s["slots_not_converged"] == 0


def test_mechanism_configs_instantiate(compose):
    from evsim.app import make_mechanism
    for m in MECHANISMS:
        assert isinstance(make_mechanism(compose(f"mechanism={m}").mechanism), Mechanism)


def test_lagrangian_and_centralised_give_the_same_trajectories(compose, tmp_path):
    runs = {m: run(compose(f"mechanism={m}", "output.figures=false", "mechanism.tol_kw=1e-6")
                   if m == "lagrangian_mpc" else compose(f"mechanism={m}", "output.figures=false"),
                   tmp_path / m, write=False) for m in ("lagrangian_mpc", "centralised")}
    a, b = runs["lagrangian_mpc"].slots, runs["centralised"].slots
    for col in ("load_kw", "storage_kw", "storage_soc_kwh"):
        assert np.allclose(a[col], b[col], atol=1e-3), col
    busy = a["n_active"] > 0
    assert np.allclose(a.loc[busy, "price_c_per_kwh"], b.loc[busy, "price_c_per_kwh"], atol=1e-3)


@pytest.mark.parametrize("scenario", [[], ["scenario=workplace_day", "scenario.n_sessions=300"]],
                         ids=["paper", "workplace_day"])
def test_offline_optimum_bounds_the_online_mechanisms(compose, tmp_path, scenario):
    """Also where the online planners hedge with a time preference (workplace_day): it is not in
    the welfare, and offline_optimal maximises the welfare itself."""
    welfare = {}
    for m in ("offline_optimal", "lagrangian_mpc", "centralised", "uncontrolled"):
        res = run(compose(f"mechanism={m}", "output.figures=false", "output.progress=never", *scenario),
                  tmp_path / m, write=False)
        welfare[m] = res.summary["social_welfare_eur"]
    for m in ("lagrangian_mpc", "centralised", "uncontrolled"):
        assert welfare["offline_optimal"] >= welfare[m] - 1e-6 * abs(welfare[m]), (m, welfare)


def test_cli_help_and_cfg():
    r = evsim_cli("--help")
    assert r.returncode == 0 and "mechanism" in r.stdout
    r = evsim_cli("--cfg", "job", "mechanism=uncontrolled")
    assert r.returncode == 0 and "Uncontrolled" in r.stdout


def test_cli_run_and_bad_value(tmp_path):
    out = tmp_path / "run"
    r = evsim_cli("mechanism=uncontrolled", "scenario=paper", f"hydra.run.dir={out}", "output.figures=false")
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "summary.json").read_text())["mechanism"] == "uncontrolled"
    bad = tmp_path / "bad"
    r = evsim_cli("scenario.ev.p_max_kw=-1", f"hydra.run.dir={bad}")
    assert r.returncode != 0
    assert "scenario.ev.p_max_kw=-1" in r.stderr and "Traceback" not in r.stderr
    assert not bad.exists()


def test_paper_scenario_converges_with_every_price_rule(compose, tmp_path):
    for rule in ("newton", "bb", "fixed"):  # fixed: the paper's projected gradient, step 0.01
        for storage in (True, False):
            res = run(compose(f"mechanism.price_rule={rule}", f"scenario.storage.enabled={storage}",
                              "output.figures=false"), tmp_path, write=False)
            assert res.summary["slots_not_converged"] == 0, (rule, storage)
            assert res.summary["slots_over_limit"] == 0


@pytest.mark.parametrize("scenario", ["acn_jpl", "trace"])
def test_real_and_user_traces_run_end_to_end(compose, tmp_path, scenario):
    extra = []
    if scenario == "trace":
        csv = tmp_path / "my.csv"
        csv.write_text("session_id,arrival,departure,energy_kwh,p_max_kw\n"
                       "a,2024-03-04T08:05:00Z,2024-03-04T12:00:00Z,12,7.4\n"
                       "b,2024-03-04T09:00:00Z,2024-03-04T17:30:00Z,30,11\n")
        extra = [f"scenario.path={csv}", "scenario.date=2024-03-04"]
    res = run(compose(f"scenario={scenario}", *extra, "output.figures=false", "output.progress=never",
                      "information.horizon=fixed", "information.horizon_h=12"), tmp_path / "run")
    s = res.summary
    assert s["sessions_arrived"] >= 2 and s["slots_not_converged"] == 0 and s["slots_over_limit"] == 0
    assert_energy_physical(res.sessions)
    if scenario == "trace":
        assert res.sessions["delivered_kwh"].tolist() == pytest.approx([12.0, 30.0])
