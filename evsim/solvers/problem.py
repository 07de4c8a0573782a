"""The welfare problem's types: what the centralised solvers take and return.

`WelfareProblem` is one planner's view of a slot problem (`from_slot_problem`) or of a whole run
(`mechanisms.offline_optimal`): every EV's window as ``start <= tau < end``; `WelfareSolution` its
optimum; `SolveOptions` the tolerances a method may read. Every solver method (`evsim.solvers.ipm`,
`evsim.solvers.sqp`, or one of the user's, named in `evsim.solvers.central`) takes and returns them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from evsim.formulation import entry_weights, in_window, unmet_rate, welfare_parts
from evsim.market import SlotProblem, StorageState
from evsim.network import NodeLimits

__all__ = ["MethodNotApplicable", "SolveOptions", "WelfareProblem", "WelfareSolution", "from_slot_problem"]


@dataclass(frozen=True, slots=True)
class SolveOptions:
    """What a solver method may read; a method ignores what does not apply to it."""

    tol: float = 1e-9  # ipm: residual and complementarity; sqp: step in p relative to 1 + max |z|
    max_iter: int = 50  # SQP steps at most
    eps_abs: float = 1e-9  # PIQP tolerances (sqp)
    eps_rel: float = 1e-10
    qp_max_iter: int = 500  # PIQP iterations per QP


class MethodNotApplicable(Exception):
    """A solver method cannot solve this problem (no interior, no convergence): the dispatcher
    solves it with SQP instead and says why in the solution's ``note``."""


@dataclass(frozen=True, slots=True, eq=False)
class WelfareProblem:
    dt_h: float
    horizon: int
    e_kwh: np.ndarray
    p_min_kw: np.ndarray
    p_max_kw: np.ndarray
    eta: np.ndarray
    w: np.ndarray
    start: np.ndarray  # first slot of each EV's window
    end: np.ndarray  # one past its last slot
    a_c_per_kw2h: float
    b_c_per_kwh: np.ndarray  # (H,)
    p_l_min_kw: np.ndarray
    p_l_max_kw: np.ndarray
    g_min_kw: float
    storage: StorageState | None
    pi_c_per_kwh: float  # value of a kWh not delivered [c/kWh]
    slot: int = 0
    last_fraction: np.ndarray | None = None  # (n,) share of the window's last slot, in (0, 1]; None: 1
    early_value_c_per_kwh: np.ndarray | None = None  # (n, H) value of energy sooner (SlotProblem); None: 0
    unmet_weight: np.ndarray | None = None  # (n,) share of pi an unmet kWh costs (SlotProblem); None: 1
    nodes: NodeLimits | None = None  # node limits below the station (evsim.network); None: none

    @property
    def n_ev(self) -> int:
        return int(self.e_kwh.shape[0])

    @property
    def mask(self) -> np.ndarray:
        return in_window(self.start, self.end, np.arange(self.horizon))

    @property
    def weights(self) -> np.ndarray:
        """``(n, H)``: 1 in the window, ``last_fraction`` in its last slot, 0 outside."""
        if self.last_fraction is None:
            return self.mask.astype(np.float64)
        return entry_weights(self.end, self.last_fraction, self.horizon, self.start)

    @property
    def pi_rate(self) -> float:
        """Weight of unmet energy in the rate-form objective, ``pi / dt``."""
        return unmet_rate(self.pi_c_per_kwh, self.dt_h)

    def early_rate(self) -> np.ndarray | None:
        """``(n, H)`` the early value of a kW in each entry, ``eta v f`` [c/kWh]; None without one."""
        if self.early_value_c_per_kwh is None:
            return None
        return np.asarray(self.early_value_c_per_kwh) * self.eta[:, None] * self.weights

    def rows(self, keep: np.ndarray) -> WelfareProblem:
        """The same problem for the EVs ``keep`` (a boolean mask) only."""
        def sub(x):
            return None if x is None else np.asarray(x)[keep]
        return dataclasses.replace(
            self, e_kwh=self.e_kwh[keep], p_min_kw=self.p_min_kw[keep], p_max_kw=self.p_max_kw[keep],
            eta=self.eta[keep], w=self.w[keep], start=self.start[keep], end=self.end[keep],
            last_fraction=sub(self.last_fraction), early_value_c_per_kwh=sub(self.early_value_c_per_kwh),
            unmet_weight=sub(self.unmet_weight), nodes=None if self.nodes is None else self.nodes.subset(keep))

    def welfare_c(self, p_kw, u_kwh, p_l_kw, p_s_kw) -> float:
        """Welfare of a full plan [c] (`evsim.formulation.welfare_parts`)."""
        wt = self.weights
        return welfare_parts(dt_h=self.dt_h, w=self.w, p_kw=np.where(wt > 0, p_kw, 0.0), weight=wt,
                             a_c_per_kw2h=self.a_c_per_kw2h, b_c_per_kwh=self.b_c_per_kwh, g_kw=p_l_kw - p_s_kw,
                             pi_c_per_kwh=self.pi_c_per_kwh,
                             u_kwh=u_kwh, storage=self.storage, p_s_kw=p_s_kw, eta=self.eta,
                             early_value_c_per_kwh=self.early_value_c_per_kwh,
                             unmet_weight=self.unmet_weight).welfare_c


@dataclass(frozen=True, slots=True, eq=False)
class WelfareSolution:
    p_kw: np.ndarray  # (n, H)
    u_kwh: np.ndarray
    p_l_kw: np.ndarray
    p_s_kw: np.ndarray
    price: np.ndarray  # balance multipliers [c/kWh]
    nu: np.ndarray  # energy multipliers
    objective: float  # welfare of the plan [c]
    iterations: int
    qp_iterations: int
    balance_residual_kw: float
    converged: bool
    retries: int = 0  # QP steps solved again with 100x looser tolerances after a stall
    method: str = "sqp"  # "ipm" (evsim.solvers.ipm) or "sqp" (PIQP)
    note: str = ""  # why the interior-point method was not used, when it was asked for
    node_price: np.ndarray | None = None  # (K, H) the node limits' multipliers [c/kWh], with nodes


def from_slot_problem(problem: SlotProblem) -> WelfareProblem:
    return WelfareProblem(
        dt_h=problem.dt_h, horizon=problem.horizon, e_kwh=problem.e_kwh, p_min_kw=problem.p_min_kw,
        p_max_kw=problem.p_max_kw, eta=problem.eta, w=problem.w, start=problem.start.astype(np.int64),
        end=problem.window.astype(np.int64), a_c_per_kw2h=problem.a_c_per_kw2h,
        b_c_per_kwh=problem.b_c_per_kwh,
        p_l_min_kw=problem.p_l_min_kw, p_l_max_kw=problem.p_l_max_kw, g_min_kw=problem.g_min_kw,
        storage=problem.storage, pi_c_per_kwh=problem.pi_c_per_kwh, slot=problem.slot,
        last_fraction=problem.last_fraction if problem.has_partial_slots else None,
        early_value_c_per_kwh=problem.early_value_c_per_kwh, unmet_weight=problem.unmet_weight,
        nodes=problem.nodes if problem.has_nodes else None,
    )
