"""The paper reproduction (``python -m evsim +experiment=paper_figures``, docs/paper_reproduction.md).

It reproduces the paper's three figures on the paper scenario, measures the claims behind them
(with small sweeps over the parameters the paper leaves unstated), runs the real-time-pricing
extension on a real ACN-Data day with Dutch day-ahead prices, and writes the document
(``templates/paper_reproduction.md``), its figures and its numbers into the run directory; with
``experiment.docs_dir=docs`` (``make docs``) also into the repository's ``docs/``. Its run
directory is itself a complete run (the paper's base case with storage), so that
``evsim.analysis`` reads it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from omegaconf import DictConfig

from evsim.results import Results, atomic_write_bytes
from evsim.studies.common import SubRuns, compose_group, publish, render, sub_run

__all__ = ["page", "run"]


def _hours(s):
    return s["t_min"].to_numpy() / 60.0


def _fig_paper(no_storage_unc, no_storage, storage, out: Path, x_ref_kwh: float, dt_h: float) -> list[Path]:
    from evsim.plots import new_figure, save_figure, step_slots
    paths = []
    u, a, b = no_storage_unc.slots, no_storage.slots, storage.slots
    fig, axes = new_figure(3, 1, figsize=(8, 8), sharex=True)
    step_slots(axes[0], u, u["load_kw"], label="uncontrolled load")
    step_slots(axes[0], u, u["station_limit_kw"], ls=":", color="k", label="station limit")
    axes[0].set_ylabel("power [kW]")
    axes[0].legend(fontsize=8)
    step_slots(axes[1], a, a["load_kw"], lw=2.5, alpha=0.6, label="demand $\\sum p$")
    step_slots(axes[1], a, a["grid_kw"], ls="--", label="offer $P_l$")
    step_slots(axes[1], a, a["station_limit_kw"], ls=":", color="k")
    axes[1].set_ylabel("power [kW]")
    axes[1].legend(fontsize=8)
    step_slots(axes[2], a, a["price_c_per_kwh"], color="tab:red")
    axes[2].set_ylabel("price [c/kWh]")
    axes[2].set_xlabel("time [h from start]")
    axes[0].set_title("Fig. 1: case without storage (lagrangian_mpc)")
    for ax in axes:
        ax.grid(alpha=0.3)
    paths.append(save_figure(fig, out / "paper_fig1_no_storage.png"))

    fig, axes = new_figure(3, 1, figsize=(8, 8), sharex=True)
    step_slots(axes[0], a, a["load_kw"], label="demand, no storage")
    step_slots(axes[0], b, b["load_kw"], ls="--", label="demand, storage")
    step_slots(axes[0], b, b["grid_kw"], ls="-.", label="offer $P_l - P_s$, storage")
    axes[0].set_ylabel("power [kW]")
    axes[0].legend(fontsize=8)
    step_slots(axes[1], a, a["price_c_per_kwh"], label="price, no storage")
    step_slots(axes[1], b, b["price_c_per_kwh"], ls="--", label="price, storage")
    axes[1].set_ylabel("price [c/kWh]")
    axes[1].legend(fontsize=8)
    # the two cases nearly coincide at the paper's storage size: what storage changes, apart
    d_load = b["load_kw"].to_numpy() - a["load_kw"].to_numpy()
    d_price = b["price_c_per_kwh"].to_numpy() - a["price_c_per_kwh"].to_numpy()
    lines = step_slots(axes[2], b, d_load, color="tab:blue", label="demand [kW]")
    axes[2].set_ylabel("demand, storage\nminus none [kW]", color="tab:blue")
    axes[2].axhline(0, color="k", lw=0.6)
    tw = axes[2].twinx()
    lines += step_slots(tw, b, d_price, color="tab:red", ls="--", label="price [c/kWh]")
    tw.set_ylabel("price, storage\nminus none [c/kWh]", color="tab:red")
    for ax_, d in ((axes[2], d_load), (tw, d_price)):  # both axes centred on 0, so their zeros align
        lim = 1.1 * float(np.max(np.abs(d), initial=0.0)) or 1.0
        ax_.set_ylim(-lim, lim)
    axes[2].legend(handles=lines, fontsize=8, loc="upper left")
    axes[2].set_xlabel("time [h from start]")
    axes[0].set_title("Fig. 2: powers and price, with and without storage")
    for ax in axes:
        ax.grid(alpha=0.3)
    paths.append(save_figure(fig, out / "paper_fig2_storage.png"))

    fig, axes = new_figure(2, 1, figsize=(8, 6), sharex=True)
    step_slots(axes[0], b, b["grid_kw"], label="net grid power $P_l - P_s$")
    step_slots(axes[0], b, b["storage_kw"], label="storage power $P_s$ (> 0 discharges)")
    axes[0].set_ylabel("power [kW]")
    axes[0].legend(fontsize=8)
    axes[1].plot(_hours(b) + dt_h, b["storage_soc_kwh"], marker=".", label="state of charge (end of slot)")
    axes[1].axhline(x_ref_kwh, ls=":", color="k", label="$x_{ref}$")
    axes[1].legend(fontsize=8)
    axes[1].set_ylabel("storage state [kWh]")
    axes[1].set_xlabel("time [h from start]")
    axes[0].set_title("Fig. 3: net grid power and storage behaviour")
    for ax in axes:
        ax.grid(alpha=0.3)
    paths.append(save_figure(fig, out / "paper_fig3_net_power_soc.png"))
    return paths


INDIFFERENT = "lagrangian_mpc, time preference 0"


def _fig_real_day(runs: dict[str, Results], out: Path) -> list[Path]:
    from evsim.plots import STYLES, format_time_axis, new_figure, plot_sessions, save_figure, step_slots
    fig, axes = new_figure(3, 1, figsize=(8, 8), sharex=True)
    first = next(iter(runs.values())).slots
    step_slots(axes[0], first, first["b_c_per_kwh"], color="k")
    axes[0].set_ylabel("day-ahead price [c/kWh]")
    for name, r in runs.items():
        style = STYLES.get(name, {"color": "C2", "lw": 1.2})
        step_slots(axes[1], r.slots, r.slots["load_kw"], label=name, **style)
        step_slots(axes[2], r.slots, r.slots["price_c_per_kwh"], label=name, **style)
    step_slots(axes[1], first, first["station_limit_kw"], ls=":", color="k", label="station limit")
    axes[1].set_ylabel("station load [kW]")
    axes[1].legend(fontsize=8)
    axes[2].set_ylabel("station price [c/kWh]")
    format_time_axis(axes[2], first)
    axes[0].set_title("Real-time pricing on a real day: ACN Caltech sessions, NL day-ahead prices")
    for ax in axes:
        ax.grid(alpha=0.3)
    paths = [save_figure(fig, out / "real_day_prices.png")]
    fig, ax = new_figure(figsize=(5.5, 4.5))
    plot_sessions({name: r.sessions for name, r in runs.items()}, ax)
    ax.set_title("Real day: what each EV got against what it asked for", fontsize=10)
    paths.append(save_figure(fig, out / "real_day_sessions.png"))
    return paths



def _price_stats(r: Results) -> dict:
    s = r.slots
    busy = s["n_active"] > 0
    p = s.loc[busy, "price_c_per_kwh"].to_numpy()
    return {"mean": float(p.mean()), "std": float(p.std()), "min": float(p.min()), "max": float(p.max())}


def run(cfg: DictConfig, out: Path) -> Results:
    """The paper's figures and claims, with sweeps over what it leaves unstated, and a real day."""
    exp = cfg.experiment
    fig_dir = out / "figures"
    progress = SubRuns(cfg, 4 + len(exp.rho_sweep) + 3 * len(exp.energy_scale_sweep) + len(exp.real_day.mechanisms) + 1)
    runs = _base_cases(cfg, out, progress)
    figures = _fig_paper(runs["uncontrolled_no_storage"], runs["lagrangian_no_storage"], runs["lagrangian_storage"],
                         fig_dir, x_ref_kwh=float(cfg.scenario.storage.x_ref_kwh), dt_h=float(cfg.scenario.dt_h))
    figures.append(_fig_convergence(runs["lagrangian_storage"], fig_dir))
    numbers = _claims(runs)
    numbers["rho_sweep"] = _rho_sweep(cfg, out, progress, base_std=numbers["price_no_storage"]["std"])
    numbers["energy_sweep"] = _energy_sweep(cfg, out, progress)
    real_runs = _real_day_runs(cfg, out, progress)
    figures += _fig_real_day(real_runs, fig_dir)
    numbers["real_day"] = {m: _real_day_numbers(r) for m, r in real_runs.items()}

    numbers_json = (json.dumps(numbers, indent=2) + "\n").encode()
    atomic_write_bytes(out / "numbers.json", numbers_json)
    doc = page(numbers, cfg).encode()
    atomic_write_bytes(out / "paper_reproduction.md", doc)
    publish(exp.get("docs_dir"), {"paper_reproduction.md": doc, "paper_reproduction.json": numbers_json}, figures)
    headline = runs["lagrangian_storage"]
    headline.summary = {**headline.summary, "experiment": "paper_figures", "figures": [str(f) for f in figures]}
    headline.write(out)  # the study's own directory is a complete run (its headline case)
    return headline


