"""Resource augmentation: how much station capacity an online mechanism needs to deliver what
the perfect-foresight optimum delivers at the original limit.

``resource_augmentation(overrides)`` runs ``offline_optimal`` on the configured scenario, then the
online mechanism at the station limit times a factor, and bisects the factor (to ``tol`` of the
original limit) for the smallest one at which the online mechanism delivers at least the offline
energy, less what the stopping rule leaves open (``tol_kw`` times the run's hours). Everything
else is equal: the same sessions, prices and information, the node limits below the station
unchanged, and the DSO's cost coefficient ``a`` that of the original limit (where the scenario
derives ``a`` from its limit, `evsim.formulation.scale_dso_cost`, it is fixed at that value, so
that more capacity is not also cheaper energy). The bisection assumes that the energy the online
mechanism delivers does not fall as its limit grows; every run it made is in ``steps``.
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from evsim.errors import ConfigError

__all__ = ["Augmentation", "augmented_limit", "resource_augmentation", "smallest_factor", "stopping_slack_kwh"]

_QUIET = ("output.figures=false", "output.progress=never", "output.ev_slots=false")


@dataclass(frozen=True)
class Augmentation:
    """The result of `resource_augmentation`."""

    mechanism: str
    factor: float | None  # the smallest factor found to deliver the offline energy; None: not within max_factor
    limit_kw: float  # the original station limit
    offline_delivered_kwh: float  # offline_optimal at the original limit
    delivered_kwh: float | None  # the online mechanism at ``factor`` times the limit
    tolerance_kwh: float  # how far below the offline energy still counts as delivering it
    steps: list[tuple[float, float]] = field(default_factory=list)  # (factor, delivered kWh) of every online run


def resource_augmentation(overrides: Sequence[str] = (), *, mechanism: str = "lagrangian_mpc", tol: float = 0.01,
                          max_factor: float = 2.0, config_dir: str | Path | None = None) -> Augmentation:
    """The smallest station-limit factor (to ``tol``, in (1, ``max_factor``]) at which
    ``mechanism`` on the scenario of ``overrides`` delivers what ``offline_optimal`` delivers
    at the original limit; 1 where it already does, None where ``max_factor`` is not enough."""
    if mechanism == "offline_optimal":
        raise ConfigError("mechanism='offline_optimal' is invalid: the online mechanism to augment, "
                          "not the perfect-foresight reference")
    if not (isinstance(tol, (int, float)) and 0 < tol < 1):
        raise ConfigError(f"tol={tol!r} is invalid: must be a share of the limit in (0, 1)")
    if not (isinstance(max_factor, (int, float)) and max_factor > 1 and math.isfinite(max_factor)):
        raise ConfigError(f"max_factor={max_factor!r} is invalid: must be a finite number > 1")
    from evsim.api import compose
    from evsim.app import run

    base = [*overrides, *_QUIET]
    with tempfile.TemporaryDirectory() as tmp:
        offline = run(compose([*base, "mechanism=offline_optimal"], config_dir=config_dir), Path(tmp), write=False)
    target = float(offline.summary["energy_delivered_kwh"])
    limit = float(offline.slots["station_limit_kw"].iloc[0])
    cfg = compose([*base, f"mechanism={mechanism}"], config_dir=config_dir)
    slack = stopping_slack_kwh(cfg, int(offline.summary["slots"]))
    steps: list[tuple[float, float]] = []

    def delivered(factor: float) -> float:
        limit_at = augmented_limit(cfg.scenario.dso, limit, factor)
        at = [*base, f"mechanism={mechanism}", *(f"{k}={'null' if v is None else repr(v)}" for k, v in
                                                  limit_at.items())]
        with tempfile.TemporaryDirectory() as tmp:
            kwh = float(run(compose(at, config_dir=config_dir), Path(tmp), write=False).summary["energy_delivered_kwh"])
        steps.append((factor, kwh))
        return kwh

    factor, kwh = smallest_factor(delivered, target - slack, tol, max_factor)
    return Augmentation(mechanism=mechanism, factor=factor, limit_kw=limit, offline_delivered_kwh=target,
                        delivered_kwh=kwh, tolerance_kwh=slack, steps=steps)


def augmented_limit(dso, limit_kw: float, factor: float) -> dict[str, float | None]:
    """The settings (dotted keys) of the station limit ``limit_kw`` times ``factor``, everything
    else equal: the DSO's cost coefficient ``a`` that of the original limit (where the scenario
    derives it from its limit, `evsim.formulation.scale_dso_cost`: more capacity is not also
    cheaper energy). ``dso``: the scenario's ``dso`` config node."""
    from evsim.formulation import scale_dso_cost
    a = (float(dso.a_c_per_kw2h) if dso.a_c_per_kw2h is not None
         else scale_dso_cost(limit_kw, float(dso.b_c_per_kwh), float(dso.marginal_cost_at_limit_c_per_kwh)))
    return {"scenario.dso.p_l_max_kw": factor * limit_kw, "scenario.dso.p_l_max_kw_per_session": None,
            "scenario.dso.a_c_per_kw2h": a}


def stopping_slack_kwh(cfg, n_slots: int) -> float:
    """How far below a target the online mechanism's energy still counts as reaching it: what its
    stopping rule leaves open, ``tol_kw`` (1e-3 kW where it has none) over the run's hours."""
    return float(cfg.mechanism.get("tol_kw", 1e-3)) * n_slots * float(cfg.scenario.dt_h)


def smallest_factor(delivered: Callable[[float], float], target_kwh: float, tol: float,
                    max_factor: float) -> tuple[float | None, float | None]:
    """The smallest factor in [1, ``max_factor``] (bisected to ``tol``) at which ``delivered``
    (the energy at a factor) reaches ``target_kwh``, and that energy; (None, None) where
    ``max_factor`` does not. Assumes the energy does not fall as the factor grows."""
    reached = delivered(1.0)
    if reached >= target_kwh:
        return 1.0, reached
    hi_kwh = delivered(max_factor)
    if hi_kwh < target_kwh:
        return None, None
    lo, hi = 1.0, float(max_factor)
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        kwh = delivered(mid)
        if kwh >= target_kwh:
            hi, hi_kwh = mid, kwh
        else:
            lo = mid
    return hi, hi_kwh
