"""The gradient price rules: the paper's projected gradient with a fixed step (``fixed``) and the
spectral projected gradient with Barzilai-Borwein steps (``bb``)."""

from __future__ import annotations

import numpy as np

from evsim.mechanisms.lagrangian_mpc.loop import PriceLoop
from evsim.mechanisms.lagrangian_mpc.newton import SUFFICIENT_DECREASE, backtrack

__all__ = ["fixed_step", "gradient_step", "spg"]

_BB_STEP_MIN, _BB_STEP_MAX = 1e-10, 1e10  # the Barzilai-Borwein step's bounds [(c/kWh)/kW]


def fixed_step(loop: PriceLoop, step_size: float):
    """The paper's rule: ``lambda <- max(lambda - step_size * r, floor)`` until the loop stops (a
    generator of the rounds' exchanges, as every price rule)."""
    while not loop.converged and loop.evals < loop.max_iter:
        new = gradient_step(loop, step_size)
        loop.accept(new, *(yield from loop.probe(new)), record=False)


def gradient_step(loop: PriceLoop, step_size: float) -> np.ndarray:
    """The paper's projected gradient step from the loop's prices and dual gradient."""
    return np.maximum(loop.lam - step_size * loop.r, loop.floor_v)


def spg(loop: PriceLoop, alpha: float | None, bb_memory: int):
    """Spectral projected gradient on the dual: min D(lambda) s.t. lambda >= floor, from the BB
    step ``alpha`` (None: ``2a``); returns (as a generator) the last BB step (the mechanism carries
    it to the next slot)."""
    problem, floor = loop.problem, loop.floor_v
    alpha = alpha if alpha is not None else 2.0 * problem.a_c_per_kw2h
    history = [loop.D]
    while not loop.converged and loop.evals < loop.max_iter:
        lam, r, D = loop.lam, loop.r, loop.D
        d = np.maximum(lam - alpha * r, floor) - lam
        gd = float(r @ d)
        if gd >= 0:  # projected step is no descent direction: at a (numerically) optimal point
            break
        f_ref = max(history[-bb_memory:])
        t = 1.0
        while True:
            trial = lam + t * d
            f_t, o_t, r_t, D_t = yield from loop.probe(trial)
            if (D_t <= f_ref + SUFFICIENT_DECREASE * t * gd or loop.evals >= loop.max_iter
                    or loop.residuals[-1] <= loop.tol_kw):
                break
            t = backtrack(t, t * gd, D_t, D)
        s = trial - lam
        y = r_t - r
        sy = float(s @ y)
        alpha = float(np.clip(float(s @ s) / sy, _BB_STEP_MIN, _BB_STEP_MAX)) if sy > 0 else _BB_STEP_MAX
        loop.accept(trial, f_t, o_t, r_t, D_t, record=False)
        history.append(loop.D)
    return alpha
