"""What information is worth to an online mechanism (``python -m evsim +experiment=value_of_information``,
docs/value_of_information.md).

One world (the composed scenario: sessions, limits, prices), one online mechanism (the composed
``mechanism``, default ``lagrangian_mpc``), run with the information the market has
(``announced``: the configured `evsim.information.AnnouncedDepartures`) and with pieces of what no
online market knows revealed to its planner (`evsim.information.Revealed`), everything else
equal; and ``offline_optimal``, which knows everything. The gap to ``offline_optimal`` splits into
what each piece is worth (the variant less ``announced``: the real departures, the real requests,
the arrivals to come), their interaction (what revealing all of them adds beyond the pieces) and
what remains with everything revealed: the mechanism's own loss.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

import pandas as pd
from omegaconf import DictConfig, open_dict

from evsim.augmentation import augmented_limit, smallest_factor, stopping_slack_kwh
from evsim.errors import ConfigError
from evsim.results import Results
from evsim.studies.common import SubRuns, finish, markdown_table, mechanism_name, render, revealed, sub_run

__all__ = ["COLUMNS", "VARIANTS", "decompose", "page", "run"]

ANNOUNCED_TARGET = "evsim.information.AnnouncedDepartures"
# each variant: what its planner is told as it is (`evsim.information.Revealed`'s reveal)
VARIANTS = {"announced": (), "actual_departures": ("departures",), "actual_requests": ("requests",),
            "known_arrivals": ("arrivals",), "all": ("departures", "requests", "arrivals")}
PIECES = ("actual_departures", "actual_requests", "known_arrivals")
UNHURRIED = "all_without_time_preference"  # not a piece of information: beside the decomposition
AUGMENTED = "augmented_limit"  # the market's information at a larger station limit: beside it too
COLUMNS = ["variant", "mechanism", "station_limit_factor", "sessions", "requested_kwh", "delivered_kwh",
           "welfare_eur", "share_of_offline_delivered", "share_of_offline_welfare", "delivers_offline_energy"]
LABELS = {"actual_departures": "departures", "actual_requests": "requests", "known_arrivals": "arrivals",
          "interaction": "interaction", "time_preference": "time preference", "mechanism": "mechanism"}


def run(cfg: DictConfig, out: Path) -> Results:
    """The composed mechanism on the composed scenario with each variant's information, and
    ``offline_optimal``: ``value_of_information.csv``, the waterfall of the gap and the page."""
    mech = mechanism_name(cfg)
    if mech == "offline_optimal":
        raise ConfigError("mechanism=offline_optimal is invalid for experiment=value_of_information: "
                          "it is the study's reference; choose an online mechanism (lagrangian_mpc, llf, ...)")
    target = str(cfg.information.get("_target_", ""))
    if target != ANNOUNCED_TARGET:
        raise ConfigError(f"information._target_={target!r} is invalid for experiment=value_of_information: "
                          f"the variants reveal on top of {ANNOUNCED_TARGET} (information=announced)")
    base = copy.deepcopy(cfg)
    with open_dict(base):
        base.output.ev_slots = False
    exp = cfg.experiment
    tol, max_factor = float(exp.augmentation_tol), float(exp.augmentation_max_factor)
    progress = SubRuns(cfg, len(VARIANTS) + 4 + math.ceil(math.log2((max_factor - 1) / tol)), at_most=True)
    runs: dict[str, Results] = {}
    for variant, reveal in VARIANTS.items():
        runs[variant] = sub_run(base, out, variant, None, overrides=revealed(cfg, reveal), progress=progress)
    # what the welfare left with all revealed owes to the drivers' time preference, which the
    # online planner weighs and the welfare does not count: `all` without it
    unhurried = {**revealed(cfg, VARIANTS["all"]), "scenario.ev.time_preference_c_per_kwh_h": 0.0}
    runs[UNHURRIED] = sub_run(base, out, UNHURRIED, None, progress=progress, overrides=unhurried)
    runs["offline_optimal"] = sub_run(base, out, "offline_optimal", "offline_optimal", progress=progress)
    target = _target_kwh(base, runs["offline_optimal"])
    factor, augmented = _augmentation(base, out, runs, target, tol, max_factor, progress)
    table = _table(runs, augmented, factor, target)
    fig = _fig_waterfall(table, out / "figures")
    files = {"value_of_information.md": page(table, cfg).encode(),
             "value_of_information.csv": table.to_csv(index=False).encode()}
    return finish(cfg, out, "value_of_information", table, files, [fig], runs["announced"], digits=4)


def _augmentation(base: DictConfig, out: Path, runs: dict[str, Results], target_kwh: float, tol: float,
                  max_factor: float, progress: SubRuns) -> tuple[float, Results]:
    """Resource augmentation (`evsim.augmentation`): the smallest station-limit factor at which the
    mechanism, with the market's information, delivers what ``offline_optimal`` delivers at the
    original limit (``target_kwh``, `_target_kwh`), and its run there; where ``max_factor`` is not
    enough, that factor's run."""
    limit = float(runs["offline_optimal"].slots["station_limit_kw"].iloc[0])
    at: dict[float, Results] = {1.0: runs["announced"]}

    def delivered(f: float) -> float:
        if f not in at:
            at[f] = sub_run(base, out, f"limit_x{f:.4f}", None, overrides=augmented_limit(base.scenario.dso, limit, f),
                            progress=progress)
        return float(at[f].summary["energy_delivered_kwh"])

    factor, _ = smallest_factor(delivered, target_kwh, tol, max_factor)
    return (factor, at[factor]) if factor is not None else (max_factor, at[max_factor])


