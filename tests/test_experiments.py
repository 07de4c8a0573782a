"""The committed study pages re-run by their commands and checked at the solvers' precision (the
paper-figures study on a shortened horizon, through the CLI: tests/test_reporting.py)."""

import json

import pytest


def _page_precision(cfg, energy_scale_kwh: float, price_scale_c_per_kwh: float, duration_h: float):
    from evsim.precision import Precision
    mech = compose_mechanism("lagrangian_mpc")
    return Precision.of_stopping_rule(tol_kw=float(mech.tol_kw), a_c_per_kw2h=float(cfg.scenario.dso.a_c_per_kw2h),
                                      duration_h=duration_h, energy_scale_kwh=energy_scale_kwh,
                                      price_scale_c_per_kwh=price_scale_c_per_kwh)


def compose_mechanism(name):
    from evsim.studies.common import compose_group
    return compose_group("mechanism", name)


def _run_preset(preset: str, out, timeout: int, *overrides: str):
    import os
    import subprocess
    import sys

    from tests.conftest import ROOT, repo_state
    before = repo_state()
    # CI re-runs the page checks with extra overrides that change the solvers' path but not the
    # problem (another start price for every price loop), as another CPU's rounding does
    extra = os.environ.get("EVSIM_PAGE_ARGS", "").split()
    res = subprocess.run([sys.executable, "-m", "evsim", f"+experiment={preset}", f"hydra.run.dir={out}",
                          "output.progress=never", *overrides, *extra], cwd=ROOT,
                         env=dict(os.environ, MPLBACKEND="Agg"), capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, res.stderr[-2000:]
    assert repo_state() == before, "running the preset changed files of the repository"


@pytest.mark.pages
def test_committed_paper_reproduction_matches_its_command(compose, tmp_path):
    """The preset, run as a user runs it, reproduces the numbers of the committed generated page
    (docs/paper_reproduction.json, written by `make docs` with the page) within what the solvers'
    stopping rules guarantee (`evsim.precision`), its structure exactly; the committed page is
    the committed numbers rendered; the run directory reads back as a complete run."""
    from evsim.analysis import load_sweep
    from evsim.precision import differences
    from evsim.studies.paper_figures import page
    from tests.conftest import ROOT

    out = tmp_path / "paper"
    _run_preset("paper_figures", out, timeout=900)
    committed = json.loads((ROOT / "docs" / "paper_reproduction.json").read_text())
    cfg = compose("+experiment=paper_figures")
    energies = [v["energy_delivered_kwh"] for v in committed["real_day"].values()]
    prices = [committed["price_no_storage"]["mean"],
              *(v["price_mean_c_per_kwh"] for v in committed["real_day"].values())]
    precision = _page_precision(cfg, min(energies), min(prices),
                                max(float(cfg.scenario.duration_h), float(cfg.experiment.real_day.duration_h)))
    assert differences(json.loads((out / "numbers.json").read_text()), committed, precision) == []
    assert page(committed, cfg) == (ROOT / "docs" / "paper_reproduction.md").read_text()
    frame = load_sweep(out)
    assert frame.loc[frame["run"] == ".", "status"].item() == "complete"


@pytest.mark.pages
def test_committed_real_weeks_page_matches_its_command(compose, tmp_path):
    """The real-weeks study, run as a user runs it, reproduces the committed docs/real_weeks.csv
    within the solvers' precision, and the committed page is that table rendered."""
    import pandas as pd

    from evsim.precision import frame_differences
    from evsim.studies.real_weeks import page
    from tests.conftest import ROOT
    out = tmp_path / "weeks"
    _run_preset("real_weeks", out, timeout=1200)
    got, committed = pd.read_csv(out / "real_weeks.csv"), pd.read_csv(ROOT / "docs" / "real_weeks.csv")
    cfg = compose("+experiment=real_weeks")
    scale = committed["paid_c_per_kwh"][committed["paid_c_per_kwh"] > 0].min()
    precision = _page_precision(compose("scenario=acn_jpl"), committed["delivered_kwh"].min(), scale,
                                24.0 * int(cfg.experiment.n_days))
    assert frame_differences(got, committed, precision) == []
    assert page(committed, cfg.experiment) == (ROOT / "docs" / "real_weeks.md").read_text()
    # what the study reports: no mechanism but uncontrolled over the station limit
    assert (got.loc[got["mechanism"] != "uncontrolled", "slots_over_limit"] == 0).all()


@pytest.mark.pages
def test_committed_value_of_information_page_matches_its_command(compose, tmp_path):
    """The value-of-information study, run as a user runs it, reproduces the committed
    docs/value_of_information.csv within the solvers' precision, and the committed page is that
    table rendered; what the page reads from it holds: both revealed, lagrangian_mpc delivers
    what offline_optimal delivers to within 0.5 % of it, and without the drivers' time preference
    (the objective offline_optimal maximises) its welfare, to the solvers' precision."""
    import pandas as pd

    from evsim.precision import frame_differences
    from evsim.studies.value_of_information import decompose, page
    from tests.conftest import ROOT
    out = tmp_path / "voi"
    _run_preset("value_of_information", out, timeout=900)
    got = pd.read_csv(out / "value_of_information.csv")
    committed = pd.read_csv(ROOT / "docs" / "value_of_information.csv")
    cfg = compose("+experiment=value_of_information")
    # money at the DSO's lowest price's precision (its constant term b): the coarsest it can be
    precision = _page_precision(cfg, committed["delivered_kwh"].min(), float(cfg.scenario.dso.b_c_per_kwh),
                                24.0 * int(cfg.scenario.n_days))
    assert frame_differences(got, committed, precision) == []
    assert page(committed, cfg) == (ROOT / "docs" / "value_of_information.md").read_text()
    terms, v = decompose(got), got.set_index("variant")
    assert abs(terms["mechanism"]) <= 0.005 * v.loc["offline_optimal", "delivered_kwh"]
    welfare = v.loc["offline_optimal", "welfare_eur"]
    assert abs(decompose(got, "welfare_eur")["mechanism"]) <= precision.tolerance("welfare_eur", welfare)


@pytest.mark.pages
def test_committed_capacity_sweep_matches_its_command(compose, tmp_path):
    """Rows of the capacity sweep re-run by its command (the whole sweep takes longer than the
    page checks may: the binding 10 kW capacity, offline_optimal, lagrangian_mpc and llf)
    reproduce the committed docs/capacity_sweep.csv's within the solvers' precision, and the
    committed page is that table rendered; what the page reads from the table holds:
    lagrangian_mpc delivers what centralised (the same problems, one optimiser) delivers at every
    capacity, more on average than the peers' baselines with the same departures, and no
    mechanism but uncontrolled goes over a limit."""
    import pandas as pd

    from evsim.precision import frame_differences
    from evsim.studies.capacity_sweep import page
    from tests.conftest import ROOT
    out = tmp_path / "sweep"
    _run_preset("capacity_sweep", out, 1200, "experiment.capacities_kw=[10]",
                "experiment.mechanisms=[offline_optimal,lagrangian_mpc,llf]")
    got = pd.read_csv(out / "capacity_sweep.csv")
    committed = pd.read_csv(ROOT / "docs" / "capacity_sweep.csv")
    cfg = compose("+experiment=capacity_sweep")
    keys = ["capacity_kw", "mechanism", "departure_info"]
    ref = got[keys].merge(committed, on=keys, how="left")
    precision = _page_precision(cfg, committed["delivered_kwh"].min(), float(cfg.scenario.dso.b_c_per_kwh),
                                24.0 * int(cfg.scenario.n_days))
    assert frame_differences(got, ref, precision) == []
    assert page(committed, cfg) == (ROOT / "docs" / "capacity_sweep.md").read_text()
    by = committed.set_index(["mechanism", "departure_info", "capacity_kw"])["delivered_kwh"]
    gap = (by["lagrangian_mpc"] - by["centralised"]).abs().dropna()  # (centralised runs no clairvoyant rows)
    assert len(gap) >= 16 and (gap <= precision.energy_kwh).all()
    told = committed[committed["departure_info"] == "clairvoyant"]  # what the page says of them
    assert len(told) >= 8 and (told["pct_of_offline"] >= 99.8).all()
    mean = committed.groupby(["mechanism", "departure_info"])["delivered_kwh"].mean()
    for info in ("announced", "actual"):
        assert all(mean["lagrangian_mpc", info] > mean[m, info] for m in ("llf", "edf", "round_robin"))
    assert (committed.loc[committed["mechanism"] != "uncontrolled", "slots_over_limit"] == 0).all()
