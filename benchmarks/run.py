"""evsim's benchmark suite: ``make bench`` (or ``python -m benchmarks.run``).

Prints a table and writes it to ``benchmarks/results/bench.md`` and ``bench.csv``, with the
median and spread (min-max) over repeats, the targets, and the versions and machine. Cases:

1. slot clearing on random `SlotProblem`s (H = 96): ``lagrangian_mpc`` (time, rounds, residual)
   and ``centralised`` (time) on the same problems, their ratio and welfare gap;
2. full runs, the whole ``python -m evsim ...`` process as a user runs it: wall time and peak RSS;
3. scaling: the fitted exponent of slot-clearing time against the number of active EVs.

``--smoke`` runs tiny cases once (CI checks that the suite works, never its timings).
"""

from __future__ import annotations

from evsim import keep_large_allocations, limit_blas_threads

limit_blas_threads()  # before numpy loads, as `python -m evsim` does
keep_large_allocations()  # as `python -m evsim` does

import argparse
import csv
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "results"


def _versions() -> dict:
    import numpy
    import pandas
    import piqp
    import scipy
    import simpy
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"python": platform.python_version(), "numpy": numpy.__version__, "scipy": scipy.__version__,
            "pandas": pandas.__version__, "piqp": piqp.__version__, "simpy": simpy.__version__,
            "machine": f"{platform.machine()}, {os.cpu_count()} cores, {cpu}",
            "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "unset")}


def _stats(xs):
    xs = np.asarray(xs, dtype=float)
    return float(np.median(xs)), float(xs.min()), float(xs.max())


def slot_clearing(sizes, repeats, storage, with_central_max):
    from benchmarks.cold_start import bench_problem
    from benchmarks.floor import round_and_floor_ms
    from evsim.market import objective
    from evsim.mechanisms.centralised import Centralised
    from evsim.mechanisms.lagrangian_mpc import LagrangianMPC
    rows = []
    for n in sizes:
        t_l, t_c, rounds, resid, gaps = [], [], [], [], []
        for seed in range(repeats):
            pb = bench_problem(seed, n, storage)
            t0 = time.perf_counter()
            d = LagrangianMPC().clear(pb)
            t_l.append(time.perf_counter() - t0)
            rounds.append(d.diagnostics.iterations)
            resid.append(d.diagnostics.residual_kw)
            if n <= with_central_max:
                t0 = time.perf_counter()
                c = Centralised().clear(pb)
                t_c.append(time.perf_counter() - t0)
                wc = objective(pb, c.plan)
                gaps.append(abs(wc - objective(pb, d.plan)) / abs(wc))
        ml = _stats(t_l)
        round_ms, round_1_ms, floor_ms = round_and_floor_ms(bench_problem(0, n, storage))
        row = {"case": f"slot clearing, {n} EVs, H=96{', storage' if storage else ''}", "n_ev": n, "storage": storage,
               "lagrangian_ms": ml[0] * 1e3, "lagrangian_ms_min": ml[1] * 1e3, "lagrangian_ms_max": ml[2] * 1e3,
               "rounds": float(np.median(rounds)), "residual_kw": float(np.max(resid)),
               "round_ms": round_ms, "round_one_thread_ms": round_1_ms, "floor_ms": floor_ms,
               "round_over_floor": round_ms / floor_ms}
        if t_c:
            mc = _stats(t_c)
            row.update(centralised_ms=mc[0] * 1e3, centralised_ms_min=mc[1] * 1e3, centralised_ms_max=mc[2] * 1e3,
                       ratio=mc[0] / ml[0], welfare_gap_rel=float(np.max(gaps)))
        rows.append(row)
        print(_fmt_slot(row), flush=True)
    return rows


