"""``python -m evsim [overrides]``: Hydra entry point, a thin wrapper around `evsim.app.run`."""

from __future__ import annotations

from evsim import imports_uncollected, keep_large_allocations, limit_blas_threads

limit_blas_threads()  # before numpy loads (see there)
keep_large_allocations()

with imports_uncollected():  # (and those of a run, in `main`)
    import contextlib
    import gc
    import os
    import sys
    from pathlib import Path

    import hydra
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode
    from omegaconf import DictConfig

    import evsim.config  # noqa: F401  (registers the schemas and resolvers before Hydra composes)
    from evsim.errors import EXIT_CODES, EvsimError, Terminated, signal_name, sigterm_raises
    from evsim.results import summary_line


@hydra.main(version_base="1.3", config_path="pkg://evsim.conf", config_name="config")
def main(cfg: DictConfig) -> None:
    with imports_uncollected():
        from evsim.app import run, run_study
        from evsim.errors import ConfigError, DataError, RunDirTaken, RunInterrupted
        from evsim.results import INCOMPLETE, mark_incomplete, owns_run_dir, release_run_dir
        from evsim.sweeps import STOP_FILE, record_refused, runs_in_this_process

    hc = HydraConfig.get()
    out = Path(hc.runtime.output_dir)
    multirun = hc.mode == RunMode.MULTIRUN
    if multirun and (Path(hc.sweep.dir) / STOP_FILE).exists():
        mark_incomplete(out, "interrupted before it started (the sweep was stopped)")
        return
    try:
        study = cfg.get("experiment") is not None and cfg.experiment.get("_target_")
        res = run_study(cfg, out) if study else run(cfg, out)
    except RunInterrupted as exc:
        print(f"evsim: {exc}", file=sys.stderr)
        if multirun and not runs_in_this_process(hc.launcher):
            return  # its marker says so; the sweep stops with its own code (a launcher must not retry it)
        raise SystemExit(EXIT_CODES[exc.signal]) from None
    except EvsimError as exc:
        print(f"evsim: error: {exc}", file=sys.stderr)
        if multirun and isinstance(exc, RunDirTaken):
            # another run's directory (a launcher's retry of a job, two jobs with one subdir): its
            # files are not touched; the sweep notes the refusal and fails at its end
            record_refused(Path(hc.sweep.dir), f"job {hc.job.num} ({out.name})", str(exc))
            return
        if multirun:
            # one failed job must not abort the sweep: it is marked, and evsim.analysis reports it
            mark_incomplete(out, f"failed: {type(exc).__name__}: {exc}")
            return
        release_run_dir(out, f"failed before the run started: {type(exc).__name__}: {exc}")
        raise SystemExit(2 if isinstance(exc, (ConfigError, DataError)) else 1) from None
    except Exception as exc:  # not evsim's (a plugin's own error, a bug): its traceback follows
        if not multirun:
            release_run_dir(out, f"failed before the run started: {type(exc).__name__}: {exc}")
        elif owns_run_dir(out) or not (out / INCOMPLETE).exists():  # (a marker the run wrote says more)
            mark_incomplete(out, f"failed: {type(exc).__name__}: {exc}")
        raise
    if study:
        runs = out / "runs"
        n = sum(1 for _ in runs.glob("**/summary.json"))  # (a study's Hydra sweeps have their jobs one level down)
        print(f"evsim: study {res.summary.get('experiment', study)}: {n} runs in {runs}; "
              f"its page, numbers and figures in {out}")
        return
    print(f"evsim: {summary_line(res.summary)} -> {out}")


def _check_run_dir(argv: list[str]) -> None:
    """Before Hydra writes into it, an explicit ``hydra.run.dir`` is claimed for this process
    (`evsim.results.claim_run_dir`): it must be creatable and must hold no other run, and of two
    runs started into it at once only one gets it (Hydra would write its ``.hydra/`` over the
    other's first)."""
    from evsim.results import claim_run_dir
    if any(a in ("-m", "--multirun") or a.startswith("hydra.mode=MULTIRUN") for a in argv):
        return  # a sweep's jobs have their own directories (evsim.sweeps.SweepGuard)
    if any(a in ("-c", "--cfg", "-h", "--help", "--hydra-help", "-i", "--info", "--version") for a in argv):
        return  # nothing runs
    for arg in argv:
        if not arg.startswith("hydra.run.dir="):
            continue
        out = Path(arg.partition("=")[2])
        parent = out
        while not parent.exists() and parent != parent.parent:
            parent = parent.parent
        if not parent.is_dir():
            _die(f"hydra.run.dir={str(out)!r} is invalid: {str(parent)!r} is not a directory")
        if not os.access(parent, os.W_OK | os.X_OK):
            _die(f"hydra.run.dir={str(out)!r} is invalid: {str(parent)!r} is not writable")
        try:
            claim_run_dir(out)
        except EvsimError as exc:
            _die(str(exc))