def _target_kwh(cfg: DictConfig, offline: Results) -> float:
    """What a run must deliver to count as delivering offline_optimal's energy (less the slack its
    stopping rule leaves, `evsim.augmentation.stopping_slack_kwh`)."""
    return offline.summary["energy_delivered_kwh"] - stopping_slack_kwh(cfg, len(offline.slots))


def _table(runs: dict[str, Results], augmented: Results, factor: float, target_kwh: float) -> pd.DataFrame:
    """One row per run: energy delivered, social welfare (`evsim.metrics`), their shares of
    offline_optimal's, and whether it delivers offline_optimal's energy (``target_kwh``), at the
    original station limit (``station_limit_factor`` 1); then ``augmented_limit``, the mechanism
    with the market's information at the smallest limit factor that delivers it (or at the
    largest tried). The welfare share is of the welfare counted from the value of the energy
    delivered (``pi`` a kWh) rather than from the penalty of the energy unmet, ``welfare + pi x
    requested``: the same differences (every run has the same requests), on a base that is
    positive where the social welfare itself is negative."""
    ref = runs["offline_optimal"].summary
    rows = []
    for variant, r in [*runs.items(), (AUGMENTED, augmented)]:
        s = r.summary
        rows.append({"variant": variant, "mechanism": s["mechanism"],
                     "station_limit_factor": factor if variant == AUGMENTED else 1.0,
                     "sessions": s["sessions_arrived"], "requested_kwh": s["energy_requested_kwh"],
                     "delivered_kwh": s["energy_delivered_kwh"], "welfare_eur": s["social_welfare_eur"],
                     "share_of_offline_delivered": s["energy_delivered_kwh"] / ref["energy_delivered_kwh"],
                     "share_of_offline_welfare": _gross_welfare_eur(s) / _gross_welfare_eur(ref),
                     "delivers_offline_energy": bool(s["energy_delivered_kwh"] >= target_kwh)})
    return pd.DataFrame(rows, columns=COLUMNS)


def _gross_welfare_eur(summary: dict) -> float:
    """The run's social welfare with its requested energy valued at ``pi`` [EUR]."""
    return summary["social_welfare_eur"] + summary["pi_c_per_kwh"] * summary["energy_requested_kwh"] / 100.0


def decompose(table: pd.DataFrame, column: str = "delivered_kwh") -> dict[str, float]:
    """The gap ``offline_optimal - announced`` of ``column`` in its terms: what each piece of
    information is worth (its variant less ``announced``), the interaction (``all - announced``
    less the pieces), what the drivers' time preference costs with all revealed (the objective
    the online planner weighs and ``offline_optimal`` does not: ``all`` without it less
    ``all``) and the mechanism's own loss (``offline_optimal`` less ``all`` without the time
    preference); with ``total``."""
    v = table.set_index("variant")[column]
    terms = {p: float(v[p] - v["announced"]) for p in PIECES}
    terms["interaction"] = float(v["all"] - v["announced"]) - sum(terms.values())
    terms["time_preference"] = float(v[UNHURRIED] - v["all"])
    terms["mechanism"] = float(v["offline_optimal"] - v[UNHURRIED])
    terms["total"] = float(v["offline_optimal"] - v["announced"])
    return terms


