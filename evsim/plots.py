"""Matplotlib figures of a run. Each ``plot_*`` draws on ``ax`` (or a new one) and returns it.

Figures are made with matplotlib's object-oriented API (`new_figure`), never through pyplot's
global state: importing evsim does not change the backend of a notebook or a GUI, and nothing
here calls ``plt.show()``. Dated scenarios (ACN days, traces with timestamps) are drawn against
clock time, the others against hours from the start.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib import colormaps
from matplotlib.dates import AutoDateLocator, ConciseDateFormatter
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from evsim.results import Results, atomic_write_bytes

__all__ = [
    "STYLES",
    "format_time_axis",
    "new_figure",
    "plot_convergence",
    "plot_load",
    "plot_nodes",
    "plot_price",
    "plot_sessions",
    "plot_storage",
    "save_figure",
    "save_run_figures",
    "step_slots",
    "time_axis",
]

# one look per mechanism wherever runs are compared; the optimisers that agree to 1e-9 are drawn
# thick and translucent under thin dashed lines, so that neither hides the other
STYLES = {
    "uncontrolled": {"color": "tab:gray", "lw": 1.4, "ls": "-"},
    "lagrangian_mpc": {"color": "tab:blue", "lw": 3.0, "ls": "-", "alpha": 0.55},
    "centralised": {"color": "tab:orange", "lw": 1.2, "ls": "--"},
    "offline_optimal": {"color": "tab:green", "lw": 1.2, "ls": "-."},
}


def new_figure(nrows: int = 1, ncols: int = 1, figsize=(8, 3.2), **kwargs):
    """A figure and its axes, without pyplot (``sharex`` etc. as for ``Figure.subplots``)."""
    fig = Figure(figsize=figsize, layout="constrained")
    return fig, fig.subplots(nrows, ncols, **kwargs)


def time_axis(slots: pd.DataFrame) -> tuple[np.ndarray, str]:
    """The x values of a run's slots and their label: clock time where the run has a date."""
    if "time" in slots.columns and slots["time"].notna().all():
        return slots["time"].to_numpy(), "local time"
    return slots["t_min"].to_numpy() / 60.0, "time [h from start]"


def _slot_edges(slots: pd.DataFrame) -> tuple[np.ndarray, str]:
    """The x values of the slot starts plus the end of the last slot (for step plots)."""
    x, label = time_axis(slots)
    if len(x) == 0:
        return x, label
    dt = (slots["t_min"].iloc[1] - slots["t_min"].iloc[0]) if len(slots) > 1 else 15
    end = x[-1] + (np.timedelta64(int(dt), "m") if label == "local time" else dt / 60.0)
    return np.append(x, end), label


def step_slots(ax, slots: pd.DataFrame, values, **kwargs):
    """A slot series drawn as steps over each slot's whole length."""
    x, _ = _slot_edges(slots)
    v = np.asarray(values, dtype=float)
    return ax.step(x, np.append(v, v[-1:]), where="post", **kwargs)


def format_time_axis(ax, slots: pd.DataFrame) -> None:
    _, label = time_axis(slots)
    if label == "local time":
        loc = AutoDateLocator()
        ax.xaxis.set_major_locator(loc)
        ax.xaxis.set_major_formatter(ConciseDateFormatter(loc))
    ax.set_xlabel(label)


def _ax(ax):
    if ax is None:
        _, ax = new_figure()
    return ax


def plot_load(slots: pd.DataFrame, ax=None, label: str = "station load", style: dict | None = None):
    """Station load, grid power and the station limit [kW] over the run."""
    ax = _ax(ax)
    step_slots(ax, slots, slots["load_kw"], label=label, **(style or {"lw": 1.6}))
    if np.any(slots["storage_kw"].to_numpy() != 0):
        step_slots(ax, slots, slots["grid_kw"], label="grid $P_l - P_s$", lw=1.2, ls="--")
    step_slots(ax, slots, slots["station_limit_kw"], color="k", lw=0.8, ls=":", label="station limit")
    over = slots["over_limit"].to_numpy(dtype=bool) if "over_limit" in slots.columns else np.zeros(len(slots), bool)
    if over.any():
        ax.fill_between(_slot_edges(slots)[0][:-1], slots["station_limit_kw"], slots["load_kw"], where=over,
                        step="post", color="tab:red", alpha=0.35, label=f"over the limit ({int(over.sum())} slots)")
    format_time_axis(ax, slots)
    ax.set_ylabel("power [kW]")
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    return ax


