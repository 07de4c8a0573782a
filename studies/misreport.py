"""An incentive audit: does a driver gain by misreporting? (``python -m evsim +experiment=misreport``,
docs/misreport.md).

For each mechanism of ``experiment.mechanisms`` the composed scenario is run as the data say
(truthful), and again for a seeded sample of ``experiment.sample`` sessions, once per report of
``experiment.reports``, with only that driver's report changed (``scenario.report``: its
announced departure moved, its request scaled; its real departure stays), everything else
identical. The driver's gain is in true terms: the utility of its charging, plus the value ``pi``
of the energy it really needed that it got (at most its truthful request), minus what it paid,
in the misreport's run less in the truthful one. A report is profitable where the gain is above
``PROFIT_EUR``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from omegaconf import DictConfig

from evsim.errors import ConfigError
from evsim.metrics import driver_value_c
from evsim.results import Results
from evsim.studies.common import SubRun, SubRuns, finish, launch_sweep, markdown_table, n_jobs, render, sub_runs

__all__ = ["COLUMNS", "PROFIT_EUR", "gains", "page", "run", "true_value_c"]

COLUMNS = ["mechanism", "session_id", "ev_id", "report", "delta_departure_h", "request_factor", "gain_eur"]
PROFIT_EUR = 1e-4  # a gain above 0.01 c is profitable; below it, the solvers' rounding
TRUTHFUL = "truthful"


def run(cfg: DictConfig, out: Path) -> Results:
    """The truthful runs, then the misreports of the sampled sessions: ``misreport.csv``, the
    figure and the page."""
    exp = cfg.experiment
    mechanisms, reports = [str(m) for m in exp.mechanisms], _reports(exp)
    if not mechanisms:
        raise ConfigError("experiment.mechanisms=[] is invalid: list at least one mechanism")
    truthful = _batch(cfg, out, TRUTHFUL, mechanisms, [(None, TRUTHFUL, 0.0, 1.0)])
    sessions = truthful[f"{mechanisms[0]}_{TRUTHFUL}"].sessions
    rows = _sample(len(sessions), int(exp.sample), int(exp.sample_seed))
    lied = _batch(cfg, out, "misreports", mechanisms,
                  [(int(row), label, shift, factor) for row in rows for label, shift, factor in reports])
    pi = float(cfg.scenario.ev.pi_c_per_kwh)
    table = pd.DataFrame([
        {"mechanism": m, "session_id": str(sessions.at[row, "session_id"]), "ev_id": int(row), "report": label,
         "delta_departure_h": shift, "request_factor": factor,
         "gain_eur": gains(truthful[f"{m}_{TRUTHFUL}"].sessions, lied[_name(m, row, label)].sessions, int(row), pi)}
        for m in mechanisms for row in rows for label, shift, factor in reports], columns=COLUMNS)
    stem = str(exp.get("page") or "misreport")
    fig = _figure(table, out / "figures" / f"{stem}.png")
    files = {f"{stem}.md": page(table, cfg).encode(), f"{stem}.csv": table.to_csv(index=False).encode()}
    return finish(cfg, out, "misreport", summary(table), files, [fig], truthful[f"{mechanisms[0]}_{TRUTHFUL}"],
                  digits=4)


def _batch(cfg: DictConfig, out: Path, batch: str, mechanisms: list[str],
           reports: list[tuple[int | None, str, float, float]]) -> dict[str, Results]:
    """Each mechanism with each report (its session, label, departure shift, request factor), by
    run name: through evsim's study pool (``experiment.launcher=pool``, ``experiment.n_jobs`` at a
    time) or as one Hydra multirun through the launcher ``experiment.launcher``."""
    exp = cfg.experiment
    launcher = str(exp.get("launcher") or "pool")
    over = {"output.ev_slots": False}
    if launcher == "pool":
        jobs = [SubRun(_name(m, row, label), m, {**over, "scenario.report.session": row,
                                                 "scenario.report.departure_shift_h": shift,
                                                 "scenario.report.request_factor": factor})
                for m in mechanisms for row, label, shift, factor in reports]
        return sub_runs(cfg, out, jobs, SubRuns(cfg, len(jobs)), n_jobs(exp.get("n_jobs")))
    as_hydra = [f"{{session:{'null' if row is None else row},departure_shift_h:{shift!r},request_factor:{factor!r}}}"
                for row, _, shift, factor in reports]
    done = launch_sweep(out, batch, {"mechanism": mechanisms, "scenario.report": as_hydra}, launcher,
                        extra=["output.ev_slots=false"])
    label_of = {(row, shift, factor): label for row, label, shift, factor in reports}
    named = {}
    for job_cfg, res in done:
        r = job_cfg.scenario.report
        key = (None if r.session is None else int(r.session), float(r.departure_shift_h), float(r.request_factor))
        named[_name(str(res.summary["mechanism"]), key[0], label_of[key])] = res
    return named


def _reports(exp: DictConfig) -> list[tuple[str, float, float]]:
    out = []
    for r in exp.reports:
        shift, factor = float(r.departure_shift_h), float(r.request_factor)
        if not (np.isfinite(shift) and np.isfinite(factor) and factor > 0) or (shift == 0 and factor == 1):
            raise ConfigError(f"experiment.reports entry {dict(r)} is invalid: a departure shift [h] and a request "
                              "factor > 0, not both truthful")
        out.append((_label(shift, factor), shift, factor))
    return out


def _label(shift_h: float, factor: float) -> str:
    parts = ([f"departure {shift_h:+g} h"] if shift_h else []) + ([f"request x{factor:g}"] if factor != 1 else [])
    return ", ".join(parts)


def _name(mechanism: str, row: int | None, label: str) -> str:
    if row is None:
        return f"{mechanism}_{label}"
    return f"{mechanism}_ev{row}_" + label.replace(" ", "").replace(",", "_").replace("+", "p").replace("-", "m")


def _sample(n: int, size: int, seed: int) -> np.ndarray:
    """``size`` of the ``n`` sessions' rows (all where there are fewer), drawn with ``seed``, in order."""
    if size < 1:
        raise ConfigError(f"experiment.sample={size} is invalid: must be >= 1")
    return np.sort(np.random.default_rng(seed).choice(n, size=min(size, n), replace=False))