def _fig_waterfall(table: pd.DataFrame, out: Path) -> Path:
    """The gap to offline_optimal, term by term: a waterfall in % of what offline_optimal
    delivers (left) and in euro of welfare (right)."""
    from evsim.plots import new_figure, save_figure
    ref = table.set_index("variant").loc["offline_optimal"]
    mech = str(table.set_index("variant").loc["announced", "mechanism"])
    panels = [(decompose(table), float(ref["delivered_kwh"]) / 100.0,
               "energy short of offline_optimal\n[% of what it delivers]"),
              (decompose(table, "welfare_eur"), 1.0, "welfare short of offline_optimal [EUR]")]
    fig, axes = new_figure(1, 2, figsize=(11, 4.2))
    names = [*LABELS, "total"]
    for ax, (terms, scale, ylabel) in zip(axes, panels, strict=True):
        level = 0.0
        for j, name in enumerate(names):
            value = round(terms[name] / scale, 9) + 0.0  # an equal delivery reads +0.00, not -0.00
            if name == "total":
                bottom, height, color = 0.0, value, "tab:gray"
            else:
                bottom, height = level, value
                color = {"mechanism": "tab:blue", "time_preference": "tab:orange"}.get(name, "tab:green")
                if value < 0:
                    color = "tab:red"
                level += value
            ax.bar(j, height, 0.6, bottom=bottom, color=color)
            ax.annotate(f"{value:+.2f}" if name != "total" else f"{value:.2f}", (j, bottom + max(height, 0.0)),
                        ha="center", va="bottom", fontsize=7, xytext=(0, 2), textcoords="offset points")
            if name != "total" and j + 1 < len(names):
                ax.plot([j + 0.3, j + 0.7], [level, level], color="k", lw=0.6)
        ax.axhline(0, color="k", lw=0.8)
        ax.set_xticks(range(len(names)), [LABELS.get(n, "total gap").replace(" ", "\n") for n in names], fontsize=7)
        low, high = ax.get_ylim()
        ax.set_ylim(low, high + 0.08 * (high - low))  # room for the values above the bars
        ax.set_ylabel(ylabel, fontsize=8)
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle(f"{mech}: the gap to offline_optimal, term by term\n(green: a piece of information revealed, "
                 "red: one that widens the gap, orange: the drivers' time preference, blue: the mechanism's own loss)",
                 fontsize=8)
    return save_figure(fig, out / "value_of_information.png")


def _world(scenario: DictConfig, table: pd.DataFrame) -> str:
    """The scenario in one sentence, from its config and the table."""
    sc = scenario
    when = f" from {sc.date}" if sc.get("date") else ""
    days = f", {int(sc.n_days)} days" if sc.get("n_days") else f", {float(sc.duration_h):g} h"
    request = f" (`scenario.request={sc.request}`)" if sc.get("request") else ""
    first = table.iloc[0]
    return (f"`scenario={sc.name}`{when}{days}: {int(first['sessions'])} sessions taking "
            f"{float(first['requested_kwh']):,.1f} kWh{request} from a {float(sc.dso.p_l_max_kw):g} kW station")


def page(table: pd.DataFrame, cfg: DictConfig) -> str:
    """The page (``templates/value_of_information.md``) of a table of the study: a function of the
    table and the study's scenario config alone, so that a committed page can be checked against
    its committed table."""
    mech = str(table.set_index("variant").loc["announced", "mechanism"])
    md = markdown_table(["variant", "station limit", "delivered [kWh]", "% of offline_optimal", "welfare [EUR]",
                         "% of offline_optimal's welfare (energy valued at pi)"],
                        [[r.variant, f"x{r.station_limit_factor:.2f}", f"{r.delivered_kwh:,.1f}",
                          f"{100 * r.share_of_offline_delivered:.2f}", f"{r.welfare_eur:,.2f}",
                          f"{100 * r.share_of_offline_welfare:.2f}"] for r in table.itertuples()])
    # rounded at the printed digits' precision, so that an equal delivery reads 0.0, not -0.0
    e = {k: round(v, 6) + 0.0 for k, v in decompose(table).items()}
    w = {k: round(v, 6) + 0.0 for k, v in decompose(table, "welfare_eur").items()}
    ref = table.set_index("variant").loc["offline_optimal"]
    pct = {k: round(100.0 * v / float(ref["delivered_kwh"]), 6) + 0.0 for k, v in e.items()}
    closed = e["total"] - e["mechanism"] - e["time_preference"]
    aug = table.set_index("variant").loc[AUGMENTED]
    factor = float(aug["station_limit_factor"])
    told = f"With the market's information, `{mech}`"
    augmentation = (f"{told} delivers what `offline_optimal` delivers at the station's limit once that limit is "
                    f"{100 * (factor - 1):.0f} % larger (x{factor:.2f}): that capacity stands in for what it does "
                    "not know." if bool(aug["delivers_offline_energy"]) else
                    f"{told} does not deliver what `offline_optimal` delivers at the station's limit at any limit "
                    f"up to x{factor:g} of it: there it delivers {float(aug['delivered_kwh']):,.1f} kWh "
                    f"({100 * float(aug['share_of_offline_delivered']):.2f} % of `offline_optimal`'s energy); "
                    "capacity alone does not make up for what it is not told.")
    share_info = 100.0 * closed / e["total"] if abs(e["total"]) > 1e-9 else float("nan")
    return render("value_of_information.md", table=md, mech=mech, world=_world(cfg.scenario, table),
                  e=e, w=w, pct=pct,
                  share_info=share_info, largest=LABELS[max(PIECES, key=lambda p: e[p])], augmentation=augmentation,
                  tol_pct=100 * float(cfg.experiment.augmentation_tol))
