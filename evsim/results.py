"""A run's results: frames + summary, written atomically to the run directory and read back.

Files of a run directory:

- ``slots.parquet``, ``sessions.parquet``, ``iterations.parquet``, ``ev_slots.parquet``,
  ``nodes.parquet``: deterministic for a given config and seed (byte-identical across runs);
- ``timings.parquet``: wall times per slot (the only non-deterministic frame);
- ``summary.json``: the run's metrics (written last; its ``wall_time_s`` and
  ``mechanism_time_*`` fields vary between runs);
- ``figures/*.png``;
- ``INCOMPLETE``: present while a run is in progress, and left behind by a run that failed
  or was killed. `load` refuses such a directory unless ``allow_incomplete=True``. While the
  run is alive it reads ``running (pid P on host H)``: the process that owns the directory, so
  that `run_state` tells a live run from a dead one.

Files are written with mode 0644 (less the umask), like the folders that hold them.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import socket
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pandas as pd
import pyarrow.parquet as pq

from evsim.errors import EvsimError
from evsim.streaming import parts_dir, read_frame

__all__ = [
    "FRAMES",
    "INCOMPLETE",
    "IncompleteRunError",
    "Results",
    "atomic_write_bytes",
    "claim_run_dir",
    "is_complete",
    "load",
    "mark_incomplete",
    "owns_run_dir",
    "release_run_dir",
    "run_state",
    "summary_line",
]

FRAMES = ("slots", "sessions", "iterations", "ev_slots", "nodes", "timings")
INCOMPLETE = "INCOMPLETE"


class IncompleteRunError(EvsimError):
    """The run directory belongs to a run that did not finish."""


def _file_mode() -> int:
    """0644 less the process's umask: what ``open()`` would give a new file."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o644 & ~mask


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder, then rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, _file_mode())  # mkstemp makes 0600
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _atomic_parquet(df: pd.DataFrame, path: Path) -> None:
    import io
    buf = io.BytesIO()
    df.to_parquet(buf, index=False, engine="pyarrow", compression="zstd")
    atomic_write_bytes(path, buf.getvalue())


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if hasattr(obj, "item"):
        return _json_safe(obj.item())
    return obj


def _owner() -> str:
    return f"pid {os.getpid()} on host {socket.gethostname()}"


RESULT_FILES = ("summary.json", INCOMPLETE, "slots.parquet")


def mark_incomplete(run_dir: Path, reason: str = "running") -> None:
    """Write the ``INCOMPLETE`` marker with ``reason`` (``running`` names this process)."""
    text = f"running ({_owner()})" if reason == "running" else reason
    atomic_write_bytes(Path(run_dir) / INCOMPLETE, (text + "\n").encode())


def owns_run_dir(run_dir: Path) -> bool:
    """Whether this process holds ``run_dir`` (its marker says ``running`` with our pid and host)."""
    try:
        return (Path(run_dir) / INCOMPLETE).read_text().strip() == f"running ({_owner()})"
    except OSError:
        return False


def claim_run_dir(run_dir: Path, key: str = "hydra.run.dir") -> None:
    """Make ``run_dir`` this process's, or refuse it: the marker is created exclusively
    (``O_EXCL``), so of two runs started into one directory exactly one gets it, and the other
    touches nothing. A directory that already holds a run's results is refused too. Raises
    `RunDirTaken` (a `ConfigError`) naming ``key``; `OutputError` when the directory cannot be written."""
    from evsim.errors import OutputError, RunDirTaken
    run_dir = Path(run_dir)
    if owns_run_dir(run_dir):
        return
    found = [name for name in RESULT_FILES if (run_dir / name).exists()]
    if found:
        raise RunDirTaken(f"{key}={str(run_dir)!r} is invalid: it already holds a run ({', '.join(found)}); "
                          "choose another directory or remove that one")
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(run_dir / INCOMPLETE, os.O_WRONLY | os.O_CREAT | os.O_EXCL, _file_mode())
    except FileExistsError:
        raise RunDirTaken(f"{key}={str(run_dir)!r} is invalid: another run has just started in it; "
                          "choose another directory") from None
    except OSError as exc:
        raise OutputError(f"cannot write the run directory {str(run_dir)!r}: {exc}") from None
    with os.fdopen(fd, "w") as fh:
        fh.write(f"running ({_owner()})\n")


