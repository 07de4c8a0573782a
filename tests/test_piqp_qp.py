"""The one PIQP wrapper (`evsim.solvers.piqp_qp.ParametricQP`): set up once, updated in place,
one retry policy, against a box-constrained QP solved by hand (x = clip(t, -1, 1) for
min 1/2 |x|^2 - t'x on [-1, 1]^n)."""

import numpy as np
import pytest
import scipy.sparse as sp

from evsim.errors import ProblemError
from evsim.solvers.piqp_qp import QP, ParametricQP, SolverStatus

N = 30
TARGET = np.random.default_rng(0).normal(size=N) * 3


def _box(max_iter=250, dense=False):
    return ParametricQP(QP(P=sp.eye(N), c=-TARGET, x_l=np.full(N, -1.0), x_u=np.full(N, 1.0)),
                        eps_abs=1e-12, eps_rel=1e-13, max_iter=max_iter, dense=dense)


@pytest.mark.parametrize("dense", [False, True])
def test_updates_move_the_solution_as_by_hand(dense):
    qp = _box(dense=dense)
    first = qp.solve()
    assert first.status is SolverStatus.SOLVED and qp.retries == 0
    np.testing.assert_allclose(first.x, np.clip(TARGET, -1, 1), atol=1e-9)
    # a new linear term and a Hessian twice as curved: x = clip(t / 2)
    qp.update(P=2 * sp.eye(N), c=-0.5 * TARGET)
    second = qp.solve()
    np.testing.assert_allclose(second.x, np.clip(0.25 * TARGET, -1, 1), atol=1e-9)
    assert qp.retries == 0 and qp.iterations == first.iterations + second.iterations


def test_a_stalled_solve_is_retried_once_looser_and_counted():
    # 9 interior-point iterations do not reach 1e-12, and do reach 1e-10 from scratch
    qp = _box(max_iter=9)
    res = qp.solve()
    assert res.status is SolverStatus.SOLVED and qp.retries == 1
    assert 9 < qp.iterations <= 18  # the stalled solve's iterations and the retry's
    np.testing.assert_allclose(res.x, np.clip(TARGET, -1, 1), atol=1e-6)


def test_a_solve_that_stalls_again_is_reported_not_hidden():
    qp = _box(max_iter=2)
    assert qp.solve().status is SolverStatus.MAX_ITER and qp.retries == 1


def test_an_update_of_the_wrong_shape_is_refused_before_piqp_sees_it():
    qp = _box()
    with pytest.raises(ProblemError, match=r"c has shape \(3,\), expected \(30,\)"):
        qp.update(c=np.zeros(3))
    with pytest.raises(ProblemError, match=r"c has shape"):
        qp.solve(np.zeros(31))
