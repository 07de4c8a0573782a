"""The node limits' Newton system solved on the Hessian's structure (`NodeHessian.solve`: slot
blocks, the energy prices' Schur complement, the binding EVs by Woodbury's identity) against the
dense solve of the same system assembled entry by entry from the EVs' curvature kernel
(`NodeHessian.parts`'s ``block``)."""

from __future__ import annotations

import numpy as np
import pytest

from evsim.mechanisms.lagrangian_mpc import LagrangianMPC
from evsim.mechanisms.lagrangian_mpc.hessian import NodeHessian
from evsim.network import NodeLimits
from evsim.testing import random_slot_problem, with_feeders


def _phases(pb, rng, share: float):
    """Three lines over three groups of EVs, each line carrying two groups (a delta connection's
    lines), each limited to ``share`` of the fleet's summed power limits."""
    coeff = np.array([[1.0, 0.0, 1.0], [1.0, 1.0, 0.0], [0.0, 1.0, 1.0]])
    limit = share * float(pb.p_max_kw.sum())
    nodes = NodeLimits(names=("ab", "bc", "ca"), coeff=coeff, group=rng.integers(0, 3, pb.n_ev),
                       limit_kw=np.full((3, pb.horizon), limit))
    return pb.replace(nodes=nodes)


def _solves(pb, monkeypatch) -> list:
    """Every structured solve a cold clear of ``pb`` asks for: (Hessian, rows, rhs, shift)."""
    seen = []
    structured = NodeHessian.solve

    def record(self, idx, rhs, shift):
        seen.append((self, idx.copy(), rhs.copy(), shift))
        return structured(self, idx, rhs, shift)

    monkeypatch.setattr(NodeHessian, "solve", record)
    LagrangianMPC().clear(pb)
    monkeypatch.setattr(NodeHessian, "solve", structured)
    return seen


@pytest.mark.parametrize("network", ["feeders", "phases"])
@pytest.mark.parametrize("storage", [False, True])
def test_structured_solve_is_the_dense_solve_along_a_clear(network, storage, monkeypatch):
    """At every Newton system of a cold clear (priced and unpriced nodes, secants, damping) the
    structured solve's answer is the dense one's, to the dense solve's own accuracy."""
    rng = np.random.default_rng(3)
    pb = random_slot_problem(rng, 16, 24, storage=storage)
    pb = with_feeders(pb, rng, load_share=0.3) if network == "feeders" else _phases(pb, rng, 0.15)
    seen = _solves(pb, monkeypatch)
    answered = [(h, idx, rhs, shift, x) for h, idx, rhs, shift in seen
                if (x := h.solve(idx, rhs, shift)) is not None]
    assert answered, "no Newton system was solved on the structure"
    assert any((idx >= pb.horizon).any() for _, idx, *_ in answered), "no node price in any system"
    for h, idx, rhs, shift, x in answered:
        M = h.parts().block(idx) + shift * np.eye(idx.size)
        want = np.linalg.solve(M, rhs)
        # the two solves agree to the system's condition times the rounding of each
        bound = 1e3 * np.finfo(float).eps * np.linalg.cond(M) * max(np.abs(want).max(), 1e-300)
        assert np.abs(x - want).max() <= bound


@pytest.mark.parametrize("storage", [False, True])
def test_structured_solve_on_any_rows_and_shift(storage, monkeypatch):
    """Rows chosen at random (whole slots and single prices left out) and shifts from tiny to
    large: the same answer as the dense solve on those rows."""
    rng = np.random.default_rng(5)
    pb = _phases(random_slot_problem(rng, 12, 16, storage=storage), rng, 0.12)
    h = _solves(pb, monkeypatch)[-1][0]
    n = h.C.shape[0] * h.H  # (1 + K) H prices
    for _ in range(20):
        idx = np.flatnonzero(rng.random(n) < rng.uniform(0.3, 1.0))
        rhs = rng.normal(size=idx.size)
        shift = 10.0 ** rng.uniform(-6, 2) * max(float(np.abs(h.parts().diag).max()), 1.0)
        x = h.solve(idx, rhs, shift)
        if x is None:  # the dense solve is the cheaper on these rows
            continue
        M = h.parts().block(idx) + shift * np.eye(idx.size)
        want = np.linalg.solve(M, rhs)
        bound = 1e3 * np.finfo(float).eps * np.linalg.cond(M) * max(np.abs(want).max(), 1e-300)
        assert np.abs(x - want).max() <= bound


def test_many_binding_evs_take_the_dense_solve(monkeypatch):
    """Where the binding EVs outnumber the rows, Woodbury's capacitance system would be the larger:
    the structured solve declines (None) and the Newton step solves dense."""
    rng = np.random.default_rng(0)
    pb = with_feeders(random_slot_problem(rng, 200, 8, storage=False), rng, load_share=0.3)
    seen = _solves(pb, monkeypatch)
    h, idx, rhs, shift = seen[-1]
    assert int(np.sum(h.fleet.binding)) ** 3 > idx.size ** 3 / 3
    assert h.solve(idx, rhs, shift) is None


def test_slot_elimination_against_each_slots_own_solve():
    """`eliminate_node_prices` on random symmetric positive definite slot blocks, rows left out at
    random: each slot's node block solved by numpy on its own, its Schur complement and energy
    right-hand side from that solve; a slot whose node block is singular is reported (False)."""
    from evsim.mechanisms.lagrangian_mpc.slot_kernel import eliminate_node_prices
    rng = np.random.default_rng(11)
    H, A, c = 30, 4, 5
    G = rng.normal(size=(H, A, A))
    P = np.einsum("tab,tcb->tac", G, G) + 0.1 * np.eye(A)
    keep = rng.random((A, H)) < 0.8
    X = rng.normal(size=(A, H, c)) * keep[:, :, None]
    shift = 0.3
    W, schur, energy = np.empty((H, A - 1, 1 + c)), np.empty(H), np.empty((H, c))
    assert eliminate_node_prices(P, shift, keep, X, W, schur, energy)
    for t in range(H):
        Q = P[t] + shift * np.eye(A)
        Q[~keep[:, t], :] = 0.0
        Q[:, ~keep[:, t]] = 0.0
        Q[~keep[:, t], ~keep[:, t]] = 1.0
        want = np.linalg.solve(Q[1:, 1:], np.column_stack([Q[1:, 0], X[1:, t, :]]))
        assert np.allclose(W[t], want, rtol=1e-12, atol=1e-12)
        assert np.isclose(schur[t], Q[0, 0] - Q[1:, 0] @ want[:, 0], rtol=1e-12)
        assert np.allclose(energy[t], X[0, t] - Q[1:, 0] @ want[:, 1:], rtol=1e-12, atol=1e-12)
    P[7, 1:, 1:] = 0.0  # a slot without curvature in its node prices, all kept, no shift
    assert not eliminate_node_prices(P, 0.0, np.ones((A, H), dtype=bool), X, W, schur, energy)
