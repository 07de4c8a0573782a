"""The ACN algorithm comparison's capacity sweep (``python -m evsim +experiment=capacity_sweep``,
docs/capacity_sweep.md).

One month of real sessions of the Caltech garage on its three-phase network (``network=acn_caltech``),
each session taking the energy it really took and the market told it, with the transformer's
capacity swept (``experiment.capacities_kw`` of the key ``experiment.capacity_key``) under every
mechanism, with the drivers' announced departures and with the real ones
(``scenario.departure_info``): what share of the requested energy each delivers, its peak and the
slots over a limit, against the published comparison's means (``experiment.anchor``). The
mechanisms of ``experiment.clairvoyant`` run a third way (``departure_info`` ``clairvoyant``): told
what ``offline_optimal`` knows (the real departures and the sessions still to come) and with its
objective (no time preference of the drivers), what is left of the gap is the mechanism's own.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from omegaconf import DictConfig, OmegaConf, open_dict

from evsim.errors import ConfigError
from evsim.formulation import over_limit
from evsim.results import Results
from evsim.studies.common import SubRun, SubRuns, finish, markdown_table, n_jobs, render, revealed, sub_runs

__all__ = ["COLUMNS", "DEPARTURE_BLIND", "page", "run", "slots_over_any_limit"]

COLUMNS = ["capacity_kw", "mechanism", "departure_info", "sessions", "requested_kwh", "delivered_kwh",
           "pct_of_requested", "pct_of_offline", "peak_kw", "slots_over_limit"]
# mechanisms whose runs do not depend on what the drivers announce: offline_optimal plans with the
# real departures, uncontrolled charges at full power until the EV is full or gone. Each runs once a
# capacity and its row stands for every departure_info (tests/test_capacity_sweep.py checks that).
DEPARTURE_BLIND = ("offline_optimal", "uncontrolled")
DEPARTURE_INFOS = ("announced", "actual")
CLAIRVOYANT = "clairvoyant"  # the departure_info of the rows told what offline_optimal knows, with its objective
# the published comparison's MPC (Caltech's) beside both of evsim's optimisers of the same problem
ANCHOR_OF = {"lagrangian_mpc": "mpc", "centralised": "mpc"}
COLORS = {"llf": "tab:purple", "edf": "tab:brown", "round_robin": "tab:pink"}  # beside evsim.plots.STYLES


def run(cfg: DictConfig, out: Path) -> Results:
    """Every mechanism at every capacity with every departure_info: ``capacity_sweep.csv``, the
    figure (% of the requested energy delivered against capacity) and the page."""
    exp = cfg.experiment
    capacities, mechanisms, infos, workers = _settings(cfg)
    clairvoyant = _clairvoyant(cfg, mechanisms)
    jobs: dict[str, SubRun] = {}
    cells = []  # each row of the table: its capacity, mechanism, departure_info and run
    for cap in capacities:
        for mech in mechanisms:
            told = {info: {"scenario.departure_info": info} for info in infos}
            if mech in clairvoyant:
                told[CLAIRVOYANT] = clairvoyant[mech]
            for info, over in told.items():
                # a departure-blind mechanism's one run stands for every departure_info
                name = _name(cap, mech, infos[0] if mech in DEPARTURE_BLIND else info)
                jobs.setdefault(name, SubRun(name, mech, {str(exp.capacity_key): cap, **over}))
                cells.append((cap, mech, info, name))
    base = cfg.copy()
    with open_dict(base):
        base.output.ev_slots = False
    runs = sub_runs(base, out, list(jobs.values()), SubRuns(cfg, len(jobs)), n_jobs=workers)
    rows = []
    for cap, mech, info, name in cells:
        r = runs[name]
        s = r.summary
        rows.append({"capacity_kw": cap, "mechanism": mech, "departure_info": info,
                     "sessions": int(s["sessions_arrived"]), "requested_kwh": s["energy_requested_kwh"],
                     "delivered_kwh": s["energy_delivered_kwh"], "peak_kw": s["peak_load_kw"],
                     "slots_over_limit": slots_over_any_limit(r)})
    table = _shares(pd.DataFrame(rows))
    fig = _fig_sweep(table, out / "figures")
    files = {"capacity_sweep.md": page(table, cfg).encode(), "capacity_sweep.csv": table.to_csv(index=False).encode()}
    return finish(cfg, out, "capacity_sweep", table[COLUMNS], files, [fig], runs[cells[0][3]], digits=2)


def _settings(cfg: DictConfig) -> tuple[list[float], list[str], list[str], int | None]:
    """The study's capacities, mechanisms, departure_infos and runs at a time, checked."""
    exp = cfg.experiment
    capacities = [float(c) for c in exp.capacities_kw]
    positive = all(np.isfinite(c) and c > 0 for c in capacities)
    if not capacities or not positive or len(set(capacities)) < len(capacities):
        raise ConfigError(f"experiment.capacities_kw={list(exp.capacities_kw)} is invalid: "
                          "allowed: distinct positive capacities [kW]")
    if OmegaConf.select(cfg, str(exp.capacity_key)) is None:
        raise ConfigError(f"experiment.capacity_key={exp.capacity_key!r} is invalid: no such key in the config of "
                          f"network={cfg.network.get('name') if cfg.get('network') else None}; allowed: a limit "
                          "the composed config has (network.site_options.transformer_kw, scenario.dso.p_l_max_kw, ...)")
    mechanisms = [str(m) for m in exp.mechanisms]
    if "offline_optimal" not in mechanisms or len(set(mechanisms)) < len(mechanisms):
        raise ConfigError(f"experiment.mechanisms={mechanisms} is invalid: distinct mechanisms, offline_optimal "
                          "among them (the reference of pct_of_offline)")
    workers = n_jobs(exp.get("n_jobs"))
    infos = [str(i) for i in exp.departure_info]
    if not infos or any(i not in DEPARTURE_INFOS for i in infos) or len(set(infos)) < len(infos):
        raise ConfigError(f"experiment.departure_info={infos} is invalid: allowed: distinct values of "
                          + ", ".join(DEPARTURE_INFOS))
    return capacities, mechanisms, infos, workers


