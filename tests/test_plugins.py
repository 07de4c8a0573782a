"""A scenario source, a mechanism and a solver method of one's own: each is one module plus one
YAML file (or one name), added from a directory outside the repository."""

import json
import os
import re
import subprocess
import sys
import textwrap

import pytest

from tests.conftest import ROOT

DEPOT_SOURCE = '''
"""Delivery vans that come back to the depot at night: a scenario source of one's own."""
from dataclasses import dataclass

import numpy as np
import pandas as pd

from evsim.errors import ConfigError
from evsim.scenario.base import ScenarioConfig, ScenarioSource, SourceSessions


@dataclass
class DepotConfig(ScenarioConfig):
    _target_: str = "depot_source.DepotSource"
    n_vans: int = 4
    return_h: float = 1.0     # the vans come back in the first 10 minutes after this
    leave_h: float = 3.0
    energy_kwh: float = 10.0


class DepotSource(ScenarioSource):
    Config = DepotConfig

    @classmethod
    def check(cls, cfg):
        if cfg.n_vans < 1:
            raise ConfigError(f"scenario.n_vans={cfg.n_vans!r} is invalid: must be >= 1")

    def sessions(self, cfg, rng, duration_min):
        n = int(cfg.n_vans)
        arrival = int(cfg.return_h * 60) + rng.integers(0, 10, n)
        leave = np.full(n, int(cfg.leave_h * 60))
        return SourceSessions(pd.DataFrame({"arrival_min": arrival, "departure_min": leave,
                                            "announced_departure_min": leave, "energy_kwh": cfg.energy_kwh,
                                            "p_max_kw": cfg.ev.p_max_kw}), n_plugs=n)
'''

DEPOT_YAML = '''
defaults:
  - /scenario_schema/common@_here_   # the keys every scenario has, with their defaults
  - _self_
_target_: depot_source.DepotSource
name: depot
n_vans: 4
duration_h: 4
start_hour: 0
storage:
  enabled: false
'''

GREEDY_MECHANISM = '''
"""First come, first served at full power, up to the station limit: a mechanism of one's own."""
import numpy as np

from evsim.market import SlotDecision, SlotDiagnostics


class FirstCome:
    name = "first_come"

    def clear(self, problem):
        need = problem.e_kwh / (problem.eta * problem.dt_h)
        want = np.minimum(need, problem.p_max_kw)
        room = problem.p_l_max_kw[0] - np.concatenate([[0.0], np.cumsum(want)[:-1]])
        p = np.clip(np.minimum(want, room), 0.0, None)
        price = 2 * problem.a_c_per_kw2h * p.sum() + problem.b_c_per_kwh[0]
        return SlotDecision(p_kw=p, p_s_kw=0.0, price_c_per_kwh=np.full(problem.horizon, price),
                            diagnostics=SlotDiagnostics())
'''

SOLVER_METHOD = '''
"""A solver method of one's own: here SQP with a call counter (a real method would be new maths)."""
from evsim.solvers.sqp import solve_welfare_sqp

CALLS = 0


def solve(problem, options):
    global CALLS
    CALLS += 1
    return solve_welfare_sqp(problem, options)
'''


