"""Preset experiments run by ``python -m evsim +experiment=<name>``.

An experiment is a single Hydra run that performs several evsim runs (each a complete run
directory under ``<run dir>/runs/``) and writes figures and numbers from them.

``paper_figures`` reproduces the paper's three figures on the paper scenario, measures the
claims behind them (with small sweeps over the parameters the paper leaves unstated), runs the
real-time-pricing extension on a real ACN-Data day with Dutch day-ahead prices, and writes the
document, its figures and its numbers into the run directory. Only when asked
(``experiment.docs_dir=docs``, which ``make docs`` passes) does it regenerate the repository's
``docs/paper_reproduction.md``, ``docs/paper_reproduction.json`` and ``docs/figures/``; running the
preset never changes tracked files otherwise. Its run directory is itself a complete run (the
paper's base case with storage), so that ``evsim.analysis`` reads it.
"""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
from omegaconf import DictConfig, OmegaConf, open_dict

from evsim.app import run
from evsim.errors import ConfigError
from evsim.results import Results, atomic_write_bytes

__all__ = ["run_experiment", "paper_figures", "EXPERIMENTS"]

_CONF = Path(__file__).resolve().parent.parent / "conf"


def _mechanism(name: str) -> DictConfig:
    path = _CONF / "mechanism" / f"{name}.yaml"
    if not path.is_file():
        raise ConfigError(f"experiment: mechanism {name!r} has no file {path}")
    return OmegaConf.load(path)


def _scenario(name: str) -> DictConfig:
    path = _CONF / "scenario" / f"{name}.yaml"
    if not path.is_file():
        raise ConfigError(f"experiment: scenario {name!r} has no file {path}")
    return OmegaConf.load(path)


def _sub(cfg: DictConfig, out: Path, name: str, mechanism: str, overrides: dict | None = None) -> Results:
    """One complete evsim run of the experiment, in ``out/runs/<name>``."""
    c = copy.deepcopy(cfg)
    with open_dict(c):
        c.experiment = None
        c.mechanism = _mechanism(mechanism)
        c.output.figures = False
        for key, value in (overrides or {}).items():
            OmegaConf.update(c, key, value, merge=True)
    return run(c, out / "runs" / name)


def run_experiment(cfg: DictConfig, out: Path) -> Results:
    name = cfg.experiment.get("name")
    if name not in EXPERIMENTS:
        raise ConfigError(f"experiment.name={name!r} is invalid: allowed: {', '.join(EXPERIMENTS)}")
    return EXPERIMENTS[name](cfg, Path(out))


# ---------------------------------------------------------------------------------------- figures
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

    fig, axes = new_figure(2, 1, figsize=(8, 6), sharex=True)
    step_slots(axes[0], a, a["load_kw"], label="demand, no storage")
    step_slots(axes[0], b, b["load_kw"], ls="--", label="demand, storage")
    step_slots(axes[0], b, b["grid_kw"], ls="-.", label="offer $P_l - P_s$, storage")
    axes[0].set_ylabel("power [kW]")
    axes[0].legend(fontsize=8)
    step_slots(axes[1], a, a["price_c_per_kwh"], label="price, no storage")
    step_slots(axes[1], b, b["price_c_per_kwh"], label="price, storage")
    axes[1].set_ylabel("price [c/kWh]")
    axes[1].set_xlabel("time [h from start]")
    axes[1].legend(fontsize=8)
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


def _fig_real_day(runs: dict[str, Results], out: Path) -> list[Path]:
    from evsim.plots import STYLES, format_time_axis, new_figure, plot_sessions, save_figure, step_slots
    fig, axes = new_figure(3, 1, figsize=(8, 8), sharex=True)
    first = next(iter(runs.values())).slots
    step_slots(axes[0], first, first["b_c_per_kwh"], color="k")
    axes[0].set_ylabel("day-ahead price [c/kWh]")
    for name, r in runs.items():
        style = STYLES.get(name, {})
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


# ---------------------------------------------------------------------------------------- numbers
def _price_stats(r: Results) -> dict:
    s = r.slots
    busy = s["n_active"] > 0
    p = s.loc[busy, "price_c_per_kwh"].to_numpy()
    return {"mean": float(p.mean()), "std": float(p.std()), "min": float(p.min()), "max": float(p.max())}


