"""A sweep's throughput and evsim's start-up (``python -m benchmarks.sweep_rate``).

- The sweep: ``python -m evsim --multirun hydra/launcher=joblib seed=range(N)`` on the paper case
  (figures off), from a small launcher (`benchmarks.run.measured`); runs per minute per core =
  N / wall minutes / the launcher's jobs.
- The start-up a run's process pays before its first slot: importing evsim's CLI, app and
  lagrangian_mpc as ``python -m evsim`` does (`evsim.imports_uncollected`) and loading the compiled
  root search (numba), less the interpreter's own start (``python -c pass``); medians of repeats.
  The process ends as ``python -m evsim`` ends (`evsim.__main__.program`: `gc.freeze`, so that
  its exit does not trace numba's objects). Beside it, the floor its dependencies set: importing
  the packages a run imports (numba, hydra, omegaconf, pandas, pyarrow's parquet, simpy, piqp)
  and loading one cached numba function of one line (numba's compiler and its registries, as the
  first kernel call does), the same way, so that evsim's own share is the difference.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
from pathlib import Path

__all__ = ["start_up", "sweep"]

ROOT = Path(__file__).resolve().parent.parent
# what ``python -m evsim`` imports before its first slot, as it does (`evsim.imports_uncollected`), then numba's
# code as a run of the paper case loads it (no slot large enough for numba's threads)
_READY = ("import gc, evsim, evsim.__main__\n"
          "with evsim.imports_uncollected():\n"
          "    import evsim.app, evsim.mechanisms.lagrangian_mpc\n"
          "from benchmarks.cold_start import load_compiled_search; load_compiled_search(threaded=False); gc.freeze()")


# the same dependencies and one cached numba function (written to a temporary directory, compiled once untimed)
_DEPS = ("import gc, sys\nsys.path.insert(0, {dir!r})\n"
         "import numba, hydra, hydra.core.config_store, omegaconf, pandas, pyarrow.parquet, simpy, piqp\n"
         "from one_line import f\nf(1.0)\ngc.freeze()")
_ONE_LINE = "import numba\n\n\n@numba.njit(cache=True)\ndef f(x):\n    return x + 1.0\n"


def start_up(repeats: int = 5) -> dict:
    from benchmarks.run import measured
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    bare = [measured([sys.executable, "-c", "pass"], env=env)[0] for _ in range(repeats)]
    ready = [measured([sys.executable, "-c", _READY], env=env)[0] for _ in range(repeats)]
    with tempfile.TemporaryDirectory() as tmp:
        Path(tmp, "one_line.py").write_text(_ONE_LINE)
        deps_cmd = [sys.executable, "-c", _DEPS.format(dir=tmp)]
        measured(deps_cmd, env=env)  # compiles and caches the one function
        deps = [measured(deps_cmd, env=env)[0] for _ in range(repeats)]
    return {"case": "evsim start-up", "start_up_s": statistics.median(ready) - statistics.median(bare),
            "python_s": statistics.median(bare), "ready_s_min": min(ready), "ready_s_max": max(ready),
            "dependencies_s": statistics.median(deps) - statistics.median(bare)}


def sweep(n_runs: int = 200, n_jobs: int = 2) -> dict:
    from benchmarks.run import measured
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "evsim", "--multirun", "hydra/launcher=joblib", f"hydra.launcher.n_jobs={n_jobs}",
               f"hydra.sweep.dir={tmp}/sweep", f"seed=range(0,{n_runs})", "output.figures=false",
               "output.progress=never"]
        wall, rss = measured(cmd, cwd=tmp)
        done = sum(1 for _ in Path(tmp, "sweep").glob("*/summary.json"))
    if done != n_runs:
        raise RuntimeError(f"the sweep finished {done} of {n_runs} runs")
    return {"case": f"joblib sweep, paper case, {n_runs} runs", "runs": n_runs, "jobs": n_jobs, "wall_s": wall,
            "runs_per_min_per_core": n_runs / (wall / 60.0) / n_jobs, "peak_rss_mb": rss}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.sweep_rate", description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args(argv)
    s = start_up()
    print(f"start-up: {s['start_up_s']:.2f} s beyond python's own {s['python_s']:.2f} s "
          f"(ready {s['ready_s_min']:.2f}-{s['ready_s_max']:.2f} s; its dependencies alone "
          f"{s['dependencies_s']:.2f} s)", flush=True)
    r = sweep(args.runs, args.jobs)
    print(f"{r['case']}: {r['wall_s']:.0f} s on {r['jobs']} jobs, {r['runs_per_min_per_core']:.1f} runs per minute "
          f"per core", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
