"""Many runs -> one DataFrame; comparison tables and figures; regret against the offline optimum.

- `load_sweep(dir)`: one row per run directory found below ``dir`` (a Hydra multirun folder, or
  any folder of run directories), with its overrides as columns, its ``status`` (``complete``,
  ``incomplete`` or ``failed``, never dropped) and every summary metric.
- `load_slots(dir)`: the per-slot frames of all complete runs, tidy, keyed by ``run``.
- `compare(frame)`: mean and spread over seeds, per mechanism and scenario (and any other
  swept key).
- `regret(online_dir, offline_dir)`: welfare lost against ``offline_optimal`` on the same
  scenario and seed [EUR], and as a share of what the optimum creates over delivering nothing
  (every requested kWh unmet, valued at ``pi``).

``python -m evsim.analysis DIR`` prints the comparison table, lists runs that did not finish,
and writes ``DIR/analysis/comparison.{csv,md}`` and comparison figures.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from evsim.augmentation import resource_augmentation
from evsim.errors import EvsimError
from evsim.results import INCOMPLETE, is_complete, run_state

__all__ = ["METRICS", "compare", "find_runs", "load_slots", "load_sweep", "main", "regret", "resource_augmentation"]

_NOT_PARAMETERS = ("counts.", "data_treatments.", "output.", "hydra.", "evsim_")
METRICS = ("peak_load_kw", "peak_grid_kw", "storage_throughput_kwh", "energy_unmet_kwh", "delivered_fraction",
           "price_std_c_per_kwh", "price_mean_c_per_kwh", "social_welfare_eur", "drivers_paid_eur",
           "congestion_rent_eur", "budget_balance_eur", "drivers_worse_off", "jain_index", "slots_over_limit",
           "node_slots_over_limit", "slots_not_converged", "iterations_median", "mechanism_time_per_slot_ms_median",
           "wall_time_s")
FIGURES = {"peak_load_kw": "peak load [kW]", "energy_unmet_kwh": "unmet energy [kWh]",
           "price_std_c_per_kwh": "price volatility (std) [c/kWh]", "social_welfare_eur": "social welfare [EUR]",
           "mechanism_time_per_slot_ms_median": "solve time per slot [ms]"}


def find_runs(root: str | Path) -> list[Path]:
    """Run directories below ``root``: folders with Hydra's ``.hydra/`` or an evsim result file."""
    root = Path(root)
    if not root.is_dir():
        raise EvsimError(f"{root} is not a directory")
    found = set()
    for marker in ("summary.json", INCOMPLETE, ".hydra"):
        for p in root.rglob(marker):
            d = p.parent
            if "analysis" not in d.parts:
                found.add(d)
    return sorted(found, key=lambda p: (len(p.parts), str(p)))


def _overrides(run_dir: Path) -> dict:
    f = run_dir / ".hydra" / "overrides.yaml"
    out: dict = {}
    if f.is_file():
        for item in yaml.safe_load(f.read_text()) or []:
            key, _, value = str(item).partition("=")
            key = key.lstrip("+~")
            if key.startswith("hydra.") or key.startswith("hydra/"):
                continue
            try:
                parsed = yaml.safe_load(value)
            except yaml.YAMLError:
                parsed = value
            # lists and mappings stay text, so that swept values can be grouped on
            out[key] = value if isinstance(parsed, (list, dict)) else parsed
    return out


def _status(run_dir: Path) -> tuple[str, str]:
    """``complete``, ``running``, ``failed`` or ``incomplete`` (killed or interrupted), with why."""
    state = run_state(run_dir)
    if state == "complete":
        return "complete", ""
    marker = run_dir / INCOMPLETE
    if not marker.exists():
        return "incomplete", "no summary.json (the run never finished or was killed before writing)"
    reason = marker.read_text().strip()
    if state == "dead":
        return "incomplete", f"killed: its process is gone ({reason})"
    return ("failed" if state == "failed" else "running" if state == "running" else "incomplete"), reason


def _flat(summary: dict) -> dict:
    row = {}
    for k, v in summary.items():
        if isinstance(v, dict):
            for kk, vv in v.items():
                row[f"{k}.{kk}"] = vv
        else:
            row[k] = v
    return row


