"""What the studies share: sub-runs composed with Hydra, documents from templates, publishing.

A study is a function ``run(cfg, out) -> Results`` named by ``experiment._target_`` in a preset
of ``conf/experiment/``; ``python -m evsim +experiment=NAME`` calls it through
`evsim.app.run_study`. It performs complete evsim runs (each a run directory under
``<out>/runs/``) with `evsim.app.run`, writes its figures (drawn with `evsim.plots`), numbers
and document into ``out``, and only when asked (``experiment.docs_dir``) copies them into a
documentation folder.
"""

from __future__ import annotations

import copy
import functools
import multiprocessing
import os
import shutil
import signal
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

from omegaconf import DictConfig, OmegaConf, open_dict

from evsim.app import run
from evsim.errors import ConfigError
from evsim.information import Revealed
from evsim.results import Results, atomic_write_bytes

__all__ = ["SubRun", "SubRuns", "compose_group", "finish", "launch_sweep", "markdown_table", "mechanism_name", "n_jobs",
           "publish", "render", "revealed", "sub_config", "sub_run", "sub_runs"]

TEMPLATES = Path(__file__).resolve().parent / "templates"
_GRACE_S = 60.0  # how long a worker of a study that is gone has to save its run's slots
_study_pid: int | None = None  # in a study's worker: the study's process (`_watch_study`)


def compose_group(group: str, option: str, overrides: list[str] | None = None) -> DictConfig:
    """The config node of ``group=option`` (with ``group.key=value`` overrides), composed by
    Hydra as ``python -m evsim group=option ...`` would compose it (inside a running evsim, with
    its config search path; otherwise from the package's own configs)."""
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra
    ov = [f"{group}={option}", *(overrides or [])]
    if GlobalHydra.instance().is_initialized():
        return compose(config_name="config", overrides=ov)[group]
    with initialize_config_module(config_module="evsim.conf", version_base="1.3"):
        return compose(config_name="config", overrides=ov)[group]


class SubRuns:
    """A study's count of its runs, said on stderr as each one starts (``sub-run k of n: name``;
    where runs go in parallel, as each one ends: ``sub-run k of n ended: name``;
    ``of at most n`` where a search may stop sooner, with the time since the study started),
    unless ``output.progress=never``."""

    def __init__(self, cfg: DictConfig, total: int, at_most: bool = False):
        self.total, self.done, self.t0 = int(total), 0, time.monotonic()
        self.of = "of at most" if at_most else "of"
        self.quiet = str(cfg.output.get("progress", "auto")) == "never"

    def start(self, name: str, mechanism: str, ended: bool = False) -> None:
        """Count the run ``name`` and say so (``ended``: said as it ends, where runs go in parallel)."""
        import sys
        self.done += 1
        if not self.quiet:
            elapsed = time.monotonic() - self.t0
            print(f"evsim: sub-run {self.done} {self.of} {self.total}{' ended' if ended else ''}: {name} "
                  f"({mechanism}), {elapsed:.0f} s so far", file=sys.stderr, flush=True)


def sub_run(cfg: DictConfig, out: Path, name: str, mechanism: str | None, overrides: dict | None = None,
            scenario: DictConfig | None = None, progress: SubRuns | None = None) -> Results:
    """One complete evsim run of a study, in ``out/runs/<name>``: the study's config with the
    mechanism ``mechanism`` (composed; None: the study's own ``mechanism`` node, with the
    user's overrides), optionally another scenario node, and ``overrides``."""
    if progress is not None:
        progress.start(name, mechanism or mechanism_name(cfg))
    return run(sub_config(cfg, mechanism, overrides, scenario), out / "runs" / name)


@dataclass(frozen=True)
class SubRun:
    """One run of a study, as `sub_run` takes it: its name (its directory ``out/runs/<name>``),
    the mechanism (None: the study's own), config overrides and another scenario node."""

    name: str
    mechanism: str | None
    overrides: dict = field(default_factory=dict)
    scenario: DictConfig | None = None


