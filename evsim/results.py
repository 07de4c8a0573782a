"""A run's results: frames + summary, written atomically to the run directory and read back.

Files of a run directory:

- ``slots.parquet``, ``sessions.parquet``, ``iterations.parquet``, ``ev_slots.parquet``,
  ``nodes.parquet``: deterministic for a given config and seed (byte-identical across runs);
- ``timings.parquet``: wall times per slot (the only non-deterministic frame);
- ``summary.json``: the run's metrics (written last; its ``wall_time_s`` and
  ``mechanism_time_*`` fields vary between runs);
- ``figures/*.png``;
- ``INCOMPLETE``: present while a run is in progress, and left behind by a run that failed
  or was killed. `load` refuses such a directory unless ``allow_incomplete=True``.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from evsim.errors import EvsimError

__all__ = ["Results", "load", "FRAMES", "INCOMPLETE", "is_complete", "atomic_write_bytes",
           "mark_incomplete", "IncompleteRunError"]

FRAMES = ("slots", "sessions", "iterations", "ev_slots", "nodes", "timings")
INCOMPLETE = "INCOMPLETE"


class IncompleteRunError(EvsimError):
    """The run directory belongs to a run that did not finish."""


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder, then rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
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


def mark_incomplete(run_dir: Path, reason: str = "running") -> None:
    atomic_write_bytes(Path(run_dir) / INCOMPLETE, (reason + "\n").encode())


def is_complete(run_dir: Path) -> bool:
    run_dir = Path(run_dir)
    return (run_dir / "summary.json").is_file() and not (run_dir / INCOMPLETE).exists()


@dataclass
class Results:
    """The frames and summary of one run."""

    slots: pd.DataFrame
    sessions: pd.DataFrame
    iterations: pd.DataFrame
    ev_slots: pd.DataFrame
    timings: pd.DataFrame
    summary: dict
    nodes: pd.DataFrame = field(default_factory=pd.DataFrame)
    run_dir: Path | None = None
    figures: list[Path] = field(default_factory=list)

    def write(self, run_dir: Path) -> None:
        """Write every frame, then ``summary.json`` last (each file atomically)."""
        run_dir = Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        for name in FRAMES:
            _atomic_parquet(getattr(self, name), run_dir / f"{name}.parquet")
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
    frames = {}
    for name in FRAMES:
        p = run_dir / f"{name}.parquet"
        frames[name] = pd.read_parquet(p) if p.exists() else pd.DataFrame()
    summary = json.loads((run_dir / "summary.json").read_text()) if (run_dir / "summary.json").exists() else {}
    figures = sorted((run_dir / "figures").glob("*.png")) if (run_dir / "figures").is_dir() else []
    return Results(summary=summary, run_dir=run_dir, figures=figures, **frames)
