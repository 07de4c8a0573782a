"""Matplotlib figures of a run. Each ``plot_*`` draws on ``ax`` (or a new one) and returns it;
nothing here calls ``plt.show()``."""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from evsim.results import Results, atomic_write_bytes  # noqa: E402

__all__ = ["plot_load", "plot_price", "plot_storage", "plot_convergence", "save_run_figures", "save_figure"]


def _hours(slots: pd.DataFrame) -> np.ndarray:
    return slots["t_min"].to_numpy() / 60.0


def _ax(ax):
    if ax is None:
        _, ax = plt.subplots(figsize=(8, 3.2))
    return ax


def plot_load(slots: pd.DataFrame, ax=None, label: str = "station load"):
    """Station load, grid power and the station limit [kW] over the run."""
    ax = _ax(ax)
    h = _hours(slots)
    ax.step(h, slots["load_kw"], where="post", label=label, lw=1.6)
    if np.any(slots["storage_kw"].to_numpy() != 0):
        ax.step(h, slots["grid_kw"], where="post", label="grid $P_l - P_s$", lw=1.2, ls="--")
    ax.step(h, slots["station_limit_kw"], where="post", color="k", lw=0.8, ls=":", label="station limit")
    ax.set_xlabel("time [h from start]")
    ax.set_ylabel("power [kW]")
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    return ax


def plot_price(slots: pd.DataFrame, ax=None, label: str = "price"):
    """The real-time price [c/kWh] of each slot."""
    ax = _ax(ax)
    ax.step(_hours(slots), slots["price_c_per_kwh"], where="post", label=label, lw=1.6)
    ax.set_xlabel("time [h from start]")
    ax.set_ylabel("price [c/kWh]")
    ax.grid(alpha=0.3)
    return ax


def plot_storage(slots: pd.DataFrame, ax=None):
    """Storage state of charge [kWh] and power [kW]."""
    ax = _ax(ax)
    h = _hours(slots)
    ax.plot(h + slots["t_min"].diff().median() / 60.0 if len(h) > 1 else h, slots["storage_soc_kwh"],
            marker=".", label="state of charge [kWh]")
    ax.set_ylabel("state of charge [kWh]")
    ax2 = ax.twinx()
    ax2.step(h, slots["storage_kw"], where="post", color="tab:red", lw=1.0, label="storage power [kW]")
    ax2.set_ylabel("power [kW] (> 0 discharges)")
    ax.set_xlabel("time [h from start]")
    ax.grid(alpha=0.3)
    return ax


def plot_convergence(iterations: pd.DataFrame, ax=None, max_slots: int = 12):
    """Balance residual against price iteration, one line per slot (a sample of slots)."""
    ax = _ax(ax)
    slots = np.unique(iterations["slot"].to_numpy())
    pick = slots[np.linspace(0, slots.size - 1, min(max_slots, slots.size)).astype(int)] if slots.size else slots
    for k in pick:
        it = iterations[iterations["slot"] == k]
        ax.semilogy(it["iteration"], np.maximum(it["residual_kw"], 1e-12), lw=1, label=f"slot {k}")
    ax.set_xlabel("price iteration")
    ax.set_ylabel("max |P_l - sum p| [kW]")
    ax.grid(alpha=0.3, which="both")
    if pick.size:
        ax.legend(fontsize=6, ncol=2)
    return ax


def save_figure(fig, path: Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path


def save_run_figures(results: Results, fig_dir: Path, title: str = "") -> list[Path]:
    """The standard figures of a run: load, price, storage (if any), convergence (if any)."""
    fig_dir = Path(fig_dir)
    out = []
    fig, ax = plt.subplots(figsize=(8, 3.2))
    plot_load(results.slots, ax)
    ax.set_title(f"{title} load".strip())
    out.append(save_figure(fig, fig_dir / "load.png"))
    fig, ax = plt.subplots(figsize=(8, 3.2))
    plot_price(results.slots, ax)
    ax.set_title(f"{title} price".strip())
    out.append(save_figure(fig, fig_dir / "price.png"))
    if results.slots["storage_soc_kwh"].notna().any():
        fig, ax = plt.subplots(figsize=(8, 3.2))
        plot_storage(results.slots, ax)
        ax.set_title(f"{title} storage".strip())
        out.append(save_figure(fig, fig_dir / "storage.png"))
    if len(results.iterations):
        fig, ax = plt.subplots(figsize=(8, 3.2))
        plot_convergence(results.iterations, ax)
        ax.set_title(f"{title} convergence".strip())
        out.append(save_figure(fig, fig_dir / "convergence.png"))
    return out