def _base_cases(cfg: DictConfig, out: Path, progress: SubRuns) -> dict[str, Results]:
    """The paper's base case: uncontrolled and lagrangian_mpc without storage, lagrangian_mpc and
    centralised with it."""
    cases = {"uncontrolled_no_storage": ("uncontrolled", False), "lagrangian_no_storage": ("lagrangian_mpc", False),
             "lagrangian_storage": ("lagrangian_mpc", True), "centralised_storage": ("centralised", True)}
    return {name: sub_run(cfg, out, name, mech, {"scenario.storage.enabled": storage}, progress=progress)
            for name, (mech, storage) in cases.items()}


def _fig_convergence(r: Results, fig_dir: Path) -> Path:
    from evsim.plots import new_figure, plot_convergence, save_figure
    fig, ax = new_figure(figsize=(8, 3.6))
    plot_convergence(r.iterations, ax)
    fig.suptitle("price rounds per slot (paper scenario, storage, default rule)")
    return save_figure(fig, fig_dir / "paper_convergence.png")


def _claims(runs: dict[str, Results]) -> dict:
    """The numbers behind the paper's claims on its three figures."""
    unc, ns, st = runs["uncontrolled_no_storage"], runs["lagrangian_no_storage"], runs["lagrangian_storage"]
    a, b = ns.slots, st.slots
    numbers = {
        "peak_load_uncontrolled_kw": unc.summary["peak_load_kw"],
        "peak_load_controlled_kw": ns.summary["peak_load_kw"],
        "slots_over_limit_uncontrolled": unc.summary["slots_over_limit"],
        "slots_over_limit_controlled": ns.summary["slots_over_limit"],
        "station_limit_kw": float(a["station_limit_kw"].iloc[0]),
        "demand_minus_offer_max_kw_no_storage": float(np.abs(a["load_kw"] - a["grid_kw"]).max()),
        "price_no_storage": _price_stats(ns),
        "price_storage": _price_stats(st),
        "iterations_no_storage": {"median": ns.summary["iterations_median"], "max": ns.summary["iterations_max"]},
        "iterations_storage": {"median": st.summary["iterations_median"], "max": st.summary["iterations_max"]},
        "corr_price_offer_no_storage": float(np.corrcoef(a["price_c_per_kwh"], a["grid_kw"])[0, 1]),
        "corr_price_demand_storage": float(np.corrcoef(b["price_c_per_kwh"], b["load_kw"])[0, 1]),
        "corr_price_net_grid_storage": float(np.corrcoef(b["price_c_per_kwh"], b["grid_kw"])[0, 1]),
        "max_load_gap_lagrangian_vs_centralised_kw": float(np.abs(
            b["load_kw"] - runs["centralised_storage"].slots["load_kw"]).max()),
        "slots_not_converged": int(ns.summary["slots_not_converged"] + st.summary["slots_not_converged"]),
    }
    base_std = numbers["price_no_storage"]["std"]
    numbers["price_std_ratio_storage"] = numbers["price_storage"]["std"] / base_std if base_std > 0 else float("nan")
    return numbers


