"""The paper-figures experiment, on a shortened horizon."""

import json

from evsim.app import run


def test_paper_figures_short(compose, tmp_path):
    cfg = compose("+experiment=paper_figures", "scenario.duration_h=4", "scenario.arrival_window_h=[0,2]",
                  "scenario.dwell_h=[1,2]", "scenario.n_sessions=8", "experiment.docs_dir=null",
                  "experiment.rho_sweep=[1.0]", "experiment.energy_scale_sweep=[1.0]",
                  "experiment.real_day.duration_h=8", "experiment.real_day.mechanisms=[uncontrolled,lagrangian_mpc]",
                  "output.progress=never")
    res = run(cfg, tmp_path)
    assert res.summary["experiment"] == "paper_figures"
    names = {p.name for p in (tmp_path / "figures").glob("*.png")}
    assert {"paper_fig1_no_storage.png", "paper_fig2_storage.png", "paper_fig3_net_power_soc.png",
            "paper_convergence.png", "real_day_prices.png"} <= names
    n = json.loads((tmp_path / "numbers.json").read_text())
    assert n["slots_over_limit_controlled"] == 0
    assert n["demand_minus_offer_max_kw_no_storage"] < 0.01
    assert n["max_load_gap_lagrangian_vs_centralised_kw"] < 1e-3
    assert set(n["real_day"]) == {"uncontrolled", "lagrangian_mpc"}
    doc = (tmp_path / "paper_reproduction.md").read_text()
    assert "Figure 1" in doc and "1/5" in doc
    for sub in ("uncontrolled_no_storage", "lagrangian_storage", "real_day_lagrangian_mpc"):
        assert (tmp_path / "runs" / sub / "summary.json").is_file()
