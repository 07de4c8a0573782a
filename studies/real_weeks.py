"""Every mechanism on real ACN-Data weeks (``python -m evsim +experiment=real_weeks``, docs/real_weeks.md).

Each week of each site runs under every mechanism with announced departures; the table
(``real_weeks.csv``), the figure and the document (``templates/real_weeks.md``) go into the run
directory, and with ``experiment.docs_dir=docs`` (``make docs``) into the repository's ``docs/``.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pandas as pd
from omegaconf import DictConfig, open_dict

from evsim.errors import ConfigError
from evsim.results import Results
from evsim.studies.common import SubRun, SubRuns, compose_group, finish, markdown_table, n_jobs, render, sub_runs

__all__ = ["page", "run", "scenario_settings"]

TOLD = {"actual_departures": "the real departures", "actual_requests": "the energy each session takes",
        "known_arrivals": "the sessions still to come"}


def run(cfg: DictConfig, out: Path) -> Results:
    """Every mechanism on real ACN-Data weeks of both sites (announced departures): delivered
    energy against ``offline_optimal`` (which knows the real departures), peaks, limit violations,
    payments; a table (``real_weeks.csv``, ``real_weeks.md``) and a figure."""
    exp = cfg.experiment
    missing = [m for m in ("offline_optimal", "lagrangian_mpc", "llf") if m not in exp.mechanisms]
    if missing:
        raise ConfigError(f"experiment.mechanisms={list(exp.mechanisms)} is invalid: the page compares "
                          f"lagrangian_mpc and llf with offline_optimal; add {', '.join(missing)}")
    told = list(exp.get("information", []))  # lagrangian_mpc told more: information=...
    base = copy.deepcopy(cfg)
    with open_dict(base):
        base.output.ev_slots = False
    keys, jobs = [], []
    for week in exp.weeks:
        site, date = str(week.site), str(week.date)
        scenario = _week_scenario(exp, site, date)
        each = [(m, "perfect foresight" if m == "offline_optimal" else "announced", {}) for m in exp.mechanisms]
        each += [("lagrangian_mpc", info, {"information": compose_group("information", info)}) for info in told]
        for mech, info, over in each:
            keys.append((site, date, mech, info))
            jobs.append(SubRun(f"{site}_{date}_{mech}" + (f"_{info}" if over else ""), mech, over, scenario))
    done = sub_runs(base, out, jobs, SubRuns(cfg, len(jobs)), n_jobs=n_jobs(exp.get("n_jobs")))
    runs = {key: done[job.name] for key, job in zip(keys, jobs, strict=True)}
    rows = []
    for (site, date, mech, info), r in runs.items():
        s = r.summary
        rows.append({"site": site, "week": date, "mechanism": mech, "information": info,
                     "sessions": s["sessions_arrived"],
                     "delivered_kwh": s["energy_delivered_kwh"], "peak_kw": s["peak_load_kw"],
                     "slots_over_limit": s["slots_over_limit"],
                     "paid_c_per_kwh": 100 * s["drivers_paid_eur"] / max(s["energy_delivered_kwh"], 1e-12)})
    table = pd.DataFrame(rows)
    ref = table[table["mechanism"] == "offline_optimal"].set_index(["site", "week"])["delivered_kwh"]
    table["pct_of_offline"] = [100 * d / ref.get((si, wk), float("nan"))
                               for si, wk, d in zip(table["site"], table["week"], table["delivered_kwh"], strict=True)]
    fig_path = _fig_real_weeks(table, out / "figures")
    files = {"real_weeks.md": page(table, exp).encode(), "real_weeks.csv": table.to_csv(index=False).encode()}
    return finish(cfg, out, "real_weeks", table, files, [fig_path], next(iter(runs.values())))


def _fig_real_weeks(table: pd.DataFrame, out: Path) -> Path:
    """Per week, each mechanism's shortfall against offline_optimal [% of its energy], from 0."""
    from evsim.plots import STYLES, new_figure, save_figure
    weeks = list(dict.fromkeys(zip(table["site"], table["week"], strict=True)))
    table = table[table["information"] == "announced"]  # the mechanisms as the market is told
    mechs = list(dict.fromkeys(table["mechanism"]))
    fig, ax = new_figure(figsize=(8, 4.4))
    width = 0.8 / max(len(mechs), 1)
    for j, m in enumerate(mechs):
        sub = table[table["mechanism"] == m].set_index(["site", "week"])
        vals = [100.0 - sub["pct_of_offline"].get(w, np.nan) for w in weeks]
        ax.bar(np.arange(len(weeks)) + (j - (len(mechs) - 1) / 2) * width, vals, width,
               color=STYLES.get(m, {}).get("color", f"C{j}"),
               label=m + (" (over the station limit)" if m == "uncontrolled" else ""))
    ax.axhline(0, color="k", lw=0.8)
    ax.axhline(2, color="tab:red", lw=0.8, ls="--", label="2 % short (98 % of offline_optimal)")
    ax.set_xticks(range(len(weeks)), [f"{s.replace('acn_', '')}\n{w}" for s, w in weeks], fontsize=8)
    ax.set_ylabel("energy short of offline_optimal\n[% of what it delivers]")
    fig.legend(*ax.get_legend_handles_labels(), fontsize=7, ncol=4, loc="outside lower center")
    ax.grid(alpha=0.3, axis="y")
    ax.set_title("Real ACN weeks, announced departures: energy short of offline_optimal "
                 "(which knows the real departures)", fontsize=9)
    return save_figure(fig, out / "real_weeks.png")


