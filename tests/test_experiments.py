"""The paper-figures experiment, on a shortened horizon."""

import json

import pytest

from evsim.app import run_study


def test_paper_figures_short(compose, tmp_path):
    cfg = compose("+experiment=paper_figures", "scenario.duration_h=4", "scenario.arrival_window_h=[0,2]",
                  "scenario.dwell_h=[1,2]", "scenario.n_sessions=8", "experiment.docs_dir=null",
                  "experiment.rho_sweep=[1.0]", "experiment.energy_scale_sweep=[1.0]",
                  "experiment.real_day.duration_h=8", "experiment.real_day.mechanisms=[uncontrolled,lagrangian_mpc]",
                  "output.progress=never")
    res = run_study(cfg, tmp_path)
    assert res.summary["experiment"] == "paper_figures"
    names = {p.name for p in (tmp_path / "figures").glob("*.png")}
    assert {"paper_fig1_no_storage.png", "paper_fig2_storage.png", "paper_fig3_net_power_soc.png",
            "paper_convergence.png", "real_day_prices.png"} <= names
    n = json.loads((tmp_path / "numbers.json").read_text())
    assert n["slots_over_limit_controlled"] == 0
    assert n["demand_minus_offer_max_kw_no_storage"] < 0.01
    assert n["max_load_gap_lagrangian_vs_centralised_kw"] < 1e-3
    assert set(n["real_day"]) == {"uncontrolled", "lagrangian_mpc", "lagrangian_mpc, time preference 0"}
    doc = (tmp_path / "paper_reproduction.md").read_text()
    assert "Figure 1" in doc and "1/5" in doc
    for sub in ("uncontrolled_no_storage", "lagrangian_storage", "real_day_lagrangian_mpc"):
        assert (tmp_path / "runs" / sub / "summary.json").is_file()


def _close(a, b, path="numbers"):
    """Numbers equal, floats to 1e-6 relative (what BLAS order can move), structure exactly."""
    if isinstance(a, dict):
        assert set(a) == set(b), f"{path}: keys {sorted(set(a) ^ set(b))}"
        for k in a:
            _close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _close(x, y, f"{path}[{i}]")
    elif isinstance(a, float) or isinstance(b, float):
        assert a == pytest.approx(b, rel=1e-6, abs=1e-9, nan_ok=True), f"{path}: {a} != {b}"
    else:
        assert a == b, f"{path}: {a} != {b}"


def test_committed_paper_reproduction_matches_its_command(tmp_path):
    """The preset, run as a user runs it, reproduces the numbers of the committed generated page
    (docs/paper_reproduction.json, written by `make docs` with the page) and leaves the
    repository's files untouched; its run directory reads back as a complete run."""
    import os
    import subprocess
    import sys

    from evsim.analysis import load_sweep
    from tests.conftest import ROOT, repo_state

    before = repo_state()
    out = tmp_path / "paper"
    res = subprocess.run([sys.executable, "-m", "evsim", "+experiment=paper_figures", f"hydra.run.dir={out}",
                          "output.progress=never"], cwd=ROOT, env=dict(os.environ, MPLBACKEND="Agg"),
                         capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-2000:]
    assert repo_state() == before, "running the preset changed files of the repository"
    committed = json.loads((ROOT / "docs" / "paper_reproduction.json").read_text())
    _close(json.loads((out / "numbers.json").read_text()), committed)
    assert (ROOT / "docs" / "paper_reproduction.md").read_text() == (out / "paper_reproduction.md").read_text()
    frame = load_sweep(out)
    assert frame.loc[frame["run"] == ".", "status"].item() == "complete"


def test_committed_real_weeks_page_matches_its_command(tmp_path):
    """The real-weeks study, run as a user runs it, reproduces the committed docs/real_weeks.*."""
    import os
    import subprocess
    import sys

    import pandas as pd

    from tests.conftest import ROOT, repo_state
    out = tmp_path / "weeks"
    before = repo_state()
    res = subprocess.run([sys.executable, "-m", "evsim", "+experiment=real_weeks", f"hydra.run.dir={out}",
                          "output.progress=never"], cwd=ROOT, env=dict(os.environ, MPLBACKEND="Agg"),
                         capture_output=True, text=True, timeout=1200)
    assert res.returncode == 0, res.stderr[-2000:]
    assert repo_state() == before, "running the study changed files of the repository"
    got, committed = pd.read_csv(out / "real_weeks.csv"), pd.read_csv(ROOT / "docs" / "real_weeks.csv")
    pd.testing.assert_frame_equal(got, committed, rtol=1e-6, atol=1e-9)
    assert (out / "real_weeks.md").read_text() == (ROOT / "docs" / "real_weeks.md").read_text()
    # what the study reports: no mechanism but uncontrolled over the station limit
    assert (got.loc[got["mechanism"] != "uncontrolled", "slots_over_limit"] == 0).all()
