"""What an ACN-Data session announced, and whose it was: the announced stays (a claimed session's
own, the others' from the earlier sessions' median) and the driver keys of the departure
model's per-driver histories (`evsim.departures`)."""

from __future__ import annotations

import bisect
from enum import StrEnum
from pathlib import Path

import numpy as np
import pandas as pd

from evsim.errors import DataError

__all__ = [
    "ACN_USER_COLUMNS",
    "DepartureKey",
    "announced_stays_min",
    "claimed_sessions",
    "departure_keys",
    "driver_codes",
]

ACN_USER_COLUMNS = ("userID", "user_id")  # ACN-Data's API names the driver of a claimed session userID


def claimed_sessions(df: pd.DataFrame) -> np.ndarray:
    """Which sessions a driver claimed in the app (entered a request and a departure); a file
    without the column: all."""
    if "claimed" not in df.columns:
        return np.ones(len(df), dtype=bool)
    return (df["claimed"].astype(str).str.strip().str.lower() == "true").to_numpy()


def announced_stays_min(arrival: pd.Series, estimate: pd.Series, claimed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each session's announced stay [min] and which sessions announced none of their own.

    A driver who claimed the session announced ``estimated_departure - arrival`` (where that is
    after the arrival). The others announced nothing: in ACN-Data their request columns,
    ``estimated_departure`` with them, are filled from what happened (the real departure), so
    their estimate is never read. Such a session is planned on the median announced stay of
    the sessions with an announcement that arrived before it (known at its arrival: nothing
    from its future), or on one minute where none did (it is then re-estimated as an overstay).
    """
    stay = (estimate - arrival).dt.total_seconds().to_numpy() / 60.0
    own = np.asarray(claimed, dtype=bool) & (stay > 0)
    out = np.where(own, stay, np.nan)
    order = np.argsort(arrival.to_numpy(), kind="stable")
    seen: list[float] = []  # the announced stays so far, sorted
    for i in order:
        if own[i]:
            bisect.insort(seen, stay[i])
            continue
        m = len(seen)
        out[i] = 1.0 if m == 0 else (seen[m // 2] if m % 2 else 0.5 * (seen[m // 2 - 1] + seen[m // 2]))
    return out, ~own


def driver_codes(values: pd.Series) -> np.ndarray:
    """A driver column as integers (in order of first appearance), -1 where it is empty."""
    raw = values.astype(str).str.strip()
    known = ~raw.str.lower().isin(["", "none", "null", "nan"])
    codes, _ = pd.factorize(raw.where(known), use_na_sentinel=True)
    return codes.astype(np.int64)


def departure_keys(df: pd.DataFrame, own: np.ndarray, stay_min: np.ndarray, key: str, path: Path) -> np.ndarray:
    """Whose session each row of an ACN-Data export is, for the departure model's per-driver
    histories (`evsim.departures`; -1: unknown), by ``scenario.departure_key``:

    - ``user``: the driver named by the file's ``userID`` (or ``user_id``) column, as ACN-Data's
      API gives it for claimed sessions;
    - ``announced_stay``: a session that announced a departure of its own is keyed by its
      announced stay to the minute (a driver's saved setting repeats it; the bundled files name
      no driver; docs/departures.md measures how well it keys them);
    - ``auto``: ``user`` where the file has the column, else ``announced_stay``; ``none``: no
      per-driver history.
    """
    col = next((c for c in ACN_USER_COLUMNS if c in df.columns), None)
    if key == "auto":
        key = "user" if col is not None else "announced_stay"
    if key == "none":
        return np.full(len(df), -1, dtype=np.int64)
    if key == "user":
        if col is None:
            raise DataError(f"{path}: scenario.departure_key='user' needs a column {' or '.join(ACN_USER_COLUMNS)}; "
                            f"found {list(df.columns)}")
        return driver_codes(df[col])
    return np.where(own, np.rint(np.nan_to_num(stay_min)), -1).astype(np.int64)


class DepartureKey(StrEnum):
    """``scenario.departure_key``: whose session each is, for the per-driver departure histories
    (`departure_keys`; the values: `evsim.scenario.traces.AcnScenarioConfig.departure_key`'s docstring)."""

    auto = "auto"
    user = "user"
    announced_stay = "announced_stay"
    none = "none"
