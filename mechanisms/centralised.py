"""Centralised optimum: one planner with full information solves each slot problem exactly.

The slot problem of ``docs/formulation.md`` (log utility, soft energy constraint, DSO, storage)
is solved exactly by `evsim.solvers.central.solve_welfare`: a structure-exploiting interior-point
method (`evsim.solvers.ipm`, one ``H x H`` price system per step) or sequential quadratic
programming with PIQP (``solver``: ``ipm``, with SQP where it does not apply, or ``sqp``, or a
method of one's own by its dotted path, see `evsim.solvers.central`). The
prices are the balance constraints' multipliers. This is the reference that `lagrangian_mpc` must
reach: same problem, same optimum, no price loop.
"""

from __future__ import annotations

import time

import numpy as np

from evsim.errors import ConfigError, ProblemError
from evsim.market import Plan, SlotDecision, SlotDiagnostics, SlotProblem
from evsim.solvers.central import from_slot_problem, resolve_method, solve_welfare

__all__ = ["Centralised"]


class Centralised:
    name = "centralised"

    def __init__(self, tol: float = 1e-9, max_iter: int = 50, eps_abs: float = 1e-9, eps_rel: float = 1e-10,
                 solver: str = "ipm"):
        for key, v in (("tol", tol), ("eps_abs", eps_abs), ("eps_rel", eps_rel)):
            if not (isinstance(v, (int, float)) and v > 0):
                raise ConfigError(f"mechanism.{key}={v!r} is invalid: must be > 0")
        if not (isinstance(max_iter, int) and max_iter >= 1):
            raise ConfigError(f"mechanism.max_iter={max_iter!r} is invalid: must be an integer >= 1")
        try:
            resolve_method(solver)
        except ProblemError as exc:
            raise ConfigError(f"mechanism.solver={solver!r} is invalid: {str(exc).partition(': ')[2]}") from None
        self.tol, self.max_iter, self.eps_abs, self.eps_rel = float(tol), int(max_iter), float(eps_abs), float(eps_rel)
        self.solver = solver

    def clear(self, problem: SlotProblem) -> SlotDecision:
        t0 = time.perf_counter()
        sol = solve_welfare(from_slot_problem(problem), method=self.solver, tol=self.tol, max_iter=self.max_iter,
                            eps_abs=self.eps_abs, eps_rel=self.eps_rel)
        n, H = problem.n_ev, problem.horizon
        diag = SlotDiagnostics(
            iterations=sol.iterations, residual_kw=sol.balance_residual_kw, converged=sol.converged,
            wall_s=time.perf_counter() - t0, messages=2 * (n + 1),
            # each EV sends its window, request and limits once; the planner sends back a curve
            floats=int(6 * n + 2 * problem.window.sum() + 4 * H),
            status="optimal" if sol.converged else "sqp_max_iter",
            note="; ".join(x for x in (sol.note, f"{sol.retries} QP step(s) retried with 100x looser tolerances"
                                       if sol.retries else "") if x),
        )
        plan = Plan(p_kw=sol.p_kw, p_l_kw=sol.p_l_kw, p_s_kw=sol.p_s_kw, u_kwh=sol.u_kwh)
        p0 = sol.p_kw[:, 0] if n else np.zeros(0)
        return SlotDecision(p_kw=p0, p_s_kw=float(sol.p_s_kw[0]), price_c_per_kwh=sol.price, plan=plan,
                            diagnostics=diag, node_price_c_per_kwh=sol.node_price)
