"""Multirun sweeps through the CLI, with the basic and the joblib launchers, then the analysis."""

import os
import subprocess
import sys

import pytest

from evsim.analysis import compare, load_sweep
from tests.conftest import ROOT, repo_state

SHORT = ["scenario.n_sessions=30", "scenario.duration_h=12", "scenario.start_hour=6", "output.progress=never"]


def _multirun(tmp_path, *args):
    env = dict(os.environ, MPLBACKEND="Agg")
    before = repo_state()
    r = subprocess.run([sys.executable, "-m", "evsim", "-m", *args, f"hydra.sweep.dir={tmp_path}"], cwd=ROOT,
                       capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert repo_state() == before, "the sweep changed or added files in the repository"
    return load_sweep(tmp_path)


@pytest.mark.parametrize("launcher", ["basic", "joblib"])
def test_compare_mechanisms_preset(tmp_path, launcher):
    extra = ["hydra/launcher=joblib", "hydra.launcher.n_jobs=2"] if launcher == "joblib" else []
    frame = _multirun(tmp_path, "+experiment=compare_mechanisms", "seed=0,1", *SHORT, *extra)
    assert len(frame) == 6 and (frame["status"] == "complete").all()
    table = compare(frame)
    assert set(table["mechanism"]) == {"uncontrolled", "lagrangian_mpc", "centralised"}
    assert (table["runs"] == 2).all()
    lag = frame[frame["mechanism"] == "lagrangian_mpc"].sort_values("seed")
    cen = frame[frame["mechanism"] == "centralised"].sort_values("seed")
    assert lag["peak_load_kw"].to_numpy() == pytest.approx(cen["peak_load_kw"].to_numpy(), abs=1e-3)


def test_submitit_local_launcher(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    frame = _multirun(tmp_path, "mechanism=uncontrolled,lagrangian_mpc", *SHORT, "hydra/launcher=submitit_local",
                      "hydra.launcher.timeout_min=10")
    assert len(frame) == 2 and (frame["status"] == "complete").all()


def test_joblib_is_deterministic(tmp_path):
    a = _multirun(tmp_path / "a", "mechanism=lagrangian_mpc", "seed=3,4", *SHORT, "hydra/launcher=joblib")
    b = _multirun(tmp_path / "b", "mechanism=lagrangian_mpc", "seed=3,4", *SHORT)
    cols = ["seed", "peak_load_kw", "social_welfare_eur", "price_std_c_per_kwh"]
    assert a.sort_values("seed")[cols].reset_index(drop=True).equals(b.sort_values("seed")[cols].reset_index(drop=True))


def test_a_failing_job_does_not_abort_the_sweep(tmp_path):
    frame = _multirun(tmp_path, "mechanism=uncontrolled", "scenario.ev.eta=0.9,1.5", *SHORT)
    assert sorted(frame["status"]) == ["complete", "failed"]
    assert frame.loc[frame["status"] == "failed", "reason"].str.contains("scenario.ev.eta").all()


@pytest.mark.parametrize("launcher", ["basic", "joblib"])
@pytest.mark.parametrize("preset,short,jobs", [
    ("scaling", ["scenario.n_sessions=20,40", "scenario.duration_h=12", "scenario.start_hour=6"], 4),
    ("storage_sensitivity", ["scenario.storage.capacity_kwh=100,400", "seed=0", "scenario.duration_h=6",
                             "scenario.arrival_window_h=[0,3]"], 6),
])
def test_presets_run_shortened(tmp_path, preset, short, jobs, launcher):
    extra = ["hydra/launcher=joblib", "hydra.launcher.n_jobs=2"] if launcher == "joblib" else []
    frame = _multirun(tmp_path, f"+experiment={preset}", *short, "output.progress=never", *extra)
    assert len(frame) == jobs and (frame["status"] == "complete").all()
    table = compare(frame)
    assert table["runs"].sum() == jobs
    if preset == "storage_sensitivity":  # what the preset studies moves with what it sweeps
        assert table["storage_throughput_kwh_mean"].nunique() == len(table)
        assert {"peak_grid_kw_mean", "storage_throughput_kwh_mean"} <= set(table.columns)


@pytest.mark.ray
def test_ray_launcher_on_a_local_instance(tmp_path):
    """Run by `make test-ray` in its own venv (Ray pins cloudpickle<3); skipped elsewhere."""
    pytest.importorskip("hydra_plugins.hydra_ray_launcher")
    frame = _multirun(tmp_path, "mechanism=uncontrolled,lagrangian_mpc", "seed=0", *SHORT, "hydra/launcher=ray",
                      "+hydra.launcher.ray.init.num_cpus=2", "+hydra.launcher.ray.init.include_dashboard=false")
    assert len(frame) == 2 and (frame["status"] == "complete").all()
    basic = _multirun(tmp_path / "basic", "mechanism=uncontrolled,lagrangian_mpc", "seed=0", *SHORT)
    cols = ["mechanism", "peak_load_kw", "social_welfare_eur"]
    assert frame.sort_values("mechanism")[cols].reset_index(drop=True).equals(
        basic.sort_values("mechanism")[cols].reset_index(drop=True))
