"""A price round against the memory floor of its arrays (``make bench``'s slot-clearing rows).

A round of `lagrangian_mpc` is every EV's answer to a price vector (`evsim.agents.ev.EvFleet.respond`,
with the sensitivities the Newton rule asks for). Its floor: one compiled pass that reads an array
of the same EVs x slots shape once (the least a round could cost, bound by memory), on the same
machine, timed the same way. The round is timed on numba's threads and on one.
"""

from __future__ import annotations

import time

import numba
import numpy as np

__all__ = ["round_and_floor_ms"]


@numba.njit(cache=True)
def _one_pass(a: np.ndarray) -> float:
    total = 0.0
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            total += a[i, j]
    return total


def _median_ms(f, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def round_and_floor_ms(problem, repeats: int = 7) -> tuple[float, float, float]:
    """The median time of a round of ``problem``'s EVs at a flat price, warm-started as in the loop
    (each answer from the last), on numba's threads and on one of them (the root search spreads
    fleets of ``evsim.agents.ev._PARALLEL_EVS`` EVs or more over the threads), and of one
    pass over an EVs x slots array on one thread [ms]."""
    from evsim.agents.ev import EvFleet
    fleet = EvFleet(problem)
    lam = np.full(problem.horizon, float(np.atleast_1d(problem.prev_price_c_per_kwh)[0]))
    fleet.respond(lam, sensitivities=True)
    rounds = _median_ms(lambda: fleet.respond(lam, sensitivities=True), repeats)
    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        one_thread = _median_ms(lambda: fleet.respond(lam, sensitivities=True), repeats)
    finally:
        numba.set_num_threads(threads)
    a = np.random.default_rng(0).random((problem.n_ev, problem.horizon))
    _one_pass(a)
    return rounds, one_thread, _median_ms(lambda: _one_pass(a), repeats)
