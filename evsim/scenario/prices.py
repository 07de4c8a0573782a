"""Real-time energy prices for the DSO's linear cost term ``b_tau``.

A price file has two columns, ``utc_start`` (ISO 8601, UTC, one row per hour) and
``eur_per_mwh`` (negative prices allowed). ``1 EUR/MWh = 0.1 c/kWh``. The series is converted
to the market's local time and aligned by local clock hour; a missing hour is filled from the
hour before it (counted), and the hours of a DST change are handled by the local clock.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from evsim.errors import DataError

__all__ = ["BUNDLED_PRICES", "load_price_file", "slot_prices"]

_DATA = Path(__file__).resolve().parent.parent / "data"
BUNDLED_PRICES = {"nl_day_ahead_2023": _DATA / "nl_day_ahead_2023.csv"}
REQUIRED = ("utc_start", "eur_per_mwh")


def _resolve(path_or_name: str) -> Path:
    if path_or_name in BUNDLED_PRICES:
        return BUNDLED_PRICES[path_or_name]
    p = Path(path_or_name).expanduser()
    if not p.is_file():
        raise DataError(f"price file {str(p)!r} does not exist (or use one of: {', '.join(BUNDLED_PRICES)})")
    return p


def load_price_file(path_or_name: str) -> pd.Series:
    """Hourly prices in c/kWh indexed by UTC hour start; raises `DataError` naming row and column."""
    path = _resolve(path_or_name)
    try:
        df = pd.read_csv(path, dtype=str, keep_default_na=False)
    except Exception as exc:  # pandas raises several parser error types
        raise DataError(f"{path}: cannot be read as CSV: {exc}") from exc
    missing = [c for c in REQUIRED if c not in df.columns]
    if missing:
        raise DataError(f"{path}: missing column(s) {missing}; a price file needs columns {list(REQUIRED)}")
    ts = pd.to_datetime(df["utc_start"], utc=True, errors="coerce", format="ISO8601")
    bad = np.flatnonzero(ts.isna().to_numpy())
    if bad.size:
        r = int(bad[0])
        raise DataError(f"{path}: row {r + 2}, column 'utc_start': cannot parse {df['utc_start'].iloc[r]!r} "
                        "as an ISO 8601 time")
    val = pd.to_numeric(df["eur_per_mwh"], errors="coerce")
    bad = np.flatnonzero(val.isna().to_numpy() | ~np.isfinite(val.to_numpy(dtype=float, na_value=np.nan)))
    if bad.size:
        r = int(bad[0])
        raise DataError(f"{path}: row {r + 2}, column 'eur_per_mwh': {df['eur_per_mwh'].iloc[r]!r} "
                        "is not a finite number")
    dup = np.flatnonzero(ts.duplicated().to_numpy())
    if dup.size:
        raise DataError(f"{path}: row {int(dup[0]) + 2}, column 'utc_start': duplicate timestamp {ts.iloc[dup[0]]}")
    order = np.diff(ts.dt.tz_convert("UTC").dt.tz_localize(None).to_numpy().astype("datetime64[s]").astype(np.int64))
    if np.any(order <= 0):
        r = int(np.flatnonzero(order <= 0)[0]) + 1
        raise DataError(f"{path}: row {r + 2}, column 'utc_start': timestamps must be increasing "
                        f"({ts.iloc[r]} after {ts.iloc[r - 1]})")
    return pd.Series(val.to_numpy(dtype=float) * 0.1, index=pd.DatetimeIndex(ts), name="c_per_kwh")


def slot_prices(series: pd.Series, date: str, tz: str, start_hour: float, dt_min: int,
                n_slots: int) -> tuple[np.ndarray, int]:
    """Prices for ``n_slots`` slots from ``date`` at ``start_hour`` local time.

    Returns the per-slot prices [c/kWh] and the number of hours filled from the hour before.
    Raises `DataError` when the date is outside the series.
    """
    try:
        day = pd.Timestamp(date)
    except ValueError as exc:
        raise DataError(f"price date {date!r} is not a date (YYYY-MM-DD)") from exc
    local = series.tz_convert(tz)
    first, last = local.index[0], local.index[-1]
    t0 = (day + pd.Timedelta(hours=start_hour)).tz_localize(tz, nonexistent="shift_forward", ambiguous=True)
    if t0 < first.floor("h") or t0 > last:
        raise DataError(f"price date {date} is outside the price series ({first.date()} to {last.date()})")
    # one entry per UTC hour over the covered span; fill gaps from the hour before
    hourly = local.tz_convert("UTC").resample("1h").mean()
    filled = int(hourly.isna().sum())
    hourly = hourly.ffill()
    t = t0.tz_convert("UTC") + pd.to_timedelta(np.arange(n_slots) * dt_min, unit="min")
    idx = hourly.index.searchsorted(t.floor("h"), side="left")
    idx = np.clip(idx, 0, len(hourly) - 1)  # beyond the end of the file: hold the last hour
    return hourly.to_numpy()[idx], filled