def plot_price(slots: pd.DataFrame, ax=None, label: str = "station price", style: dict | None = None,
               energy_price: bool = True):
    """The real-time price [c/kWh] of each slot, with the exogenous energy price ``b`` it starts from."""
    ax = _ax(ax)
    step_slots(ax, slots, slots["price_c_per_kwh"], label=label, **(style or {"lw": 1.6}))
    if energy_price:
        step_slots(ax, slots, slots["b_c_per_kwh"], color="k", lw=0.9, ls="--", label="energy price $b$ (exogenous)")
    format_time_axis(ax, slots)
    ax.set_ylabel("price [c/kWh]")
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    return ax


def plot_storage(slots: pd.DataFrame, ax=None):
    """Storage state of charge [kWh] (at the end of each slot) and power [kW]."""
    ax = _ax(ax)
    x, _ = _slot_edges(slots)
    soc = ax.plot(x[1:], slots["storage_soc_kwh"], marker=".", color="tab:blue", label="state of charge (end of slot)")
    ax.set_ylabel("state of charge [kWh]")
    ax2 = ax.twinx()
    power = step_slots(ax2, slots, slots["storage_kw"], color="tab:red", lw=1.0, label="storage power (> 0 discharges)")
    ax2.set_ylabel("storage power [kW]")
    ax.legend(handles=soc + power, loc="upper right", fontsize=8)
    format_time_axis(ax, slots)
    ax.grid(alpha=0.3)
    return ax


def plot_convergence(iterations: pd.DataFrame, ax=None, max_slots: int = 12):
    """Balance residual against price round for a sample of the slots that needed more than one
    round (colour = slot, on a colour bar); slots settled in one round are counted in the title."""
    ax = _ax(ax)
    rounds = iterations.groupby("slot")["iteration"].max() if len(iterations) else pd.Series(dtype=int)
    multi = rounds[rounds > 1].index.to_numpy()
    pick = multi[np.linspace(0, multi.size - 1, min(max_slots, multi.size)).astype(int)] if multi.size else multi
    pick = np.unique(pick)
    cmap = colormaps["viridis"]
    lo, hi = (int(rounds.index.min()), int(rounds.index.max())) if len(rounds) else (0, 1)
    for k in pick:
        it = iterations[iterations["slot"] == k]
        c = cmap((k - lo) / max(hi - lo, 1))
        ax.semilogy(it["iteration"], np.maximum(it["residual_kw"], 1e-12), lw=1, marker=".", ms=3, color=c)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("price round")
    ax.set_ylabel("max |P_l - sum p| [kW]")
    ax.grid(alpha=0.3, which="both")
    if pick.size:
        from matplotlib.cm import ScalarMappable
        from matplotlib.colors import Normalize
        ax.figure.colorbar(ScalarMappable(Normalize(lo, hi), cmap), ax=ax, label="slot")
    ax.set_title(f"{pick.size} of {multi.size} slots with more than one round shown; "
                 f"{int((rounds <= 1).sum())} slots settled in one round", fontsize=8)
    return ax


def plot_sessions(sessions: dict[str, pd.DataFrame], ax=None):
    """What each EV got against what it asked for [kWh], one colour per run (mechanism)."""
    ax = _ax(ax)
    top = 0.0
    # a marker and size per run, so that runs that agree exactly still show as a combined mark
    marks = (("o", 18), ("+", 80), ("x", 28), ("^", 14), ("s", 10))
    for i, (name, s) in enumerate(sessions.items()):
        style = STYLES.get(name, {})
        marker, size = marks[i % len(marks)]
        ax.scatter(s["requested_kwh"], s["delivered_kwh"], s=size, alpha=0.8, lw=1.2,
                   color=style.get("color", f"C{i}"), marker=marker, label=name)
        top = max(top, float(np.max(s["requested_kwh"].to_numpy(), initial=0.0)))
    ax.plot([0, top], [0, top], color="k", lw=0.8, ls=":", label="delivered = requested")
    ax.set_xlabel("requested [kWh]")
    ax.set_ylabel("delivered [kWh]")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return ax


