"""``run(cfg, out_dir) -> Results``: one run, from a composed config to a finished run directory.

`evsim.__main__` is a thin Hydra wrapper around this function; tests call it directly with a
config from Hydra's compose API.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import signal
import threading
import time
from pathlib import Path

import numpy as np
from hydra.errors import InstantiationException
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf, open_dict

from evsim.comms import make_comms
from evsim.config import validate
from evsim.errors import ConfigError, OutputError, RunInterrupted, Terminated, signal_name, sigterm_raises
from evsim.market import Mechanism
from evsim.metrics import summarise
from evsim.outlook import InformationModel
from evsim.progress import Progress
from evsim.recorder import Recorder
from evsim.results import INCOMPLETE, Results, claim_run_dir, mark_incomplete, release_run_dir
from evsim.scenario import build_scenario
from evsim.world import World

__all__ = ["assemble", "make_information", "make_mechanism", "make_world", "provenance", "run", "run_study"]

log = logging.getLogger(__name__)


@functools.lru_cache(maxsize=1)
def provenance() -> dict:
    """Which evsim made a result: its version and, run from a git checkout, the commit (with
    ``+dirty`` when the tree had uncommitted changes)."""
    import subprocess

    from evsim._version import __version__
    info = {"evsim_version": __version__}
    root = Path(__file__).resolve().parent.parent
    if (root / ".git").exists():
        try:
            commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                                    timeout=5, check=True).stdout.strip()
            dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                                   capture_output=True, text=True, timeout=5, check=True).stdout.strip()
            info["evsim_commit"] = commit + ("+dirty" if dirty else "")
        except (OSError, subprocess.SubprocessError):
            pass
    return info


def _migrated_target(target: str | None) -> str | None:
    """Before version 0.2 the bundled mechanisms were the top-level package ``mechanisms``;
    installed they are ``evsim.mechanisms``. An old ``_target_: mechanisms.X`` naming a bundled
    module is read as ``evsim.mechanisms.X`` (with a warning), so that the module is loaded once."""
    import importlib.util
    if not isinstance(target, str) or not target.startswith("mechanisms."):
        return target
    module = "evsim." + target.rpartition(".")[0]
    try:
        found = importlib.util.find_spec(module) is not None
    except ImportError:
        found = False
    if not found:
        return target  # a package of the user's own that happens to be called mechanisms
    log.warning("mechanism._target_=%r: the bundled mechanisms are evsim.mechanisms now; read as %r "
                "(update the config)", target, "evsim." + target)
    return "evsim." + target


def _instantiate(node: DictConfig, key: str):
    """The object that ``<key>._target_`` names, with the node's other keys as arguments; a bad
    key or value is one `ConfigError`, and so is a key left ``???``."""
    target = node.get("_target_")
    missing = sorted(str(k) for k in OmegaConf.missing_keys(node))
    if missing:
        raise ConfigError(f"{missing[0]} is missing: {key}._target_={target!r} needs a value for it "
                          f"(e.g. {missing[0]}=...)")
    try:
        return instantiate(node, _convert_="all")
    except InstantiationException as exc:
        cause = exc.__cause__ or exc
        if isinstance(cause, ConfigError):
            raise cause from None
        raise ConfigError(f"{key}._target_={target!r} could not be instantiated: {cause}") from None


def make_mechanism(mech_cfg: DictConfig) -> Mechanism:
    """Instantiate the mechanism of ``mechanism._target_``; a bad key is a `ConfigError`."""
    target = _migrated_target(mech_cfg.get("_target_"))
    if target != mech_cfg.get("_target_"):
        mech_cfg = mech_cfg.copy()
        with open_dict(mech_cfg):
            mech_cfg._target_ = target
    mech = _instantiate(mech_cfg, "mechanism")
    if not isinstance(mech, Mechanism):
        raise ConfigError(f"mechanism._target_={target!r} is invalid: it must have a name and clear(problem)")
    return mech


def make_information(info_cfg: DictConfig) -> InformationModel:
    """Instantiate the information model of ``information._target_``; a bad key is a `ConfigError`."""
    info = _instantiate(info_cfg, "information")
    if not isinstance(info, InformationModel):
        raise ConfigError(f"information._target_={info_cfg.get('_target_')!r} is invalid: it must have "
                          "start(scenario), departed(rows, leave_min), plan(k, rows) and revise(problem)")
    return info


def run_study(cfg: DictConfig, out_dir: str | Path) -> Results:
    """Run the study that ``experiment._target_`` names: a function ``study(cfg, out_dir) ->
    Results`` (evsim's are in ``studies/``, installed as ``evsim.studies``), which performs its
    runs with `run` and writes its figures and documents into ``out_dir``."""
    from hydra.utils import get_method
    target = cfg.experiment.get("_target_")
    try:
        study = get_method(target)
    except Exception as exc:
        raise ConfigError(f"experiment._target_={target!r} is invalid: {str(exc).splitlines()[0]}") from None
    out = Path(out_dir)
    claim_run_dir(out)
    try:
        results = study(cfg, out)
    except BaseException as exc:
        interrupted = isinstance(exc, (KeyboardInterrupt, RunInterrupted))
        _mark(out, f"interrupted: {exc}" if interrupted else f"failed: {type(exc).__name__}: {exc}")
        raise
    (out / INCOMPLETE).unlink(missing_ok=True)
    return results


@contextlib.contextmanager
def _signals_wait():
    """SIGINT and SIGTERM are held back while the frames computed are written (main thread);
    yields the list of those that arrived meanwhile."""
    got: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield got
        return
    previous = {sig: signal.signal(sig, lambda signum, frame: got.append(signum))
                for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield got
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def assemble(recorder: Recorder, scenario, mechanism, seed: int, *, partial: bool = False,
             checkpoint: bool = False) -> Results:
    """The run's frames and summary; ``partial``: of the slots recorded so far, with the summary's
    session and energy counts over the sessions that arrived before the last recorded slot ended.
    Streamed ev_slots rows (`Recorder.stream_ev_slots`) are put on disk: into their file, or, at a
    ``checkpoint``, into the stream's closed parts, the stream going on."""
    slots = recorder.slots_frame()
    timings = slots[["slot", "wall_s", "mechanism_wall_s"]].copy()
    slots = slots.drop(columns=["wall_s", "mechanism_wall_s"])
    nodes = recorder.nodes_frame()
    every_session = recorder.sessions
    if every_session is None:
        raise RuntimeError("the run's sessions were not handed to the recorder (World.finish_sessions)")
    sessions = every_session
    if partial:
        sessions = sessions[sessions["arrival_min"] < recorder.slots_recorded * scenario.dt_min]
    summary = summarise(slots, sessions, timings, dt_h=scenario.dt_h, pi_c_per_kwh=scenario.pi_c_per_kwh,
                        has_storage=scenario.storage is not None, counts=recorder.counts,
                        treatments=scenario.treatments, nodes=nodes)
    summary = {"mechanism": mechanism.name, "scenario": scenario.name, "seed": seed, **provenance(), **summary}
    return Results(slots=slots, sessions=every_session.reset_index(), iterations=recorder.iterations_frame(),
                   ev_slots=recorder.ev_slots_to_disk(final=not checkpoint) or recorder.ev_slots_frame(),
                   timings=timings, summary=summary, nodes=nodes)


def _mark(out: Path, reason: str) -> None:
    with contextlib.suppress(OSError):  # the disk that refused the results may refuse the marker too
        mark_incomplete(out, reason)


def _keep_partial(out: Path, recorder: Recorder, world: World, scenario, mechanism, seed: int, reason: str) -> None:
    """Write what was computed up to the interruption, marked incomplete with the reason."""
    try:
        world.finish_sessions()
        partial = assemble(recorder, scenario, mechanism, seed, partial=True)
        partial.summary["incomplete"] = reason
        partial.write(out)
    except Exception as exc:
        reason += f"; the partial results could not be written ({type(exc).__name__}: {exc})"
    _mark(out, reason)


class _Checkpoints:
    """Every ``every_s`` seconds of wall time, the frames of the slots computed so far are
    written into the run directory (each file atomically; ``INCOMPLETE`` still names the running
    process), so that a run killed outright (``kill -9``, a node lost) keeps them."""

    def __init__(self, out: Path, every_s: float, recorder: Recorder, scenario, mechanism, seed: int):
        self.out, self.every_s = out, float(every_s)
        self.args = (recorder, scenario, mechanism, seed)
        self.last = time.monotonic()
        self.written = 0

    def __call__(self, world: World, k: int) -> None:
        if self.every_s <= 0 or time.monotonic() - self.last < self.every_s:
            return
        recorder, scenario, mechanism, seed = self.args
        world.finish_sessions()
        partial = assemble(recorder, scenario, mechanism, seed, partial=True, checkpoint=True)
        partial.summary["incomplete"] = f"checkpoint at slot {recorder.slots_recorded} of {scenario.n_slots}"
        partial.write(self.out)
        self.written += 1
        self.last = time.monotonic()


def run(cfg: DictConfig, out_dir: str | Path, *, write: bool = True) -> Results:
    """Simulate the configured scenario under the configured mechanism and write its results.

    What the market is told is the configured information model (``information._target_``,
    `evsim.information`).

    A run that is interrupted (Ctrl-C, SIGTERM) or fails keeps the slots computed so far in its
    directory, with an ``INCOMPLETE`` marker that says why and where (``interrupted at slot k of
    n``); ``evsim.results.load(dir, allow_incomplete=True)`` reads them. An interruption is then
    raised as `RunInterrupted`, a failure to write as `OutputError`. Interrupted before its world
    runs, a run leaves its directory as it found it (`evsim.results.release_run_dir`); while its
    results are written, Ctrl-C and SIGTERM wait until they are, and then interrupt it before its
    figures.
    """
    t_start = time.perf_counter()
    if cfg.get("experiment") is not None and cfg.experiment.get("_target_"):
        raise ConfigError(f"experiment._target_={cfg.experiment._target_!r}: a study preset runs through "
                          "evsim.app.run_study (python -m evsim +experiment=NAME), not app.run")
    cfg = validate(cfg)
    seed = int(cfg.seed)
    out = Path(out_dir)
    with sigterm_raises():
        world, progress = _start(cfg, out, seed, write)
        scenario, mechanism, recorder = world.sc, world.mechanism, world.rec
        try:
            world.run()
        except BaseException as exc:
            where = f"at slot {recorder.slots_recorded} of {scenario.n_slots}"
            interrupted = isinstance(exc, (KeyboardInterrupt, Terminated))
            sig = signal_name(exc)
            reason = (f"interrupted {where} ({sig})" if interrupted else f"failed {where}: {type(exc).__name__}: {exc}")
            progress.close()
            if write:
                with _signals_wait():  # a second Ctrl-C or SIGTERM does not cut the save short
                    _keep_partial(out, recorder, world, scenario, mechanism, seed, reason)
            if interrupted:
                raise RunInterrupted(reason + (f"; the slots before it are kept in {out}" if write else ""),
                                     signal=sig) from None
            raise
        with _signals_wait() as held:  # the results whole, or (on a full disk) marked
            results = _save(cfg, out, world, seed, t_start, write)
    if held:
        raise RunInterrupted(f"interrupted after its results were written ({signal_name(held[0])}), before its "
                             f"figures; the results are in {out}", signal=signal_name(held[0]))
    if write and cfg.output.figures:
        _write_figures(results, out, f"{scenario.name} / {mechanism.name}")
    return results


def _start(cfg: DictConfig, out: Path, seed: int, write: bool) -> tuple[World, Progress]:
    """The run's world, and with ``write`` its directory claimed (a directory holding a run, or
    claimed by another process, is refused) and its checkpoints set; interrupted meanwhile, the
    directory is released and `RunInterrupted` raised."""
    try:
        world, progress = _world(cfg, out)
        if write:
            claim_run_dir(out)
            world.rec.stream_ev_slots(out)
            world.after_slot = _Checkpoints(out, cfg.output.checkpoint_s, world.rec, world.sc, world.mechanism, seed)
    except (KeyboardInterrupt, Terminated) as exc:
        sig = signal_name(exc)
        if write and out.is_dir():
            release_run_dir(out, f"interrupted before the run started ({sig})")
        raise RunInterrupted(f"interrupted before the run started ({sig})", signal=sig) from None
    return world, progress


def _save(cfg: DictConfig, out: Path, world: World, seed: int, t_start: float, write: bool) -> Results:
    """The run's results assembled and, with ``write``, written (the frames first, so that a full
    disk keeps them rather than the figures; the summary last), the marker removed."""
    recorder, scenario, mechanism = world.rec, world.sc, world.mechanism

    def assembled() -> Results:
        results = assemble(recorder, scenario, mechanism, seed)  # (its streamed rows into their file)
        if world.comms.simulated:
            results.summary["comms_deadline_s"] = float(cfg.comms.deadline_s)
        results.summary["wall_time_s"] = time.perf_counter() - t_start
        return results

    if not write:
        return assembled()
    try:
        results = assembled()
        results.write(out)
        (out / INCOMPLETE).unlink(missing_ok=True)
    except OSError as exc:
        _mark(out, f"failed: {type(exc).__name__}: {exc}")
        raise OutputError(f"cannot write the results to {str(out)!r}: {exc}") from None
    except BaseException as exc:  # the frames are computed: keep them, say what failed
        _keep_partial(out, recorder, world, scenario, mechanism, seed,
                      f"failed writing the results: {type(exc).__name__}: {exc}")
        raise
    return results


def _world(cfg: DictConfig, out: Path) -> tuple[World, Progress]:
    """The validated configuration's world with a progress bar."""
    world = make_world(cfg)
    world.progress = Progress(world.sc.n_slots, cfg.output.progress,
                              f"job {out.name}" if (out.parent / "multirun.yaml").exists() else "")
    return world, world.progress


def make_world(cfg: DictConfig, *, seed: int | None = None, mechanism: Mechanism | None = None) -> World:
    """The world of a validated configuration (`evsim.config.validate`): its scenario drawn with
    ``seed`` (default ``cfg.seed``), its mechanism (or ``mechanism``), information model, comms
    and recorder, not yet started."""
    seed = int(cfg.seed) if seed is None else int(seed)
    # the scenario's stream is the first child of the run's seed; the second places the sessions
    # on the network's EVSEs (so that a network leaves the sessions as they are)
    rng_scenario, rng_place = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    scenario = build_scenario(cfg.scenario, rng_scenario, network=cfg.get("network"), placement_rng=rng_place)
    mechanism = make_mechanism(cfg.mechanism) if mechanism is None else mechanism
    comms = make_comms(cfg.comms, seed)
    recorder = Recorder(scenario, keep_ev_slots=bool(cfg.output.ev_slots), comms=comms.simulated)
    return World(scenario, mechanism, recorder, information=make_information(cfg.information),
                 initial_price_c_per_kwh=cfg.market.initial_price_c_per_kwh,
                 on_solver_failure=cfg.market.on_solver_failure, comms=comms)


def _write_figures(results: Results, out: Path, title: str) -> None:
    """The run's figures, once its frames and summary are written (a failure keeps them)."""
    from evsim.plots import save_run_figures
    try:
        results.figures = save_run_figures(results, out / "figures", title=title)
    except OSError as exc:
        raise OutputError(f"the results are in {str(out)!r}, but its figures could not be written: {exc}") from None