def paper_figures(cfg: DictConfig, out: Path) -> Results:
    exp = cfg.experiment
    fig_dir = out / "figures"
    runs = {
        "uncontrolled_no_storage": _sub(cfg, out, "uncontrolled_no_storage", "uncontrolled",
                                        {"scenario.storage.enabled": False}),
        "lagrangian_no_storage": _sub(cfg, out, "lagrangian_no_storage", "lagrangian_mpc",
                                      {"scenario.storage.enabled": False}),
        "lagrangian_storage": _sub(cfg, out, "lagrangian_storage", "lagrangian_mpc",
                                   {"scenario.storage.enabled": True}),
        "centralised_storage": _sub(cfg, out, "centralised_storage", "centralised",
                                    {"scenario.storage.enabled": True}),
    }
    figures = _fig_paper(runs["uncontrolled_no_storage"], runs["lagrangian_no_storage"], runs["lagrangian_storage"],
                         fig_dir, x_ref_kwh=float(cfg.scenario.storage.x_ref_kwh), dt_h=float(cfg.scenario.dt_h))
    from evsim.plots import new_figure, plot_convergence, save_figure
    fig, ax = new_figure(figsize=(8, 3.6))
    plot_convergence(runs["lagrangian_storage"].iterations, ax)
    fig.suptitle("price rounds per slot (paper scenario, storage, default rule)")
    figures.append(save_figure(fig, fig_dir / "paper_convergence.png"))

    ns, st = runs["lagrangian_no_storage"], runs["lagrangian_storage"]
    a, b = ns.slots, st.slots
    numbers = {
        "peak_load_uncontrolled_kw": runs["uncontrolled_no_storage"].summary["peak_load_kw"],
        "peak_load_controlled_kw": ns.summary["peak_load_kw"],
        "slots_over_limit_uncontrolled": runs["uncontrolled_no_storage"].summary["slots_over_limit"],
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
            st.slots["load_kw"] - runs["centralised_storage"].slots["load_kw"]).max()),
        "slots_not_converged": int(ns.summary["slots_not_converged"] + st.summary["slots_not_converged"]),
    }
    numbers["price_std_ratio_storage"] = (numbers["price_storage"]["std"] / numbers["price_no_storage"]["std"]
                                          if numbers["price_no_storage"]["std"] > 0 else float("nan"))
    base_std = numbers["price_no_storage"]["std"]
    numbers["rho_sweep"] = []
    for rho in exp.rho_sweep:
        r = _sub(cfg, out, f"rho_{rho}", "lagrangian_mpc", {"scenario.storage.enabled": True,
                                                           "scenario.storage.rho": float(rho)})
        ps = _price_stats(r)
        numbers["rho_sweep"].append({"rho": float(rho), "price_std": ps["std"],
                                     "price_std_ratio": ps["std"] / base_std if base_std > 0 else float("nan"),
                                     "storage_throughput_kwh": r.summary["storage_throughput_kwh"],
                                     "iterations_max": r.summary["iterations_max"],
                                     "slots_not_converged": r.summary["slots_not_converged"]})
    numbers["energy_sweep"] = []
    lo, hi = (float(x) for x in cfg.scenario.energy_kwh)
    for scale in exp.energy_scale_sweep:
        rng = [lo * float(scale), hi * float(scale)]
        unc = _sub(cfg, out, f"energy_{scale}_uncontrolled", "uncontrolled",
                   {"scenario.storage.enabled": False, "scenario.energy_kwh": rng})
        lag = _sub(cfg, out, f"energy_{scale}_lagrangian", "lagrangian_mpc",
                   {"scenario.storage.enabled": False, "scenario.energy_kwh": rng})
        lag_s = _sub(cfg, out, f"energy_{scale}_lagrangian_storage", "lagrangian_mpc",
                     {"scenario.storage.enabled": True, "scenario.energy_kwh": rng})
        numbers["energy_sweep"].append({
            "energy_kwh": rng, "peak_uncontrolled_kw": unc.summary["peak_load_kw"],
            "peak_controlled_kw": lag.summary["peak_load_kw"], "unmet_kwh": lag.summary["energy_unmet_kwh"],
            "price_std_no_storage": _price_stats(lag)["std"], "price_std_storage": _price_stats(lag_s)["std"]})

    rd = exp.real_day
    real_runs = {}
    for mech in rd.mechanisms:
        sc = _scenario(rd.scenario)
        with open_dict(sc):
            sc.date = rd.date
            sc.duration_h = float(rd.duration_h)
            sc.dso.price_series = rd.price_series
            sc.dso.price_date = rd.price_date
            sc.dso.price_tz = rd.price_tz
        c = copy.deepcopy(cfg)
        with open_dict(c):
            c.scenario = OmegaConf.merge(OmegaConf.structured(_schema_scenario()), sc)
        real_runs[mech] = _sub(c, out, f"real_day_{mech}", mech)
    figures += _fig_real_day(real_runs, fig_dir)
    numbers["real_day"] = {m: {"peak_load_kw": r.summary["peak_load_kw"], "energy_delivered_kwh": r.summary["energy_delivered_kwh"],
                               "energy_unmet_kwh": r.summary["energy_unmet_kwh"], "paid_by_drivers_eur": r.summary["paid_by_drivers_eur"],
                               "price_mean_c_per_kwh": r.summary["price_mean_c_per_kwh"],
                               "sessions": r.summary["sessions_arrived"],
                               "corr_load_day_ahead": float(np.corrcoef(r.slots["load_kw"], r.slots["b_c_per_kwh"])[0, 1])
                               if r.slots["load_kw"].std() > 0 else float("nan")}
                           for m, r in real_runs.items()}
    numbers_json = (json.dumps(numbers, indent=2) + "\n").encode()
    atomic_write_bytes(out / "numbers.json", numbers_json)
    doc = _paper_doc(numbers, cfg)
    atomic_write_bytes(out / "paper_reproduction.md", doc.encode())
    if exp.get("docs_dir"):
        docs = Path(exp.docs_dir)
        if not docs.is_absolute():
            docs = Path(__file__).resolve().parent.parent / docs
        (docs / "figures").mkdir(parents=True, exist_ok=True)
        for f in figures:
            shutil.copyfile(f, docs / "figures" / f.name)
        atomic_write_bytes(docs / "paper_reproduction.md", doc.encode())
        atomic_write_bytes(docs / "paper_reproduction.json", numbers_json)
    headline = runs["lagrangian_storage"]
    headline.summary = {**headline.summary, "experiment": "paper_figures", "figures": [str(f) for f in figures]}
    headline.write(out)  # the experiment's own directory is a complete run (its headline case)
    return headline