def release_run_dir(run_dir: Path, reason: str) -> None:
    """A run directory this process claimed for a run that stopped before it started: removed when
    it holds nothing but Hydra's files and is not a sweep's job (the sweep's report lists its
    jobs), else its marker says ``reason`` instead of naming this process, so that it does not
    read as a run still going on; another process's directory is never touched."""
    run_dir = Path(run_dir)
    if not owns_run_dir(run_dir):
        return
    leftovers = {p.name for p in run_dir.iterdir()} - {".hydra", "evsim.log", "__main__.log", INCOMPLETE}
    sweep_job = "multirun" in run_dir.parts or (run_dir.parent / "multirun.yaml").exists()
    if not leftovers and not sweep_job:
        shutil.rmtree(run_dir, ignore_errors=True)
    else:
        mark_incomplete(run_dir, reason)


_OWNER = re.compile(r"running \(pid (\d+) on host (.+)\)")  # the marker of a claimed run dir


def run_owner(run_dir: Path) -> tuple[int, str] | None:
    """The pid and host recorded by the process that claimed ``run_dir``, while its marker says running."""
    try:
        m = _OWNER.fullmatch((Path(run_dir) / INCOMPLETE).read_text().strip())
    except OSError:
        return None
    return (int(m.group(1)), m.group(2)) if m else None


def run_state(run_dir: Path) -> str:
    """``complete``, ``running`` (its process is alive on this host, or it runs on another
    host), ``dead`` (its process on this host is gone: killed), ``failed``, ``interrupted``,
    or ``incomplete`` (no marker and no summary)."""
    run_dir = Path(run_dir)
    if is_complete(run_dir):
        return "complete"
    try:
        text = (run_dir / INCOMPLETE).read_text().strip()
    except OSError:
        return "incomplete"
    owner = run_owner(run_dir)
    if owner is not None:
        if owner[1] != socket.gethostname():
            return "running"
        try:
            os.kill(owner[0], 0)
        except ProcessLookupError:
            return "dead"
        except PermissionError:
            pass
        return "running"
    if text == "running":  # a marker written before the owner was recorded
        return "running"
    return "failed" if text.startswith("failed") else "interrupted" if text.startswith("interrupted") else "incomplete"


def is_complete(run_dir: Path) -> bool:
    run_dir = Path(run_dir)
    return (run_dir / "summary.json").is_file() and not (run_dir / INCOMPLETE).exists()


def limits_broken(s: dict) -> str:
    """What a run's summary says of its limits: ``""`` when none was exceeded, else e.g.
    ``"21 station and 224 node slots over the limit"``."""
    station, nodes = int(s.get("slots_over_limit", 0) or 0), int(s.get("node_slots_over_limit", 0) or 0)
    parts = [f"{station} station" if station else "", f"{nodes} node" if nodes else ""]
    parts = [p for p in parts if p]
    return f"{' and '.join(parts)} slot{'s' if station + nodes != 1 or len(parts) > 1 else ''} over the limit" \
        if parts else ""


def summary_line(s: dict) -> str:
    """One line of a run's summary: mechanism, scenario, peak, energy, price, limits, convergence."""
    broken = limits_broken(s)
    limits = f"LIMIT BROKEN: {broken}" if broken else "no slot over a limit"
    return (f"{s['mechanism']} on {s['scenario']}: peak load {s['peak_load_kw']:.1f} kW, "
            f"delivered {s['energy_delivered_kwh']:.1f}/{s['energy_requested_kwh']:.1f} kWh, "
            f"price {s['price_mean_c_per_kwh']:.2f} c/kWh (std {s['price_std_c_per_kwh']:.2f}), {limits}, "
            f"slots not converged {s['slots_not_converged']}")


