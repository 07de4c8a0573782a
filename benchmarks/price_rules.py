"""The three price rules of ``lagrangian_mpc`` from a cold start, by fleet size (docs/mechanisms.md).

``python -m benchmarks.price_rules [--sizes 1,10,100,1000,10000] [--seeds 3]``: random slot
problems (`benchmarks.cold_start.bench_problem`: H = 96, no storage, loose station limit, 10 % of
the requests beyond what their window allows, the previous price the market's initial one), each
cleared by ``newton``, ``bb`` and ``fixed`` (gamma 0.01) with ``max_iter`` 2000 and ``tol_kw``
1e-3. Per size and rule: the median rounds and wall time over the seeds, and how many converged.
``bb`` and ``fixed`` are not run above 1,000 EVs (at 1,000 they already stop at ``max_iter``).
"""

from __future__ import annotations

from evsim import keep_large_allocations, limit_blas_threads

limit_blas_threads()
keep_large_allocations()

import argparse
import time

import numpy as np

from benchmarks.cold_start import bench_problem, load_compiled_search

RULES = ("newton", "bb", "fixed")
_LARGEST_FOR_GRADIENT_RULES = 1000  # bb and fixed: not run on larger fleets


def cell(n: int, rule: str, seeds: int) -> str:
    """The table's cell for ``n`` EVs and one rule: median rounds and time, converged count."""
    from evsim.mechanisms.lagrangian_mpc import LagrangianMPC
    if rule != "newton" and n > _LARGEST_FOR_GRADIENT_RULES:
        return "not run"
    rounds, times, converged = [], [], 0
    for seed in range(seeds):
        pb = bench_problem(seed, n)
        mech = LagrangianMPC(price_rule=rule, max_iter=2000)
        t0 = time.perf_counter()
        d = mech.clear(pb)
        times.append(time.perf_counter() - t0)
        rounds.append(d.diagnostics.iterations)
        converged += bool(d.diagnostics.converged)
    text = f"{np.median(rounds):g} rounds, {1e3 * np.median(times):.0f} ms"
    return text if converged == seeds else f"{text} ({converged}/{seeds} converged)"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1,10,100,1000,10000", help="fleet sizes, comma-separated")
    ap.add_argument("--seeds", type=int, default=3, help="random problems per size")
    args = ap.parse_args(argv)
    load_compiled_search()
    cell(2, "newton", 1)  # the mechanism's modules imported before anything is timed
    print("| EVs | " + " | ".join(RULES) + " |")
    print("| --- |" + " --- |" * len(RULES))
    for n in (int(s) for s in args.sizes.split(",")):
        print(f"| {n:,} | " + " | ".join(cell(n, rule, args.seeds) for rule in RULES) + " |", flush=True)


if __name__ == "__main__":
    main()