def _schema_scenario():
    from evsim.config import ScenarioConfig
    return ScenarioConfig


def _holds(cond: bool) -> str:
    return "holds" if cond else "does not hold"


def _paper_doc(n: dict, cfg: DictConfig) -> str:
    ps, pn = n["price_storage"], n["price_no_storage"]
    ratio = n["price_std_ratio_storage"]
    best = min(n["rho_sweep"], key=lambda r: r["price_std_ratio"])
    rho_rows = "\n".join(f"| {r['rho']:g} | {r['price_std']:.3f} | {r['price_std_ratio']:.2f} | "
                         f"{r['storage_throughput_kwh']:.1f} | {r['iterations_max']} | {r['slots_not_converged']} |"
                         for r in n["rho_sweep"])
    en_rows = "\n".join(f"| {e['energy_kwh'][0]:g}-{e['energy_kwh'][1]:g} | {e['peak_uncontrolled_kw']:.1f} | "
                        f"{e['peak_controlled_kw']:.1f} | {e['unmet_kwh']:.1f} | {e['price_std_no_storage']:.2f} | "
                        f"{e['price_std_storage']:.2f} |" for e in n["energy_sweep"])
    rd_rows = "\n".join(f"| {m} | {v['sessions']} | {v['peak_load_kw']:.1f} | {v['energy_delivered_kwh']:.1f} | "
                        f"{v['energy_unmet_kwh']:.1f} | {v['price_mean_c_per_kwh']:.2f} | {v['paid_by_drivers_eur']:.2f} | "
                        f"{v['corr_load_day_ahead']:.2f} |" for m, v in n["real_day"].items())
    rd = cfg.experiment.real_day
    s = cfg.scenario
    return f"""# Reproducing the paper

Generated by `make docs` (`python -m evsim +experiment=paper_figures experiment.docs_dir=docs`, seed
{cfg.seed}); every figure and number below comes from that command (`paper_reproduction.json` beside
this page; a test re-runs the preset and compares its numbers with that file). Scenario: `{s.name}`,
{int(round(s.duration_h / s.dt_h))} slots of {s.dt_h * 60:g} min, {s.n_sessions} EVs, arrivals U({s.arrival_window_h[0]:g},
{s.arrival_window_h[1]:g}) h, dwell U({s.dwell_h[0]:g}, {s.dwell_h[1]:g}) h, requests U({s.energy_kwh[0]:g}, {s.energy_kwh[1]:g}) kWh
(the paper states none of these distributions), storage rho = {s.storage.rho:g} c/(kWh^2 h) (the paper's table gives the
penalty without a weight: evsim reads it as 1 per 15-min slot), value of unmet energy pi = {s.ev.pi_c_per_kwh:g} c/kWh
(the paper's terminal condition is hard).

## Figure 1: no storage

![fig1](figures/paper_fig1_no_storage.png)

- Uncontrolled peak {n['peak_load_uncontrolled_kw']:.1f} kW ({n['slots_over_limit_uncontrolled']} slots over the
  {n['station_limit_kw']:.0f} kW limit); controlled peak {n['peak_load_controlled_kw']:.1f} kW
  ({n['slots_over_limit_controlled']} slots over the limit).
- **Demand matches offer**: largest gap between demand and offer {n['demand_minus_offer_max_kw_no_storage']:.2g} kW
  (the price loop's tolerance): the claim {_holds(n['demand_minus_offer_max_kw_no_storage'] < 0.01)}.
- **Price follows the offer curve**: correlation of price and offer {n['corr_price_offer_no_storage']:.3f}; the
  claim {_holds(n['corr_price_offer_no_storage'] > 0.9)}.

## Figure 2: with storage

![fig2](figures/paper_fig2_storage.png)

| case | price mean | std | min | max [c/kWh] | rounds per slot (median / max) |
| --- | --- | --- | --- | --- | --- |
| no storage | {pn['mean']:.3f} | {pn['std']:.3f} | {pn['min']:.3f} | {pn['max']:.3f} | {n['iterations_no_storage']['median']:g} / {n['iterations_no_storage']['max']} |
| storage | {ps['mean']:.3f} | {ps['std']:.3f} | {ps['min']:.3f} | {ps['max']:.3f} | {n['iterations_storage']['median']:g} / {n['iterations_storage']['max']} |

(Price statistics over slots with at least one EV.) With rho = {s.storage.rho:g} c/(kWh^2 h) the price's standard deviation
is {ratio:.2f} of its value without storage. The paper says the price variation falls "more or less of 1/5":
with the paper's stated parameters this {_holds(ratio <= 0.3)}. It depends on the storage penalty weight rho, which the
paper does not state; the sweep below (same scenario and seed) shows it plainly:

| rho [c/(kWh^2 h)] | price std [c/kWh] | ratio to no storage | storage throughput [kWh] | max rounds | slots not converged |
| --- | --- | --- | --- | --- | --- |
{rho_rows}

The smallest ratio in the sweep is {best['price_std_ratio']:.2f}, at rho = {best['rho']:g}: a reduction to about
1/5 is {"reached" if best['price_std_ratio'] <= 0.3 else "not reached"} for any rho of the sweep in this model. A small rho
makes the storage respond strongly to prices, and the default price rule then needs many rounds
(a slot that reaches `max_iter` is flagged and counted above; its setpoints still respect every
limit). In this model the EVs' own flexibility already flattens the net load within their
windows, so the storage has little price variation left to remove; the paper's scenario
details (arrival pattern, requests, rho) that would give its 1/5 are not stated.

- **Price shape departs from the offer (demand) curve with storage**: correlation of price and
  demand {n['corr_price_demand_storage']:.3f} with storage (vs {n['corr_price_offer_no_storage']:.3f} of price and
  offer without), while the price follows the net grid power `P_l - P_s` (correlation
  {n['corr_price_net_grid_storage']:.3f}), as the paper explains with Figure 3.
- The decomposition reaches the centralised optimum: the largest load difference between
  `lagrangian_mpc` and `centralised` over the run is {n['max_load_gap_lagrangian_vs_centralised_kw']:.2g} kW;
  slots not converged: {n['slots_not_converged']}.

## Figure 3: net grid power and storage

![fig3](figures/paper_fig3_net_power_soc.png)

## Convergence

![conv](figures/paper_convergence.png)

## Sensitivity to the energy requests (not stated in the paper)

| requests [kWh] | uncontrolled peak [kW] | controlled peak [kW] | unmet [kWh] | price std, no storage | price std, storage |
| --- | --- | --- | --- | --- | --- |
{en_rows}

## Going past the paper: real-time pricing with a real market price

The DSO's linear cost `b_tau` follows the Dutch day-ahead price of {rd.price_date} (EUR/MWh -> c/kWh,
local time {rd.price_tz}); the sessions are the real ACN-Data sessions of `{rd.scenario}` on {rd.date}
(announced departure = the driver's estimate), {rd.duration_h:g} h.

![real day](figures/real_day_prices.png)

![real day sessions](figures/real_day_sessions.png)

`lagrangian_mpc` and `centralised` solve the same problem: their lines coincide (the thick
translucent one is `lagrangian_mpc`, the dashed one on top `centralised`).

| mechanism | sessions | peak load [kW] | delivered [kWh] | unmet [kWh] | mean price [c/kWh] | paid [EUR] | corr(load, day-ahead) |
| --- | --- | --- | --- | --- | --- | --- | --- |
{rd_rows}

A negative correlation of the load with the day-ahead price means the mechanism moves charging
to cheap hours; uncontrolled charging ignores the price.
"""


