"""What a reader sees: the progress line, a study's account of its sub-runs, the analysis
figures (a line against the one number swept, labelled bars, whiskers said), the node and load
figures (slots over the limit shaded, one price scale), and the precision of page checks."""

import json

import numpy as np
import pandas as pd
import pytest

from evsim.precision import Precision, differences
from tests.conftest import evsim_cli

SHORT = ["scenario.n_sessions=20", "scenario.duration_h=6", "scenario.start_hour=6", "output.figures=false"]


def test_the_progress_line_has_elapsed_time_and_time_left(tmp_path):
    r = evsim_cli(*SHORT, "output.progress=always", f"hydra.run.dir={tmp_path / 'run'}")
    assert r.returncode == 0, r.stderr
    updates = [u for u in r.stderr.splitlines() if u.startswith("evsim [")]  # each \r a line in text mode
    mid = [u for u in updates if " left" in u]
    assert mid and all("elapsed" in u and "/24 slots" in u for u in updates), r.stderr[-500:]
    assert "24/24 slots" in updates[-1] and " left" not in updates[-1]


def test_a_sweep_says_which_job_a_progress_line_is(tmp_path):
    r = evsim_cli("-m", *SHORT, "seed=0,1", "output.progress=always", f"hydra.sweep.dir={tmp_path / 's'}")
    assert r.returncode == 0, r.stderr
    assert "evsim job 0 [" in r.stderr and "evsim job 1 [" in r.stderr


@pytest.mark.long
def test_a_study_counts_its_sub_runs_and_ends_with_its_own_line(tmp_path):
    """The paper-figures study, shortened, through the CLI: its account of the sub-runs, then its
    figures, numbers and page."""
    out = tmp_path / "study"
    r = evsim_cli("+experiment=paper_figures", "scenario.duration_h=4", "scenario.arrival_window_h=[0,2]",
                  "scenario.dwell_h=[1,2]", "scenario.n_sessions=8", "experiment.docs_dir=null",
                  "experiment.rho_sweep=[1.0]", "experiment.energy_scale_sweep=[1.0]",
                  "experiment.real_day.duration_h=8", "experiment.real_day.mechanisms=[uncontrolled,lagrangian_mpc]",
                  "output.progress=auto", f"hydra.run.dir={out}")  # no bar (no terminal), the counts
    assert r.returncode == 0, r.stderr[-2000:]
    counted = [line for line in r.stderr.splitlines() if line.startswith("evsim: sub-run ")]
    n_runs = len([d for d in (out / "runs").iterdir() if d.is_dir()])
    assert len(counted) == n_runs and counted[0].startswith(f"evsim: sub-run 1 of {n_runs}: ")
    assert counted[-1].startswith(f"evsim: sub-run {n_runs} of {n_runs}: ")
    last = r.stdout.strip().splitlines()[-1]
    assert last == (f"evsim: study paper_figures: {n_runs} runs in {out / 'runs'}; "
                    f"its page, numbers and figures in {out}")
    names = {p.name for p in (out / "figures").glob("*.png")}
    assert {"paper_fig1_no_storage.png", "paper_fig2_storage.png", "paper_fig3_net_power_soc.png",
            "paper_convergence.png", "real_day_prices.png"} <= names
    n = json.loads((out / "numbers.json").read_text())
    assert n["slots_over_limit_controlled"] == 0
    assert n["demand_minus_offer_max_kw_no_storage"] < 0.01
    assert n["max_load_gap_lagrangian_vs_centralised_kw"] < 1e-3
    assert set(n["real_day"]) == {"uncontrolled", "lagrangian_mpc", "lagrangian_mpc, time preference 0"}
    doc = (out / "paper_reproduction.md").read_text()
    assert "Figure 1" in doc and "1/5" in doc
    for sub in ("uncontrolled_no_storage", "lagrangian_storage", "real_day_lagrangian_mpc"):
        assert (out / "runs" / sub / "summary.json").is_file()


@pytest.fixture
def drawn(monkeypatch):
    """The figures the analysis draws, kept open instead of written."""
    import matplotlib
    matplotlib.use("Agg")
    import evsim.plots
    figures = {}

    def keep(fig, path):
        figures[path.name] = fig
        return path
    monkeypatch.setattr(evsim.plots, "save_figure", keep)
    return figures


def _table(**columns):
    n = len(next(iter(columns.values())))
    base = {"runs": [3] * n, "limits": ["kept"] * n, "peak_load_kw_mean": np.linspace(50, 80, n),
            "peak_load_kw_std": np.full(n, 2.0)}
    return pd.DataFrame({**columns, **base})


def test_one_number_swept_is_drawn_as_lines_against_it(tmp_path, drawn):
    from evsim.analysis import _figures
    table = _table(mechanism=["uncontrolled", "lagrangian_mpc"] * 3,
                   **{"scenario.n_sessions": [100, 100, 1000, 1000, 10000, 10000]})
    table.loc[table["mechanism"] == "uncontrolled", "limits"] = "BROKEN in 3/3 runs"
    _figures(table, tmp_path)
    ax = drawn["peak_load_kw.png"].axes[0]
    assert ax.get_xlabel() == "scenario.n_sessions"
    labels = sorted(t.get_text() for t in ax.get_legend().get_texts())
    assert labels == ["lagrangian_mpc", "uncontrolled (broke a limit)"]
    assert "whiskers: +-1 std over 3 seeds" in ax.get_title()
    assert len(ax.patches) == 0  # no bars


