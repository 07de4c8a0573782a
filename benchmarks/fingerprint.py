"""Fingerprint of evsim's results, to show that a restructuring left behaviour unchanged.

``python -m benchmarks.fingerprint --out before.json`` runs a fixed set of configurations through
``python -m evsim`` (every mechanism on the paper case, a workplace day, an ACN day, a trace) and
the benchmark's random slot problems through `lagrangian_mpc` and `centralised`, and records

- the SHA-256 of every parquet file of each run except ``timings.parquet`` (wall times),
- each run's summary without its wall times and provenance (commit, version),
- per benchmark problem: the price rounds and the plan's bytes (SHA-256).

``--compare before.json`` runs the same and lists every difference (exit 1 if there is one).
The files are only comparable on one machine with one set of library versions.
"""

from __future__ import annotations

from evsim import limit_blas_threads

limit_blas_threads()

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent

RUNS = {
    "paper_lagrangian": [],
    **{f"paper_{m}": [f"mechanism={m}"] for m in
       ("uncontrolled", "centralised", "offline_optimal", "edf", "llf", "round_robin")},
    "paper_sqp": ["mechanism=centralised", "mechanism.solver=sqp"],
    "paper_bb": ["mechanism.price_rule=bb"],
    "paper_fixed_rule": ["mechanism.price_rule=fixed"],
    "paper_fixed_horizon": ["information.horizon=fixed", "information.horizon_h=6", "scenario.dt_h=0.5"],
    "workplace_300": ["scenario=workplace_day", "scenario.n_sessions=300"],
    "workplace_plugs_queue": ["scenario=workplace_day", "scenario.n_plugs=40", "scenario.on_plugs_full=queue"],
    "workplace_plugs_reject": ["scenario=workplace_day", "scenario.n_plugs=40", "mechanism=edf"],
    "acn_jpl_day": ["scenario=acn_jpl", "scenario.date=2019-06-03"],
    "acn_caltech_llf": ["scenario=acn_caltech", "scenario.date=2019-07-02", "mechanism=llf"],
}
# wall-clock fields and provenance differ between any two runs; everything else must not
VOLATILE = ("wall", "time_per_slot", "_ms", "evsim_commit", "evsim_version", "seconds")


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def _stable(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if not any(s in k for s in VOLATILE) and not k.endswith("_s")}


def _runs(tmp: Path) -> dict:
    out = {}
    for name, args in RUNS.items():
        run_dir = tmp / name
        env = dict(os.environ, MPLBACKEND="Agg")
        proc = subprocess.run([sys.executable, "-m", "evsim", *args, f"hydra.run.dir={run_dir}",
                               "output.progress=never", "output.figures=false"],
                              cwd=ROOT, env=env, capture_output=True, text=True)
        if proc.returncode != 0:
            raise SystemExit(f"python -m evsim {' '.join(args)} failed: {proc.stderr[-400:]}")
        files = {p.name: _sha(p) for p in sorted(run_dir.glob("*.parquet")) if p.name != "timings.parquet"}
        out[name] = {"files": files, "summary": _stable(json.loads((run_dir / "summary.json").read_text()))}
        print(f"{name}: {len(files)} parquet files", flush=True)
    return out


def _slot_problems() -> dict:
    from benchmarks.cold_start import bench_problem
    from evsim.mechanisms.centralised import Centralised
    from evsim.mechanisms.lagrangian_mpc import LagrangianMPC
    out = {}
    for n, storage in ((10, False), (100, False), (1000, False), (20, True), (100, True)):
        for seed in range(2):
            pb = bench_problem(seed, n, storage)
            d = LagrangianMPC().clear(pb)
            c = Centralised().clear(pb)
            out[f"n{n}{'_storage' if storage else ''}_seed{seed}"] = {
                "rounds": int(d.diagnostics.iterations),
                "lagrangian_plan": hashlib.sha256(np.ascontiguousarray(d.plan.p_kw).tobytes()).hexdigest()[:16],
                "centralised_plan": hashlib.sha256(np.ascontiguousarray(c.plan.p_kw).tobytes()).hexdigest()[:16]}
    return out


def _diff(a, b, path=""):
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                yield f"{path}/{k}: only in {'after' if k not in a else 'before'}"
            else:
                yield from _diff(a[k], b[k], f"{path}/{k}")
    elif a != b:
        yield f"{path}: {a!r} -> {b!r}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.fingerprint", description=__doc__.split("\n")[0])
    ap.add_argument("--out", help="write the fingerprint to this JSON file")
    ap.add_argument("--compare", help="compare with a fingerprint written before; exit 1 on a difference")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        fp = {"runs": _runs(Path(tmp)), "slot_problems": _slot_problems()}
    if args.out:
        Path(args.out).write_text(json.dumps(fp, indent=1, sort_keys=True) + "\n")
    if args.compare:
        diffs = list(_diff(json.loads(Path(args.compare).read_text()), fp))
        print("\n".join(diffs) if diffs else "identical: every parquet file, summary and benchmark plan")
        return 1 if diffs else 0
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
