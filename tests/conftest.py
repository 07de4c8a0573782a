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
    307 s of pytest that way, 286 s with this, 268 s with the cache warm). A user's first fleet
    compiles it once the same way."""
    if hasattr(config, "workerinput") or not config.getoption("numprocesses", default=None):
        return  # a worker (the controller has compiled it), or no workers: the one process compiles it
    import numpy as np

    from evsim.mechanisms.lagrangian_mpc import LagrangianMPC
    from evsim.testing import random_slot_problem

    LagrangianMPC().clear(random_slot_problem(np.random.default_rng(0), 4, 3, storage=False))


def pytest_collection_modifyitems(config, items):
    """The tests marked ``long`` (10 s or more) first, each file's order kept otherwise: with the
    longest tests started last, one worker ran the tutorial's 30 s while the other had finished."""
    items.sort(key=lambda item: item.get_closest_marker("long") is None)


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


def interrupt_clearing_at(monkeypatch, slot: int) -> None:
    """``lagrangian_mpc``'s clearing of ``slot`` raises KeyboardInterrupt, as Ctrl-C there would."""
    import evsim.mechanisms.lagrangian_mpc as lm
    orig = lm.LagrangianMPC.clear

    def interrupt(self, problem):
        if problem.slot == slot:
            raise KeyboardInterrupt
        return orig(self, problem)
    monkeypatch.setattr(lm.LagrangianMPC, "clear", interrupt)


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


def evsim_cli(*args: str, cwd=ROOT):
    """``evsim ARGS`` through the console script's function (`evsim.__main__.cli`) in this process,
    as a `subprocess.CompletedProcess`: the exit code, and stdout and stderr with each ``\\r`` a line
    break as in a pipe read in text mode. The same code path as the command; what it saves is the
    interpreter's start-up and imports (about 1.5 s a run, a quarter of the suite's time when
    every CLI test started a process). Tests of what only a process shows (signals, two runs at
    once, an import-order trap, the installed script, a plugin on ``PYTHONPATH``) start one."""
    import contextlib
    import io
    import subprocess
    import sys
    import traceback

    import evsim.__main__ as entry

    out, err = io.StringIO(), io.StringIO()
    saved = sys.argv, os.getcwd(), os.environ.get("HYDRA_FULL_ERROR")
    code = 0
    try:
        sys.argv = ["evsim", *map(str, args)]
        os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                entry.cli()
            except SystemExit as stop:
                code = stop.code if isinstance(stop.code, int) else (0 if stop.code is None else 1)
                if isinstance(stop.code, str):
                    print(stop.code, file=sys.stderr)
            except Exception:
                traceback.print_exc()
                code = 1
    finally:
        sys.argv = saved[0]
        os.chdir(saved[1])
        if saved[2] is None:
            os.environ.pop("HYDRA_FULL_ERROR", None)
        else:
            os.environ["HYDRA_FULL_ERROR"] = saved[2]

    def text(buf):
        return buf.getvalue().replace("\r\n", "\n").replace("\r", "\n")
    return subprocess.CompletedProcess(["evsim", *args], code, text(out), text(err))