def _clairvoyant(cfg: DictConfig, mechanisms: list[str]) -> dict[str, dict]:
    """Per mechanism of ``experiment.clairvoyant`` that the study runs, the overrides of its
    clairvoyant runs: the real departures, the sessions still to come revealed besides what the
    information model reveals, and no time preference (the objective offline_optimal maximises)."""
    names = [str(m) for m in cfg.experiment.get("clairvoyant") or []]
    if len(set(names)) < len(names) or any(m in DEPARTURE_BLIND for m in names):
        raise ConfigError(f"experiment.clairvoyant={names} is invalid: allowed: distinct mechanisms that plan "
                          "with what they are told (not offline_optimal, uncontrolled)")
    names = [m for m in names if m in mechanisms]
    over = {**revealed(cfg, ["arrivals"], added=True), "scenario.departure_info": "actual",
            "scenario.ev.time_preference_c_per_kwh_h": 0.0}
    return {m: over for m in names}


def _name(capacity_kw: float, mechanism: str, info: str) -> str:
    return f"{capacity_kw:g}kW_{mechanism}_{info}"


def slots_over_any_limit(results: Results) -> int:
    """The slots in which the station's load or any node's is over its limit (the test
    `evsim.formulation.over_limit` the summary's counts use, on the slots and nodes frames)."""
    over = results.slots["over_limit"].to_numpy(dtype=bool).copy()
    nodes = results.nodes
    if len(nodes):
        hit = over_limit(nodes["setpoint_load_kw"].to_numpy(), nodes["limit_kw"].to_numpy())
        over[np.unique(nodes["slot"].to_numpy()[hit])] = True
    return int(over.sum())


def _shares(table: pd.DataFrame) -> pd.DataFrame:
    """The table with each row's delivered energy in % of its requested energy and of what
    offline_optimal delivers at the same capacity."""
    ref = table[table["mechanism"] == "offline_optimal"].groupby("capacity_kw")["delivered_kwh"].first()
    table["pct_of_requested"] = 100.0 * table["delivered_kwh"] / table["requested_kwh"]
    table["pct_of_offline"] = 100.0 * table["delivered_kwh"] / table["capacity_kw"].map(ref)
    return table[COLUMNS]


