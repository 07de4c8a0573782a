"""``python -m evsim [overrides]``: Hydra entry point, a thin wrapper around `evsim.app.run`."""

from __future__ import annotations

import os

# evsim's dense linear algebra is small (96 x 96 to 192 x 192): on few cores a multi-threaded
# BLAS spends more time waking its threads than computing (measured 2-4x slower on 2 cores).
# Before numpy loads; a value set by the user wins.
for _var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import shutil
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig

import evsim.config  # noqa: F401  (registers the schemas and resolvers before Hydra composes)
from evsim.errors import EvsimError


def _remove_if_empty_run(run_dir: Path) -> None:
    """A run that failed before writing results leaves no directory behind (only Hydra's files)."""
    leftovers = {p.name for p in run_dir.iterdir()} - {".hydra", "evsim.log", "__main__.log", "INCOMPLETE"}
    if not leftovers and "multirun" not in run_dir.parts:
        shutil.rmtree(run_dir, ignore_errors=True)


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> None:
    from evsim.app import run
    from evsim.errors import ConfigError, DataError
    from evsim.results import mark_incomplete

    hc = HydraConfig.get()
    out = Path(hc.runtime.output_dir)
    multirun = hc.mode == RunMode.MULTIRUN
    try:
        res = run(cfg, out)
    except EvsimError as exc:
        print(f"evsim: error: {exc}", file=sys.stderr)
        if multirun:
            # one failed job must not abort the sweep: it is marked, and evsim.analysis reports it
            mark_incomplete(out, f"failed: {type(exc).__name__}: {exc}")
            return
        if isinstance(exc, (ConfigError, DataError)):
            _remove_if_empty_run(out)
            raise SystemExit(2) from None
        raise SystemExit(1) from None
    s = res.summary
    print(f"evsim: {s['mechanism']} on {s['scenario']}: peak load {s['peak_load_kw']:.1f} kW, "
          f"delivered {s['energy_delivered_kwh']:.1f}/{s['energy_requested_kwh']:.1f} kWh, "
          f"price {s['price_mean_c_per_kwh']:.2f} c/kWh (std {s['price_std_c_per_kwh']:.2f}), "
          f"slots not converged {s['slots_not_converged']} -> {out}")


if __name__ == "__main__":
    main()
