"""What a sweep (``python -m evsim --multirun ...``) promises about its directory.

`SweepGuard` is a Hydra callback (``hydra.callbacks.sweep_guard`` in conf/config.yaml) that runs
in the process that launches the jobs, whatever the launcher:

- before any job starts, a sweep directory that already holds runs (any run directory, or a
  ``multirun.yaml`` beside job folders) is refused with one line and exit code 2, so that no finished run is written
  over; ``hydra.sweep.dir`` must be a new or empty folder;
- when the jobs have ended, the sweep exits with code 1 if any of them failed or was
  interrupted, and says which (each job's directory keeps its ``INCOMPLETE`` with the reason;
  `evsim.analysis` reports them).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

from evsim.results import INCOMPLETE, RESULT_FILES, run_state

__all__ = ["SweepGuard", "runs_in", "failed_jobs"]


def runs_in(sweep_dir: Path) -> list[str]:
    """What in ``sweep_dir`` shows that a sweep or a run already used it."""
    sweep_dir = Path(sweep_dir)
    if not sweep_dir.is_dir():
        return []
    found = [name for name in RESULT_FILES if (sweep_dir / name).exists()]
    for name in RESULT_FILES:
        found += sorted(str(p.relative_to(sweep_dir)) for p in sweep_dir.glob(f"*/{name}"))
    # a sweep whose jobs started (a sweep refused as it composed leaves its multirun.yaml alone)
    if (sweep_dir / "multirun.yaml").exists() and any(p.is_dir() for p in sweep_dir.iterdir()):
        found.insert(0, "multirun.yaml")
    return found


def failed_jobs(sweep_dir: Path) -> list[tuple[str, str]]:
    """The job directories of ``sweep_dir`` that did not complete, with their marker's reason."""
    out = []
    for marker in sorted(Path(sweep_dir).glob(f"*/{INCOMPLETE}")):
        job = marker.parent
        if run_state(job) in ("complete", "running"):
            continue
        out.append((job.name, marker.read_text().strip()))
    return out


class SweepGuard(Callback):
    """Refuse a used sweep directory before any job starts; make a sweep with a failed job exit 1."""

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(str(config.hydra.sweep.dir))
        found = runs_in(sweep_dir)
        if found:
            shown = ", ".join(found[:4]) + (f", ... ({len(found)} in all)" if len(found) > 4 else "")
            print(f"evsim: error: hydra.sweep.dir={str(sweep_dir)!r} is invalid: it already holds runs ({shown}); "
                  "choose a new directory", file=sys.stderr)
            raise SystemExit(2)

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(str(config.hydra.sweep.dir))
        failed = failed_jobs(sweep_dir)
        if failed:
            print(f"evsim: {len(failed)} job(s) of the sweep in {sweep_dir} did not complete: "
                  + "; ".join(f"{name}: {reason}" for name, reason in failed), file=sys.stderr)
            raise SystemExit(1)