def sub_runs(cfg: DictConfig, out: Path, jobs: list[SubRun], progress: SubRuns | None = None,
             n_jobs: int | None = 1) -> dict[str, Results]:
    """The runs ``jobs`` of a study, each as `sub_run` runs it, by name; ``n_jobs`` at a time in
    worker processes (None: one a core this process may use; 1: one after the other, here). The
    configs are composed here, so that a worker needs no Hydra; each run writes its own directory
    and is the same whichever process runs it, so the study's files do not depend on ``n_jobs``.
    A failed run stops the study with its error once the runs under way have ended (their
    directories are kept). A worker whose study's process is gone (killed) interrupts its run (the
    run keeps its slots, marked ``INCOMPLETE``) and ends: none writes on after the study."""
    names = [j.name for j in jobs]
    if len(set(names)) != len(names):
        raise ValueError(f"sub-run names repeat: {sorted(n for n in set(names) if names.count(n) > 1)}")
    workers = min(len(jobs), n_jobs if n_jobs is not None else _cores())
    if workers <= 1:
        return {j.name: sub_run(cfg, out, j.name, j.mechanism, j.overrides, j.scenario, progress) for j in jobs}
    configs = {j.name: sub_config(cfg, j.mechanism, j.overrides, j.scenario) for j in jobs}
    done: dict[str, Results] = {}
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=_watch_study,
                             initargs=(os.getpid(),)) as pool:
        futures = {pool.submit(_run_in_worker, configs[j.name], out / "runs" / j.name): j for j in jobs}
        try:
            for fut in as_completed(futures):
                j = futures[fut]
                done[j.name] = fut.result()
                if progress is not None:
                    progress.start(j.name, j.mechanism or mechanism_name(cfg), ended=True)
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            raise
    return {name: done[name] for name in names}


def launch_sweep(out: Path, name: str, params: dict[str, list[str]], launcher: str,
                 extra: list[str] | None = None) -> list[tuple[DictConfig, Results]]:
    """A study's runs as one Hydra multirun (``python -m evsim --multirun``) through the Hydra
    launcher ``launcher`` (``basic``, ``joblib``, ``ray``, ``submitit_local``, ``submitit_slurm``:
    ``hydra/launcher=NAME``, its plugin installed): the study's command-line overrides (the
    study's own left out), ``extra``, and the sweep ``params`` (each key's values, Hydra's
    override syntax), into ``out/runs/<name>``. Each job's composed config and results, in the jobs'
    order; a failed job stops the study with the sweep's error."""
    import subprocess
    import sys

    from hydra.core.hydra_config import HydraConfig

    from evsim.results import load
    try:
        task = list(HydraConfig.get().overrides.task)
    except ValueError:
        raise ConfigError(f"experiment.launcher={launcher!r} is invalid here: a Hydra launcher needs the study "
                          "started by python -m evsim; from Python, use experiment.launcher=pool") from None
    mine = [o for o in task if not o.lstrip("+~").startswith(("experiment", "hydra", "output."))]
    sweep = out / "runs" / name
    cmd = [sys.executable, "-m", "evsim", "--multirun", f"hydra/launcher={launcher}", *mine, *(extra or []),
           "output.figures=false", "output.progress=never", f"hydra.sweep.dir={sweep}",
           *(f"{k}={','.join(v)}" for k, v in params.items())]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"the study's sweep through hydra/launcher={launcher} failed (exit {res.returncode}): "
                           + res.stderr.strip()[-1500:])
    jobs = sorted((d for d in sweep.iterdir() if d.is_dir() and d.name.isdigit()), key=lambda d: int(d.name))
    return [(OmegaConf.load(d / ".hydra" / "config.yaml"), load(d)) for d in jobs]


def _cores() -> int:
    """The cores this process may use (its affinity where the system has one: Linux)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def revealed(cfg: DictConfig, reveal: tuple[str, ...] | list[str], *, added: bool = False) -> dict:
    """The overrides of a run whose planner is told ``reveal`` as it is: the configured information
    model as `evsim.information.Revealed` with that ``reveal`` (nothing to override for none);
    with ``added``, what the configured model reveals (where it is a `Revealed`) and ``reveal``."""
    target = f"{Revealed.__module__}.{Revealed.__qualname__}"
    info = cfg.information
    if added and str(info.get("_target_")) == target:
        reveal = list(dict.fromkeys([*info.get("reveal", []), *reveal]))
    if not reveal:
        return {}
    told = copy.deepcopy(info)
    with open_dict(told):
        told._target_, told.reveal = target, list(reveal)
    return {"information": told}


def n_jobs(value) -> int | None:
    """A study's ``experiment.n_jobs``, checked: null (one run a core) or a positive whole number."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(f"experiment.n_jobs={value!r} is invalid: allowed: null (one run a core) or a positive "
                          "whole number of runs at a time")
    return value