def true_value_c(sessions: pd.DataFrame, row: int, needed_kwh: float, pi_c_per_kwh: float) -> float:
    """What session ``row`` got in true terms [c]: its utility, plus ``pi`` for each kWh of what it
    really needed that it got, minus what it paid."""
    got = min(float(sessions.at[row, "delivered_kwh"]), needed_kwh)
    return driver_value_c(float(sessions.at[row, "utility_c"]), got, float(sessions.at[row, "paid_c"]), pi_c_per_kwh)


def gains(truthful: pd.DataFrame, lied: pd.DataFrame, row: int, pi_c_per_kwh: float) -> float:
    """The driver of ``row``'s gain from its misreport [EUR], its need the truthful request."""
    needed = float(truthful.at[row, "requested_kwh"])
    return (true_value_c(lied, row, needed, pi_c_per_kwh) - true_value_c(truthful, row, needed, pi_c_per_kwh)) / 100


def summary(table: pd.DataFrame) -> pd.DataFrame:
    """Per mechanism: the sessions audited, the share with a profitable misreport, the largest and
    the median gain over every misreport [EUR]."""
    rows = []
    for m, part in table.groupby("mechanism", sort=False):
        best = part.groupby("ev_id")["gain_eur"].max()
        rows.append({"mechanism": m, "sessions": int(best.size),
                     "share_profitable": float((best > PROFIT_EUR).mean()),
                     "max_gain_eur": float(part["gain_eur"].max()),
                     "median_gain_eur": float(part["gain_eur"].median())})
    return pd.DataFrame(rows)


def _figure(table: pd.DataFrame, path: Path) -> Path:
    """Each misreport's gain, per mechanism (columns of points, one colour per report)."""
    from evsim.plots import new_figure, save_figure
    fig, ax = new_figure(figsize=(8, 3.6))
    mechanisms, reports = list(dict.fromkeys(table["mechanism"])), list(dict.fromkeys(table["report"]))
    width = 0.8 / max(len(reports), 1)
    for j, rep in enumerate(reports):
        part = table[table["report"] == rep]
        x = np.array([mechanisms.index(m) for m in part["mechanism"]]) - 0.4 + (j + 0.5) * width
        ax.plot(x, part["gain_eur"], "o", ms=3, alpha=0.7, label=rep)
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.axhline(PROFIT_EUR, color="tab:red", lw=0.6, ls=":")
    # gains of cents beside losses of tens of euros: linear within a cent of 0, logarithmic beyond
    ax.set_yscale("symlog", linthresh=0.01)
    ax.set_xticks(range(len(mechanisms)), mechanisms)
    ax.set_ylabel("the driver's gain [EUR] (symlog)")
    ax.legend(fontsize=7, ncols=3)
    return save_figure(fig, path)


def page(table: pd.DataFrame, cfg: DictConfig) -> str:
    """docs/misreport.md: per mechanism, and per mechanism and report."""
    per = summary(table)
    head = ["mechanism", "sessions", "with a profitable misreport", "largest gain [EUR]", "median gain [EUR]"]
    rows = [[r.mechanism, f"{r.sessions:d}", f"{100 * r.share_profitable:.0f} %", f"{r.max_gain_eur:.4f}",
             f"{r.median_gain_eur:.4f}"] for r in per.itertuples()]
    by = table.assign(profitable=table["gain_eur"] > PROFIT_EUR).groupby(["mechanism", "report"], sort=False)
    detail = [[m, rep, f"{100 * part['profitable'].mean():.0f} %", f"{part['gain_eur'].max():.4f}",
               f"{part['gain_eur'].median():.4f}"] for (m, rep), part in by]
    stem = str(cfg.experiment.get("page") or "misreport")
    return render("misreport.md", scenario=str(cfg.scenario.name), sessions=int(per["sessions"].max()),
                  profit_c=100 * PROFIT_EUR, table=markdown_table(head, rows), figure=stem,
                  detail=markdown_table(["mechanism", "report", "profitable", "largest gain [EUR]",
                                         "median gain [EUR]"], detail))