def _fig_sweep(table: pd.DataFrame, out: Path) -> Path:
    """Per departure_info (a column each): the % of the requested energy each mechanism delivers
    against the capacity (top, one line per mechanism; uncontrolled dotted: it goes over the
    limits) and how far each mechanism that keeps the limits falls short of offline_optimal
    there, in % of what offline_optimal delivers (bottom)."""
    from evsim.plots import STYLES, new_figure, save_figure
    infos = [i for i in _info_order(table["departure_info"]) if i != CLAIRVOYANT]
    fig, axes = new_figure(2, len(infos), figsize=(5.4 * len(infos), 7.2), sharex=True, sharey="row", squeeze=False)
    for col, info in enumerate(infos):
        top, bottom = axes[0, col], axes[1, col]
        sub = table[table["departure_info"] == info]
        for j, mech in enumerate(dict.fromkeys(sub["mechanism"])):
            m = sub[sub["mechanism"] == mech].sort_values("capacity_kw")
            style = {"color": COLORS.get(mech, f"C{j}"), "lw": 1.2, "ls": "-", **STYLES.get(mech, {})}
            over = int(m["slots_over_limit"].sum())
            if over:
                style["ls"] = ":"
            top.plot(m["capacity_kw"], m["pct_of_requested"], marker="o", ms=3, **style,
                     label=mech + (" (over the limits)" if over else ""))
            if not over:
                bottom.plot(m["capacity_kw"], 100.0 - m["pct_of_offline"], marker="o", ms=3, **style)
        if info == "actual":  # the clairvoyant rows beside the real departures'
            told = table[table["departure_info"] == CLAIRVOYANT]
            for mech in dict.fromkeys(told["mechanism"]):
                m = told[told["mechanism"] == mech].sort_values("capacity_kw")
                style = {"color": "k", "lw": 1.0, "ls": "--", "marker": "x", "ms": 4}
                top.plot(m["capacity_kw"], m["pct_of_requested"], **style, label=f"{mech}, clairvoyant")
                bottom.plot(m["capacity_kw"], 100.0 - m["pct_of_offline"], **style)
        top.set_title(f"departure_info={info}" + (" (the real departures)" if info == "actual"
                                                  else " (the drivers' announcements)"), fontsize=9)
        bottom.set_xlabel("transformer capacity [kW]")
        for ax in (top, bottom):
            ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("energy delivered [% of requested]")
    axes[1, 0].set_ylabel("short of offline_optimal\n[% of what it delivers]")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=7, ncol=4, loc="outside lower center")
    fig.suptitle("Caltech ACN, three-phase network: energy delivered against the transformer's capacity "
                 "(lagrangian_mpc under centralised's dashes where they agree)", fontsize=9)
    return save_figure(fig, out / "capacity_sweep.png")


def means(table: pd.DataFrame) -> pd.DataFrame:
    """Per mechanism and departure_info, over the sweep: the mean % of requested, that mean in %
    of offline_optimal's (a ratio of means, as the published comparison's), the worst % of
    offline_optimal at one capacity, and the slots over a limit in all."""
    g = table.groupby(["departure_info", "mechanism"], sort=False)
    out = pd.DataFrame({"pct_of_requested": g["pct_of_requested"].mean(),
                        "worst_pct_of_offline": g["pct_of_offline"].min(),
                        "slots_over_limit": g["slots_over_limit"].sum()}).reset_index()
    ref = float(table.loc[table["mechanism"] == "offline_optimal", "pct_of_requested"].groupby(
        table["capacity_kw"]).first().mean())
    out.insert(3, "pct_of_offline", 100.0 * out["pct_of_requested"] / ref)
    return out


def _info_order(infos) -> list[str]:
    """The departure_infos as the page and the figure take them: the real departures first (the
    anchor's setting), then the announced ones, then the clairvoyant rows."""
    return sorted(dict.fromkeys(infos), key=lambda i: {"actual": 0, CLAIRVOYANT: 2}.get(i, 1))


def _read_order(table: pd.DataFrame) -> list[tuple[str, str]]:
    """The (departure_info, mechanism) pairs as the page lists them (`_info_order`), a
    departure-blind mechanism once (under the first departure_info)."""
    infos = _info_order(table["departure_info"])
    present = set(zip(table["departure_info"], table["mechanism"], strict=True))
    mechs = list(dict.fromkeys(table["mechanism"]))
    return [(i, m) for i in infos for m in mechs
            if (i, m) in present and (m not in DEPARTURE_BLIND or i == infos[0])]


def _label(info: str, mech: str) -> tuple[str, str]:
    """A row's departure_info and mechanism as the page writes them."""
    return ("either" if mech in DEPARTURE_BLIND else info,
            mech + (" (over the limits)" if mech == "uncontrolled" else ""))


