"""The negotiation over a network (``python -m evsim +experiment=comms_sweep``, docs/comms_sweep.md).

The composed mechanism (default ``lagrangian_mpc``) on the composed scenario (default the paper's)
and on a workplace day of ``experiment.workplace_sessions`` sessions, each with its messages on the
simulated clock of the ``experiment.comms`` preset (`evsim.comms`) over a grid of median one-way
latency x loss x deadline, and once with ``comms=ideal``: the energy delivered and the welfare
against ``ideal``'s, the slots over a limit (the enforcement must keep it at 0 whatever the
network does), the deadlines missed, the slots that fell back and the time to clear.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pandas as pd
from omegaconf import DictConfig

from evsim.errors import ConfigError
from evsim.results import Results
from evsim.studies.capacity_sweep import slots_over_any_limit
from evsim.studies.common import (
    SubRun,
    SubRuns,
    compose_group,
    finish,
    markdown_table,
    mechanism_name,
    n_jobs,
    render,
    sub_runs,
)

__all__ = ["COLUMNS", "page", "run"]

COLUMNS = ["world", "latency_ms", "loss", "deadline_s", "slots", "delivered_kwh", "delivered_share_of_ideal",
           "welfare_eur", "welfare_change_rel", "slots_over_limit", "deadline_misses", "fallback_slots",
           "clear_ms_median", "clear_ms_max", "messages_lost"]
IDEAL = "ideal"
WORKPLACE = "workplace_day"


def run(cfg: DictConfig, out: Path) -> Results:
    """Each world with ``comms=ideal`` and at each point of the grid: ``comms_sweep.csv``, the
    figure and the page."""
    exp = cfg.experiment
    grid = [(float(a), float(b), float(c)) for a, b, c in itertools.product(
        _values(exp, "latency_ms"), _values(exp, "loss"), _values(exp, "deadline_s"))]
    base = compose_group("comms", str(exp.comms))
    worlds = {"paper" if str(cfg.scenario.get("name")) == "paper" else str(cfg.scenario.get("name")): None}
    if int(exp.workplace_sessions) > 0:
        worlds[WORKPLACE] = compose_group("scenario", WORKPLACE, [f"scenario.n_sessions={int(exp.workplace_sessions)}"])
    jobs = []
    for world, scenario in worlds.items():
        jobs.append(SubRun(f"{world}_{IDEAL}", None, {"comms": compose_group("comms", IDEAL),
                                                       "output.ev_slots": False}, scenario))
        for latency, loss, deadline in grid:
            jobs.append(SubRun(_name(world, latency, loss, deadline), None,
                               {"comms": base, "comms.latency_ms": latency, "comms.loss": loss,
                                "comms.deadline_s": deadline, "output.ev_slots": False}, scenario))
    runs = sub_runs(cfg, out, jobs, SubRuns(cfg, len(jobs)), n_jobs(exp.get("n_jobs")))
    table = _table(runs, worlds, grid)
    fig = _figure(table, out / "figures")
    files = {"comms_sweep.md": page(table, cfg, base).encode(), "comms_sweep.csv": table.to_csv(index=False).encode()}
    return finish(cfg, out, "comms_sweep", table, files, [fig], runs[f"{next(iter(worlds))}_{IDEAL}"], digits=3)


def _values(exp: DictConfig, key: str) -> list[float]:
    values = [float(v) for v in exp.get(key) or []]
    if not values:
        raise ConfigError(f"experiment.{key}={list(exp.get(key) or [])} is invalid: list at least one value")
    return values


def _name(world: str, latency: float, loss: float, deadline: float) -> str:
    return f"{world}_{latency:g}ms_loss{loss:g}_{deadline:g}s"


def _row(world: str, latency: float, loss: float, deadline: float, res: Results, ideal: Results) -> dict:
    s, w0 = res.summary, ideal.summary["social_welfare_eur"]
    delivered, delivered0 = float(res.sessions["delivered_kwh"].sum()), float(ideal.sessions["delivered_kwh"].sum())
    return {"world": world, "latency_ms": latency, "loss": loss, "deadline_s": deadline, "slots": s["slots"],
            "delivered_kwh": delivered, "delivered_share_of_ideal": delivered / delivered0 if delivered0 else np.nan,
            "welfare_eur": s["social_welfare_eur"],
            "welfare_change_rel": (s["social_welfare_eur"] - w0) / abs(w0) if w0 else np.nan,
            "slots_over_limit": slots_over_any_limit(res),
            "deadline_misses": s.get("comms_deadline_misses", 0), "fallback_slots": s.get("comms_fallback_slots", 0),
            "clear_ms_median": s.get("comms_clear_ms_median", 0.0), "clear_ms_max": s.get("comms_clear_ms_max", 0.0),
            "messages_lost": s.get("messages_lost_total", 0)}


def _table(runs: dict[str, Results], worlds: dict, grid: list[tuple[float, float, float]]) -> pd.DataFrame:
    rows = []
    for world in worlds:
        ideal = runs[f"{world}_{IDEAL}"]
        rows.append(_row(world, 0.0, 0.0, np.nan, ideal, ideal))
        rows += [_row(world, a, b, c, runs[_name(world, a, b, c)], ideal) for a, b, c in grid]
    return pd.DataFrame(rows, columns=COLUMNS)


def _figure(table: pd.DataFrame, out: Path) -> Path:
    """Per world and deadline: the energy delivered against ``ideal``'s and the share of the slots
    that fell back, over the median latency, one line per loss."""
    from evsim.plots import new_figure, save_figure
    grid = table[table["deadline_s"].notna()].assign(
        delivered_pct=lambda t: 100 * t["delivered_share_of_ideal"], fallback_pct=lambda t: 100 * t["fallback_slots"]
        / t["slots"])
    worlds, deadlines = list(dict.fromkeys(grid["world"])), sorted(grid["deadline_s"].unique())
    metrics = (("delivered_pct", "delivered, % of ideal"), ("fallback_pct", "slots fallen back, %"))
    fig, axes = new_figure(2 * len(worlds), len(deadlines), figsize=(3.0 * len(deadlines), 4.4 * len(worlds)),
                           squeeze=False, sharex=True, sharey="row")
    for i, world in enumerate(worlds):
        for m, (column, label) in enumerate(metrics):
            for j, deadline in enumerate(deadlines):
                ax = axes[2 * i + m, j]
                cell = grid[(grid["world"] == world) & (grid["deadline_s"] == deadline)]
                for loss, line in cell.groupby("loss"):
                    ax.plot(line["latency_ms"], line[column], marker="o", label=f"loss {loss:g}")
                ax.set_xscale("log")
                ax.set_title(f"{world}, deadline {deadline:g} s", fontsize=9)
                if j == 0:
                    ax.set_ylabel(label, fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("median one-way latency [ms]")
    axes[0, 0].legend(fontsize=7)
    return save_figure(fig, out / "comms_sweep.png")


def page(table: pd.DataFrame, cfg: DictConfig, base: DictConfig) -> str:
    """docs/comms_sweep.md: the setting and one table per world."""
    exp = cfg.experiment
    sections = []
    for world, part in table.groupby("world", sort=False):
        rows = [["ideal" if np.isnan(r.deadline_s) else f"{r.latency_ms:g}",
                 "" if np.isnan(r.deadline_s) else f"{r.loss:g}", "" if np.isnan(r.deadline_s) else f"{r.deadline_s:g}",
                 f"{r.delivered_kwh:.1f}", f"{100 * r.delivered_share_of_ideal:.2f}", f"{r.welfare_eur:.2f}",
                 f"{100 * r.welfare_change_rel:+.2f}", f"{r.slots_over_limit:d}", f"{r.deadline_misses:d}",
                 f"{r.fallback_slots:d}", f"{r.clear_ms_median:.0f}", f"{r.clear_ms_max:.0f}", f"{r.messages_lost:d}"]
                for r in part.itertuples()]
        header = ["latency [ms]", "loss", "deadline [s]", "delivered [kWh]", "% of ideal", "welfare [EUR]",
                  "welfare vs ideal [%]", "slots over a limit", "deadlines missed", "fell back",
                  "clear median [ms]", "clear max [ms]", "lost"]
        sections.append(f"### {world}\n\n{markdown_table(header, rows)}")
    return render("comms_sweep.md", mechanism=mechanism_name(cfg), preset=str(exp.comms),
                  sigma=float(base.latency_sigma), timeout_ms=float(base.timeout_ms), retries=int(base.retries),
                  on_deadline=str(base.on_deadline), sessions=int(exp.workplace_sessions),
                  tables="\n\n".join(sections), over=int(table["slots_over_limit"].sum()))
