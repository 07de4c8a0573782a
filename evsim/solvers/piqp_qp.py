"""PIQP behind a small typed wrapper: keyword arguments only, shapes checked, status mapped.

PIQP solves ``min 1/2 x'Px + c'x  s.t.  A x = b,  h_l <= G x <= h_u,  x_l <= x <= x_u`` and
reports multipliers with the convention ``P x + c + A'y + G'(z_u - z_l) + (z_bu - z_bl) = 0``.
Only the upper triangle of ``P`` is read, so the wrapper passes ``triu(P)``. Wrong shapes make
PIQP segfault on ``solve()``, so every shape is checked before ``setup()``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import piqp

from evsim.errors import ProblemError

__all__ = ["QP", "RETRY_LOOSENING", "ParametricQP", "QPResult", "SolverStatus", "configure", "status_of"]

# a solve that stalls (max_iter_reached, numerics) is solved again once with tolerances this much
# looser (`ParametricQP`: the one retry policy of every PIQP solve in evsim)
RETRY_LOOSENING = 100.0


class SolverStatus(enum.Enum):
    SOLVED = "solved"
    MAX_ITER = "max_iter_reached"
    PRIMAL_INFEASIBLE = "primal_infeasible"
    DUAL_INFEASIBLE = "dual_infeasible"
    NUMERICS = "numerics"
    UNSOLVED = "unsolved"
    INVALID_SETTINGS = "invalid_settings"


_STATUS = {
    piqp.PIQP_SOLVED: SolverStatus.SOLVED,
    piqp.PIQP_MAX_ITER_REACHED: SolverStatus.MAX_ITER,
    piqp.PIQP_PRIMAL_INFEASIBLE: SolverStatus.PRIMAL_INFEASIBLE,
    piqp.PIQP_DUAL_INFEASIBLE: SolverStatus.DUAL_INFEASIBLE,
    piqp.PIQP_NUMERICS: SolverStatus.NUMERICS,
    piqp.PIQP_UNSOLVED: SolverStatus.UNSOLVED,
    piqp.PIQP_INVALID_SETTINGS: SolverStatus.INVALID_SETTINGS,
}


if TYPE_CHECKING:  # scipy.sparse is imported where a QP is set up: start-up without QPs skips it
    from typing import TypeAlias

    import scipy.sparse

    # a matrix as PIQP takes it: dense, or scipy-sparse (converted to CSC before setup)
    Matrix: TypeAlias = np.ndarray | scipy.sparse.spmatrix | scipy.sparse.sparray


@dataclass(frozen=True, slots=True, eq=False)
class QP:
    """A QP in PIQP's names. ``P`` may be dense or scipy-sparse; None means absent."""

    P: Matrix
    c: np.ndarray
    A: Matrix | None = None
    b: np.ndarray | None = None
    G: Matrix | None = None
    h_l: np.ndarray | None = None
    h_u: np.ndarray | None = None
    x_l: np.ndarray | None = None
    x_u: np.ndarray | None = None

    @property
    def n(self) -> int:
        return int(np.shape(self.c)[0])

    def check(self) -> None:
        n = self.n
        errs = []
        if tuple(self.P.shape) != (n, n):
            errs.append(f"P is {self.P.shape}, expected ({n}, {n})")
        for mat, vecs, name in ((self.A, (self.b,), "A"), (self.G, (self.h_l, self.h_u), "G")):
            if mat is None:
                continue
            if mat.shape[1] != n:
                errs.append(f"{name} has {mat.shape[1]} columns, expected {n}")
            for v in vecs:
                if v is None:
                    errs.append(f"a bound of {name} is absent, expected shape ({mat.shape[0]},)")
                elif np.shape(v) != (mat.shape[0],):
                    errs.append(f"a bound of {name} has shape {np.shape(v)}, expected ({mat.shape[0]},)")
        for name in ("x_l", "x_u"):
            v = getattr(self, name)
            if v is not None and np.shape(v) != (n,):
                errs.append(f"{name} has shape {np.shape(v)}, expected ({n},)")
        if errs:
            raise ProblemError("QP shapes do not match: " + "; ".join(errs))


@dataclass(frozen=True, slots=True, eq=False)
class QPResult:
    status: SolverStatus
    x: np.ndarray
    y: np.ndarray
    z_l: np.ndarray
    z_u: np.ndarray
    iterations: int
    primal_res: float
    dual_res: float
    duality_gap: float


def status_of(code) -> SolverStatus:
    """PIQP's status code as a `SolverStatus`."""
    return _STATUS.get(code, SolverStatus.UNSOLVED)


def configure(solver, eps_abs: float, eps_rel: float, max_iter: int, assume_feasible: bool = False,
              gap_default: bool = False) -> None:
    """evsim's settings of a PIQP solver (dense or sparse): tolerances, a duality-gap test tied to
    them (``gap_default``: PIQP's own), quiet, and with ``assume_feasible`` no infeasibility
    detection."""
    solver.settings.eps_abs = eps_abs
    solver.settings.eps_rel = eps_rel
    solver.settings.max_iter = max_iter
    solver.settings.verbose = False
    # objectives dominated by large penalty terms: the default duality-gap test (1e-9 relative)
    # stops while the small marginal terms are still off, so it is tied to eps_abs / eps_rel
    if not gap_default:
        solver.settings.eps_duality_gap_abs = eps_abs
        solver.settings.eps_duality_gap_rel = min(eps_rel, 1e-13)
    if assume_feasible:
        # a problem feasible and bounded by construction: an infeasibility "certificate" can
        # only be a numerical artefact (seen on well-posed instances), so detection is made inert
        solver.settings.eps_primal_inf = 1e-30
        solver.settings.eps_dual_inf = 1e-30


