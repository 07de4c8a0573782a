"""Uncontrolled charging: no market, every EV at full power from plug-in until full or gone.

``p_i = min(p_max_i, e_i / (eta_i dt))`` (the second term fills the battery exactly in the
slot); the storage stays idle; the station limit is not enforced, and the world measures its
violation. The reported price is the DSO's marginal cost ``2 a g + b`` of the resulting load.
"""

from __future__ import annotations

import time

import numpy as np

from evsim.market import SlotDecision, SlotDiagnostics, SlotProblem, marginal_cost


class Uncontrolled:
    name = "uncontrolled"

    def clear(self, problem: SlotProblem) -> SlotDecision:
        t0 = time.perf_counter()
        p = problem.full_power_kw
        g = float(p.sum())
        price = marginal_cost(problem.a_c_per_kw2h, g, problem.b_c_per_kwh[0])
        diag = SlotDiagnostics(iterations=0, residual_kw=0.0, converged=True,
                               wall_s=time.perf_counter() - t0, status="ok")
        return SlotDecision(p_kw=p, p_s_kw=0.0, price_c_per_kwh=np.full(problem.horizon, price),
                            enforce_station_limit=False, diagnostics=diag)
