"""The EV battery's charging curve (``scenario.ev.battery=taper``).

A two-stage curve, as acnportal's two-stage battery: the charger may draw the EV's full power
``p_max`` up to the transition state of charge ``taper_soc``, then at most
``p_max (1 - soc) / (1 - taper_soc)``, falling linearly to zero at full. The battery gains
``eta`` times what the charger draws, so the state of charge ``soc`` (0..1) of a battery of
``capacity_kwh`` moves as ``d soc / dt = eta min(p, P(soc)) / capacity``.

`energy_kwh` integrates this exactly over a slot (constant power until the curve falls to the
setpoint, then the exponential approach to full that the linear taper gives), so the energy an EV
receives does not depend on the slot length. `power_limit_kw` is what an EV can take at the start
of a slot: the mechanisms see it as the EV's ``p_max`` for that slot.

What the sessions do not say (capacities, states of charge at arrival) is the documented
assumption of `battery_of_sessions`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Batteries", "battery_of_sessions", "energy_kwh", "power_limit_kw"]


@dataclass(frozen=True, eq=False)
class Batteries:
    """Every session's battery: capacity [kWh] and state of charge at arrival (0..1)."""

    capacity_kwh: np.ndarray
    soc_arrival: np.ndarray
    taper_soc: float = 0.8


def power_limit_kw(p_max_kw, soc, taper_soc: float) -> np.ndarray:
    """The most the charger may draw at state of charge ``soc`` [kW]."""
    soc = np.asarray(soc, dtype=float)
    return np.asarray(p_max_kw, dtype=float) * np.clip((1.0 - soc) / (1.0 - taper_soc), 0.0, 1.0)


def energy_kwh(soc, p_kw, p_max_kw, eta, capacity_kwh, taper_soc: float, hours) -> np.ndarray:
    """Energy the battery gains [kWh] when the charger is set to ``p_kw`` for ``hours`` from
    state of charge ``soc``, along the two-stage curve (exact)."""
    soc = np.asarray(soc, dtype=float)
    cap = np.asarray(capacity_kwh, dtype=float)
    eta = np.asarray(eta, dtype=float)
    p_max = np.asarray(p_max_kw, dtype=float)
    T = np.maximum(np.asarray(hours, dtype=float), 0.0)
    p = np.clip(np.asarray(p_kw, dtype=float), 0.0, p_max)
    with np.errstate(divide="ignore", invalid="ignore"):
        # the state of charge where the curve falls to the setpoint: constant power below it
        s_star = np.where(p >= p_max, taper_soc, 1.0 - (1.0 - taper_soc) * p / p_max)
        rate = eta * p / cap  # d soc / dt at constant power [1/h]
        t_a = np.where(rate > 0, np.maximum(s_star - soc, 0.0) / rate, np.inf)
        k = eta * p_max / ((1.0 - taper_soc) * cap)  # the taper's decay rate [1/h]
        s_from = np.maximum(soc, s_star)
        tapered = 1.0 - (1.0 - s_from) * np.exp(-k * np.maximum(T - t_a, 0.0))
    s_end = np.where(p <= 0, soc, np.where(t_a >= T, soc + rate * T, tapered))
    return np.maximum(cap * (np.minimum(s_end, 1.0) - soc), 0.0)


def battery_of_sessions(energy_kwh_requested, capacity_choices_kwh, departure_soc: float, taper_soc: float, *,
                        weights=None, rng: np.random.Generator | None = None, capacity_kwh=None,
                        soc_arrival=None) -> Batteries:
    """Each session's battery, where the data give none. Capacity: drawn from
    ``capacity_choices_kwh`` with ``weights`` (from ``rng``), or without weights the smallest
    choice whose ``departure_soc`` holds the request (the largest if none does, as acnportal sizes
    the batteries of ACN-Data sessions). State of charge at arrival: what the request would bring
    to ``departure_soc``, at least 0 (a request above ``capacity`` cannot be met in full).
    ``capacity_kwh`` and ``soc_arrival``, where the data give them, are taken as they are."""
    e = np.asarray(energy_kwh_requested, dtype=float)
    choices = np.sort(np.asarray(capacity_choices_kwh, dtype=float))
    if capacity_kwh is not None:
        cap = np.asarray(capacity_kwh, dtype=float)
    elif weights:
        if rng is None:
            raise TypeError("battery_of_sessions: capacities drawn with weights need an rng")
        order = np.argsort(np.asarray(capacity_choices_kwh, dtype=float), kind="stable")
        w = np.asarray(weights, dtype=float)[order]
        cap = rng.choice(choices, size=e.size, p=w / w.sum())
    else:
        fits = e[:, None] <= departure_soc * choices[None, :]
        idx = np.where(fits.any(axis=1), np.argmax(fits, axis=1), choices.size - 1)
        cap = choices[idx]
    soc0 = (np.asarray(soc_arrival, dtype=float) if soc_arrival is not None
            else np.maximum(departure_soc - e / cap, 0.0))
    return Batteries(capacity_kwh=cap, soc_arrival=soc0, taper_soc=float(taper_soc))
