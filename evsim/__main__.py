"""``python -m evsim [overrides]``: Hydra entry point, a thin wrapper around `evsim.app.run`."""

from __future__ import annotations

from evsim import limit_blas_threads

limit_blas_threads()  # before numpy loads (see there)

import shutil  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import hydra  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from hydra.types import RunMode  # noqa: E402
from omegaconf import DictConfig  # noqa: E402

import evsim.config  # noqa: E402, F401  (registers the schemas and resolvers before Hydra composes)
from evsim.errors import EvsimError  # noqa: E402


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