def _rho_sweep(cfg: DictConfig, out: Path, progress: SubRuns, base_std: float) -> list[dict]:
    """The storage penalty rate rho, which the paper does not state, against the price variation."""
    rows = []
    for rho in cfg.experiment.rho_sweep:
        r = sub_run(cfg, out, f"rho_{rho}", "lagrangian_mpc", {"scenario.storage.enabled": True,
                                                              "scenario.storage.rho": float(rho)}, progress=progress)
        ps = _price_stats(r)
        rows.append({"rho": float(rho), "price_std": ps["std"],
                     "price_std_ratio": ps["std"] / base_std if base_std > 0 else float("nan"),
                     "storage_throughput_kwh": r.summary["storage_throughput_kwh"],
                     "iterations_max": r.summary["iterations_max"],
                     "slots_not_converged": r.summary["slots_not_converged"]})
    return rows


def _energy_sweep(cfg: DictConfig, out: Path, progress: SubRuns) -> list[dict]:
    """The requests, which the paper does not state, scaled: peaks, unmet energy, price variation."""
    rows = []
    lo, hi = (float(x) for x in cfg.scenario.energy_kwh)
    for scale in cfg.experiment.energy_scale_sweep:
        rng = [lo * float(scale), hi * float(scale)]

        def case(name, mech, storage, scale=scale, rng=rng):
            return sub_run(cfg, out, f"energy_{scale}_{name}", mech,
                           {"scenario.storage.enabled": storage, "scenario.energy_kwh": rng}, progress=progress)
        unc, lag = case("uncontrolled", "uncontrolled", False), case("lagrangian", "lagrangian_mpc", False)
        lag_s = case("lagrangian_storage", "lagrangian_mpc", True)
        rows.append({"energy_kwh": rng, "peak_uncontrolled_kw": unc.summary["peak_load_kw"],
                     "peak_controlled_kw": lag.summary["peak_load_kw"], "unmet_kwh": lag.summary["energy_unmet_kwh"],
                     "price_std_no_storage": _price_stats(lag)["std"], "price_std_storage": _price_stats(lag_s)["std"]})
    return rows


