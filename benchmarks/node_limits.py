"""Node limits from a cold start against centralised (``python -m benchmarks.node_limits [--sizes
20,200] [--seeds 6]``): random slot problems (`evsim.testing.random_slot_problem`, H = 96, loose
station) under two networks of node limits, each node limited to U(0.55, 0.85) of its peak load in
the optimum without node limits (so that it binds): a tree (a transformer over two feeders, each EV
on one) and phase-like rows (three lines, each carrying two of three groups of EVs, as a delta
connection's lines carry two phase pairs). Per case: ``lagrangian_mpc``'s and ``centralised``'s
time and rounds, their welfare gap, and in how many problems ``lagrangian_mpc`` was the slower.
"""

from __future__ import annotations

from evsim import keep_large_allocations, limit_blas_threads

limit_blas_threads()
keep_large_allocations()

import argparse

import numpy as np

__all__ = ["NETWORKS", "compare", "node_problem"]

# each network: the node rows over the EV groups (coefficients), one group per EV drawn uniformly
NETWORKS = {"tree": np.array([[1.0, 1.0], [1.0, 0.0], [0.0, 1.0]]),
            "phases": np.array([[1.0, 0.0, 1.0], [1.0, 1.0, 0.0], [0.0, 1.0, 1.0]])}


def node_problem(seed: int, n: int, network: str, storage: bool):
    """A random slot problem with the network's node limits at U(0.55, 0.85) of each node's peak
    in the problem's optimum without them (centralised)."""
    from evsim.mechanisms.centralised import Centralised
    from evsim.network import NodeLimits
    from evsim.testing import random_slot_problem
    rng = np.random.default_rng(seed)
    pb = random_slot_problem(rng, n, 96, storage=storage)
    coeff = NETWORKS[network]
    group = rng.integers(0, coeff.shape[1], n)
    free = Centralised().clear(pb).plan.p_kw
    by_group = np.stack([free[group == g].sum(axis=0) for g in range(coeff.shape[1])])
    peak = (coeff @ by_group).max(axis=1)
    limit = rng.uniform(0.55, 0.85, size=coeff.shape[0]) * peak
    nodes = NodeLimits(names=tuple(f"{network}_{k}" for k in range(coeff.shape[0])), coeff=coeff, group=group,
                       limit_kw=np.outer(limit, np.ones(pb.horizon)))
    return pb.replace(nodes=nodes)


def compare(n: int, network: str, storage: bool, seeds: int) -> dict:
    """The medians over ``seeds`` problems and the count of those ``lagrangian_mpc`` was slower in."""
    from benchmarks.cold_start import timed_clear
    from evsim.market import objective
    from evsim.mechanisms.centralised import Centralised
    from evsim.mechanisms.lagrangian_mpc import LagrangianMPC
    lag_s, cen_s, rounds, gaps, converged = [], [], [], [], True
    for seed in range(seeds):
        pb = node_problem(seed, n, network, storage)
        d, t_l = timed_clear(LagrangianMPC(), pb)
        c, t_c = timed_clear(Centralised(), pb)
        lag_s.append(t_l)
        cen_s.append(t_c)
        rounds.append(d.diagnostics.iterations)
        converged &= bool(d.diagnostics.converged)
        wc = objective(pb, c.plan)
        gaps.append(abs(wc - objective(pb, d.plan)) / abs(wc))
    ratio = np.array(lag_s) / np.array(cen_s)
    return {"case": f"{network}, {'storage' if storage else 'no storage'}, {n} EVs", "n_ev": n, "network": network,
            "storage": storage, "seeds": seeds, "lagrangian_ms": 1e3 * float(np.median(lag_s)),
            "centralised_ms": 1e3 * float(np.median(cen_s)), "ratio_median": float(np.median(ratio)),
            "ratio_max": float(ratio.max()), "slower": int((ratio > 1).sum()),
            "rounds_median": float(np.median(rounds)), "rounds_max": int(max(rounds)),
            "welfare_gap_rel": float(max(gaps)), "converged": converged}


def main(argv=None) -> int:
    from benchmarks.cold_start import load_compiled_search
    ap = argparse.ArgumentParser(prog="python -m benchmarks.node_limits", description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="20,200")
    ap.add_argument("--seeds", type=int, default=6)
    args = ap.parse_args(argv)
    load_compiled_search()
    from evsim.mechanisms.centralised import Centralised
    from evsim.mechanisms.lagrangian_mpc import LagrangianMPC
    for network in NETWORKS:  # the first clearing of each kind pays one-time costs (imports, first calls)
        warm = node_problem(10_000, 10, network, storage=True)
        LagrangianMPC().clear(warm)
        Centralised().clear(warm)
    print("| case | lagrangian [ms] | centralised [ms] | time ratio (median / max) | lagrangian slower | "
          "rounds (median / max) | welfare gap | converged |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for n in (int(x) for x in args.sizes.split(",")):
        for network in NETWORKS:
            for storage in (False, True):
                r = compare(n, network, storage, args.seeds)
                print(f"| {r['case']} | {r['lagrangian_ms']:.0f} | {r['centralised_ms']:.0f} | "
                      f"{r['ratio_median']:.2f} / {r['ratio_max']:.2f} | {r['slower']} of {r['seeds']} | "
                      f"{r['rounds_median']:.0f} / {r['rounds_max']} | {r['welfare_gap_rel']:.1e} | "
                      f"{'yes' if r['converged'] else 'NO'} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
