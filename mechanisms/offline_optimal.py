"""Perfect-foresight offline optimum: the whole run's welfare problem solved once.

Through ``prepare(scenario)`` it sees every session in advance (arrival, *actual* departure,
request, limits) and the whole price series; at the first slot it solves one welfare problem
over the run (`evsim.solvers.central`, each EV's window from the slot boundary after its
arrival to its real departure, the last, partial slot with its fraction, as in
`evsim.formulation.stay_slots`), and then the world plays the plan. It is the upper
bound of welfare for online mechanisms on the same scenario and seed (it assumes every session
gets a plug, so with too few plugs the bound is loose). With a network of limits
(`evsim.network`) every node's limit holds in every slot of the plan.

It maximises the welfare the summary reports, nothing else: the online planners' hedges against
what they cannot see, departure risk and the time preference (`evsim.formulation`), have no
object for a plan that sees every departure and arrival (with the ACN scenarios' time
preference it would trade delivered energy for sooner delivery and stop being the bound of
delivered energy: docs/departures.md).
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from evsim.errors import ConfigError, EvsimError
from evsim.formulation import stay_slots
from evsim.market import Plan, SlotDecision, SlotDiagnostics, SlotProblem
from evsim.solvers.central import WelfareProblem, WelfareSolution, solve_welfare

if TYPE_CHECKING:
    from evsim.scenario import Scenario

__all__ = ["OfflineOptimal"]


class OfflineOptimal:
    name = "offline_optimal"

    def __init__(self, tol: float = 1e-9, max_iter: int = 60):
        if not (isinstance(tol, (int, float)) and tol > 0):
            raise ConfigError(f"mechanism.tol={tol!r} is invalid: must be > 0")
        if not (isinstance(max_iter, int) and max_iter >= 1):
            raise ConfigError(f"mechanism.max_iter={max_iter!r} is invalid: must be an integer >= 1")
        self.tol, self.max_iter = float(tol), int(max_iter)
        self._scenario: Scenario | None = None
        self._sol: WelfareSolution | None = None
        self.solve_s = 0.0

    def prepare(self, scenario: Scenario) -> None:
        self._scenario = scenario
        self._sol = None

    def _solve(self, sc: Scenario, pi: float) -> WelfareSolution:
        s = sc.sessions
        dt = sc.dt_min
        start = -(-s["arrival_min"].to_numpy() // dt)  # next boundary at or after arrival
        end, frac = stay_slots(s["departure_min"].to_numpy(), dt, sc.n_slots)
        frac = np.where(end > start, frac, 1.0)
        end = np.maximum(end, start)
        H = sc.n_slots
        wp = WelfareProblem(
            dt_h=sc.dt_h, horizon=H, e_kwh=s["energy_kwh"].to_numpy(float), p_min_kw=np.zeros(len(s)),
            p_max_kw=s["p_max_kw"].to_numpy(float), eta=s["eta"].to_numpy(float), w=s["w"].to_numpy(float),
            start=start.astype(np.int64), end=end.astype(np.int64), a_c_per_kw2h=sc.a_c_per_kw2h,
            b_c_per_kwh=sc.b_over(0, H),
            p_l_min_kw=np.full(H, sc.p_l_min_kw), p_l_max_kw=np.full(H, sc.p_l_max_kw), g_min_kw=sc.g_min_kw,
            storage=sc.storage, pi_c_per_kwh=pi, slot=0, last_fraction=frac,
            nodes=sc.node_limits(np.arange(len(s)), 0, H),  # every node limit of the site, over the run
        )
        t0 = time.perf_counter()
        sol = solve_welfare(wp, tol=self.tol, max_iter=self.max_iter)
        self.solve_s = time.perf_counter() - t0
        return sol

    def clear(self, problem: SlotProblem) -> SlotDecision:
        if self._scenario is None:
            raise EvsimError("offline_optimal needs prepare(scenario) before the first slot")
        t0 = time.perf_counter()
        first = self._sol is None
        if self._sol is None:
            self._sol = self._solve(self._scenario, problem.pi_c_per_kwh)
        sol = self._sol
        k = problem.slot
        H = problem.horizon
        idx = np.minimum(np.arange(k, k + H), sol.price.size - 1)
        p = sol.p_kw[problem.ev_id, k] if problem.n_ev else np.zeros(0)
        diag = SlotDiagnostics(iterations=sol.iterations if first else 0, residual_kw=sol.balance_residual_kw,
                               converged=sol.converged, wall_s=time.perf_counter() - t0,
                               status="optimal" if sol.converged else "sqp_max_iter")
        plan = Plan(p_kw=sol.p_kw[problem.ev_id][:, idx] if problem.n_ev else np.zeros((0, H)),
                    p_l_kw=sol.p_l_kw[idx], p_s_kw=sol.p_s_kw[idx], u_kwh=np.zeros(problem.n_ev))
        return SlotDecision(p_kw=p, p_s_kw=float(sol.p_s_kw[k]), price_c_per_kwh=sol.price[idx], plan=plan,
                            diagnostics=diag,
                            node_price_c_per_kwh=None if sol.node_price is None else sol.node_price[:, idx])
