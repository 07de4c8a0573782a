"""``python -m evsim [overrides]``: Hydra entry point, a thin wrapper around `evsim.app.run`."""

from __future__ import annotations

from evsim import limit_blas_threads

limit_blas_threads()  # before numpy loads (see there)

import os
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


@hydra.main(version_base="1.3", config_path="pkg://evsim.conf", config_name="config")
def main(cfg: DictConfig) -> None:
    from evsim.app import run, run_study
    from evsim.errors import ConfigError, DataError, RunInterrupted
    from evsim.results import mark_incomplete

    hc = HydraConfig.get()
    out = Path(hc.runtime.output_dir)
    multirun = hc.mode == RunMode.MULTIRUN
    try:
        study = cfg.get("experiment") is not None and cfg.experiment.get("_target_")
        res = run_study(cfg, out) if study else run(cfg, out)
    except RunInterrupted as exc:
        print(f"evsim: {exc}", file=sys.stderr)
        raise SystemExit(143 if exc.signal == "SIGTERM" else 130) from None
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


def _check_run_dir(argv: list[str]) -> None:
    """Before Hydra writes into it: an explicit ``hydra.run.dir`` must be creatable and must not
    hold another run (Hydra would write its ``.hydra/`` over that run's first)."""
    from evsim.app import refuse_reuse
    for arg in argv:
        if not arg.startswith("hydra.run.dir="):
            continue
        out = Path(arg.partition("=")[2])
        try:
            refuse_reuse(out)
        except EvsimError as exc:
            _die(str(exc))
        parent = out
        while not parent.exists() and parent != parent.parent:
            parent = parent.parent
        if not parent.is_dir():
            _die(f"hydra.run.dir={str(out)!r} is invalid: {str(parent)!r} is not a directory")
        if not os.access(parent, os.W_OK | os.X_OK):
            _die(f"hydra.run.dir={str(out)!r} is invalid: {str(parent)!r} is not writable")


def _die(message: str) -> None:
    print(f"evsim: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def cli() -> None:
    _check_run_dir(sys.argv[1:])
    try:
        main()
    except KeyboardInterrupt:  # outside the simulation (composing, writing figures)
        print("evsim: interrupted", file=sys.stderr)
        raise SystemExit(130) from None


if __name__ == "__main__":
    cli()
