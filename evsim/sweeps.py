"""What a sweep (``python -m evsim --multirun ...``) promises about its directory.

`SweepGuard` is a Hydra callback (``hydra.callbacks.sweep_guard`` in conf/config.yaml) that runs
in the process that launches the jobs, whatever the launcher:

- before any job starts, a sweep directory that already holds runs (any run directory, or a
  ``multirun.yaml`` beside job folders) is refused with one line and exit code 2, so that no finished run is written
  over; ``hydra.sweep.dir`` must be a new or empty folder;
- when the jobs have ended, the sweep exits with code 1 if any of them failed or was
  interrupted, and says which (each job's directory keeps its ``INCOMPLETE`` with the reason;
  `evsim.analysis` reports them);
- with a launcher that runs the jobs in worker processes (joblib), Ctrl-C or SIGTERM to the
  sweep is passed on to the workers as Ctrl-C, and the sweep waits for the jobs that were
  running to keep the slots they computed (each one's ``INCOMPLETE`` says ``interrupted at slot
  k of n``) before it stops its workers; jobs that had not started are not started (a
  ``.interrupted`` file in the sweep directory tells them). Exit code 130 (SIGTERM: 143).
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

from evsim.results import INCOMPLETE, RESULT_FILES, run_state

__all__ = ["SweepGuard", "runs_in", "failed_jobs", "STOP_FILE", "WAIT_FOR_JOBS_S"]

STOP_FILE = ".interrupted"  # in the sweep directory: the sweep was stopped; a job still to start does not
WAIT_FOR_JOBS_S = 60.0  # how long an interrupted sweep waits for its running jobs to keep their slots
_WORKER_LAUNCHERS = ("joblib",)  # launchers whose jobs run in worker processes of this one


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


def _children(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (Linux ``/proc``; none elsewhere)."""
    out = []
    for entry in Path("/proc").glob("[0-9]*/stat") if Path("/proc").is_dir() else ():
        try:
            fields = entry.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(entry.parent.name))
    return out


def _running_jobs(sweep_dir: Path) -> list[Path]:
    return [m.parent for m in Path(sweep_dir).glob(f"*/{INCOMPLETE}") if run_state(m.parent) == "running"]


class _StopWorkers:
    """The handler of SIGINT and SIGTERM in a process whose jobs run in worker processes."""

    def __init__(self, sweep_dir: Path):
        self.sweep_dir = sweep_dir
        self.previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
        self.stopping = False

    def install(self) -> None:
        for sig in self.previous:
            signal.signal(sig, self)

    def restore(self) -> None:
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)

    def __call__(self, signum, frame) -> None:
        if self.stopping:
            return  # a second Ctrl-C while the jobs save what they computed
        self.stopping = True
        name = signal.Signals(signum).name
        try:
            (self.sweep_dir / STOP_FILE).write_text(f"{name}\n")
        except OSError:
            pass
        running = _running_jobs(self.sweep_dir)
        for child in _children(os.getpid()):
            try:
                os.kill(child, signal.SIGINT)
            except (ProcessLookupError, PermissionError):
                pass
        deadline = time.monotonic() + WAIT_FOR_JOBS_S
        while time.monotonic() < deadline and any(run_state(d) == "running" for d in running):
            time.sleep(0.1)
        print(f"evsim: sweep interrupted ({name}): {len(running)} running job(s) kept their slots in "
              f"{self.sweep_dir}", file=sys.stderr)
        self.restore()
        raise SystemExit(143 if signum == signal.SIGTERM else 130)


class SweepGuard(Callback):
    """Refuse a used sweep directory before any job starts; make a sweep with a failed job exit 1;
    stop a sweep's worker processes so that their jobs keep what they computed."""

    _handler: _StopWorkers | None = None

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(str(config.hydra.sweep.dir))
        found = runs_in(sweep_dir)
        if found:
            shown = ", ".join(found[:4]) + (f", ... ({len(found)} in all)" if len(found) > 4 else "")
            print(f"evsim: error: hydra.sweep.dir={str(sweep_dir)!r} is invalid: it already holds runs ({shown}); "
                  "choose a new directory", file=sys.stderr)
            raise SystemExit(2)
        launcher = str(config.hydra.launcher.get("_target_", ""))
        in_workers = any(name in launcher for name in _WORKER_LAUNCHERS)
        if in_workers and threading.current_thread() is threading.main_thread():
            sweep_dir.mkdir(parents=True, exist_ok=True)
            self._handler = _StopWorkers(sweep_dir)
            self._handler.install()

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        if self._handler is not None:
            self._handler.restore()
        sweep_dir = Path(str(config.hydra.sweep.dir))
        failed = failed_jobs(sweep_dir)
        if failed:
            print(f"evsim: {len(failed)} job(s) of the sweep in {sweep_dir} did not complete: "
                  + "; ".join(f"{name}: {reason}" for name, reason in failed), file=sys.stderr)
            raise SystemExit(1)
