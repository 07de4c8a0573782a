"""What a sweep (``python -m evsim --multirun ...``) promises about its directory.

`SweepGuard` is a Hydra callback (``hydra.callbacks.sweep_guard`` in conf/config.yaml) that runs
in the process that launches the jobs, whatever the launcher:

- before any job starts, a sweep directory that already holds runs (any run directory, or a
  ``multirun.yaml`` beside job folders) is refused with one line and exit code 2, so that no finished run is written
  over; ``hydra.sweep.dir`` must be a new or empty folder;
- when the jobs have ended, the sweep exits with code 1 if any of them failed or was
  interrupted, and says which (each job's directory keeps its ``INCOMPLETE`` with the reason;
  `evsim.analysis` reports them);
- with a launcher that runs the jobs in other processes on this host (joblib, submitit_local,
  a local Ray instance), Ctrl-C or SIGTERM to the sweep is passed on as Ctrl-C to each running
  job, found by the pid its ``INCOMPLETE`` marker records (as SIGTERM to Ray's workers, which
  ignore Ctrl-C), and to this process's idle worker processes; the sweep waits for the running
  jobs to keep the slots they computed (each one's ``INCOMPLETE`` says ``interrupted at slot k
  of n``) before it stops; jobs that had not started are not started (a ``.interrupted`` file
  in the sweep directory tells them). Exit code 130 (SIGTERM: 143). Jobs on other hosts
  (SLURM, a Ray cluster) are stopped by their scheduler (``scancel`` sends SIGTERM, which a run
  also answers by keeping its slots).
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

from evsim.errors import EXIT_CODES, signal_name
from evsim.results import INCOMPLETE, RESULT_FILES, run_owner, run_state

__all__ = [
    "REFUSED_FILE",
    "STOP_FILE",
    "WAIT_FOR_JOBS_S",
    "SweepGuard",
    "failed_jobs",
    "record_refused",
    "runs_in",
    "runs_in_this_process",
]

STOP_FILE = ".interrupted"  # in the sweep directory: the sweep was stopped; a job still to start does not
REFUSED_FILE = ".refused"  # in the sweep directory: the jobs refused a directory another run holds, a line each
WAIT_FOR_JOBS_S = 60.0  # how long an interrupted sweep waits for its running jobs to keep their slots
_IN_PROCESS_LAUNCHERS = ("BasicLauncher",)  # launchers whose jobs run in this process (they see the signal themselves)
_POOL_LAUNCHERS = ("joblib",)  # launchers whose jobs run in a pool of this process's children
_RAY = "ray_launcher"  # Ray's workers ignore SIGINT: their jobs are stopped with SIGTERM


def _launcher(launcher_cfg: Any) -> str:
    return str(launcher_cfg.get("_target_", "")) if launcher_cfg is not None else ""


def runs_in_this_process(launcher_cfg: Any) -> bool:
    """Whether the launcher (``hydra.launcher``) runs its jobs in the sweep's own process."""
    return any(name in _launcher(launcher_cfg) for name in _IN_PROCESS_LAUNCHERS)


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


def record_refused(sweep_dir: Path, job: str, reason: str) -> None:
    """Note in the sweep directory that job ``job`` refused its directory, which another run holds
    (``hydra.sweep.subdir`` the same for two jobs, a launcher's retry of a job): that run's files
    are not touched, so its failure is written here."""
    line = " ".join(f"{job}\t{reason}".split("\n")) + "\n"
    with open(Path(sweep_dir) / REFUSED_FILE, "a") as fh:  # one short append: whole lines from each job
        fh.write(line)


def failed_jobs(sweep_dir: Path) -> list[tuple[str, str]]:
    """The jobs of ``sweep_dir`` that did not complete, with their marker's reason, then the jobs
    that refused a directory another run holds."""
    out = []
    for marker in sorted(Path(sweep_dir).glob(f"*/{INCOMPLETE}")):
        job = marker.parent
        if run_state(job) in ("complete", "running"):
            continue
        out.append((job.name, marker.read_text().strip()))
    try:
        lines = (Path(sweep_dir) / REFUSED_FILE).read_text().splitlines()
    except OSError:
        lines = []
    out += [(job, reason) for job, _, reason in (line.partition("\t") for line in lines) if reason]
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


