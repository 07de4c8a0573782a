"""The status vocabulary of a session, one for the world (codes), the recorder and the results
(names in ``sessions.parquet``)."""

from __future__ import annotations

import numpy as np

__all__ = ["CODE_NAMES", "DEPARTED", "LEFT_QUEUE", "PENDING", "PLUGGED", "QUEUED", "REJECTED", "ended", "result_names"]

# the world's codes, one per session while the run goes on; from DEPARTED on a session has ended
PENDING, QUEUED, PLUGGED, DEPARTED, REJECTED, LEFT_QUEUE = range(6)
CODE_NAMES = {PENDING: "pending", QUEUED: "queued", PLUGGED: "plugged", DEPARTED: "departed",
              REJECTED: "rejected", LEFT_QUEUE: "left_queue"}
# what a finished run reports: a session that left after being plugged in was served; one still
# plugged in when the run ended is plugged_at_end
_RESULT_NAMES = np.array([CODE_NAMES[c] for c in range(6)], dtype=object)
_RESULT_NAMES[DEPARTED] = "served"
_RESULT_NAMES[PLUGGED] = "plugged_at_end"


def ended(codes: np.ndarray) -> np.ndarray:
    """Booleans: the session has ended (departed, rejected or left the queue)."""
    return np.asarray(codes) >= DEPARTED


def result_names(codes: np.ndarray) -> np.ndarray:
    """The ``status`` column of ``sessions.parquet`` for the world's codes."""
    return _RESULT_NAMES[np.asarray(codes, dtype=np.int64)].astype(str)
