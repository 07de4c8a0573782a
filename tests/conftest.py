import os
from pathlib import Path

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")
ROOT = Path(__file__).resolve().parent.parent
CONF = ROOT / "conf"


def pytest_configure(config):
    """Compile the EVs' root search once, before pytest-xdist starts its workers: numba caches
    the compiled code next to `evsim.agents.ev_kernel`, and on a fresh clone every worker and
    every run it starts would otherwise compile it at the same time (on 2 cores the suite took
    307 s of pytest that way, 286 s with this, 268 s with the cache warm). A user's first large
    fleet compiles it once the same way."""
    if hasattr(config, "workerinput") or not config.getoption("numprocesses", default=None):
        return  # a worker (the controller has compiled it), or no workers: the one process compiles it
    import numpy as np

    from evsim.mechanisms.lagrangian_mpc import LagrangianMPC
    from evsim.testing import random_slot_problem

    LagrangianMPC(ev_search="compiled").clear(random_slot_problem(np.random.default_rng(0), 4, 3, storage=False))


@pytest.fixture
def compose():
    """Compose a config through Hydra's compose API, as the CLI does."""
    from hydra import compose as _compose
    from hydra import initialize_config_dir

    import evsim.config  # noqa: F401  (schemas and resolvers)

    def make(*overrides: str):
        with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
            return _compose(config_name="config", overrides=list(overrides))

    return make


def repo_state():
    """``git status --porcelain`` of the repository (tracked changes and untracked files that are
    not ignored), or None outside a git checkout: a study or sweep must leave it as it found it."""
    import subprocess
    if not (ROOT / ".git").exists():
        return None
    return subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain"], capture_output=True, text=True).stdout


# a short paper-like scenario used by fast end-to-end tests
TINY = ["scenario.duration_h=4", "scenario.n_sessions=6", "scenario.arrival_window_h=[0,2]",
        "scenario.dwell_h=[1,2]", "scenario.energy_kwh=[5,15]", "output.figures=false",
        "output.progress=never"]


def assert_energy_physical(sessions, run_end_min=None):
    """Each session's energy against what its stay allows, from the scenario's own numbers
    (no identity of the recorder): none negative, none above its request, none above
    ``eta * p_max`` times the time it was plugged in, nothing for a session never plugged in."""
    import numpy as np
    d = sessions["delivered_kwh"].to_numpy()
    end = sessions["departure_min"].to_numpy()
    if run_end_min is not None:
        end = np.minimum(end, run_end_min)
    plugged = sessions["plug_in_min"].to_numpy()
    stay_h = np.where(plugged >= 0, np.maximum(end - plugged, 0), 0) / 60.0
    cap = sessions["eta"].to_numpy() * sessions["p_max_kw"].to_numpy() * stay_h
    assert (d >= -1e-12).all()
    assert (d <= sessions["requested_kwh"].to_numpy() * (1 + 1e-12) + 1e-9).all()
    assert (d <= cap * (1 + 1e-12) + 1e-9).all(), "more energy than the stay allows"