def test_other_groups_are_labelled_bars(tmp_path, drawn):
    from evsim.analysis import _figures
    table = _table(mechanism=["lagrangian_mpc"] * 4, **{"scenario.storage.capacity_kwh": [25, 25, 100, 100],
                                                        "scenario.storage.rho": [0.04, 4.0, 0.04, 4.0]})
    _figures(table, tmp_path)
    ax = drawn["peak_load_kw.png"].axes[0]
    ticks = [t.get_text() for t in ax.get_xticklabels()]
    assert ticks[0] == "capacity_kwh=25, rho=0.04" and len(ax.patches) == 4
    assert ax.get_xlabel() == "group: scenario.storage.capacity_kwh, scenario.storage.rho"
    assert "mechanism = lagrangian_mpc" in ax.get_title() and "bars: mean" in ax.get_title()


def _slots(n):
    return pd.DataFrame({"slot": np.arange(n), "t_min": 15 * np.arange(n), "dt_h": 0.25})


def test_the_node_figure_shades_slots_over_a_limit_on_one_price_scale():
    from evsim.plots import plot_nodes
    n = 8
    load = np.array([10, 20, 30, 45, 45, 30, 20, 10], dtype=float)
    nodes = pd.concat([
        pd.DataFrame({"slot": np.arange(n), "node": "station", "setpoint_load_kw": load, "limit_kw": 50.0,
                      "price_c_per_kwh": np.linspace(5, 40, n)}),
        pd.DataFrame({"slot": np.arange(n), "node": "feeder", "setpoint_load_kw": load / 2, "limit_kw": 20.0,
                      "price_c_per_kwh": np.where(load / 2 >= 20, 3.0, 0.0)})])
    nodes["node"] = pd.Categorical(nodes["node"], categories=["station", "feeder"])  # as the recorder writes it
    fig = plot_nodes(nodes, _slots(n))
    twins = [ax for ax in fig.axes if "price" in ax.get_ylabel()]
    assert [ax.get_ylabel().split("\n")[0] for ax in twins] == ["energy", "congestion"]
    assert len({ax.get_ylim() for ax in twins}) == 1 and twins[0].get_ylim()[1] >= 40
    load_axes = [ax for ax in fig.axes if ax.get_ylabel() == "load [kW]"]
    shaded = [len(ax.collections) for ax in load_axes]
    assert shaded == [0, 1]  # the feeder is over its 20 kW in two slots; the station never
    assert "over the limit" in [t.get_text() for t in fig.legends[0].get_texts()]


def test_the_load_figure_shades_slots_over_the_station_limit():
    from evsim.plots import new_figure, plot_load
    n = 6
    load = np.array([10.0, 60, 60, 30, 10, 0])
    slots = _slots(n).assign(load_kw=load, grid_kw=0.0, storage_kw=0.0, station_limit_kw=50.0, over_limit=load > 50)
    _, ax = new_figure()
    plot_load(slots, ax)
    assert len(ax.collections) == 1  # the two slots at 60 kW
    assert "over the limit (2 slots)" in [t.get_text() for t in ax.get_legend().get_texts()]
    _, ax = new_figure()
    plot_load(slots.assign(load_kw=np.minimum(load, 50.0), over_limit=False), ax)
    assert len(ax.collections) == 0


def test_page_tolerances_follow_the_stopping_rule():
    """tol_kw = 1e-3 kW over 24 h: energies within 0.024 kWh, prices within 2 a tol_kw, powers
    within tol_kw; counts exact; rounds and times not compared."""
    p = Precision.of_stopping_rule(tol_kw=1e-3, a_c_per_kw2h=0.06, duration_h=24.0, energy_scale_kwh=100.0,
                                   price_scale_c_per_kwh=5.0)
    assert p.energy_kwh == pytest.approx(0.024) and p.price_c_per_kwh == pytest.approx(1.2e-4)
    ref = {"energy_delivered_kwh": 500.0, "peak_load_kw": 90.0, "price_mean_c_per_kwh": 7.0, "sessions": 40,
           "rounds": 450, "wall_time_s": 3.0}
    inside = {**ref, "energy_delivered_kwh": 500.02, "peak_load_kw": 90.0009, "price_mean_c_per_kwh": 7.0001,
              "rounds": 440, "wall_time_s": 9.0}
    assert differences(inside, ref, p) == []
    outside = {**ref, "energy_delivered_kwh": 500.03, "peak_load_kw": 90.002, "sessions": 41}
    found = differences(outside, ref, p)
    assert len(found) == 3 and {f.split(":")[0] for f in found} == {"energy_delivered_kwh", "peak_load_kw",
                                                                     "sessions"}
    assert differences({**ref, "extra": 1}, ref, p) == [".: keys differ (['extra'])"]

