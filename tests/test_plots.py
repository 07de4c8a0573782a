"""Figures: what a reader needs is on them (checked on the axes, not on the pixels)."""

import subprocess
import sys

import numpy as np
import pytest
from matplotlib.ticker import MaxNLocator

from evsim.app import run
from evsim.plots import new_figure, plot_convergence, plot_price, plot_sessions, plot_storage, save_run_figures


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    from hydra import compose, initialize_config_dir

    import evsim.config  # noqa: F401
    from tests.conftest import CONF
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        paper = run(compose("config", overrides=["scenario.storage.rho=0.04", "output.progress=never",
                                                 "output.figures=false"]), "unused", write=False)
        acn = run(compose("config", overrides=["scenario=acn_jpl", "scenario.date=2019-07-22", "output.progress=never",
                                               "output.figures=false"]), "unused", write=False)
    return paper, acn


def test_importing_evsim_plots_keeps_the_users_backend():
    code = "import matplotlib; matplotlib.use('pdf'); import evsim.plots; print(matplotlib.get_backend())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "pdf"


def test_price_plot_shows_the_exogenous_energy_price(runs):
    paper, _ = runs
    _, ax = new_figure()
    plot_price(paper.slots, ax)
    labels = [line.get_label() for line in ax.get_lines()]
    assert "station price" in labels and any("energy price" in lab for lab in labels)


def test_storage_plot_has_one_legend_for_both_axes(runs):
    paper, _ = runs
    _, ax = new_figure()
    plot_storage(paper.slots, ax)
    texts = [t.get_text() for t in ax.get_legend().get_texts()]
    assert len(texts) == 2 and any("state of charge" in t for t in texts) and any("power" in t for t in texts)


def test_convergence_plot_integer_rounds_distinct_colours_visible_lines(runs):
    paper, _ = runs
    _, ax = new_figure()
    plot_convergence(paper.iterations, ax)
    assert isinstance(ax.xaxis.get_major_locator(), MaxNLocator)
    assert all(t == int(t) for t in ax.get_xticks())
    lines = ax.get_lines()
    assert lines and all(len(line.get_xdata()) >= 2 for line in lines)  # no single-point line is drawn
    colours = {tuple(np.round(line.get_color(), 6)) for line in lines}
    assert len(colours) == len(lines)


def test_dated_runs_are_drawn_against_clock_time(runs, tmp_path):
    _, acn = runs
    _, ax = new_figure()
    plot_price(acn.slots, ax)
    assert ax.get_xlabel() == "local time"
    assert np.issubdtype(np.asarray(ax.get_lines()[0].get_xdata()).dtype, np.datetime64)
    acn.summary["mechanism"] = "lagrangian_mpc"
    names = {p.name for p in save_run_figures(acn, tmp_path)}
    assert {"load.png", "price.png", "convergence.png", "sessions.png"} <= names


def test_sessions_plot_one_series_per_run_with_distinct_markers(runs):
    _, acn = runs
    _, ax = new_figure()
    plot_sessions({"lagrangian_mpc": acn.sessions, "centralised": acn.sessions}, ax)
    cols = ax.collections
    v0, v1 = (c.get_paths()[0].vertices for c in cols)
    assert len(cols) == 2 and (v0.shape != v1.shape or not np.allclose(v0, v1))  # different markers
    assert [t.get_text() for t in ax.get_legend().get_texts()][:2] == ["lagrangian_mpc", "centralised"]
