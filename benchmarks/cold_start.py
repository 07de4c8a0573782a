"""Slot clearing from a cold start on hard families of problems, and the slot after it (warm).

``python -m benchmarks.cold_start [--sizes 20,200,1000] [--seeds 3]`` (``make bench`` runs it
too). Families: loose / tight x storage off / on x fleet sizes (`evsim.testing.cold_start_problem`).
Per case: ``lagrangian_mpc``'s price rounds, time and convergence from the flat initial price
(cold), the same for the next slot warm-started from the cold slot's prices
(`evsim.testing.next_slot`), and ``centralised``'s time on the cold problem, with the welfare gap.
Then the rounds of ``make bench``'s random 1,000-EV slot problems from the same cold start.
"""

from __future__ import annotations

from evsim import keep_large_allocations, limit_blas_threads

limit_blas_threads()
keep_large_allocations()

import argparse
import time
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parent / "results"


def bench_problem(seed: int, n: int, storage: bool = False):
    """The benchmarks' random slot problem (`evsim.testing.random_slot_problem`): ``n`` EVs over
    H = 96 slots from the seed's own stream, the previous price the market's initial one (a cold
    start), with or without the storage unit. ``make bench``'s slot clearing, the price rules'
    table and the fingerprint clear these."""
    from evsim.testing import random_slot_problem
    return random_slot_problem(np.random.default_rng(seed), n, 96, storage=storage)


def load_compiled_search(threaded: bool = True) -> None:
    """Load the EVs' compiled kernels (`evsim.agents.ev_kernel`) before anything is timed: the root
    search, the curvature and the values, one after another and, with ``threaded``, on numba's
    threads (a fleet of `evsim.agents.ev._PARALLEL_EVS` EVs, as large slots use them; a small
    run never does). numba's import and the cached code take 1.0-1.2 s once per process in a slow
    hour of the 2-core machine, which a run pays once (the full-run rows of ``make bench``
    include it) and a slot-clearing row should not."""
    from evsim.agents.ev import _PARALLEL_EVS, EvFleet
    from evsim.testing import random_slot_problem
    for n in (2, _PARALLEL_EVS) if threaded else (2,):
        pb = random_slot_problem(np.random.default_rng(0), n, 4, storage=False)
        fleet = EvFleet(pb)
        lam = np.full(4, 16.0)
        r = fleet.respond(lam, sensitivities=True)
        fleet.add_curvature(np.zeros((4, 4)), r)
        fleet.value(lam, r.p_kw, r.u_kwh)


def timed_clear(mech, problem):
    """``mech``'s decision on ``problem`` and the seconds it took."""
    t0 = time.perf_counter()
    d = mech.clear(problem)
    return d, time.perf_counter() - t0


def family(n: int, kind: str, storage: bool, seeds: int, cold_start: str = "flat") -> dict:
    from evsim.market import objective
    from evsim.mechanisms.centralised import Centralised
    from evsim.mechanisms.lagrangian_mpc import LagrangianMPC
    from evsim.testing import cold_start_problem, next_slot
    cold_r, cold_t, warm_r, warm_t, cen_t, gaps, conv = [], [], [], [], [], [], True
    for seed in range(seeds):
        pb = cold_start_problem(np.random.default_rng(seed), n, kind, storage=storage)
        d, t = timed_clear(LagrangianMPC(cold_start=cold_start), pb)
        cold_r.append(d.diagnostics.iterations)
        cold_t.append(t)
        conv &= bool(d.diagnostics.converged)
        c, t = timed_clear(Centralised(), pb)
        cen_t.append(t)
        wc = objective(pb, c.plan)
        gaps.append(abs(wc - objective(pb, d.plan)) / abs(wc))
        w, t = timed_clear(LagrangianMPC(), next_slot(pb, d))
        warm_r.append(w.diagnostics.iterations)
        warm_t.append(t)
        conv &= bool(w.diagnostics.converged)
    return {"case": f"{kind}, {'storage' if storage else 'no storage'}, {n} EVs", "kind": kind, "storage": storage,
            "n_ev": n, "seeds": seeds, "cold_rounds_median": float(np.median(cold_r)),
            "cold_rounds_max": int(max(cold_r)),
            "cold_ms": 1e3 * float(np.median(cold_t)), "warm_rounds_median": float(np.median(warm_r)),
            "warm_rounds_max": int(max(warm_r)), "warm_ms": 1e3 * float(np.median(warm_t)),
            "centralised_ms": 1e3 * float(np.median(cen_t)), "welfare_gap_rel": float(max(gaps)), "converged": conv,
            "cold_rounds": cold_r}