def _week_scenario(exp, site: str, date: str) -> DictConfig:
    n_days = int(exp.n_days)
    return compose_group("scenario", site, [f"scenario.date='{date}'", f"scenario.n_days={n_days}",
                                            f"scenario.duration_h={24.0 * n_days}"])


def scenario_settings(exp) -> set[tuple[float, float, str]]:
    """The weeks' scenarios' time preferences, utility weights and departure keys."""
    out = set()
    for week in exp.weeks:
        sc = _week_scenario(exp, str(week.site), str(week.date))
        out.add((float(sc.ev.time_preference_c_per_kwh_h), float(sc.ev.w), str(sc.get("departure_key", "none"))))
    return out


def page(table: pd.DataFrame, exp) -> str:
    """The page (``templates/real_weeks.md``) of a table of the study: a function of the table
    and the preset alone, so that a committed page can be checked against its committed table."""
    md = markdown_table(["site", "week", "mechanism", "information", "sessions", "delivered [kWh]",
                         "% of offline_optimal", "peak [kW]", "slots over the limit", "paid [c/kWh]"],
                        [[r.site, r.week, r.mechanism, r.information, str(r.sessions), f"{r.delivered_kwh:.1f}",
                          f"{r.pct_of_offline:.1f}", f"{r.peak_kw:.1f}", str(r.slots_over_limit),
                          f"{r.paid_c_per_kwh:.1f}"] for r in table.itertuples()])
    return _document(md, table, exp, scenario_settings(exp))


def _document(table_md: str, table: pd.DataFrame, exp, settings: set) -> str:
    """``templates/real_weeks.md`` filled with the table and what it shows (``settings``: the
    scenarios' time preferences, utility weights and departure keys)."""
    online = table["information"] == "announced"
    lag = table[online & (table["mechanism"] == "lagrangian_mpc")]
    llf = table[online & (table["mechanism"] == "llf")].set_index(["site", "week"])["delivered_kwh"]
    told = []
    for info in dict.fromkeys(table.loc[~online & (table["mechanism"] == "lagrangian_mpc"), "information"]):
        pct = table.loc[table["information"] == info, "pct_of_offline"]
        told.append(f"with `information={info}` ({TOLD.get(info, info)}) `lagrangian_mpc` delivers "
                    f"{pct.min():.1f}-{pct.max():.1f}%")
    told_text = ("Told more than the market knows, " + "; ".join(told) + " (the rows marked so; the figure shows "
                 "the mechanisms as the market is told).") if told else ""
    margin = np.array([d - llf.get((s, w), np.nan)
                       for s, w, d in zip(lag["site"], lag["week"], lag["delivered_kwh"], strict=True)])
    margin = np.round(margin, 6) + 0.0  # an equal delivery (to rounding) reads +0.0, not -0.0
    beats = int(np.sum(margin >= -1e-9))
    drivers = "; ".join(f"time preference {tp:g} c/kWh per hour from now, w = {w:g} c/h, "
                        f"drivers' own histories `departure_key={key}`" for tp, w, key in sorted(settings))
    return render("real_weeks.md", table=table_md, n_days=int(exp.n_days), lag_min=lag["pct_of_offline"].min(),
                  lag_max=lag["pct_of_offline"].max(), beats=beats, weeks=margin.size, drivers=drivers,
                  margin_min=np.nanmin(margin), margin_max=np.nanmax(margin), told=told_text)