def _job_pid(job_dir: Path) -> int | None:
    """The pid of the process running the job in ``job_dir``, when it runs on this host."""
    owner = run_owner(job_dir)
    return owner[0] if owner is not None and owner[1] == socket.gethostname() else None


class _StopWorkers:
    """The handler of SIGINT and SIGTERM in a process whose jobs run in worker processes."""

    def __init__(self, sweep_dir: Path, pool: bool, ray: bool):
        self.sweep_dir = sweep_dir
        self.pool = pool  # the children are workers: each gets Ctrl-C too (one about to start a job)
        self.ray = ray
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
        with contextlib.suppress(OSError):
            (self.sweep_dir / STOP_FILE).write_text(f"{name}\n")
        running = _running_jobs(self.sweep_dir)
        jobs = {pid for pid in map(_job_pid, running) if pid is not None} - {os.getpid()}
        workers = set(_children(os.getpid()) if self.pool else ()) - jobs
        job_signal = signal.SIGTERM if self.ray else signal.SIGINT
        for pid, sig in [(p, job_signal) for p in sorted(jobs)] + [(p, signal.SIGINT) for p in sorted(workers)]:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(pid, sig)
        deadline = time.monotonic() + WAIT_FOR_JOBS_S
        while time.monotonic() < deadline and any(run_state(d) == "running" for d in running):
            time.sleep(0.1)
        late = [d.name for d in running if run_state(d) == "running"]
        kept = f"{len(running) - len(late)} of {len(running)}" if late else f"{len(running)}"
        print(f"evsim: sweep interrupted ({name}): {kept} running job(s) kept their slots in {self.sweep_dir}"
              + (f"; still running after {WAIT_FOR_JOBS_S:g} s: {', '.join(late)}" if late else ""), file=sys.stderr)
        self.restore()
        code = EXIT_CODES[signal_name(signum)]
        if self.ray:  # ray.get turns any exception raised here into SystemExit(1): stop Ray, then exit
            import ray
            ray.shutdown()
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(code)
        raise SystemExit(code)


def _start_ray(launcher_cfg: Any) -> None:
    """Start Ray as the Ray launcher would (``hydra.launcher.ray.init``), before the stop handler is
    installed: ``ray.init`` sets a SIGTERM handler of its own (exit at once), which would
    otherwise replace it. The launcher finds Ray running and uses it."""
    import ray
    from omegaconf import OmegaConf
    if not ray.is_initialized():
        init = OmegaConf.to_container(launcher_cfg.ray.init, resolve=True)
        ray.init(**({str(k): v for k, v in init.items()} if isinstance(init, dict) else {}))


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
        from omegaconf import OmegaConf
        sweep = OmegaConf.to_container(config.hydra.sweep, resolve=False)
        subdir = sweep.get("subdir") if isinstance(sweep, dict) else None
        if isinstance(subdir, str) and "${" not in subdir:
            print(f"evsim: error: hydra.sweep.subdir={subdir!r} is invalid: every job would write into one directory; "
                  "allowed: a pattern naming each job, e.g. ${hydra.job.num} (the default) or "
                  "${hydra.job.override_dirname}", file=sys.stderr)
            raise SystemExit(2)
        launcher = _launcher(config.hydra.launcher)
        if not runs_in_this_process(config.hydra.launcher) and threading.current_thread() is threading.main_thread():
            if _RAY in launcher:
                _start_ray(config.hydra.launcher)
            sweep_dir.mkdir(parents=True, exist_ok=True)
            self._handler = _StopWorkers(sweep_dir, pool=any(name in launcher for name in _POOL_LAUNCHERS),
                                         ray=_RAY in launcher)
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
