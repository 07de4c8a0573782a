"""The same market at 1 to 100 times its size: price rounds against the fleet size with nothing
else changed (``python -m benchmarks.replicated [--n 1000] [--factors 1,10,100] [--seeds 2]``).

Each base problem of ``n`` EVs (`make bench`'s random slot problem, `benchmarks.cold_start.bench_problem`,
and the cold-start families, `evsim.testing.cold_start_problem`) is replicated ``k`` times
(`evsim.testing.replicated`: every EV ``k`` times, the limits, the storage and the DSO's load
``k`` times as large): the optimum per copy is the base's. Per case: ``lagrangian_mpc``'s rounds
and time from the flat initial price (a cold start). The random family's own sizes
(``bench_problem(seed, n)`` for a larger ``n``) are another market at each size: its DSO's cost
``a`` is the same at every size, so its prices rise with the fleet.
"""

from __future__ import annotations

from evsim import keep_large_allocations, limit_blas_threads

limit_blas_threads()
keep_large_allocations()

import argparse

import numpy as np

__all__ = ["replicated_rows", "replicated_table"]

BASES = (("random", False), ("loose", False), ("tight", False), ("loose", True), ("tight", True))


def _base(kind: str, storage: bool, n: int, seed: int):
    from benchmarks.cold_start import bench_problem
    from evsim.testing import cold_start_problem
    if kind == "random":
        return bench_problem(seed, n, storage)
    return cold_start_problem(np.random.default_rng(seed), n, kind, storage=storage)


def replicated_rows(n: int = 1000, factors=(1, 10, 100), seeds: int = 2) -> list[dict]:
    """One row per base family and factor ``k``: the median and largest rounds over the seeds and
    the median time, for ``n * k`` EVs."""
    from benchmarks.cold_start import timed_clear
    from evsim.mechanisms.lagrangian_mpc import LagrangianMPC
    from evsim.testing import replicated
    rows = []
    for kind, storage in BASES:
        for k in factors:
            rounds, ms = [], []
            for seed in range(seeds):
                pb = replicated(_base(kind, storage, n, seed), k)
                d, t = timed_clear(LagrangianMPC(), pb)
                ms.append(1e3 * t)
                rounds.append(d.diagnostics.iterations)
            rows.append({"case": f"{kind}{', storage' if storage else ''}, {n} EVs x {k}", "family": kind,
                         "storage": storage, "k": k, "n_ev": n * k, "rounds_median": float(np.median(rounds)),
                         "rounds_max": int(max(rounds)), "ms": float(np.median(ms)), "rounds": rounds})
            print(f"{rows[-1]['case']}: rounds {rounds}, {rows[-1]['ms']:.0f} ms", flush=True)
    return rows


def replicated_table(rows: list[dict]) -> list[str]:
    md = ["| base problem | k | EVs | rounds (median / max) | cold [ms] |", "| --- | --- | --- | --- | --- |"]
    for r in rows:
        base = r["case"].rsplit(" x ", 1)[0]
        md.append(f"| {base} | {r['k']} | {r['n_ev']:,} | {r['rounds_median']:.0f} / {r['rounds_max']} | "
                  f"{r['ms']:.0f} |")
    return md


def main(argv=None) -> int:
    from benchmarks.cold_start import load_compiled_search
    ap = argparse.ArgumentParser(prog="python -m benchmarks.replicated", description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--factors", default="1,10,100")
    ap.add_argument("--seeds", type=int, default=2)
    args = ap.parse_args(argv)
    load_compiled_search()
    rows = replicated_rows(args.n, [int(x) for x in args.factors.split(",")], args.seeds)
    print("\n".join(replicated_table(rows)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