def network_clearing(n: int, repeats: int) -> dict:
    """Slot clearing with ``network=feeders``: random problems of ``n`` EVs (H = 96, no storage,
    cold) with three feeders (`evsim.testing.with_feeders`) against the same problems without
    them; the median of the per-problem time ratios, the rounds and how many feeder entries
    carried a price."""
    from benchmarks.cold_start import bench_problem
    from evsim.mechanisms.lagrangian_mpc import LagrangianMPC
    from evsim.testing import with_feeders
    ratios, t_single, t_nodes, r_single, r_nodes, priced = [], [], [], [], [], []
    for seed in range(repeats):
        pb = bench_problem(seed, n)
        pf = with_feeders(pb, np.random.default_rng(1000 + seed))
        ts, tf = [], []
        for _ in range(3):  # interleaved, best of 3 each
            t0 = time.perf_counter()
            d = LagrangianMPC().clear(pb)
            ts.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            f = LagrangianMPC().clear(pf)
            tf.append(time.perf_counter() - t0)
        t_single.append(min(ts))
        t_nodes.append(min(tf))
        ratios.append(min(tf) / min(ts))
        r_single.append(d.diagnostics.iterations)
        r_nodes.append(f.diagnostics.iterations)
        priced.append(int((f.node_price_c_per_kwh > 0).sum()))
    row = {"case": f"network=feeders, slot clearing, {n} EVs, H=96, cold", "ratio": float(np.median(ratios)),
           "ratio_min": float(np.min(ratios)), "ratio_max": float(np.max(ratios)),
           "single_ms": 1e3 * float(np.median(t_single)), "feeders_ms": 1e3 * float(np.median(t_nodes)),
           "rounds_single": float(np.median(r_single)), "rounds_feeders": float(np.median(r_nodes)),
           "priced_entries": float(np.median(priced))}
    print(f"{row['case']}: {row['feeders_ms']:.0f} ms vs {row['single_ms']:.0f} ms single, ratio "
          f"{row['ratio']:.2f} [{row['ratio_min']:.2f}-{row['ratio_max']:.2f}], rounds {row['rounds_feeders']:.0f} vs "
          f"{row['rounds_single']:.0f}", flush=True)
    return row


def network_in_run(n_sessions: int, min_active: int, repeats: int = 3) -> dict:
    """In-run slot clearing on a workplace day with ``network=feeders`` (``feeder_a`` at 20 % of
    the station limit, so that it binds at the peak) against ``single``: the median mechanism time
    over the slots with at least ``min_active`` active EVs, the lowest of ``repeats`` runs of each
    (interleaved: this machine's timings drift by up to 2x between runs)."""
    import json

    import pandas as pd
    out = {}
    for _ in range(repeats):
        for name, extra in (("single", []), ("feeders", ["network=feeders", "network.nodes.0.limit_share=0.2"])):
            full_run(["scenario=workplace_day", f"scenario.n_sessions={n_sessions}", *extra], 1)
            slots = pd.read_parquet(OUT / "tmp_run" / "slots.parquet", columns=["slot", "n_active", "iterations"])
            times = pd.read_parquet(OUT / "tmp_run" / "timings.parquet", columns=["slot", "mechanism_wall_s"])
            busy = slots.merge(times, on="slot")
            busy = busy[busy["n_active"] >= min_active]
            summary = json.loads((OUT / "tmp_run" / "summary.json").read_text())
            got = (1e3 * float(busy["mechanism_wall_s"].median()), len(busy), float(busy["iterations"].median()),
                   summary.get("node_slots_at_limit", 0))
            out[name] = min(out.get(name, got), got)
    row = {"case": f"network=feeders, in-run slots of >= {min_active} active EVs (workplace_day, {n_sessions} "
                   f"sessions, best of {repeats})", "ratio": out["feeders"][0] / out["single"][0],
           "single_ms": out["single"][0],
           "feeders_ms": out["feeders"][0], "slots": out["feeders"][1], "rounds_single": out["single"][2],
           "rounds_feeders": out["feeders"][2], "node_slots_at_limit": out["feeders"][3]}
    print(f"{row['case']}: {row['feeders_ms']:.1f} ms vs {row['single_ms']:.1f} ms, ratio {row['ratio']:.2f} "
          f"over {row['slots']} slots; feeder-slots at the limit {row['node_slots_at_limit']}", flush=True)
    return row