class _OnDisk:
    """A frame field that may hold the path of its parquet file instead (`evsim.streaming.read_frame`
    reads it, on first access): a streamed or loaded frame stays on disk until it is asked for."""

    def __set_name__(self, owner, name):
        self.name = "_" + name

    def __get__(self, obj, objtype=None):
        if obj is None:
            raise AttributeError(self.name)  # (a dataclass field without a default)
        value = getattr(obj, self.name)
        if isinstance(value, Path):
            value = read_frame(value)
            setattr(obj, self.name, value)
        return value

    def __set__(self, obj, value):
        setattr(obj, self.name, value)


def _rows(frame: pd.DataFrame | Path) -> int:
    """A frame's rows, or those of its parquet file (or its stream's closed parts) without reading them."""
    if not isinstance(frame, Path):
        return len(frame)
    files = [frame] if frame.is_file() else sorted(parts_dir(frame).glob("part-*.parquet"))
    return sum(pq.ParquetFile(f).metadata.num_rows for f in files)


@dataclass
class Results:
    """The frames and summary of one run (``ev_slots``: a frame, or the path of its file, read when asked for)."""

    slots: pd.DataFrame
    sessions: pd.DataFrame
    iterations: pd.DataFrame
    if TYPE_CHECKING:
        ev_slots: pd.DataFrame  # (what the attribute reads; the constructor also takes a Path)
    else:
        ev_slots: pd.DataFrame = _OnDisk()
    timings: pd.DataFrame
    summary: dict
    nodes: pd.DataFrame = field(default_factory=pd.DataFrame)
    run_dir: Path | None = None
    figures: list[Path] = field(default_factory=list)

    def __repr__(self) -> str:
        frames = ", ".join(f"{name} {_rows(self._held(name))}" for name in FRAMES if name != "timings")
        where = f" in {str(self.run_dir)!r}" if self.run_dir is not None else ""
        head = summary_line(self.summary) if {"mechanism", "peak_load_kw"} <= set(self.summary) else "no summary"
        return f"<Results{where}: {head}; rows: {frames}>"

    def _held(self, name: str) -> pd.DataFrame | Path:
        """A frame as held, not read: ev_slots may be the path of its file."""
        return self.__dict__.get("_" + name, self.__dict__.get(name))

    def write(self, run_dir: Path) -> None:
        """Write every frame, then ``summary.json`` last (each file atomically)."""
        run_dir = Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        for name in FRAMES:
            path = run_dir / f"{name}.parquet"
            held = self._held(name)
            if isinstance(held, Path) and held.resolve() == path.resolve():
                continue  # streamed there (a run's `evsim.recorder.Recorder.stream_ev_slots`)
            _atomic_parquet(getattr(self, name), path)
        text = json.dumps(_json_safe(self.summary), indent=2, sort_keys=True)
        atomic_write_bytes(run_dir / "summary.json", (text + "\n").encode())
        self.run_dir = run_dir


def load(run_dir: str | Path, *, allow_incomplete: bool = False) -> Results:
    """Read a run directory back into a `Results`."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise EvsimError(f"run directory {str(run_dir)!r} does not exist")
    if not allow_incomplete and not is_complete(run_dir):
        why = (run_dir / INCOMPLETE).read_text().strip() if (run_dir / INCOMPLETE).exists() else "no summary.json"
        raise IncompleteRunError(f"{run_dir} is an incomplete run ({why})")
    # ev_slots read when asked for (or the closed parts of its stream), the others now
    frames: dict[str, pd.DataFrame | Path] = {"ev_slots": run_dir / "ev_slots.parquet"}
    for name in FRAMES:
        p = run_dir / f"{name}.parquet"
        if name not in frames:
            frames[name] = pd.read_parquet(p) if p.exists() else pd.DataFrame()
    summary = json.loads((run_dir / "summary.json").read_text()) if (run_dir / "summary.json").exists() else {}
    figures = sorted((run_dir / "figures").glob("*.png")) if (run_dir / "figures").is_dir() else []
    return Results(summary=summary, run_dir=run_dir, figures=figures, **frames)