def _watch_study(study_pid: int) -> None:
    """A worker's start: a thread that, once the study's process ``study_pid`` is gone, sends the
    worker SIGTERM: its run (`evsim.app.run`) keeps what it computed, says so and ends the worker
    (`_run_in_worker`); an idle worker ends at once."""
    global _study_pid
    _study_pid = study_pid
    threading.Thread(target=_end_with_the_study, name="evsim-watch-study", daemon=True).start()


def _end_with_the_study() -> None:
    while os.getppid() == _study_pid:
        time.sleep(0.5)
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(_GRACE_S)  # a run that does not end on its own
    os._exit(1)


def _run_in_worker(cfg: DictConfig, out: Path) -> Results:
    """`evsim.app.run` in a study's worker; interrupted because the study is gone, it ends the worker."""
    from evsim.errors import RunInterrupted
    try:
        return run(cfg, out)
    except RunInterrupted:
        if os.getppid() != _study_pid:
            os._exit(1)
        raise


def sub_config(cfg: DictConfig, mechanism: str | None, overrides: dict | None = None,
               scenario: DictConfig | None = None) -> DictConfig:
    """The config of one run of a study (`sub_run`): the study's, without the study, with the
    mechanism ``mechanism`` composed (None: the study's own), another scenario node and
    ``overrides``; no figures."""
    c = copy.deepcopy(cfg)
    with open_dict(c):
        c.experiment = None
        if mechanism is not None:
            c.mechanism = copy.deepcopy(_mechanism_node(mechanism))
        if scenario is not None:
            c.scenario = scenario
        c.output.figures = False
        for key, value in (overrides or {}).items():
            OmegaConf.update(c, key, value, merge=True)
    return c


@functools.cache
def _mechanism_node(name: str) -> DictConfig:
    """``mechanism=name`` composed once per study process (a study of hundreds of runs of a few
    mechanisms would otherwise compose each run's)."""
    return compose_group("mechanism", name)


def mechanism_name(cfg: DictConfig) -> str:
    """The name of the config's mechanism, as its class gives it (``lagrangian_mpc``, ``llf``...)."""
    from evsim.app import make_mechanism
    return str(make_mechanism(cfg.mechanism).name)


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    """A Markdown table of the cells ``rows`` (each already written as the page wants it)."""
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    return "\n".join([*lines, *("| " + " | ".join(row) + " |" for row in rows)])


def render(template: str, **fields) -> str:
    """The document ``templates/<template>`` with its fields filled: Python format fields
    (``{n[peak_kw]:.1f}``), so that the template says how each number is written; a field
    that is not given is an error."""
    return (TEMPLATES / template).read_text().format_map(fields)


def finish(cfg: DictConfig, out: Path, name: str, table, files: dict[str, bytes], figures: list[Path],
           results: Results, digits: int = 1) -> Results:
    """The end of a study of one table: its ``files`` (document and numbers) written into ``out``,
    the table printed (``digits`` decimals), everything copied into ``experiment.docs_dir``
    when one is given, and ``results`` (one of its runs) written as the study's own run,
    marked with its name."""
    for fname, data in files.items():
        atomic_write_bytes(out / fname, data)
    print(table.to_string(index=False, float_format=lambda v: f"{v:.{digits}f}"))
    publish(cfg.experiment.get("docs_dir"), files, figures)
    results.summary = {**results.summary, "experiment": name}
    results.write(out)
    return results


def publish(docs_dir: str | None, files: dict[str, bytes], figures: list[Path]) -> None:
    """Copy a study's document, numbers and figures into ``docs_dir`` (relative to the working
    directory; ``make docs`` passes ``docs``). Nothing is written when it is null."""
    if not docs_dir:
        return
    docs = Path(docs_dir)
    (docs / "figures").mkdir(parents=True, exist_ok=True)
    for f in figures:
        shutil.copyfile(f, docs / "figures" / f.name)
    for name, data in files.items():
        atomic_write_bytes(docs / name, data)