def _real_day_runs(cfg: DictConfig, out: Path, progress: SubRuns) -> dict[str, Results]:
    """Real ACN-Data sessions of one day under a real day-ahead price, per mechanism."""
    rd = cfg.experiment.real_day
    overrides = [f"scenario.date='{rd.date}'", f"scenario.duration_h={float(rd.duration_h)}",
                 f"scenario.dso.price_series='{rd.price_series}'", f"scenario.dso.price_date='{rd.price_date}'",
                 f"scenario.dso.price_tz='{rd.price_tz}'"]
    day = compose_group("scenario", rd.scenario, overrides)
    runs = {mech: sub_run(cfg, out, f"real_day_{mech}", mech, scenario=day, progress=progress)
            for mech in rd.mechanisms}
    # what the ACN drivers' time preference costs in price response: the same day, drivers
    # indifferent to when they charge (the paper's drivers)
    indifferent = compose_group("scenario", rd.scenario, [*overrides, "scenario.ev.time_preference_c_per_kwh_h=0"])
    runs[INDIFFERENT] = sub_run(cfg, out, "real_day_lagrangian_mpc_tp0", "lagrangian_mpc", scenario=indifferent,
                                progress=progress)
    return runs


def _real_day_numbers(r: Results) -> dict:
    s = r.summary
    return {"peak_load_kw": s["peak_load_kw"], "energy_delivered_kwh": s["energy_delivered_kwh"],
            "energy_unmet_kwh": s["energy_unmet_kwh"], "drivers_paid_eur": s["drivers_paid_eur"],
            "price_mean_c_per_kwh": s["price_mean_c_per_kwh"], "sessions": s["sessions_arrived"],
            "corr_load_day_ahead": float(np.corrcoef(r.slots["load_kw"], r.slots["b_c_per_kwh"])[0, 1])
            if r.slots["load_kw"].std() > 0 else float("nan")}


def _holds(cond: bool) -> str:
    return "holds" if cond else "does not hold"


def page(n: dict, cfg: DictConfig) -> str:
    """``templates/paper_reproduction.md`` filled with the numbers (a function of the numbers and
    the preset alone, so that a committed page can be checked against its committed numbers);
    tables' rows are built here."""
    best = min(n["rho_sweep"], key=lambda r: r["price_std_ratio"])
    rho_rows = "\n".join(f"| {r['rho']:g} | {r['price_std']:.3f} | {r['price_std_ratio']:.2f} | "
                         f"{r['storage_throughput_kwh']:.1f} | {r['iterations_max']} | {r['slots_not_converged']} |"
                         for r in n["rho_sweep"])
    en_rows = "\n".join(f"| {e['energy_kwh'][0]:g}-{e['energy_kwh'][1]:g} | {e['peak_uncontrolled_kw']:.1f} | "
                        f"{e['peak_controlled_kw']:.1f} | {e['unmet_kwh']:.1f} | {e['price_std_no_storage']:.2f} | "
                        f"{e['price_std_storage']:.2f} |" for e in n["energy_sweep"])
    rd_rows = "\n".join(f"| {m} | {v['sessions']} | {v['peak_load_kw']:.1f} | {v['energy_delivered_kwh']:.1f} | "
                        f"{v['energy_unmet_kwh']:.1f} | {v['price_mean_c_per_kwh']:.2f} | "
                        f"{v['drivers_paid_eur']:.2f} | {v['corr_load_day_ahead']:.2f} |"
                        for m, v in n["real_day"].items())
    s = cfg.scenario
    tp = float(compose_group("scenario", cfg.experiment.real_day.scenario, []).ev.time_preference_c_per_kwh_h)
    return render("paper_reproduction.md", n=n, s=s, rd=cfg.experiment.real_day, seed=cfg.seed, tp=tp, tp3=3 * tp,
                  n_slots=round(s.duration_h / s.dt_h), slot_min=s.dt_h * 60,
                  pn=n["price_no_storage"], ps=n["price_storage"], best=best,
                  rho_rows=rho_rows, en_rows=en_rows, rd_rows=rd_rows,
                  demand_matches_offer=_holds(n["demand_minus_offer_max_kw_no_storage"] < 0.01),
                  price_follows_offer=_holds(n["corr_price_offer_no_storage"] > 0.9),
                  one_fifth_holds=_holds(n["price_std_ratio_storage"] <= 0.3),
                  one_fifth_reached="reached" if best["price_std_ratio"] <= 0.3 else "not reached")
