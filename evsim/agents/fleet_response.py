"""The fleet's answer to one price vector (`evsim.agents.ev.EvFleet.respond`): the EVs' curves,
unmet energy and multipliers, and with sensitivities the sums the price rule's curvature takes;
the sensitivities themselves are made from the curves when asked for (`FleetResponse.sens`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["FleetResponse"]


@dataclass(frozen=True, slots=True, eq=False)
class FleetResponse:
    p_kw: np.ndarray  # (n, H) curves, 0 outside each window
    load_kw: np.ndarray  # (H,) the fleet's draw, sum_i p_i (as p_kw.sum(axis=0))
    u_kwh: np.ndarray  # (n,) unmet energy
    nu: np.ndarray  # (n,) energy multipliers (+inf for EVs with nothing to charge)
    value: float  # sum of the EVs' local objectives at their optimum (nan when not asked for)
    root_iterations: int  # the most passes of the root search an EV took (the output pass excluded)
    binding: np.ndarray | None = None  # (n,) energy constraint met exactly (nu free, not at nu_min)
    sens_price: np.ndarray | None = None  # (H,) sum_i -dp_i/dlambda at fixed nu: sum_i sens_i / f_i
    sens_energy: np.ndarray | None = None  # (n,) sum_tau f_tau sens_tau (the rank-one term's norm)
    sens_price_groups: np.ndarray | None = None  # (G, H) sens_price per group of the problem's nodes
    # with sensitivities: each EV's w, 1 + p_min and 1 + p_max, from which `sens` is made, and the
    # entries where it is not the curves' (`EvFleet.secant_response`): EVs, slots and their values
    curve_limits: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    sens_patch: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    @property
    def sens(self) -> np.ndarray | None:
        """``(n, H)`` ``(1 + p)^2 / w = -dp/d(lambda / f)`` at fixed ``nu`` on the free entries
        (strictly between the power limits), else 0, with ``sens_patch``'s entries in place of
        the curves'; None without sensitivities. Made from the curves on each call
        (`evsim.agents.ev_kernel.sensitivities`: the search's own floats), so a round writes the
        curves alone; a caller that reads it twice keeps it."""
        if self.curve_limits is None:
            return None
        from evsim.agents.ev_kernel import sensitivities
        s = sensitivities(self.p_kw, *self.curve_limits)
        if self.sens_patch is not None:
            evs, slots, values = self.sens_patch
            s[np.ix_(evs, slots)] = values
        return s

