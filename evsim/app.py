"""``run(cfg, out_dir) -> Results``: one run, from a composed config to a finished run directory.

`evsim.__main__` is a thin Hydra wrapper around this function; tests call it directly with a
config from Hydra's compose API.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from hydra.errors import InstantiationException
from hydra.utils import instantiate
from omegaconf import DictConfig

from evsim.config import validate
from evsim.formulation import horizon_slots
from evsim.errors import ConfigError
from evsim.market import Mechanism
from evsim.metrics import summarise
from evsim.recorder import Recorder
from evsim.results import INCOMPLETE, Results, mark_incomplete
from evsim.scenario import build_scenario
from evsim.world import World

__all__ = ["run", "make_mechanism"]


def make_mechanism(mech_cfg: DictConfig) -> Mechanism:
    """Instantiate the mechanism of ``mechanism._target_``; a bad key is a `ConfigError`."""
    target = mech_cfg.get("_target_")
    try:
        mech = instantiate(mech_cfg, _convert_="all")
    except InstantiationException as exc:
        cause = exc.__cause__ or exc
        if isinstance(cause, ConfigError):
            raise cause from None
        raise ConfigError(f"mechanism._target_={target!r} could not be instantiated: {cause}") from None
    if not isinstance(mech, Mechanism):
        raise ConfigError(f"mechanism._target_={target!r} is invalid: it must have a name and clear(problem)")
    return mech


def run(cfg: DictConfig, out_dir: str | Path, *, write: bool = True) -> Results:
    """Simulate the configured scenario under the configured mechanism and write its results."""
    t_start = time.perf_counter()
    if cfg.get("experiment") is not None and cfg.experiment.get("name"):
        from evsim.experiments import run_experiment
        return run_experiment(cfg, Path(out_dir))
    validate(cfg)
    seed = int(cfg.seed)
    rng_scenario, rng_mechanism = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    scenario = build_scenario(cfg.scenario, rng_scenario)
    mechanism = make_mechanism(cfg.mechanism)
    if hasattr(mechanism, "seed"):
        mechanism.seed(rng_mechanism)
    out = Path(out_dir)
    if write:
        mark_incomplete(out, "running")
    m = cfg.market
    recorder = Recorder(scenario, keep_ev_slots=bool(cfg.output.ev_slots))
    world = World(scenario, mechanism, recorder, horizon=m.horizon,
                  horizon_slots=horizon_slots(m.horizon_h, scenario.dt_min),
                  initial_price_c_per_kwh=m.initial_price_c_per_kwh,
                  on_solver_failure=m.on_solver_failure, progress=cfg.output.progress)
    try:
        world.run()
    except BaseException as exc:
        if write:
            mark_incomplete(out, f"failed: {type(exc).__name__}: {exc}")
        raise
    slots = recorder.slots_frame()
    timings = slots[["slot", "wall_s", "mechanism_wall_s"]].copy()
    slots = slots.drop(columns=["wall_s", "mechanism_wall_s"])
    summary = summarise(slots, recorder.sessions, timings, dt_h=scenario.dt_h, pi_c_per_kwh=scenario.pi_c_per_kwh,
                        has_storage=scenario.storage is not None, counts=dict(recorder.counts),
                        treatments=scenario.treatments)
    summary = {"mechanism": mechanism.name, "scenario": scenario.name, "seed": seed, **summary}
    results = Results(slots=slots, sessions=recorder.sessions.reset_index(), iterations=recorder.iterations_frame(),
                      ev_slots=recorder.ev_slots_frame(), timings=timings, summary=summary)
    if write:
        if cfg.output.figures:
            from evsim.plots import save_run_figures
            results.figures = save_run_figures(results, out / "figures", title=f"{scenario.name} / {mechanism.name}")
        summary["wall_time_s"] = time.perf_counter() - t_start
        results.write(out)
        (out / INCOMPLETE).unlink(missing_ok=True)
    else:
        summary["wall_time_s"] = time.perf_counter() - t_start
    return results