def page(table: pd.DataFrame, cfg: DictConfig) -> str:
    """The page (``templates/capacity_sweep.md``) of a table of the study: a function of the table
    and the study's config alone, so that a committed page can be checked against its committed
    table."""
    exp, sc = cfg.experiment, cfg.scenario
    anchor = {str(k): float(v) for k, v in exp.anchor.items()}
    a_off = anchor.get("offline_optimal")
    m = means(table).set_index(["departure_info", "mechanism"])
    order = _read_order(table)
    rows = []
    for info, mech in order:
        r = m.loc[(info, mech)]
        # the anchor's departures were known to its planners: beside the real departures' rows
        a = anchor.get(ANCHOR_OF.get(mech, mech)) if info == "actual" or mech == "offline_optimal" else None
        rows.append([*_label(info, mech), f"{r.pct_of_requested:.2f}", f"{r.pct_of_offline:.2f}",
                     f"{r.worst_pct_of_offline:.2f}", str(int(r.slots_over_limit)),
                     f"{a:.2f}" if a is not None else "", f"{100 * a / a_off:.1f}" if a is not None and a_off else ""])
    summary = markdown_table(["departure_info", "mechanism", "% of requested (mean)", "% of offline_optimal's mean",
                              "% of offline_optimal (worst capacity)", "slots over a limit (all capacities)",
                              "anchor: % of requested", "anchor: % of offline_optimal's mean"], rows)
    wide = table.set_index(["capacity_kw", "departure_info", "mechanism"])["pct_of_requested"]
    caps = list(dict.fromkeys(table["capacity_kw"]))
    detail = markdown_table(["capacity [kW]", *(f"{mech} ({_label(info, mech)[0]})" for info, mech in order)],
                            [[f"{c:g}", *(f"{wide.loc[(c, *o)]:.2f}" for o in order)] for c in caps])
    lag_text = _lagrangian_text(table)
    ref = float(m.xs("offline_optimal", level="mechanism")["pct_of_requested"].iloc[0])
    first = table.iloc[0]
    return render("capacity_sweep.md", summary=summary, detail=detail, ref=ref, lag_text=lag_text,
                  caps=", ".join(f"{c:g}" for c in caps), date=sc.get("date"), n_days=int(sc.n_days),
                  dt_min=round(60 * float(sc.dt_h)), sessions=int(first["sessions"]),
                  requested=float(first["requested_kwh"]), key=str(exp.capacity_key), n_runs=_n_runs(table))


def _lagrangian_text(table: pd.DataFrame) -> str:
    """What the table says of lagrangian_mpc: its worst share of offline_optimal per
    departure_info and where, how far centralised's energy is from it, and its worst share
    clairvoyant (its own loss)."""
    lag = table[table["mechanism"] == "lagrangian_mpc"]
    if not len(lag):
        return ""

    def worst(info: str) -> str:
        r = lag[lag["departure_info"] == info].sort_values("pct_of_offline").iloc[0]
        return f"{r.pct_of_offline:.2f} % (at {r.capacity_kw:g} kW)"

    infos = [i for i in _info_order(lag["departure_info"]) if i != CLAIRVOYANT]
    told = {"actual": "with the real departures", "announced": "with the announced ones"}
    text = ("Against `offline_optimal` at the same capacity `lagrangian_mpc` delivers at least "
            + " and at least ".join(f"{worst(i)} {told[i]}" for i in infos) + ".")
    cen = table[table["mechanism"] == "centralised"].set_index(["capacity_kw", "departure_info"])["delivered_kwh"]
    if len(cen):
        both = lag.set_index(["capacity_kw", "departure_info"])["delivered_kwh"]
        gap = float((both - cen.reindex(both.index)).abs().max())
        text += (f" `centralised`, the same slot problems solved by one optimiser, delivers the same to within "
                 f"{gap:.2g} kWh at every capacity: the shortfall is that of planning online with this "
                 "information, not the decomposition's.")
    if CLAIRVOYANT in set(lag["departure_info"]):
        text += (f" Told what `offline_optimal` knows and with its objective (`clairvoyant`), it delivers at least "
                 f"{worst(CLAIRVOYANT)}: what is left is the mechanism's own loss.")
    return text + " "


def _n_runs(table: pd.DataFrame) -> int:
    """The study's runs: one per capacity, mechanism and departure_info, one per capacity for a
    departure-blind mechanism."""
    blind = table["mechanism"].isin(DEPARTURE_BLIND)
    return int((~blind).sum() + table.loc[blind, ["capacity_kw", "mechanism"]].drop_duplicates().shape[0])
