"""The checks of a `evsim.market.SlotProblem`, made when it is built: shapes first (the value
checks need consistent shapes), then values. Each returns its errors as sentences; the problem
raises one `evsim.errors.ProblemError` with all of them. The problem is read by its attributes
(nothing here imports `evsim.market`)."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["shape_errors", "value_errors"]


def shape_errors(p: Any) -> list[str]:
    """What is wrong with the problem's shapes: one row per EV, one entry per slot of the horizon."""
    errors: list[str] = []
    H, n = p.horizon, p.ev_id.shape[0]
    if H < 1:
        errors.append(f"horizon ({H}) must be >= 1")
    if not p.dt_h > 0:
        errors.append(f"dt_h ({p.dt_h}) must be > 0")
    for name in ("e_kwh", "p_max_kw", "p_min_kw", "eta", "w", "window", "last_fraction", "start"):
        if getattr(p, name).shape != (n,):
            errors.append(f"{name} has shape {getattr(p, name).shape}, expected ({n},) = (n_ev,)")
    for name in ("b_c_per_kwh", "p_l_min_kw", "p_l_max_kw"):
        if getattr(p, name).shape != (H,):
            errors.append(f"{name} has shape {getattr(p, name).shape}, expected ({H},) = (horizon,)")
    ev = p.early_value_c_per_kwh
    if ev is not None and ev.shape != (n, H):
        errors.append(f"early_value_c_per_kwh has shape {ev.shape}, expected ({n}, {H}) = (n_ev, horizon)")
    if p.prev_price_c_per_kwh.size < 1:
        errors.append("prev_price_c_per_kwh must have at least one entry")
    nd = p.nodes
    if nd is not None and (nd.group.shape != (n,) or nd.limit_kw.shape != (nd.n_nodes, H)):
        errors.append(f"nodes has groups of shape {nd.group.shape} and limits of shape {nd.limit_kw.shape}, "
                      f"expected ({n},) and ({nd.n_nodes}, {H})")
    return errors


def _ev_checks(p: Any) -> list[tuple[np.ndarray, str]]:
    """Each per-EV condition of the problem's values (True where it holds) and what it requires."""
    H = p.horizon
    checks = [
        (p.e_kwh >= 0, "e_kwh must be >= 0"),
        (p.p_max_kw > 0, "p_max_kw must be > 0"),
        (p.p_min_kw >= 0, "p_min_kw must be >= 0"),
        (p.p_min_kw <= p.p_max_kw, "p_min_kw must be <= p_max_kw"),
        ((p.eta > 0) & (p.eta <= 1), "eta must be in (0, 1]"),
        (p.w > 0, "w must be > 0"),
        ((p.window >= 0) & (p.window <= H), f"window must be in [0, horizon={H}]"),
        ((p.last_fraction > 0) & (p.last_fraction <= 1), "last_fraction must be in (0, 1]"),
        (p.p_min_kw * p.eta * p.dt_h * p.planned_slots <= p.e_kwh * (1 + 1e-12) + 1e-12,
         "p_min_kw * eta * dt_h * planned_slots must not exceed e_kwh (the request would be infeasible)"),
    ]
    if p.window_start is not None:  # (without it every EV is plugged in: start 0)
        start = p.window_start
        checks += [((start >= 0) & ((start < p.window) | (start == 0)), "window_start must be in [0, window)"),
                   ((start == 0) | (p.p_min_kw == 0), "p_min_kw must be 0 for an EV not yet arrived")]
    return checks


def value_errors(p: Any) -> list[str]:
    """What is wrong with the problem's values (each EV's named by its ``ev_id``, at most five).
    Each check is one array operation; only a check that fails looks for its rows."""
    errors: list[str] = []
    n = p.ev_id.shape[0]
    for name, arr in (("e_kwh", p.e_kwh), ("p_max_kw", p.p_max_kw), ("p_min_kw", p.p_min_kw),
                      ("eta", p.eta), ("w", p.w), ("b_c_per_kwh", p.b_c_per_kwh)):
        finite = np.isfinite(arr)
        if not finite.all():
            errors.append(f"{name} has non-finite entries at rows {np.flatnonzero(~finite)[:5].tolist()}")
    if errors:  # the comparisons below would repeat them
        return errors
    for ok, msg in _ev_checks(p):
        if not ok.all():
            errors.append(f"{msg}: ev_id {p.ev_id[np.flatnonzero(~ok)[:5]].tolist()}")
    ev = p.early_value_c_per_kwh
    if ev is not None and not np.isfinite(ev).all():
        errors.append("early_value_c_per_kwh must be finite")
    uw = p.unmet_weight
    if uw is not None and (uw.shape != (n,) or not ((uw > 0) & (uw <= 1)).all()):
        errors.append(f"unmet_weight must have shape ({n},) and entries in (0, 1]")
    if not p.a_c_per_kw2h > 0:
        errors.append(f"a_c_per_kw2h ({p.a_c_per_kw2h}) must be > 0")
    if (p.p_l_min_kw > p.p_l_max_kw).any():
        errors.append("p_l_min_kw must be <= p_l_max_kw at every tau")
    if not p.pi_c_per_kwh > 0:
        errors.append(f"pi_c_per_kwh ({p.pi_c_per_kwh}) must be > 0")
    ids = p.ev_id  # (the world's rows are sorted: unique without a sort)
    if not (n < 2 or (ids[1:] > ids[:-1]).all() or np.unique(ids).size == n):
        errors.append("ev_id must be unique")
    return errors