def _die(message: str) -> None:
    print(f"evsim: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def _help() -> str:
    """evsim's help page: the config groups' options, read from the bundled configs."""
    from importlib.resources import files

    import evsim
    conf = files("evsim.conf")

    def options(group: str) -> str:
        return ", ".join(sorted(p.name[:-5] for p in conf.joinpath(group).iterdir() if p.name.endswith(".yaml")))

    return f"""evsim {evsim.__version__}: an agent-based simulator for EV charging markets

usage: evsim [OVERRIDES ...]            one run   (python -m evsim works the same)
       evsim -m [OVERRIDES ...]         a sweep: comma-separated values, e.g. seed=0,1,2
       evsim +experiment=PRESET [...]   a study preset

config groups (choose with GROUP=OPTION):
  mechanism   {options("mechanism")}   (default lagrangian_mpc)
  scenario    {options("scenario")}   (default paper)
  network     {options("network")}   (default single)
  information {options("information")}   (default announced: what the market is told)
  +experiment {options("experiment")}

main keys: seed, information.horizon, information.horizon_h, scenario.n_sessions, scenario.duration_h,
  scenario.storage.enabled, scenario.dso.price_series, mechanism.<its parameters>,
  output.figures, output.progress, output.checkpoint_s, hydra.run.dir, hydra.sweep.dir
  (every key, its default and allowed values: docs/config.md)

examples:
  evsim mechanism=centralised scenario=workplace_day scenario.n_sessions=1000
  evsim scenario=acn_jpl network=acn_jpl
  evsim -m mechanism=uncontrolled,lagrangian_mpc seed=0,1 hydra.sweep.dir=sweeps/first
  python -m evsim.analysis sweeps/first      the table and figures of a sweep

flags: --version, --cfg job (print the composed config), --config-dir DIR (configs of your own),
  --hydra-help (Hydra's own flags). Python: evsim.run([...overrides]) -> Results.
Docs: docs/tutorial.md (a first session), README.md."""


def cli() -> None:
    import evsim
    from evsim.hydra_errors import composition_error
    argv = sys.argv[1:]
    if "--version" in argv:
        print(f"evsim {evsim.__version__}")
        return
    if "--help" in argv or "-h" in argv:
        print(_help())
        return
    # a single run: SIGTERM interrupts it wherever it is, as Ctrl-C does (a sweep's guard handles both)
    sweep = any(a in ("-m", "--multirun") or a.startswith("hydra.mode=MULTIRUN") for a in argv)
    with contextlib.nullcontext() if sweep else sigterm_raises():
        try:
            _check_run_dir(argv)
            # Hydra raises its composition errors instead of printing them; evsim says them in one line
            os.environ["HYDRA_FULL_ERROR"] = "1"
            main()
        except (KeyboardInterrupt, Terminated) as exc:  # outside the simulation (composing, writing figures)
            sig = signal_name(exc)
            _release_claimed_run_dir(argv, f"interrupted before the run started ({sig})")  # no directory left
            print("evsim: interrupted", file=sys.stderr)
            raise SystemExit(EXIT_CODES[sig]) from None
        except Exception as exc:
            error = composition_error(exc, argv)  # (Hydra's missing-config error is an OSError too)
            if error is not None:
                _release_claimed_run_dir(argv, f"failed before the run started: {error}")
                _die(str(error))
            if not isinstance(exc, OSError):
                raise
            # Hydra could not make the run or sweep directory, or write its files there
            key = "hydra.sweep.dir" if any(a in ("-m", "--multirun") for a in argv) else "hydra.run.dir"
            where = f" {exc.filename!r}" if exc.filename else ""
            _die(f"cannot write{where}: {exc.strerror or exc}; choose a writable folder with {key}=DIR")


def _release_claimed_run_dir(argv: list[str], reason: str) -> None:
    """The explicit run directory claimed for a run that never started is released again
    (`evsim.results.release_run_dir`, its marker saying ``reason`` if it holds more)."""
    from evsim.results import release_run_dir
    for arg in argv:
        if arg.startswith("hydra.run.dir="):
            out = Path(arg.partition("=")[2])
            if out.is_dir():
                release_run_dir(out, reason)


def program() -> None:
    """`cli` as the process's program (``python -m evsim``, the ``evsim`` command). Its last act
    moves every object to the collector's permanent generation (`gc.freeze`): the interpreter's
    exit then frees them without first tracing them all for cycles (numba's compiler alone holds
    about two fifths of a run's objects). Nothing waits on that collection: the results are
    written and closed before, and the exit handlers (`logging.shutdown`) still run."""
    try:
        cli()
    finally:
        gc.freeze()


if __name__ == "__main__":
    program()