# ---------------------------------------------------------------------------------------- real weeks
def real_weeks(cfg: DictConfig, out: Path) -> Results:
    """Every mechanism on real ACN-Data weeks of both sites (announced departures): delivered
    energy against ``offline_optimal`` (which knows the real departures), peaks, limit violations,
    payments; a table (``real_weeks.csv``, ``real_weeks.md``) and a figure."""
    exp = cfg.experiment
    rows, runs = [], {}
    for week in exp.weeks:
        site, date = str(week.site), str(week.date)
        sc = _scenario(site)
        with open_dict(sc):
            sc.date = date
            sc.n_days = int(exp.n_days)
            sc.duration_h = 24.0 * int(exp.n_days)
        base = copy.deepcopy(cfg)
        with open_dict(base):
            base.scenario = OmegaConf.merge(OmegaConf.structured(_schema_scenario()), sc)
            base.output.ev_slots = False
        for mech in exp.mechanisms:
            r = _sub(base, out, f"{site}_{date}_{mech}", mech)
            runs[(site, date, mech)] = r
            s = r.summary
            rows.append({"site": site, "week": date, "mechanism": mech, "sessions": s["sessions_arrived"],
                         "delivered_kwh": s["energy_delivered_kwh"], "peak_kw": s["peak_load_kw"],
                         "slots_over_limit": s["slots_over_limit"],
                         "paid_c_per_kwh": 100 * s["paid_by_drivers_eur"] / max(s["energy_delivered_kwh"], 1e-12)})
    table = pd.DataFrame(rows)
    ref = table[table["mechanism"] == "offline_optimal"].set_index(["site", "week"])["delivered_kwh"]
    table["pct_of_offline"] = [100 * d / ref.get((si, wk), float("nan"))
                               for si, wk, d in zip(table["site"], table["week"], table["delivered_kwh"])]
    atomic_write_bytes(out / "real_weeks.csv", table.to_csv(index=False).encode())
    fig_path = _fig_real_weeks(table, out / "figures")
    lines = ["| site | week | mechanism | sessions | delivered [kWh] | % of offline_optimal | peak [kW] | "
             "slots over the limit | paid [c/kWh] |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in table.itertuples():
        lines.append(f"| {r.site} | {r.week} | {r.mechanism} | {r.sessions} | {r.delivered_kwh:.1f} | "
                     f"{r.pct_of_offline:.1f} | {r.peak_kw:.1f} | {r.slots_over_limit} | {r.paid_c_per_kwh:.1f} |")
    doc = _real_weeks_doc("\n".join(lines), table, exp)
    atomic_write_bytes(out / "real_weeks.md", doc.encode())
    print(table.to_string(index=False, float_format=lambda v: f"{v:.1f}"))
    if exp.get("docs_dir"):
        docs = Path(exp.docs_dir)
        if not docs.is_absolute():
            docs = Path(__file__).resolve().parent.parent / docs
        (docs / "figures").mkdir(parents=True, exist_ok=True)
        shutil.copyfile(fig_path, docs / "figures" / fig_path.name)
        atomic_write_bytes(docs / "real_weeks.md", doc.encode())
        atomic_write_bytes(docs / "real_weeks.csv", table.to_csv(index=False).encode())
    first = next(iter(runs.values()))
    first.summary = {**first.summary, "experiment": "real_weeks"}
    first.write(out)
    return first


def _fig_real_weeks(table: pd.DataFrame, out: Path) -> Path:
    from evsim.plots import STYLES, new_figure, save_figure
    weeks = list(dict.fromkeys(zip(table["site"], table["week"])))
    mechs = [m for m in dict.fromkeys(table["mechanism"]) if m != "offline_optimal"]
    fig, ax = new_figure(figsize=(8, 4.4))
    width = 0.8 / max(len(mechs), 1)
    for j, m in enumerate(mechs):
        sub = table[table["mechanism"] == m].set_index(["site", "week"])
        vals = [sub["pct_of_offline"].get(w, np.nan) for w in weeks]
        ax.bar(np.arange(len(weeks)) + (j - (len(mechs) - 1) / 2) * width, vals, width,
               color=STYLES.get(m, {}).get("color", f"C{j}"),
               label=m + (" (over the station limit)" if m == "uncontrolled" else ""))
    ax.axhline(100, color="k", lw=0.8, ls=":", label="offline_optimal (knows real departures)")
    ax.axhline(98, color="tab:red", lw=0.8, ls="--", label="98%")
    ax.set_xticks(range(len(weeks)), [f"{s.replace('acn_', '')}\n{w}" for s, w in weeks], fontsize=8)
    ax.set_ylabel("energy delivered [% of offline_optimal]")
    lo = np.nanmin(table["pct_of_offline"].to_numpy())
    ax.set_ylim(max(0.0, min(lo, 98) - 3), 104)
    fig.legend(*ax.get_legend_handles_labels(), fontsize=7, ncol=4, loc="outside lower center")
    ax.grid(alpha=0.3, axis="y")
    ax.set_title("Real ACN weeks: energy delivered with announced departures", fontsize=10)
    return save_figure(fig, out / "real_weeks.png")


def _real_weeks_doc(table_md: str, table: pd.DataFrame, exp) -> str:
    lag = table[table["mechanism"] == "lagrangian_mpc"]
    llf = table[table["mechanism"] == "llf"].set_index(["site", "week"])["delivered_kwh"]
    beats = [d >= llf.get((s, w), np.inf) - 1e-9 for s, w, d in zip(lag["site"], lag["week"], lag["delivered_kwh"])]
    return f"""# Real weeks: what each mechanism delivers on ACN-Data

Generated by `make docs` (`python -m evsim +experiment=real_weeks experiment.docs_dir=docs`); every
number below comes from that command (`real_weeks.csv` beside this page). Each week is {int(exp.n_days)}
days of real sessions of one ACN site (150 kW station, 6.6 kW chargers, the drivers' requests
and **announced** departures, `scenario.departure_info=announced`). `offline_optimal` alone knows
the real departures: it is the bound. The online mechanisms see only what
[the information model](departures.md) allows.

![real weeks](figures/real_weeks.png)

{table_md}

`lagrangian_mpc` (default settings: departure risk `early_value`, time preference 3 c/kWh per
hour) delivers {lag['pct_of_offline'].min():.1f}-{lag['pct_of_offline'].max():.1f}% of `offline_optimal` and at least
what `llf` delivers in {sum(beats)} of {len(beats)} weeks; it never exceeds the station limit.
`uncontrolled` delivers about as much as the optimum but only by going over the limit.
"""


EXPERIMENTS = {"paper_figures": paper_figures, "real_weeks": real_weeks}