def load_sweep(root: str | Path) -> pd.DataFrame:
    """One row per run below ``root``: ``run``, ``status``, ``reason``, overrides, metrics."""
    rows = []
    for d in find_runs(root):
        status, reason = _status(d)
        row = {"run": str(d.relative_to(root)) if d != Path(root) else ".", "status": status, "reason": reason}
        row.update(_overrides(d))
        if status == "complete":
            row.update(_flat(json.loads((d / "summary.json").read_text())))
        rows.append(row)
    df = pd.DataFrame(rows)
    if len(df) == 0:
        raise EvsimError(f"no run directory found below {root}")
    return df


def load_slots(root: str | Path) -> pd.DataFrame:
    """The ``slots`` frames of all complete runs below ``root``, with ``run`` and override columns."""
    parts = []
    for d in find_runs(root):
        if _status(d)[0] != "complete":
            continue
        s = pd.read_parquet(d / "slots.parquet")
        s.insert(0, "run", str(d.relative_to(root)) if d != Path(root) else ".")
        for k, v in _overrides(d).items():
            s[k] = v
        parts.append(s)
    if not parts:
        raise EvsimError(f"no complete run below {root}")
    return pd.concat(parts, ignore_index=True)


def _label(value) -> str:
    """A swept value as text: ``(default)`` where a run did not set it, ``7`` for 7.0."""
    if pd.isna(value):
        return "(default)"
    if isinstance(value, float) and value.is_integer():
        return str(int(value))
    return str(value)


def compare(frame: pd.DataFrame, metrics=METRICS) -> pd.DataFrame:
    """Mean and std of each metric over seeds, grouped by every other swept key."""
    done = frame[frame["status"] == "complete"]
    skip = {"run", "status", "reason", "seed"}
    keys = [c for c in ("mechanism", "scenario") if c in done.columns]
    # study parameters: overrides that differ between runs; output options and summary
    # sub-fields (counts, data_treatments) do not change what a run computes
    swept = [c for c in frame.columns if c not in skip and c not in keys and "." in c
             and not c.startswith(_NOT_PARAMETERS) and done[c].nunique(dropna=False) > 1]
    keys += swept
    present = [m for m in metrics if m in done.columns]
    done = done.copy()
    for c in swept:  # a run that did not override a key ran with its default
        if done[c].isna().any():
            done[c] = done[c].map(_label)
    over = np.zeros(len(done), dtype=bool)
    for col in ("slots_over_limit", "node_slots_over_limit"):
        if col in done.columns:
            over |= done[col].fillna(0).to_numpy(dtype=float) > 0
    done["_over"] = over
    g = done.groupby(keys, dropna=False)
    table = g[present].agg(["mean", "std"])
    table.columns = [f"{m}_{s}" for m, s in table.columns]
    table.insert(0, "runs", g.size())
    # a mechanism that broke the station's or a node's limit in any run is flagged: its welfare
    # is not comparable with that of one that kept them
    broken = g["_over"].sum()
    table.insert(1, "limits", ["kept" if b == 0 else f"BROKEN in {int(b)}/{n} runs"
                               for b, n in zip(broken, table["runs"], strict=True)])
    return table.reset_index()


def regret(online_dir: str | Path, offline_dir: str | Path) -> dict:
    """Welfare an online run lost against the offline optimum of the same scenario and seed."""
    a, b = Path(online_dir), Path(offline_dir)
    for d in (a, b):
        if not is_complete(d):
            raise EvsimError(f"{d} is not a complete run")
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    if sb.get("mechanism") != "offline_optimal":
        raise EvsimError(f"{b} is a {sb.get('mechanism')} run, not offline_optimal")
    ca, cb = (yaml.safe_load((d / ".hydra" / "config.yaml").read_text()) if (d / ".hydra" / "config.yaml").exists()
              else None for d in (a, b))
    if sa.get("seed") != sb.get("seed") or (ca and cb and ca.get("scenario") != cb.get("scenario")):
        raise EvsimError(f"{a} and {b} are not the same scenario and seed")
    gap = sb["social_welfare_eur"] - sa["social_welfare_eur"]
    # the base: what the optimum creates over delivering nothing (every requested kWh unmet, at pi)
    nothing = -sb["pi_c_per_kwh"] * sb["energy_requested_kwh"] / 100.0
    base = sb["social_welfare_eur"] - nothing
    return {"online": sa["mechanism"], "welfare_online_eur": sa["social_welfare_eur"],
            "welfare_offline_eur": sb["social_welfare_eur"], "welfare_nothing_delivered_eur": nothing,
            "regret_eur": gap, "regret_relative": gap / base if base > 0 else float("nan")}


