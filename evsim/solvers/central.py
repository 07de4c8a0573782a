"""The welfare problem solved by one planner with full information: the method dispatcher.

The problem (`evsim.solvers.problem.WelfareProblem`, the rate form of `evsim.formulation`) is
solved exactly by a *method*: a function ``method(problem, options) -> WelfareSolution``.
Built in: ``"ipm"``, the structure-exploiting interior-point method (`evsim.solvers.ipm`, the
default), and ``"sqp"``, sequential quadratic programming with PIQP (`evsim.solvers.sqp`, exact on
every problem). A method of one's own is one module with such a function, named by its dotted
path (``mechanism.solver=my_solvers.solve``) or registered under a name (`register_method`).
A method that raises `MethodNotApplicable` is replaced by SQP for that problem, and the
solution's ``note`` says why.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable

from evsim.errors import ProblemError
from evsim.solvers import ipm, sqp
from evsim.solvers.problem import MethodNotApplicable, SolveOptions, WelfareProblem, WelfareSolution, from_slot_problem

__all__ = [
    "METHODS",
    "SolveOptions",
    "WelfareProblem",
    "WelfareSolution",
    "from_slot_problem",
    "register_method",
    "resolve_method",
    "solve_welfare",
]

Method = Callable[[WelfareProblem, SolveOptions], WelfareSolution]

METHODS: dict[str, Method] = {"ipm": ipm.solve, "sqp": sqp.solve_welfare_sqp}


def register_method(name: str, method: Method) -> None:
    """Make ``method`` available as ``solve_welfare(..., method=name)`` (and ``mechanism.solver=name``)."""
    if not callable(method):
        raise ProblemError(f"method {name!r} is invalid: it must be callable as method(problem, options)")
    METHODS[name] = method


def resolve_method(name: str) -> Method:
    """A registered method by name, or a function by its dotted path (``package.module.function``)."""
    if name in METHODS:
        return METHODS[name]
    module, _, attr = str(name).rpartition(".")
    allowed = f"allowed: {', '.join(METHODS)}, or the dotted path of a function method(problem, options)"
    if not module:
        raise ProblemError(f"method={name!r} is invalid: {allowed}")
    try:
        fn = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise ProblemError(f"method={name!r} is invalid: {exc}; {allowed}") from None
    if not callable(fn):
        raise ProblemError(f"method={name!r} is invalid: it is not a function; {allowed}")
    return fn


def solve_welfare(wp: WelfareProblem, *, method: str = "ipm", tol: float = 1e-9, max_iter: int = 50,
                  eps_abs: float = 1e-9, eps_rel: float = 1e-10, qp_max_iter: int = 500) -> WelfareSolution:
    """Maximise welfare exactly with ``method`` (a name of `METHODS` or a dotted path); where it
    raises `MethodNotApplicable`, with SQP (``note`` then says why)."""
    solve = resolve_method(method)
    options = SolveOptions(tol=tol, max_iter=max_iter, eps_abs=eps_abs, eps_rel=eps_rel, qp_max_iter=qp_max_iter)
    try:
        return solve(wp, options)
    except MethodNotApplicable as exc:
        note = f"{'interior point' if method == 'ipm' else f'method {method!r}'} not used: {exc}; solved by SQP"
    return dataclasses.replace(sqp.solve_welfare_sqp(wp, options), note=note)