def _busiest_nodes(nodes: pd.DataFrame, most: int) -> list[str]:
    """The root and the nodes that came nearest their limit (setpoint load / limit), at most ``most``."""
    names = list(nodes["node"].cat.categories)
    peak = nodes.assign(use=nodes["setpoint_load_kw"] / nodes["limit_kw"].where(nodes["limit_kw"] > 0)).groupby(
        "node", observed=True)["use"].max()
    below = sorted(names[1:], key=lambda n: (-float(peak.get(n, 0.0) if np.isfinite(peak.get(n, 0.0)) else 0.0),
                                             names.index(n)))
    return [names[0], *below[:most - 1]]


def plot_nodes(nodes: pd.DataFrame, slots: pd.DataFrame, most: int = 6) -> Figure:
    """The network's nodes: each one's load of the setpoints (the highest of each slot) against
    its limit, the slots over it shaded, and its price on a second axis, one scale for all
    panels: the root's energy price, a node's congestion price (the extra a kWh drawn below it
    pays; none where the mechanism sets no congestion prices). The root and the nodes nearest
    their limits, at most ``most`` panels."""
    from matplotlib.artist import Artist
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    show = _busiest_nodes(nodes, most)
    shown = nodes[nodes["node"].isin(show)]
    price_all = shown["price_c_per_kwh"].to_numpy(dtype=float)
    has_price = np.isfinite(price_all).any() and np.nanmax(np.abs(price_all), initial=0.0) > 0
    p_lo = min(0.0, float(np.nanmin(price_all))) if has_price else 0.0
    p_hi = max(1.0, 1.1 * float(np.nanmax(price_all))) if has_price else 1.0
    fig, axes = new_figure(len(show), 1, figsize=(8, 1.5 + 1.45 * len(show)), sharex=True, squeeze=False)
    any_over = False
    for i, (ax, name) in enumerate(zip(axes[:, 0], show, strict=True)):
        part = nodes[nodes["node"] == name].sort_values("slot")
        step_slots(ax, slots, part["setpoint_load_kw"].to_numpy(), color="tab:blue", lw=1.2)
        step_slots(ax, slots, part["limit_kw"].to_numpy(), color="black", lw=1.0, ls="--")
        over = part["setpoint_load_kw"].to_numpy() > part["limit_kw"].to_numpy() * (1 + 1e-9) + 1e-9
        if over.any():
            any_over = True
            ax.fill_between(_slot_edges(slots)[0][:-1], part["limit_kw"], part["setpoint_load_kw"], where=over,
                            step="post", color="tab:red", alpha=0.35)
        price = part["price_c_per_kwh"].to_numpy()
        if has_price and np.isfinite(price).any():
            tw = ax.twinx()
            step_slots(tw, slots, np.nan_to_num(price), color="tab:orange", lw=0.9, alpha=0.8)
            tw.set_ylim(p_lo, p_hi)
            tw.set_ylabel(("energy" if i == 0 else "congestion") + "\nprice [c/kWh]", color="tab:orange", fontsize=7)
            tw.tick_params(axis="y", labelcolor="tab:orange", labelsize=7)
        ax.set_ylabel("load [kW]", fontsize=8)
        ax.set_title(name + (" (the station limit)" if i == 0 else ""), fontsize=9, loc="left")
        ax.set_ylim(bottom=0)
    handles: list[Artist] = [Line2D([], [], color="tab:blue", lw=1.2, label="load of the setpoints"),
                             Line2D([], [], color="black", lw=1.0, ls="--", label="limit")]
    if any_over:
        handles.append(Patch(color="tab:red", alpha=0.35, label="over the limit"))
    if has_price:
        handles.append(Line2D([], [], color="tab:orange", lw=0.9,
                              label="price: energy (station), congestion (nodes); one scale"))
    fig.legend(handles=handles, fontsize=7, loc="outside lower center", ncols=len(handles))
    format_time_axis(axes[-1, 0], slots)
    return fig