def _result(solver, status) -> QPResult:
    r = solver.result
    return QPResult(
        status=status_of(status),
        x=np.array(r.x), y=np.array(r.y), z_l=np.array(r.z_l), z_u=np.array(r.z_u),
        iterations=int(r.info.iter), primal_res=float(r.info.primal_res),
        dual_res=float(r.info.dual_res), duality_gap=float(r.info.duality_gap),
    )


def _vec(v):
    return None if v is None else np.ascontiguousarray(v, dtype=np.float64)


class ParametricQP:
    """A QP set up once (PIQP's sparse solver, or its dense one with ``dense``); between solves
    its linear term ``c``, its Hessian ``P`` and equality rows ``A`` (each with the sparsity
    pattern it was set up with) and ``b`` may change (`update`). ``P`` and the constraint
    matrices may be dense arrays or scipy-sparse; the sparse solver pays where they are banded
    (the DSO's storage QP in its state variables: about 14x faster than the same QP dense in
    ``[P_l; P_s]``).

    The one retry policy of every PIQP solve in evsim: a solve that stalls (``max_iter_reached``,
    ``numerics``) is solved again once, from scratch, with tolerances `RETRY_LOOSENING` times
    looser and PIQP's own duality-gap test; `retries` counts them and `iterations` counts the
    interior-point iterations of every solve, retries included."""

    def __init__(self, qp: QP, *, eps_abs: float = 1e-9, eps_rel: float = 1e-10, max_iter: int = 250,
                 assume_feasible: bool = False, dense: bool = False):
        qp.check()
        self._dense = dense
        self._settings = (eps_abs, eps_rel, max_iter, assume_feasible)
        self.data = dict(  # the matrices and bounds as given to PIQP (read them, do not change them)
            P=self._matrix(qp.P, upper=True), c=_vec(qp.c), A=self._matrix(qp.A), b=_vec(qp.b),
            G=self._matrix(qp.G), h_l=_vec(qp.h_l), h_u=_vec(qp.h_u), x_l=_vec(qp.x_l), x_u=_vec(qp.x_u),
        )
        self._solver = self._new_solver(eps_abs, eps_rel, gap_default=False)
        self._solver.setup(**self.data)
        self.retries = 0
        self.iterations = 0
        self.n = qp.n

    def _matrix(self, m, upper: bool = False):
        import scipy.sparse as sp  # here, not at the top: 0.1 s of start-up that runs without QPs skip

        if m is None:
            return None
        if self._dense:
            m = m.toarray() if sp.issparse(m) else np.asarray(m, dtype=np.float64)
            return np.asfortranarray(np.triu(m) if upper else m, dtype=np.float64)
        m = sp.csc_matrix(m, dtype=np.float64)
        return sp.triu(m, format="csc") if upper else m

    def _new_solver(self, eps_abs: float, eps_rel: float, *, gap_default: bool):
        solver = piqp.DenseSolver() if self._dense else piqp.SparseSolver()
        configure(solver, eps_abs, eps_rel, self._settings[2], self._settings[3], gap_default=gap_default)
        return solver

    def update(self, *, P=None, c: np.ndarray | None = None, A=None, b: np.ndarray | None = None) -> None:
        """New values of ``P`` or ``A`` (the sparsity pattern they were set up with), ``c`` or ``b``,
        given to PIQP in one update."""
        changed = {}
        if P is not None:
            changed["P"] = self._matrix(P, upper=True)
        if c is not None:
            changed["c"] = _vec(c)
        if A is not None:
            changed["A"] = self._matrix(A)
        if b is not None:
            changed["b"] = _vec(b)
        for name, value in changed.items():
            if np.shape(value) != np.shape(self.data[name]):
                raise ProblemError(f"{name} has shape {np.shape(value)}, expected {np.shape(self.data[name])}")
        if changed:
            self.data.update(changed)
            self._solver.update(**changed)

    def solve(self, c: np.ndarray | None = None) -> QPResult:
        """Solve (with a new linear term); a stalled solve is retried once, looser."""
        if c is not None:
            self.update(c=c)
        res = _result(self._solver, self._solver.solve())
        self.iterations += res.iterations
        if res.status in (SolverStatus.MAX_ITER, SolverStatus.NUMERICS):
            eps_abs, eps_rel = self._settings[0], self._settings[1]
            loose = self._new_solver(eps_abs * RETRY_LOOSENING, eps_rel * RETRY_LOOSENING, gap_default=True)
            loose.setup(**self.data)
            res = _result(loose, loose.solve())
            self.iterations += res.iterations
            self.retries += 1
        return res
