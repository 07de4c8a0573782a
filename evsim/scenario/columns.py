"""A CSV trace's columns read and checked: every value parsed, a bad one raised as `DataError`
naming the file, the row (as a line number of the file, header = line 1) and the column."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from evsim.errors import DataError

__all__ = ["check_order", "floats", "minutes", "read_csv", "require", "times"]


def read_csv(path: Path) -> pd.DataFrame:
    """The file as strings (no value read as missing); `DataError` if it is absent or not CSV."""
    if not path.is_file():
        raise DataError(f"trace file {str(path)!r} does not exist")
    try:
        return pd.read_csv(path, dtype=str, keep_default_na=False)
    except Exception as exc:  # pandas raises several parser error types
        raise DataError(f"{path}: cannot be read as CSV: {exc}") from exc


def require(df: pd.DataFrame, cols, path: Path) -> None:
    """`DataError` listing the columns of ``cols`` the file lacks."""
    missing = [c for c in cols if c not in df.columns]
    if missing:
        raise DataError(f"{path}: missing column(s) {missing}; found {list(df.columns)}")


def times(df: pd.DataFrame, col: str, path: Path) -> pd.Series:
    """The column as UTC times (ISO 8601); `DataError` at the first value that is not one."""
    raw = df[col]
    ts = pd.to_datetime(raw, utc=True, errors="coerce", format="ISO8601")
    bad = np.flatnonzero(ts.isna().to_numpy())
    if bad.size:
        r = int(bad[0])
        raise DataError(f"{path}: row {r + 2}, column {col!r}: cannot parse {raw.iloc[r]!r} as a time")
    return ts


def floats(df: pd.DataFrame, col: str, path: Path, *, min_value: float | None = None,
            strict: bool = False) -> np.ndarray:
    """The column as finite floats, at least ``min_value`` (above it when ``strict``); `DataError`
    at the first value that is not."""
    raw = df[col]
    v = pd.to_numeric(raw, errors="coerce").to_numpy(dtype=float, na_value=np.nan)
    bad = np.flatnonzero(~np.isfinite(v))
    if bad.size:
        r = int(bad[0])
        raise DataError(f"{path}: row {r + 2}, column {col!r}: {raw.iloc[r]!r} is not a finite number")
    if min_value is not None:
        bad = np.flatnonzero(v <= min_value if strict else v < min_value)
        if bad.size:
            r = int(bad[0])
            op = ">" if strict else ">="
            raise DataError(f"{path}: row {r + 2}, column {col!r}: {v[r]} must be {op} {min_value}")
    return v


def check_order(arr_min: np.ndarray, dep_min: np.ndarray, path: Path, dep_col: str) -> None:
    """`DataError` at the first row whose departure (column ``dep_col``) is not after its arrival."""
    bad = np.flatnonzero(dep_min <= arr_min)
    if bad.size:
        r = int(bad[0])
        raise DataError(f"{path}: row {r + 2}, column {dep_col!r}: departure is not after arrival")


def minutes(ts: pd.Series, start: pd.Timestamp) -> np.ndarray:
    """Whole minutes from ``start`` (rounded down: a time inside a minute belongs to it)."""
    return np.floor((ts - start).dt.total_seconds().to_numpy() / 60.0).astype(np.int64)
