"""Seeded session generators: the paper's base case and ElaadNL-based realistic days.

Every generator takes a `numpy.random.Generator` and returns a sessions frame with the columns
of `evsim.scenario.SESSION_COLUMNS`; times are integer minutes from the start of the run. The two
scenario sources (`PaperSource`, `ElaadSource`; `evsim.scenario.base`) wrap them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from evsim.errors import ConfigError, DataError, invalid
from evsim.scenario.base import ScenarioConfig, ScenarioSource, SourceSessions

__all__ = [
    "ElaadScenarioConfig",
    "ElaadSource",
    "GeneratedDepartureInfo",
    "GeneratedScenarioConfig",
    "PaperScenarioConfig",
    "PaperSource",
    "draw_choices",
    "draw_p_max",
    "elaad_sessions",
    "elaad_tables",
    "paper_sessions",
]



class GeneratedDepartureInfo(StrEnum):
    """``scenario.departure_info`` of a generated scenario: `evsim.scenario.base.DepartureInfo` and
    ``noise`` (the values: `GeneratedScenarioConfig.departure_info`'s docstring)."""

    announced = "announced"
    actual = "actual"
    noise = "noise"

_DATA = Path(__file__).resolve().parent.parent / "data"


def draw_choices(rng: np.random.Generator, n: int, choices, weights) -> np.ndarray:
    """``n`` draws from ``choices`` with ``weights`` (normalised; empty: equal weights)."""
    w = np.asarray(weights if len(weights) else np.ones(len(choices)), dtype=float)
    return rng.choice(np.asarray(choices, dtype=float), size=n, p=w / w.sum())


def draw_p_max(rng: np.random.Generator, n: int, ev_cfg) -> np.ndarray:
    """Charger power of each session: ``ev.p_max_kw``, or a draw from ``ev.p_max_choices_kw``."""
    choices = list(ev_cfg.p_max_choices_kw)
    if not choices:
        return np.full(n, float(ev_cfg.p_max_kw))
    return draw_choices(rng, n, choices, list(ev_cfg.p_max_weights))


def paper_sessions(cfg, rng: np.random.Generator) -> pd.DataFrame:
    """The paper's base case: random arrivals and departures over a half day.

    Arrival ~ U(arrival_window_h), dwell ~ U(dwell_h) cut at the end of the run,
    request ~ U(energy_kwh). The paper gives no distribution; these are evsim's defaults.
    """
    n = int(cfg.n_sessions)
    end = round(cfg.duration_h * 60)
    lo, hi = (float(x) * 60 for x in cfg.arrival_window_h)
    arrival = np.floor(rng.uniform(lo, hi, n)).astype(np.int64)
    dwell = rng.uniform(float(cfg.dwell_h[0]) * 60, float(cfg.dwell_h[1]) * 60, n)
    departure = np.minimum(arrival + np.round(dwell).astype(np.int64), end)
    short = departure <= arrival  # a stay under a minute, or cut to nothing at the end
    departure = np.where(short, arrival + 1, departure)
    energy = rng.uniform(float(cfg.energy_kwh[0]), float(cfg.energy_kwh[1]), n)
    s = _frame(arrival, departure, departure, energy, draw_p_max(rng, n, cfg.ev))
    s.attrs["treatments"] = {"stays_under_a_minute_set_to_one_minute": int(short.sum())}
    return s


def _read_elaad(name: str) -> pd.DataFrame:
    path = _DATA / name
    df = pd.read_csv(path, encoding="utf-8-sig")
    return df


def elaad_tables(profile: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(arrival percent per quarter hour [96], connection-time quantiles [101], energy quantiles [101])."""
    arr = _read_elaad("distribution-of-arrival.csv")
    conn = _read_elaad("distribution-of-connection-time.csv")
    energy = _read_elaad("distribution-of-energy-demand.csv")
    profiles = [c for c in arr.columns[1:]]
    if profile not in profiles:
        raise ConfigError(f"scenario.profile={profile!r} is invalid: allowed: {', '.join(profiles)}")
    a = arr[profile].to_numpy(dtype=float)
    if a.shape != (96,) or np.any(a < 0):
        raise DataError("distribution-of-arrival.csv: expected 96 non-negative quarter-hour rows")
    return a, conn[profile].to_numpy(dtype=float), energy[profile].to_numpy(dtype=float)


def _sample_exceedance(table: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Inverse transform of a table whose row k is the value that k percent of sessions exceed."""
    k = np.arange(table.size, dtype=float) * (100.0 / (table.size - 1))
    # value exceeded with probability k/100: quantile level 1 - k/100; u is a uniform quantile
    return np.interp(100.0 * (1.0 - u), k, table)


def elaad_sessions(cfg, rng: np.random.Generator) -> pd.DataFrame:
    """A day of ``n_sessions`` sessions from the ElaadNL statistics of ``cfg.profile``.

    Arrival: quarter hour drawn from the arrival distribution, then uniform minute within it,
    counted from ``start_hour``; connection time and energy by inverse transform of their
    (independent) distributions. Announced departure = actual departure.
    """
    n = int(cfg.n_sessions)
    arr_pct, conn, energy = elaad_tables(cfg.profile)
    quarter = rng.choice(96, size=n, p=arr_pct / arr_pct.sum())
    clock_min = quarter * 15 + rng.integers(0, 15, size=n)
    arrival = (clock_min - round(cfg.start_hour * 60)) % (24 * 60)
    dwell_h = _sample_exceedance(conn, rng.uniform(size=n))
    stay = np.round(dwell_h * 60).astype(np.int64)
    departure = arrival + np.maximum(stay, 1)
    raw = _sample_exceedance(energy, rng.uniform(size=n))
    e = np.maximum(raw, 0.1)
    s = _frame(arrival.astype(np.int64), departure, departure, e, draw_p_max(rng, n, cfg.ev))
    s.attrs["treatments"] = {"stays_under_a_minute_set_to_one_minute": int(np.sum(stay < 1)),
                             "requests_under_0.1_kwh_set_to_0.1": int(np.sum(raw < 0.1))}
    return s


def _frame(arrival, departure, announced, energy, p_max) -> pd.DataFrame:
    order = np.argsort(arrival, kind="stable")
    n = len(arrival)
    return pd.DataFrame({
        "session_id": [f"s{i:06d}" for i in range(n)],
        "arrival_min": np.asarray(arrival, dtype=np.int64)[order],
        "departure_min": np.asarray(departure, dtype=np.int64)[order],
        "announced_departure_min": np.asarray(announced, dtype=np.int64)[order],
        "energy_kwh": np.asarray(energy, dtype=float)[order],
        "p_max_kw": np.asarray(p_max, dtype=float)[order],
    })


@dataclass
class GeneratedScenarioConfig(ScenarioConfig):
    """The keys of a generated scenario."""

    # the generated sources allow one more value than every source's DepartureInfo
    departure_info: GeneratedDepartureInfo = GeneratedDepartureInfo.announced  # type: ignore[assignment]
    """`announced` (each session announces its real departure), `actual` (the same), or `noise` (the
    announcements off by the ACN-Data sessions' own overruns) ([departures.md](departures.md))."""
    n_sessions: int = 20
    """>= 1: the sessions of the run."""


@dataclass
class PaperScenarioConfig(GeneratedScenarioConfig):
    _target_: str = "evsim.scenario.synthetic.PaperSource"
    name: str = "paper"
    arrival_window_h: list[float] = field(default_factory=lambda: [0.0, 6.0])
    """[low, high] h from the start, ending by ``duration_h``: the arrivals, uniform."""
    dwell_h: list[float] = field(default_factory=lambda: [2.0, 6.0])
    """[low, high] h: the stays, uniform."""
    energy_kwh: list[float] = field(default_factory=lambda: [10.0, 30.0])
    """[low, high] kWh: the requests, uniform."""


class _GeneratedSource(ScenarioSource):
    """A source that draws ``n_sessions`` sessions with a generator ``generate(cfg, rng)``;
    generated sessions announce their real departure unless ``departure_info=noise``."""

    # the generator (cfg, rng) -> sessions frame, set by each source
    generate: Callable[[Any, np.random.Generator], pd.DataFrame]

    @classmethod
    def check(cls, cfg) -> None:
        if not isinstance(cfg.n_sessions, int) or isinstance(cfg.n_sessions, bool) or cfg.n_sessions < 1:
            raise invalid("scenario.n_sessions", cfg.n_sessions,
                          "must be an integer >= 1 (a fleet of 0 sessions has nothing to simulate)")

    def sessions(self, cfg, rng: np.random.Generator, duration_min: int) -> SourceSessions:
        s = type(self).generate(cfg, rng)
        return SourceSessions(s, n_plugs=len(s), treatments=dict(s.attrs.get("treatments", {})))


class PaperSource(_GeneratedSource):
    """The paper's generator: uniform arrivals, dwell times and requests (`paper_sessions`)."""

    Config = PaperScenarioConfig
    generate = staticmethod(paper_sessions)

    @classmethod
    def check(cls, cfg) -> None:
        super().check(cfg)
        for key in ("arrival_window_h", "dwell_h", "energy_kwh"):
            v = list(cfg[key])
            if len(v) != 2 or not (0 <= v[0] <= v[1]):
                raise invalid(f"scenario.{key}", v, "must be [low, high] with 0 <= low <= high")
        if cfg.arrival_window_h[1] > cfg.duration_h:
            raise invalid("scenario.arrival_window_h", list(cfg.arrival_window_h),
                          f"must end by duration_h={cfg.duration_h}")


@dataclass
class ElaadScenarioConfig(GeneratedScenarioConfig):
    _target_: str = "evsim.scenario.synthetic.ElaadSource"
    name: str = "workplace_day"
    n_sessions: int = 200
    profile: str = "workplace"
    """the ElaadNL statistics' profile: `workplace`, `public` or `private` (the columns of the
    bundled tables)."""


class ElaadSource(_GeneratedSource):
    """A day from the ElaadNL statistics of one profile (`elaad_sessions`)."""

    Config = ElaadScenarioConfig
    generate = staticmethod(elaad_sessions)