def plot_comms(slots: pd.DataFrame, deadline_s: float | None = None, ax=None):
    """Each slot's simulated time to clear (``comms.clock=simulated``, `evsim.comms`) against the
    deadline, the slots that missed it or fell back marked."""
    ax = _ax(ax)
    x, _ = time_axis(slots)
    clear_s = slots["clear_ms"].to_numpy() / 1e3
    step_slots(ax, slots, clear_s, color="tab:blue", lw=1.2, label="time to clear")
    if deadline_s is not None:
        ax.axhline(deadline_s, color="tab:red", lw=0.9, ls="--", label=f"deadline ({deadline_s:g} s)")
    fell = slots["comms_fallback"].to_numpy() != ""
    if fell.any():
        ax.plot(x[fell], clear_s[fell], "v", color="tab:red", ms=4, ls="none", label="fell back")
    ax.set_ylabel("simulated time to clear [s]")
    ax.legend(fontsize=8)
    return ax


def plot_fairness(sessions: pd.DataFrame):
    """Who got what they asked for: the share delivered, and each group's share of the unmet
    energy, by the hour the session arrived and by the size of its request
    (`evsim.metrics.fairness_by`)."""
    from evsim.metrics import fairness_by
    fig, axes = new_figure(1, 2, figsize=(9, 3.6))
    for ax, by, label in ((axes[0], "arrival_hour", "arrival hour"), (axes[1], "request_kwh", "request [kWh]")):
        t = fairness_by(sessions, by)
        x = np.arange(len(t))
        ax.bar(x - 0.2, 100 * t["delivered_share"], 0.4, color="tab:blue", label="delivered, % of requested")
        ax.bar(x + 0.2, 100 * t["unmet_share"], 0.4, color="tab:red", label="share of all unmet energy, %")
        ax.set_xticks(x, [str(v) for v in t[by]], fontsize=7)
        ax.set_xlabel(label)
        ax.set_ylim(0, 105)
    axes[0].set_ylabel("%")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=7, loc="outside lower center", ncols=2)
    return fig


def save_figure(fig, path: Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    atomic_write_bytes(path, buf.getvalue())
    return path


def save_run_figures(results: Results, fig_dir: Path, title: str = "") -> list[Path]:
    """The standard figures of a run: load, price, storage (if any), convergence (if any), and
    what each EV got against what it asked for."""
    fig_dir = Path(fig_dir)
    out = []
    slots = results.slots
    for name, draw in (("load", plot_load), ("price", plot_price)):
        fig, ax = new_figure()
        draw(slots, ax)
        ax.set_title(f"{title} {name}".strip())
        out.append(save_figure(fig, fig_dir / f"{name}.png"))
    if slots["storage_soc_kwh"].notna().any():
        fig, ax = new_figure()
        plot_storage(slots, ax)
        ax.set_title(f"{title} storage".strip())
        out.append(save_figure(fig, fig_dir / "storage.png"))
    if len(results.iterations):
        fig, ax = new_figure(figsize=(8, 3.6))
        plot_convergence(results.iterations, ax)
        fig.suptitle(f"{title} convergence".strip())
        out.append(save_figure(fig, fig_dir / "convergence.png"))
    if len(results.nodes) and results.nodes["node"].nunique() > 1:
        fig = plot_nodes(results.nodes, slots)
        fig.suptitle(f"{title} network: load against each limit".strip())
        out.append(save_figure(fig, fig_dir / "nodes.png"))
    if "clear_ms" in slots:
        fig, ax = new_figure()
        plot_comms(slots, results.summary.get("comms_deadline_s"), ax)
        format_time_axis(ax, slots)
        ax.set_title(f"{title} negotiation in simulated time".strip())
        out.append(save_figure(fig, fig_dir / "comms.png"))
    if len(results.sessions) and (results.sessions["requested_kwh"] > 0).any():
        fig = plot_fairness(results.sessions)
        fig.suptitle(f"{title} fairness: Jain's index {results.summary.get('jain_index', float('nan')):.3f}".strip())
        out.append(save_figure(fig, fig_dir / "fairness.png"))
    if len(results.sessions):
        fig, ax = new_figure(figsize=(5, 4.2))
        plot_sessions({results.summary.get("mechanism", "run"): results.sessions}, ax)
        ax.set_title(f"{title} sessions".strip())
        out.append(save_figure(fig, fig_dir / "sessions.png"))
    return out