def _fmt_slot(r):
    c = (f"centralised {r['centralised_ms']:.0f} ms [{r['centralised_ms_min']:.0f}-{r['centralised_ms_max']:.0f}], "
         f"ratio {r['ratio']:.1f}, welfare gap {r['welfare_gap_rel']:.1e}"
         ) if "centralised_ms" in r else "centralised not run"
    return (f"{r['case']}: lagrangian {r['lagrangian_ms']:.1f} ms "
            f"[{r['lagrangian_ms_min']:.1f}-{r['lagrangian_ms_max']:.1f}], "
            f"{r['rounds']:.0f} rounds, residual {r['residual_kw']:.1e} kW; {c}")


# a small process that runs a command and reports its wall time [s] and peak RSS [KiB]: a child
# forked from the benchmark process itself would report the benchmark's own high-water mark
# (Linux keeps it across exec: a 400 MB process spawning `python -c pass` reads 407 MB)
_LAUNCHER = ("import resource, subprocess, sys, time; t0 = time.perf_counter(); "
             "r = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL); wall = time.perf_counter() - t0; "
             "print(wall, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss); sys.exit(r.returncode)")


def measured(cmd: list[str], cwd=None, env=None) -> tuple[float, float]:
    """Wall time [s] and peak RSS [MB] of the command ``cmd``, run from a small launcher."""
    proc = subprocess.run([sys.executable, "-c", _LAUNCHER, *cmd], cwd=cwd, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed: {proc.stderr[-500:]}")
    wall, kib = proc.stdout.split()[-2:]
    return float(wall), int(kib) / 1024.0


def full_run(args, repeats):
    """Wall time and peak RSS of ``python -m evsim <args>`` (the whole process)."""
    walls, rss = [], []
    for _ in range(repeats):
        env = dict(os.environ, MPLBACKEND="Agg")
        shutil.rmtree(OUT / "tmp_run", ignore_errors=True)  # evsim never writes over an earlier run
        wall, peak = measured([sys.executable, "-m", "evsim", *args, "hydra.run.dir=" + str(OUT / "tmp_run"),
                               "output.progress=never"], cwd=ROOT, env=env)
        walls.append(wall)
        rss.append(peak)
    w = _stats(walls)
    row = {"case": " ".join(["python -m evsim", *args]), "wall_s": w[0], "wall_s_min": w[1], "wall_s_max": w[2],
           "peak_rss_mb": max(rss)}
    # slot clearing as it happens inside the run (warm-started), from the run's own records
    import pandas as pd
    slots = pd.read_parquet(OUT / "tmp_run" / "slots.parquet", columns=["slot", "n_active", "iterations"])
    times = pd.read_parquet(OUT / "tmp_run" / "timings.parquet", columns=["slot", "mechanism_wall_s"])
    busy = slots.merge(times, on="slot")
    busy = busy[busy["n_active"] > 0]
    if len(busy):
        row.update(peak_active=int(busy["n_active"].max()),
                   slot_ms_median=1e3 * float(busy["mechanism_wall_s"].median()),
                   slot_ms_max=1e3 * float(busy["mechanism_wall_s"].max()),
                   slot_rounds_max=int(busy["iterations"].max()))
    return row


_DAY = "python -m evsim scenario=workplace_day scenario.n_sessions=10000 mechanism="
TARGETS = [
    ("lagrangian_mpc, 1,000 active EVs, H = 96", "slot clearing, 1000 EVs, H=96", "lagrangian_ms", 20.0, "ms"),
    ("lagrangian_mpc, 10,000 active EVs, H = 96", "slot clearing, 10000 EVs, H=96", "lagrangian_ms", 100.0, "ms"),
    ("lagrangian_mpc, 100,000 active EVs, H = 96", "slot clearing, 100000 EVs, H=96", "lagrangian_ms", 1000.0, "ms"),
    ("centralised, 1,000 active EVs, H = 96", "slot clearing, 1000 EVs, H=96", "centralised_ms", 1000.0, "ms"),
    ("python -m evsim (paper, figures)", "python -m evsim", "wall_s", 4.0, "s"),
    ("workplace_day, 10,000 sessions, lagrangian_mpc", _DAY + "lagrangian_mpc", "wall_s", 60.0, "s"),
    ("  peak RSS of the same", _DAY + "lagrangian_mpc", "peak_rss_mb", 2048.0, "MB"),
    ("workplace_day, 10,000 sessions, uncontrolled", _DAY + "uncontrolled", "wall_s", 10.0, "s"),
    ("price rounds per slot, paper case, median", "paper rounds", "rounds", 25.0, "rounds"),
    ("cold start, families of 20-1,000 EVs: median rounds", "cold", "rounds_median", 20.0, "rounds"),
    ("cold start, families of 20-1,000 EVs: max rounds", "cold", "rounds_max", 60.0, "rounds"),
    ("cold start, storage, 200 and 1,000 EVs: time / centralised's (max)", "cold", "storage_ratio_max", 1.0, "x"),
    ("cold start, no storage, loose, 1,000 EVs", "cold", "loose_1000_ms", 50.0, "ms"),
    # the same 1,000-EV market 100 times over (benchmarks/replicated.py): rounds against the fleet size alone
    ("cold start, 100,000 EVs (a 1,000-EV market x100), random: max rounds", "random, 1000 EVs x 100",
     "rounds_max", 20.0, "rounds"),
    ("  the same, loose family", "loose, 1000 EVs x 100", "rounds_max", 20.0, "rounds"),
    ("  the same, tight family", "tight, 1000 EVs x 100", "rounds_max", 20.0, "rounds"),
    ("  the same, loose family with storage", "loose, storage, 1000 EVs x 100", "rounds_max", 20.0, "rounds"),
    ("  the same, tight family with storage", "tight, storage, 1000 EVs x 100", "rounds_max", 20.0, "rounds"),
    # network=feeders in a run, slots of 1,000 active EVs (the cold random problems with feeders
    # are in the network section's table, without a target)
    ("network=feeders, in-run slots of >= 1,000 EVs: time / single's", "network in-run", "ratio", 2.0, "x"),
    ("comms=lan, workplace_day, 1,000 sessions: wall time / comms=ideal's", "comms lan", "ratio", 3.0, "x"),
    ("scenario=city, 100,000 sessions, lagrangian_mpc", "python -m evsim scenario=city", "wall_s", 300.0, "s"),
    ("  peak RSS of the same", "python -m evsim scenario=city", "peak_rss_mb", 4096.0, "MB"),
    # a run's process before its first slot: evsim's imports and the compiled search (benchmarks/sweep_rate.py)
    ("evsim's start-up a run (imports, numba), beyond python's own", "evsim start-up", "start_up_s", 1.0, "s"),
    # 1,000 steps a second (benchmarks/gym_steps.py; the prices mode is stated beside it)
    ("gym env, setpoints, paper case: time per step", "gym env, setpoints, paper case", "step_ms", 1.0, "ms"),
]
_LAN_DAY = ["scenario=workplace_day", "scenario.n_sessions=1000", "mechanism=lagrangian_mpc"]


def _gym_rows(smoke: bool) -> list[dict]:
    """The environment's step rate, setpoints (the target) and prices; none without gymnasium."""
    import importlib.util
    if importlib.util.find_spec("gymnasium") is None:
        print("gymnasium is not installed: no environment rows", flush=True)
        return []
    from benchmarks.gym_steps import measure
    return [measure("setpoints", 2 if smoke else 20, 1 if smoke else 5),
            measure("prices", 1 if smoke else 4, 1 if smoke else 3)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.run", description=__doc__.split("\n")[0])
    ap.add_argument("--smoke", action="store_true", help="tiny cases once: checks the suite runs")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    reps = 1 if args.smoke else args.repeats
    sizes = [10, 50] if args.smoke else [10, 100, 1000, 10000, 100000]
    from benchmarks.cold_start import families, load_compiled_search, summary, table
    load_compiled_search()
    print("== slot clearing (random SlotProblems, cold start at 16 c/kWh) ==", flush=True)
    slot_rows = slot_clearing(sizes, reps, storage=False, with_central_max=50 if args.smoke else 1000)
    slot_rows += slot_clearing([20] if args.smoke else [100, 1000], reps, storage=True,
                               with_central_max=50 if args.smoke else 1000)
    print("== cold-start families ==", flush=True)
    cold_rows = families([20] if args.smoke else [20, 200, 1000, 10000, 100000], 1 if args.smoke else reps)
    cold = summary(cold_rows)
    print("== the same market replicated ==", flush=True)
    from benchmarks.replicated import replicated_rows, replicated_table
    rep_rows = (replicated_rows(50, (1, 2), 1) if args.smoke else replicated_rows(1000, (1, 10, 100), 2))
    print("== network of limits ==", flush=True)
    net_cold = network_clearing(50 if args.smoke else 1000, 1 if args.smoke else max(reps, 5))
    net_run = None if args.smoke else network_in_run(2500, 1000)
    print("== a sweep and the start-up ==", flush=True)
    from benchmarks.sweep_rate import start_up, sweep
    start = start_up(1 if args.smoke else 5)
    sweep_row = sweep(4 if args.smoke else 200)
    print(f"start-up {start['start_up_s']:.2f} s; {sweep_row['case']}: {sweep_row['wall_s']:.0f} s, "
          f"{sweep_row['runs_per_min_per_core']:.1f} runs per minute per core", flush=True)
    print("== the Gymnasium environment ==", flush=True)
    gym_rows = _gym_rows(args.smoke)
    print("== full runs (whole process) ==", flush=True)
    cases = ([["scenario.duration_h=3", "scenario.arrival_window_h=[0,2]", "scenario.dwell_h=[1,2]"]] if args.smoke else
             [[], ["scenario=workplace_day", "scenario.n_sessions=1000", "mechanism=uncontrolled"],
              _LAN_DAY, [*_LAN_DAY, "comms=lan"],
              ["scenario=workplace_day", "scenario.n_sessions=10000", "mechanism=uncontrolled"],
              ["scenario=workplace_day", "scenario.n_sessions=10000", "mechanism=lagrangian_mpc"],
              ["scenario=city"]])
    run_rows = []
    for c in cases:
        r = full_run(c, 1 if (args.smoke or "scenario.n_sessions=10000" in c or "scenario=city" in c) else reps)
        run_rows.append(r)
        print(f"{r['case']}: {r['wall_s']:.2f} s [{r['wall_s_min']:.2f}-{r['wall_s_max']:.2f}], "
              f"peak RSS {r['peak_rss_mb']:.0f} MB",
              flush=True)
    import json
    paper_summary = json.loads((OUT / "tmp_run" / "summary.json").read_text()) if args.smoke else None
    if not args.smoke:
        full_run([], 1)
        paper_summary = json.loads((OUT / "tmp_run" / "summary.json").read_text())
    rounds = paper_summary["iterations_median"]
    # scaling exponent of lagrangian time against n (no storage)
    pts = [(r["n_ev"], r["lagrangian_ms"]) for r in slot_rows if not r["storage"] and r["n_ev"] >= 10]
    x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    exponent = float(np.polyfit(x, y, 1)[0]) if len(pts) >= 2 else float("nan")
    print(f"== scaling: lagrangian_mpc time ~ n^{exponent:.2f} ==")

    import numba

    from evsim.agents.ev import _PARALLEL_EVS as PARALLEL_EVS
    by_case = {r["case"]: r for r in slot_rows + run_rows + gym_rows + rep_rows + [start, sweep_row]}
    by_case["paper rounds"] = {"rounds": rounds}
    by_case["cold"] = cold
    by_case["network cold"] = net_cold
    if net_run is not None:
        by_case["network in-run"] = net_run
    ideal_day, lan_day = (by_case.get(" ".join(["python -m evsim", *c])) for c in (_LAN_DAY, [*_LAN_DAY, "comms=lan"]))
    if ideal_day is not None and lan_day is not None:
        by_case["comms lan"] = {"ratio": lan_day["wall_s"] / ideal_day["wall_s"]}
    lines = ["| target | measured | target | met |", "| --- | --- | --- | --- |"]
    for label, case, key, target, unit in TARGETS:
        r = by_case.get(case)
        if r is None or key not in r:
            lines.append(f"| {label} | not run | <= {target:g} {unit} | - |")
            continue
        v = r[key]
        lines.append(f"| {label} | {v:.3g} {unit} | <= {target:g} {unit} | {'yes' if v <= target else 'NO'} |")
    ver = _versions()
    md = ["# evsim benchmark", "", "Machine and versions: " + ", ".join(f"{k} {v}" for k, v in ver.items()), "",
          "## Targets", "", *lines, "", "## Slot clearing (median [min-max] over seeds)", "",
          "Timed after the compiled root search was loaded (`benchmarks.cold_start.load_compiled_search`: "
          "numba's start-up, once per process, is in the full runs' wall times).", "",
          "A round: every EV's answer to a price vector (`EvFleet.respond`); its floor: one compiled pass "
          "over an EVs x slots array of the same shape on one thread (`benchmarks.floor`). The root search "
          f"spreads fleets of {PARALLEL_EVS:,} EVs or more over numba's threads ({numba.get_num_threads()} here): "
          "the round on one thread beside it, and the scaling.", "",
          "| case | lagrangian [ms] | rounds | residual [kW] | round [ms] / floor [ms] | round on 1 thread [ms] "
          "(scaling) | centralised [ms] | ratio | welfare gap |",
          "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in slot_rows:
        cen = (f"{r['centralised_ms']:.0f} [{r['centralised_ms_min']:.0f}-{r['centralised_ms_max']:.0f}] | "
               f"{r['ratio']:.1f} | {r['welfare_gap_rel']:.1e}") if "centralised_ms" in r else "- | - | -"
        md.append(f"| {r['case']} | {r['lagrangian_ms']:.1f} "
                  f"[{r['lagrangian_ms_min']:.1f}-{r['lagrangian_ms_max']:.1f}] | "
                  f"{r['rounds']:.0f} | {r['residual_kw']:.1e} | {r['round_ms']:.2f} / {r['floor_ms']:.3f} "
                  f"({r['round_over_floor']:.1f}x) | {r['round_one_thread_ms']:.2f} "
                  f"({r['round_one_thread_ms'] / r['round_ms']:.2f}x) | {cen} |")
    md += ["", "## Cold start on the hard families (`python -m benchmarks.cold_start`)", "",
           "Medians over the seeds; warm = the next slot, started from the cold slot's prices. Every case "
           f"converged: {'yes' if cold['all_converged'] else 'NO'}.", "", *table(cold_rows)]
    md += ["", "## The same market replicated (`python -m benchmarks.replicated`)", "",
           "Each base problem of 1,000 EVs (the random slot problem above, and the cold-start families) "
           "replicated k times (`evsim.testing.replicated`: every EV k times, the limits, the storage and the "
           "DSO's load k times as large; the optimum per copy is the base's), cleared from a cold start: the "
           "rounds against the fleet size with nothing else changed (median / max over 2 seeds). The random "
           "problems' own sizes in the slot-clearing table are another market at each size (the DSO's `a` is "
           "the same at every size, so prices rise with the fleet).", "", *replicated_table(rep_rows)]
    md += ["", "## Network of limits", "",
           "In-run (the target row): `workplace_day` with `network=feeders network.nodes.0.limit_share=0.2` "
           "against `single`, the median over the slots with at least 1,000 active EVs, best of 3 runs each. "
           "Cold (no target): the slot-clearing problems above with three "
           "feeders (`evsim.testing.with_feeders`), median over seeds of the per-problem time ratio (best of 3 "
           "each).", "",
           "| case | feeders [ms] | single [ms] | ratio | rounds feeders / single |", "| --- | --- | --- | --- | --- |"]
    for r in (net_cold, net_run):
        if r is not None:
            span = f" [{r['ratio_min']:.2f}-{r['ratio_max']:.2f}]" if "ratio_min" in r else ""
            md.append(f"| {r['case']} | {r['feeders_ms']:.1f} | {r['single_ms']:.1f} | {r['ratio']:.2f}{span} | "
                      f"{r['rounds_feeders']:.0f} / {r['rounds_single']:.0f} |")
    md += ["", "## Full runs (whole process)", "",
           "In-run slot clearing: the mechanism's time per slot inside the run (warm-started from the previous "
           "slot), over the slots with at least one active EV.", "",
           "| command | wall [s] | peak RSS [MB] | active EVs (peak) | slot [ms] median / max | rounds (max) |",
           "| --- | --- | --- | --- | --- | --- |"]
    for r in run_rows:
        inrun = (f"{r['peak_active']} | {r['slot_ms_median']:.1f} / {r['slot_ms_max']:.1f} | {r['slot_rounds_max']}"
                 if "peak_active" in r else "- | - | -")
        md.append(f"| `{r['case']}` | {r['wall_s']:.2f} [{r['wall_s_min']:.2f}-{r['wall_s_max']:.2f}] | "
                  f"{r['peak_rss_mb']:.0f} | {inrun} |")
    if gym_rows:
        md += ["", "## The Gymnasium environment (`python -m benchmarks.gym_steps`)", "",
               "`evsim.gym.env.EvsimEnv` on the paper case with a fixed action: the time of `env.step` (median "
               "[min-max] over repeats), the reset's apart (a new scenario, its world built).", "",
               "| action | step [ms] | steps/s | reset [ms] | steps/s with resets |", "| --- | --- | --- | --- | --- |"]
        md += [f"| {r['action']} | {r['step_ms']:.3f} [{r['step_ms_min']:.3f}-{r['step_ms_max']:.3f}] | "
               f"{r['steps_per_s']:.0f} | {r['reset_ms']:.1f} | {r['steps_per_s_with_resets']:.0f} |" for r in gym_rows]
    md += ["", "## A sweep (`python -m benchmarks.sweep_rate`)", "",
           f"`python -m evsim --multirun hydra/launcher=joblib seed=range(0,{sweep_row['runs']})` on the paper case "
           f"(figures off), {sweep_row['jobs']} jobs: {sweep_row['wall_s']:.0f} s, "
           f"**{sweep_row['runs_per_min_per_core']:.1f} runs per minute per core**, peak RSS "
           f"{sweep_row['peak_rss_mb']:.0f} MB. A run's process starts in {start['start_up_s']:.2f} s beyond python's "
           f"own {start['python_s']:.2f} s (evsim's app and lagrangian_mpc imported, the compiled search loaded; "
           f"median of repeats, {start['ready_s_min']:.2f}-{start['ready_s_max']:.2f} s in all), of which its "
           f"dependencies' own imports and numba's start-up take {start['dependencies_s']:.2f} s (the same packages "
           f"imported and one cached numba function of one line loaded, `benchmarks.sweep_rate`)."]
    md += ["", f"Scaling: lagrangian_mpc slot-clearing time grows as n^{exponent:.2f} (fit over 10 to "
           f"{max(p[0] for p in pts)} EVs, no storage).", f"Paper case: median {rounds:g} price rounds per slot.", ""]
    text = "\n".join(md)
    print(text)
    name = "bench_smoke" if args.smoke else "bench"
    (out / f"{name}.md").write_text(text)
    with open(out / f"{name}.csv", "w", newline="") as fh:
        all_rows = (slot_rows + run_rows + cold_rows + rep_rows + gym_rows + [start, sweep_row]
                    + [r for r in (net_cold, net_run) if r is not None])
        keys = sorted({k for r in all_rows for k in r})
        wr = csv.DictWriter(fh, fieldnames=keys)
        wr.writeheader()
        for r in all_rows:
            wr.writerow(r)
    shutil.rmtree(OUT / "tmp_run", ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