def families(sizes, seeds: int, large_seeds: int = 1, cold_start: str = "flat") -> list[dict]:
    rows = []
    for storage in (False, True):
        for kind in ("loose", "tight"):
            for n in sizes:
                r = family(n, kind, storage, seeds if n <= 1000 else large_seeds, cold_start)
                rows.append(r)
                print(format_row(r), flush=True)
    return rows


def format_row(r: dict) -> str:
    return (f"{r['case']}: cold {r['cold_rounds_median']:.0f} rounds (max {r['cold_rounds_max']}) "
            f"{r['cold_ms']:.0f} ms; warm {r['warm_rounds_median']:.0f} (max {r['warm_rounds_max']}) "
            f"{r['warm_ms']:.0f} ms; centralised {r['centralised_ms']:.0f} ms; "
            f"gap {r['welfare_gap_rel']:.1e}; converged {r['converged']}")


def summary(rows: list[dict]) -> dict:
    """The targets over the families of 20 to 1,000 EVs (results/bench.md)."""
    small = [r for r in rows if r["n_ev"] <= 1000]
    rounds = [x for r in small for x in r["cold_rounds"]]
    out = {"rounds_median": float(np.median(rounds)) if rounds else float("nan"),
           "rounds_max": max(rounds) if rounds else 0, "all_converged": all(r["converged"] for r in rows)}
    st = [r for r in rows if r["storage"] and r["n_ev"] in (200, 1000)]
    out["storage_ratio_max"] = max((r["cold_ms"] / r["centralised_ms"] for r in st), default=float("nan"))
    loose = [r for r in rows if not r["storage"] and r["kind"] == "loose" and r["n_ev"] == 1000]
    out["loose_1000_ms"] = loose[0]["cold_ms"] if loose else float("nan")
    return out


def table(rows: list[dict]) -> list[str]:
    md = ["| family | cold rounds (median / max) | cold [ms] | warm rounds (median / max) | warm [ms] | "
          "centralised [ms] | welfare gap | converged |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        md.append(f"| {r['case']} ({r['seeds']} seed{'s' if r['seeds'] > 1 else ''}) | "
                  f"{r['cold_rounds_median']:.0f} / {r['cold_rounds_max']} | {r['cold_ms']:.0f} | "
                  f"{r['warm_rounds_median']:.0f} / {r['warm_rounds_max']} | "
                  f"{r['warm_ms']:.0f} | {r['centralised_ms']:.0f} | {r['welfare_gap_rel']:.1e} | "
                  f"{'yes' if r['converged'] else 'NO'} |")
    return md


def random_rounds(n: int, seeds: int, cold_start: str) -> list[int]:
    """The rounds of ``make bench``'s slot-clearing problems (`bench_problem`, ``n`` EVs, no
    storage) from a cold start, one per seed."""
    from evsim.mechanisms.lagrangian_mpc import LagrangianMPC
    return [LagrangianMPC(cold_start=cold_start).clear(bench_problem(seed, n)).diagnostics.iterations
            for seed in range(seeds)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.cold_start", description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="20,200,1000")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--cold-start", default="flat", choices=["flat", "spread"],
                    help="lagrangian_mpc's cold_start (mechanism.cold_start)")
    args = ap.parse_args(argv)
    load_compiled_search()
    rows = families([int(x) for x in args.sizes.split(",")], args.seeds, cold_start=args.cold_start)
    print("\n".join(table(rows)))
    print(summary(rows))
    print(f"random 1,000-EV problems (make bench's slot clearing, no storage): rounds "
          f"{random_rounds(1000, args.seeds, args.cold_start)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
