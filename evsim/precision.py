"""How closely two runs of one config agree on different machines, from the stopping rules.

Same config, seed, machine and package versions give byte-identical frames. Another CPU (other
BLAS kernels, numba code compiled for another host) changes the rounding of every float, and
the iterative solvers then stop at a slightly different iterate inside their tolerances. What
they guarantee, and so what a check of a computed number against a committed one may ask:

- **power** [kW]: the price loop stops when every slot of the horizon is balanced to ``tol_kw``
  (``max_tau |P_l - sum p| <= tol_kw``), so a slot's powers move by at most ``tol_kw``;
- **price** [c/kWh]: the DSO's marginal cost ``2 a P + b`` over that imbalance, ``2 a tol_kw``
  (the agents' responses only narrow it: an imbalance ``r`` moves the price by at most
  ``r / (dP_l/dlambda)``); statistics of a price series (mean, std, min, max) by no more;
- **energy** [kWh]: the powers over the run, ``tol_kw * duration_h``;
- **everything derived** (money, ratios, correlations, shares): the relative error of its
  inputs, ``energy / energy_scale + price / price_scale``, times ``max(|value|, 1)``;
- **counts** (sessions, slots over the limit, slots not converged): exactly;
- **iteration counts and times**: not compared (they depend on the rounding, by design).

`differences` compares two nested numbers structures (as a study's ``numbers.json``) key by
key with these tolerances and their structure exactly; `frame_differences` two tables.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import pandas as pd

__all__ = ["NOT_COMPARED", "Precision", "differences", "frame_differences"]

# keys whose values depend on rounding by design: iteration counts and wall times
NOT_COMPARED = re.compile(r"iteration|rounds|wall|time_s|_ms(_|$)")
_STATS = {"mean", "std", "min", "max", "median"}


@dataclass(frozen=True)
class Precision:
    """Tolerances of one run's numbers (module docstring: how each is derived)."""

    power_kw: float
    price_c_per_kwh: float
    energy_kwh: float
    relative: float

    @classmethod
    def of_stopping_rule(cls, *, tol_kw: float, a_c_per_kw2h: float, duration_h: float, energy_scale_kwh: float,
                         price_scale_c_per_kwh: float) -> Precision:
        """The tolerances of a run balanced to ``tol_kw`` under a DSO of quadratic cost
        ``a_c_per_kw2h`` over ``duration_h``; the scales are the smallest energy and the
        smallest mean price that the derived numbers are made of."""
        energy = tol_kw * duration_h
        price = 2.0 * a_c_per_kw2h * tol_kw
        return cls(power_kw=tol_kw, price_c_per_kwh=price, energy_kwh=energy,
                   relative=energy / energy_scale_kwh + price / price_scale_c_per_kwh)

    def tolerance(self, path: str, reference: float) -> float | None:
        """The tolerance of the number at ``path`` (dotted keys, the last one its name), or None
        for a number that is not compared."""
        names = [p for p in re.split(r"[.\[\]]", path) if p and not p.isdigit() and not p.startswith("row ")]
        leaf = names[-1] if names else ""
        parent = names[-2] if len(names) > 1 else ""
        if NOT_COMPARED.search(leaf) or NOT_COMPARED.search(parent):
            return None
        unit = leaf.split("_")
        derived = self.relative * max(abs(reference), 1.0)
        if {"ratio", "corr", "pct", "eur", "paid"} & set(unit):  # money and what is made of it
            return derived
        if "c_per_kwh" in leaf or leaf.startswith("price_std") or ("price" in parent and leaf in _STATS):
            return self.price_c_per_kwh
        if "kwh" in unit:
            return self.energy_kwh
        if "kw" in unit:
            return self.power_kw
        return derived


def _is_count(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def differences(got, ref, precision: Precision, path: str = "") -> list[str]:
    """Where ``got`` differs from ``ref`` beyond ``precision``: keys, lengths, types and counts
    exactly, floats within their tolerance; each difference as one line."""
    if isinstance(ref, dict):
        if not isinstance(got, dict) or set(got) != set(ref):
            keys = sorted(set(got) ^ set(ref)) if isinstance(got, dict) else type(got).__name__
            return [f"{path or '.'}: keys differ ({keys})"]
        return [d for k in ref for d in differences(got[k], ref[k], precision, f"{path}.{k}" if path else k)]
    if isinstance(ref, list):
        if not isinstance(got, list) or len(got) != len(ref):
            return [f"{path}: length {len(got) if isinstance(got, list) else type(got).__name__} != {len(ref)}"]
        return [d for i, (g, r) in enumerate(zip(got, ref, strict=True))
                for d in differences(g, r, precision, f"{path}[{i}]")]
    if isinstance(ref, float) or isinstance(got, float):
        if ref is None or got is None:
            return [] if got is ref else [f"{path}: {got!r} != {ref!r}"]
        tol = precision.tolerance(path, float(ref))
        if tol is None:
            return []
        g, r = float(got), float(ref)
        if math.isnan(r) or math.isnan(g):
            return [] if math.isnan(r) and math.isnan(g) else [f"{path}: {g!r} != {r!r}"]
        return [] if abs(g - r) <= tol else [f"{path}: {g!r} != {r!r} (tolerance {tol:.3g})"]
    if _is_count(ref) and _is_count(got) and precision.tolerance(path, float(ref)) is None:
        return []
    return [] if got == ref else [f"{path}: {got!r} != {ref!r}"]


def frame_differences(got: pd.DataFrame, ref: pd.DataFrame, precision: Precision) -> list[str]:
    """`differences` for two tables row by row: the same columns, rows and text cells exactly,
    each number by its column's name."""
    if list(got.columns) != list(ref.columns) or len(got) != len(ref):
        return [f"columns or rows differ: {list(got.columns)} x {len(got)} != {list(ref.columns)} x {len(ref)}"]
    out = []
    for i, (g, r) in enumerate(zip(got.to_dict("records"), ref.to_dict("records"), strict=True)):
        out += differences(g, r, precision, f"row {i}")
    return out