def _display(table: pd.DataFrame, metrics=("peak_load_kw", "peak_grid_kw", "storage_throughput_kwh",
                                             "energy_unmet_kwh", "price_std_c_per_kwh", "social_welfare_eur",
                                             "slots_over_limit", "node_slots_over_limit", "slots_not_converged",
                                             "mechanism_time_per_slot_ms_median")
             ) -> pd.DataFrame:
    """A narrow view for the terminal: 'mean +- std' for the main metrics (the storage's only
    where some run has one)."""
    keys = [c for c in table.columns if not c.endswith(("_mean", "_std"))]
    out = table[keys].copy()
    no_storage = "storage_throughput_kwh_mean" in table and not (table["storage_throughput_kwh_mean"] > 0).any()
    for m in metrics:
        if m == "storage_throughput_kwh" and not (table.get(f"{m}_mean", pd.Series([0.0])) > 0).any():
            continue
        if m == "peak_grid_kw" and no_storage:
            continue  # without storage the grid power is the load
        if f"{m}_mean" in table:
            mean, std = table[f"{m}_mean"], table[f"{m}_std"].fillna(0.0)
            out[m] = [f"{a:.4g} +- {b:.2g}" for a, b in zip(mean, std, strict=True)]
    return out


def _short(key: str) -> str:
    return key.rsplit(".", 1)[-1]


def _numeric(values: pd.Series) -> bool:
    return pd.to_numeric(values, errors="coerce").notna().all()


def _figures(table: pd.DataFrame, out: Path, frame: pd.DataFrame | None = None,
             root: Path | None = None) -> list[Path]:
    """One figure per metric: against the swept number when a sweep varies one number (fleet
    size, capacity, ...) besides the mechanism, one line per mechanism; else one bar per group
    labelled ``key=value``. Whiskers are one standard deviation over the seeds."""
    from evsim.plots import new_figure, save_figure
    paths = []
    label_cols = [c for c in table.columns if not c.endswith(("_mean", "_std")) and c not in ("runs", "limits")]
    varying = [c for c in label_cols if table[c].nunique(dropna=False) > 1]
    label_cols = varying or label_cols  # what is the same for every bar goes to the title
    numbers = [c for c in varying if c not in ("mechanism", "scenario") and _numeric(table[c])]
    others = [c for c in varying if c not in numbers and c != "mechanism"]
    against = numbers[0] if len(numbers) == 1 and not others else None
    seeds = int(table["runs"].max()) if "runs" in table else 1
    spread = f"; whiskers: +-1 std over {seeds} seeds" if seeds > 1 else ""
    fixed = [f"{_short(c)} = {table[c].iloc[0]}" for c in table.columns
             if c not in label_cols and not c.endswith(("_mean", "_std")) and c not in ("runs", "limits")]
    for metric, title in FIGURES.items():
        if f"{metric}_mean" not in table.columns:
            continue
        values = table[f"{metric}_mean"].to_numpy(dtype=float)
        if against is not None:
            fig, ax = new_figure(figsize=(6.5, 3.8))
            _lines_against(ax, table, metric, against)
            what = f"mean{spread}" if spread else "one run each"
        else:
            fig, ax = new_figure(figsize=(max(5, 0.9 * len(table) + 2), 3.8))
            _bars(ax, table, metric, label_cols)
            what = f"bars: mean{spread}" if spread else "bars: one run each"
        ax.set_ylabel(title)
        ax.grid(alpha=0.3, axis="y")
        if np.nanmin(values, initial=0.0) >= 0:
            ax.set_ylim(bottom=0.0)
        if np.all(values == 0):
            ax.set_ylim(0.0, 1.0)
            ax.text(0.5, 0.5, "0 in every run", transform=ax.transAxes, ha="center", va="center")
        ax.set_title(", ".join([*fixed, what]), fontsize=8)
        paths.append(save_figure(fig, out / f"{metric}.png"))
    if frame is not None and root is not None and "mechanism" in frame.columns:
        paths += _sessions_figure(frame, Path(root), out)
    return paths


