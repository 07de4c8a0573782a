"""The Python API: ``evsim.compose(overrides)`` and ``evsim.run(overrides)``, as the CLI runs.

``evsim.run(["mechanism=llf", "scenario=acn_caltech"])`` composes the same config as
``python -m evsim mechanism=llf scenario=acn_caltech``, runs it (or the study preset that
``+experiment=NAME`` names) and returns its `Results`, with the same run directory as the CLI
writes, ``.hydra/config.yaml`` and ``.hydra/overrides.yaml`` included, so that
`evsim.analysis` reads API and CLI runs alike. Errors are the CLI's: one `ConfigError` line
naming the key (``did you mean ...`` for a typo), the value and what is allowed.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from omegaconf import DictConfig, OmegaConf, open_dict

__all__ = ["compose", "default_run_dir", "run", "without_hydra"]


def compose(overrides: Sequence[str] = (), *, config_dir: str | Path | None = None) -> DictConfig:
    """The config of ``python -m evsim [--config-dir DIR] OVERRIDES``, Hydra's own node included
    (``cfg.hydra``). ``config_dir``: a folder of the user's own YAML files searched before
    evsim's (its mechanisms, scenarios, presets)."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    import evsim.config  # noqa: F401  (the schemas and resolvers, before Hydra composes)
    from evsim.hydra_errors import composition_error

    overrides = [str(o) for o in overrides]
    if GlobalHydra.instance().is_initialized():
        GlobalHydra.instance().clear()
    if config_dir is not None:
        overrides = [*overrides, f"hydra.searchpath=[pkg://evsim.conf,file://{Path(config_dir).resolve()}]"]
    try:
        with initialize_config_module(config_module="evsim.conf", version_base="1.3"):
            if config_dir is not None:
                with initialize_config_dir(config_dir=str(Path(config_dir).resolve()), version_base="1.3"):
                    return hydra_compose(config_name="config", overrides=overrides, return_hydra_config=True)
            return hydra_compose(config_name="config", overrides=overrides, return_hydra_config=True)
    except Exception as exc:
        error = composition_error(exc, overrides)
        if error is None:
            raise
        raise error from None


def without_hydra(cfg: DictConfig) -> DictConfig:
    """A copy of a composed config without Hydra's own node (``cfg.hydra``): the config a run
    takes (`evsim.app.run`), as Hydra hands it to the CLI's task."""
    task = cfg.copy()
    if "hydra" in task:
        with open_dict(task):
            del task["hydra"]
    return task


def default_run_dir() -> Path:
    """Where a run goes when no directory is given: ``outputs/<date>/<H-M-S-microseconds>``
    below the working directory, as the CLI's default ``hydra.run.dir``."""
    from datetime import datetime
    return Path("outputs") / datetime.now().strftime("%Y-%m-%d") / datetime.now().strftime("%H-%M-%S-%f")


def run(overrides: Sequence[str] = (), *, run_dir: str | Path | None = None, config_dir: str | Path | None = None):
    """Compose, run and return the `Results` of ``python -m evsim OVERRIDES`` (a study preset
    with ``+experiment=NAME``), written into ``run_dir`` (default `default_run_dir`): frames,
    summary, figures and ``.hydra/``. A directory that holds a run is refused (`ConfigError`
    naming ``run_dir``)."""
    from evsim.app import run as run_config
    from evsim.app import run_study
    from evsim.results import claim_run_dir

    cfg = compose(overrides, config_dir=config_dir)
    out = Path(run_dir) if run_dir is not None else default_run_dir()
    claim_run_dir(out, key="run_dir")
    task = without_hydra(cfg)
    hydra_dir = out / ".hydra"
    hydra_dir.mkdir(parents=True, exist_ok=True)
    (hydra_dir / "config.yaml").write_text(OmegaConf.to_yaml(task))
    (hydra_dir / "overrides.yaml").write_text(OmegaConf.to_yaml(list(overrides)))
    study = task.get("experiment") is not None and task.experiment.get("_target_")
    results = run_study(task, out) if study else run_config(task, out)
    results.run_dir = out
    return results
