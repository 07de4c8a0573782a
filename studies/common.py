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
import shutil
from pathlib import Path

from omegaconf import DictConfig, OmegaConf, open_dict

from evsim.app import run
from evsim.results import Results, atomic_write_bytes

__all__ = ["SubRuns", "compose_group", "finish", "markdown_table", "mechanism_name", "publish", "render", "sub_run"]

TEMPLATES = Path(__file__).resolve().parent / "templates"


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
    """A study's count of its runs, said on stderr as each one starts (``sub-run k of n: name``,
    ``of at most n`` where a search may stop sooner, with the time since the study started),
    unless ``output.progress=never``."""

    def __init__(self, cfg: DictConfig, total: int, at_most: bool = False):
        import time
        self.total, self.done, self.t0 = int(total), 0, time.monotonic()
        self.of = "of at most" if at_most else "of"
        self.quiet = str(cfg.output.get("progress", "auto")) == "never"

    def start(self, name: str, mechanism: str) -> None:
        import sys
        import time
        self.done += 1
        if not self.quiet:
            elapsed = time.monotonic() - self.t0
            print(f"evsim: sub-run {self.done} {self.of} {self.total}: {name} ({mechanism}), {elapsed:.0f} s so far",
                  file=sys.stderr, flush=True)


def sub_run(cfg: DictConfig, out: Path, name: str, mechanism: str | None, overrides: dict | None = None,
            scenario: DictConfig | None = None, progress: SubRuns | None = None) -> Results:
    """One complete evsim run of a study, in ``out/runs/<name>``: the study's config with the
    mechanism ``mechanism`` (composed; None: the study's own ``mechanism`` node, with the
    user's overrides), optionally another scenario node, and ``overrides``."""
    if progress is not None:
        progress.start(name, mechanism or mechanism_name(cfg))
    c = copy.deepcopy(cfg)
    with open_dict(c):
        c.experiment = None
        if mechanism is not None:
            c.mechanism = compose_group("mechanism", mechanism)
        if scenario is not None:
            c.scenario = scenario
        c.output.figures = False
        for key, value in (overrides or {}).items():
            OmegaConf.update(c, key, value, merge=True)
    return run(c, out / "runs" / name)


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