def _evsim(cwd, *args):
    env = dict(os.environ, MPLBACKEND="Agg", OPENBLAS_NUM_THREADS="1")
    env.pop("PYTHONPATH", None)
    return subprocess.run([sys.executable, "-m", "evsim", *args, "output.progress=never", "output.figures=false"],
                          cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


@pytest.fixture
def plugin_dir(tmp_path):
    (tmp_path / "conf" / "scenario").mkdir(parents=True)
    (tmp_path / "conf" / "mechanism").mkdir(parents=True)
    (tmp_path / "depot_source.py").write_text(textwrap.dedent(DEPOT_SOURCE))
    (tmp_path / "conf" / "scenario" / "depot.yaml").write_text(textwrap.dedent(DEPOT_YAML))
    (tmp_path / "first_come.py").write_text(textwrap.dedent(GREEDY_MECHANISM))
    (tmp_path / "conf" / "mechanism" / "first_come.yaml").write_text("_target_: first_come.FirstCome\n")
    (tmp_path / "my_solver.py").write_text(textwrap.dedent(SOLVER_METHOD))
    assert ROOT not in tmp_path.parents
    return tmp_path


def test_a_scenario_source_and_a_mechanism_of_ones_own_from_another_directory(plugin_dir):
    out = plugin_dir / "run"
    proc = _evsim(plugin_dir, "--config-dir", str(plugin_dir / "conf"), "scenario=depot", "scenario.n_vans=6",
                  "mechanism=first_come", f"hydra.run.dir={out}")
    assert proc.returncode == 0, proc.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert (s["scenario"], s["mechanism"]) == ("depot", "first_come")
    assert s["sessions_arrived"] == 6
    # by hand: six vans of 10 kWh, each plugged in for at least 1 h 50 min at 22 kW (100 kW
    # station): every request is met, and the station limit holds
    assert s["energy_delivered_kwh"] == pytest.approx(60.0, abs=1e-9)
    assert s["slots_over_limit"] == 0
    # the same source under evsim's own mechanism
    proc = _evsim(plugin_dir, "--config-dir", str(plugin_dir / "conf"), "scenario=depot",
                  "mechanism=lagrangian_mpc", f"hydra.run.dir={plugin_dir / 'run2'}")
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_a_source_of_ones_own_checks_its_keys_in_one_line(plugin_dir):
    proc = _evsim(plugin_dir, "--config-dir", str(plugin_dir / "conf"), "scenario=depot", "scenario.n_vans=0",
                  f"hydra.run.dir={plugin_dir / 'bad'}")
    assert proc.returncode == 2
    assert proc.stderr.strip() == "evsim: error: scenario.n_vans=0 is invalid: must be >= 1"
    proc = _evsim(plugin_dir, "--config-dir", str(plugin_dir / "conf"), "scenario=depot", "+scenario.n_van=3",
                  f"hydra.run.dir={plugin_dir / 'bad2'}")
    assert proc.returncode == 2
    assert "scenario.n_van is not a known key (did you mean scenario.n_vans?)" in proc.stderr
    assert not (plugin_dir / "bad").exists() and not (plugin_dir / "bad2").exists()


def test_a_source_that_returns_bad_sessions_is_named(monkeypatch, plugin_dir):
    import numpy as np
    from omegaconf import OmegaConf

    from evsim.errors import DataError
    from evsim.scenario import build_scenario
    monkeypatch.syspath_prepend(str(plugin_dir))
    import depot_source
    cfg = OmegaConf.structured(depot_source.DepotConfig(return_h=3.0, leave_h=3.0, duration_h=4.0))
    message = "depot_source.DepotSource: session row 0 departs at or before it arrives"
    with pytest.raises(DataError, match=re.escape(message)):
        build_scenario(cfg, np.random.default_rng(0))


def test_a_solver_method_of_ones_own_by_its_dotted_path(compose, monkeypatch, plugin_dir):
    from evsim.app import run
    from tests.conftest import TINY
    monkeypatch.syspath_prepend(str(plugin_dir))
    import my_solver
    mine = run(compose(*TINY, "mechanism=centralised", "mechanism.solver=my_solver.solve"), "unused", write=False)
    assert my_solver.CALLS >= 1
    sqp = run(compose(*TINY, "mechanism=centralised", "mechanism.solver=sqp"), "unused", write=False)
    ipm = run(compose(*TINY, "mechanism=centralised"), "unused", write=False)
    assert mine.summary["social_welfare_eur"] == sqp.summary["social_welfare_eur"]
    assert mine.summary["social_welfare_eur"] == pytest.approx(ipm.summary["social_welfare_eur"], rel=1e-7)


def test_a_solver_method_by_registration(monkeypatch):
    import numpy as np

    from evsim.solvers import central
    from evsim.testing import random_slot_problem
    calls = []

    def counted(problem, options):
        calls.append(problem.n_ev)
        return central.METHODS["sqp"](problem, options)

    monkeypatch.setattr(central, "METHODS", dict(central.METHODS))  # the registration ends with the test
    central.register_method("counted", counted)
    wp = central.from_slot_problem(random_slot_problem(np.random.default_rng(0), 5, 8))
    a = central.solve_welfare(wp, method="counted")
    b = central.solve_welfare(wp, method="sqp")
    assert calls == [5] and a.objective == b.objective


def test_a_bad_solver_method_is_one_config_error(compose):
    from evsim.app import run
    from evsim.errors import ConfigError
    from tests.conftest import TINY
    message = "mechanism.solver='nowhere.solve' is invalid: No module named 'nowhere'"
    with pytest.raises(ConfigError, match=re.escape(message)):
        run(compose(*TINY, "mechanism=centralised", "mechanism.solver=nowhere.solve"), "unused", write=False)
    with pytest.raises(ConfigError, match=re.escape("mechanism.solver='magic' is invalid: allowed: ipm, sqp")):
        run(compose(*TINY, "mechanism=centralised", "mechanism.solver=magic"), "unused", write=False)


def test_an_old_mechanisms_target_is_read_as_the_bundled_one(compose, caplog):
    """Configs written before 0.2 name the bundled mechanisms as the top-level package mechanisms."""
    import logging

    from evsim.app import run
    from evsim.mechanisms.uncontrolled import Uncontrolled
    from tests.conftest import TINY
    cfg = compose(*TINY, "mechanism=uncontrolled", "mechanism._target_=mechanisms.uncontrolled.Uncontrolled")
    with caplog.at_level(logging.WARNING, logger="evsim.app"):
        old = run(cfg, "unused", write=False)
    assert "read as 'evsim.mechanisms.uncontrolled.Uncontrolled'" in caplog.text
    new = run(compose(*TINY, "mechanism=uncontrolled"), "unused", write=False)
    assert old.summary["energy_delivered_kwh"] == new.summary["energy_delivered_kwh"]
    assert Uncontrolled.__module__ == "evsim.mechanisms.uncontrolled"


def test_a_bad_study_target_is_one_config_error(compose, tmp_path):
    from evsim.app import run_study
    from evsim.errors import ConfigError
    cfg = compose("+experiment=paper_figures", "experiment._target_=nowhere.run")
    with pytest.raises(ConfigError, match=re.escape("experiment._target_='nowhere.run' is invalid")):
        run_study(cfg, tmp_path)