def _lines_against(ax, table: pd.DataFrame, metric: str, against: str) -> None:
    """``metric`` against the one number swept, a line per mechanism (flagged if it broke a limit)."""
    from evsim.plots import STYLES
    groups = table.groupby("mechanism", sort=False) if "mechanism" in table.columns else [("", table)]
    for name, part in groups:
        part = part.assign(_x=pd.to_numeric(part[against])).sort_values("_x")
        broke = "limits" in part and (part["limits"] != "kept").any()
        ax.errorbar(part["_x"], part[f"{metric}_mean"], yerr=part[f"{metric}_std"].fillna(0), capsize=3,
                    marker="o", label=(name + (" (broke a limit)" if broke else "")) or None,
                    color=STYLES.get(name, {}).get("color"))
    ax.set_xlabel(against)
    if "mechanism" in table.columns:
        ax.legend(fontsize=8)


def _bars(ax, table: pd.DataFrame, metric: str, label_cols: list[str]) -> None:
    """``metric``, a bar per group labelled ``key=value`` (flagged if it broke a limit)."""
    labels = (table[label_cols].astype(object).where(table[label_cols].notna(), "-").astype(str)
              if label_cols else pd.DataFrame({"run": table.index.astype(str)}))
    ticks = [", ".join(f"{_short(c)}={v}" if c not in ("mechanism", "scenario") else str(v)
                       for c, v in row.items()) for _, row in labels.iterrows()]
    if "limits" in table:  # a group that went over a limit is not comparable as it stands
        ticks = [t + ("\n(broke a limit)" if lim != "kept" else "")
                 for t, lim in zip(ticks, table["limits"], strict=True)]
    ax.bar(range(len(table)), table[f"{metric}_mean"].to_numpy(dtype=float),
           yerr=table[f"{metric}_std"].fillna(0), capsize=3)
    ax.set_xticks(range(len(table)), ticks, rotation=30, ha="right", fontsize=8)
    ax.set_xlabel("group: " + ", ".join(label_cols))


def _sessions_figure(frame: pd.DataFrame, root: Path, out: Path) -> list[Path]:
    """Per EV, on one scenario and seed: the first complete run of each mechanism there."""
    from evsim.plots import new_figure, plot_sessions, save_figure
    done = frame[frame["status"] == "complete"].sort_values(["seed", "run"])
    if not len(done):
        return []
    first = done.iloc[0]
    runs = done[(done["scenario"] == first["scenario"]) & (done["seed"] == first["seed"])].drop_duplicates("mechanism")
    sessions = {r["mechanism"]: pd.read_parquet(root / r["run"] / "sessions.parquet") for _, r in runs.iterrows()}
    fig, ax = new_figure(figsize=(5.5, 4.5))
    plot_sessions(sessions, ax)
    ax.set_title(f"{first['scenario']}, seed {first['seed']}: each EV", fontsize=10)
    return [save_figure(fig, out / "sessions.png")]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m evsim.analysis", description=__doc__.split("\n")[0])
    ap.add_argument("root", help="a multirun directory, or any folder of run directories")
    ap.add_argument("--no-figures", action="store_true")
    ap.add_argument("--out", help="where to write the tables and figures (default: ROOT/analysis)")
    args = ap.parse_args(argv)
    root = Path(args.root)
    try:
        frame = load_sweep(root)
    except EvsimError as exc:
        print(f"evsim.analysis: error: {exc}", file=sys.stderr)
        return 2
    bad = frame[frame["status"] != "complete"]
    out = Path(args.out) if args.out else root / "analysis"
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        print(f"evsim.analysis: error: cannot write the analysis to {str(out)!r} ({exc.strerror}); "
              "choose another folder with --out DIR", file=sys.stderr)
        return 2
    print(f"{len(frame)} runs below {root}: {int((frame['status'] == 'complete').sum())} complete, "
          f"{len(bad)} failed or incomplete")
    for _, r in bad.iterrows():
        print(f"  {r['status'].upper()}: {r['run']}: {r['reason']}")
    if len(bad) == len(frame):
        return 1
    table = compare(frame)
    print(_display(table).to_string(index=False))
    table.to_csv(out / "comparison.csv", index=False)
    (out / "comparison.md").write_text(table.to_markdown(index=False, floatfmt=".4g") + "\n"
                                       if _has_tabulate() else table.to_string(index=False) + "\n")
    frame.to_csv(out / "runs.csv", index=False)
    if not args.no_figures:
        _figures(table, out, frame, root)
    print(f"wrote {out}")
    return 0 if bad.empty else 1


def _has_tabulate() -> bool:
    try:
        import tabulate  # noqa: F401
        return True
    except ImportError:
        return False


if __name__ == "__main__":
    raise SystemExit(main())
