"""Multirun sweeps through the CLI, with the basic and the joblib launchers, then the analysis."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from evsim.analysis import compare, load_sweep
from tests.conftest import ROOT, evsim_cli, repo_state

SHORT = ["scenario.n_sessions=30", "scenario.duration_h=12", "scenario.start_hour=6", "output.progress=never"]


def _sweep(sweep_dir, *args):
    """A sweep through the CLI: in this process with the basic launcher; a process of its own
    with another (whose workers and signals are the test's subject)."""
    if not any(a.startswith("hydra/launcher=") for a in args):
        return evsim_cli("-m", *args, f"hydra.sweep.dir={sweep_dir}")
    env = dict(os.environ, MPLBACKEND="Agg")
    return subprocess.run([sys.executable, "-m", "evsim", "-m", *args, f"hydra.sweep.dir={sweep_dir}"], cwd=ROOT,
                          capture_output=True, text=True, env=env, timeout=600)


def _multirun(tmp_path, *args, returncode=0):
    before = repo_state()
    r = _sweep(tmp_path, *args)
    assert r.returncode == returncode, r.stderr[-2000:]
    assert repo_state() == before, "the sweep changed or added files in the repository"
    return load_sweep(tmp_path)


def _files(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


# a second launcher for the same preset: make test-all (the joblib launcher's own tests stay in make test)
SECOND_LAUNCHER = pytest.param("joblib", marks=pytest.mark.slow)


@pytest.mark.long
@pytest.mark.parametrize("launcher", ["basic", SECOND_LAUNCHER])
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


@pytest.mark.slow  # an optional launcher (evsim[slurm]): make test-all
def test_submitit_local_launcher(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    frame = _multirun(tmp_path, "mechanism=uncontrolled,lagrangian_mpc", *SHORT, "hydra/launcher=submitit_local",
                      "hydra.launcher.timeout_min=10")
    assert len(frame) == 2 and (frame["status"] == "complete").all()


@pytest.mark.long
def test_joblib_is_deterministic(tmp_path):
    """The same jobs in joblib's workers and in the sweep's process give the same numbers."""
    small = ["scenario.n_sessions=15", "scenario.duration_h=6", "scenario.start_hour=6", "output.progress=never",
             "output.figures=false"]
    a = _multirun(tmp_path / "a", "mechanism=lagrangian_mpc", "seed=3,4", *small, "hydra/launcher=joblib")
    b = _multirun(tmp_path / "b", "mechanism=lagrangian_mpc", "seed=3,4", *small)
    cols = ["seed", "peak_load_kw", "social_welfare_eur", "price_std_c_per_kwh"]
    assert a.sort_values("seed")[cols].reset_index(drop=True).equals(b.sort_values("seed")[cols].reset_index(drop=True))


@pytest.mark.parametrize("launcher", ["basic", SECOND_LAUNCHER])
def test_a_failing_job_does_not_abort_the_sweep_but_fails_it(tmp_path, launcher):
    """The other jobs run to the end; the sweep exits 1 and names the failed job and its reason."""
    extra = ["hydra/launcher=joblib", "hydra.launcher.n_jobs=2"] if launcher == "joblib" else []
    r = _sweep(tmp_path, "mechanism=uncontrolled", "scenario.ev.eta=0.9,1.5", *SHORT, *extra)
    assert r.returncode == 1, r.stderr[-2000:]
    assert "1 job(s) of the sweep" in r.stderr and "scenario.ev.eta=1.5" in r.stderr
    frame = load_sweep(tmp_path)
    assert sorted(frame["status"]) == ["complete", "failed"]
    assert frame.loc[frame["status"] == "failed", "reason"].str.contains("scenario.ev.eta").all()


def test_a_second_sweep_into_a_used_dir_is_refused_and_touches_nothing(tmp_path):
    """The second sweep stops before any job starts: the first sweep's files are byte for byte
    what they were, and every run of it still loads as complete."""
    _multirun(tmp_path, "mechanism=edf,llf", *SHORT, "output.figures=false")
    before = _files(tmp_path)
    r = _sweep(tmp_path, "mechanism=round_robin,uncontrolled", *SHORT)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [r.stderr.strip()]  # one line
    assert "already holds runs" in r.stderr and "multirun.yaml" in r.stderr
    assert _files(tmp_path) == before
    frame = load_sweep(tmp_path)
    assert sorted(frame["mechanism"]) == ["edf", "llf"] and (frame["status"] == "complete").all()


def test_one_directory_for_every_job_is_refused_before_any_job(tmp_path):
    r = _sweep(tmp_path / "s", "seed=0,1", *SHORT, "hydra.sweep.subdir=same")
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "hydra.sweep.subdir='same' is invalid" in r.stderr and not (tmp_path / "s").exists()


def test_a_job_whose_directory_holds_another_run_leaves_it_and_fails_the_sweep(tmp_path):
    """Two jobs into one directory through a pattern that does not name the job (as a launcher's
    retry of a finished job would): the first run's results are untouched and load as complete;
    the second job is refused, and the sweep exits 1 naming it."""
    from evsim.results import load
    r = _sweep(tmp_path, "seed=0,1", *SHORT, "output.figures=false", "hydra.sweep.subdir=shared_${hydra.job.name}")
    assert r.returncode == 1, r.stderr[-2000:]
    assert "1 job(s) of the sweep" in r.stderr and "job 1 (shared_evsim)" in r.stderr
    assert "already holds a run" in r.stderr
    kept = load(tmp_path / "shared_evsim")
    assert kept.summary["seed"] == 0 and not (tmp_path / "shared_evsim" / "INCOMPLETE").exists()


def test_two_runs_into_one_run_dir_at_once_leave_the_winner_whole(tmp_path):
    """Of two runs started into the same ``hydra.run.dir`` together, one runs and the other is
    refused with one line (exit 2) without touching the winner's config record or log."""
    env = dict(os.environ, MPLBACKEND="Agg")
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "evsim", "mechanism=uncontrolled", *SHORT, "output.figures=false",
           f"hydra.run.dir={out}"]
    procs = [subprocess.Popen([*cmd, f"seed={k}"], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for k in (1, 2)]
    results = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    codes = sorted(code for code, _ in results)
    assert codes == [0, 2], results
    winner = next(k for k, (code, _) in zip((1, 2), results, strict=True) if code == 0)
    loser_err = next(err for code, err in results if code == 2)
    assert "hydra.run.dir=" in loser_err and ("another run" in loser_err or "already holds a run" in loser_err)
    assert (out / ".hydra" / "overrides.yaml").read_text().count(f"seed={winner}") == 1
    assert (out / "evsim.log").exists()
    from evsim.results import load
    assert load(out).summary["seed"] == winner


@pytest.mark.parametrize("launcher", ["basic", SECOND_LAUNCHER])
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


def test_a_mechanism_that_breaks_the_limit_is_flagged(tmp_path):
    """On the paper's day uncontrolled charging goes over the station limit: the run's own line
    says so, and the analysis flags the mechanism beside its welfare."""
    from evsim.analysis import main as analysis
    one = evsim_cli("mechanism=uncontrolled", "output.figures=false", "output.progress=never",
                    f"hydra.run.dir={tmp_path / 'one'}")
    assert one.returncode == 0, one.stderr
    over = json.loads((tmp_path / "one" / "summary.json").read_text())["slots_over_limit"]
    assert over > 0 and f"LIMIT BROKEN: {over} station slot" in one.stdout
    sweep = tmp_path / "sweep"
    frame = _multirun(sweep, "mechanism=uncontrolled,lagrangian_mpc", "output.figures=false", "output.progress=never")
    table = compare(frame).set_index("mechanism")
    assert table.loc["uncontrolled", "limits"] == "BROKEN in 1/1 runs"
    assert table.loc["lagrangian_mpc", "limits"] == "kept"
    assert table.loc["uncontrolled", "slots_over_limit_mean"] == over
    # the analysis writes elsewhere when asked (a read-only sweep), and says so in one line when it cannot
    assert analysis([str(sweep), "--out", str(tmp_path / "elsewhere"), "--no-figures"]) == 0
    assert (tmp_path / "elsewhere" / "comparison.csv").is_file() and not (sweep / "analysis").exists()
    (tmp_path / "afile").write_text("")
    assert analysis([str(sweep), "--out", str(tmp_path / "afile" / "x"), "--no-figures"]) == 2


def test_the_compare_preset_composes_on_every_scenario():
    for scenario in ("paper", "workplace_day", "acn_caltech", "acn_jpl", "trace"):
        r = evsim_cli("+experiment=compare_mechanisms", f"scenario={scenario}", "--cfg", "job")
        assert r.returncode == 0, (scenario, r.stderr)


def _descendants_of(pid):
    from evsim.sweeps import _children
    out, todo = [], [pid]
    while todo:
        kids = _children(todo.pop())
        out += kids
        todo += kids
    return out


@pytest.mark.parametrize(("launcher", "how"), [
    ("joblib", "ctrl_c"), ("joblib", "sigterm_to_the_sweep"),
    pytest.param("submitit_local", "sigterm_to_the_sweep", marks=pytest.mark.slow),
    pytest.param("ray", "ctrl_c", marks=pytest.mark.ray),
    pytest.param("ray", "sigterm_to_the_sweep", marks=pytest.mark.ray)])
def test_an_interrupted_sweep_keeps_each_jobs_slots(tmp_path, launcher, how):
    """Ctrl-C (SIGINT to the process group) or SIGTERM to the sweep's process: each running job
    keeps the slots it computed with its reason, no job starts after it, no worker is left.
    joblib runs two jobs at a time in workers of the sweep; submitit_local all three at once, each
    in a process of its own that a SIGTERM to the sweep does not reach by itself; Ray (`make
    test-ray`) two at a time in workers that ignore Ctrl-C, under a SIGTERM handler of Ray's."""
    import signal
    import time

    if launcher != "joblib":
        pytest.importorskip(f"hydra_plugins.hydra_{launcher.split('_')[0]}_launcher")
    from evsim.results import load
    out = tmp_path / "sweep"
    launch = {"joblib": ["hydra/launcher=joblib", "hydra.launcher.n_jobs=2"],
              "submitit_local": ["hydra/launcher=submitit_local"],
              "ray": ["hydra/launcher=ray", "+hydra.launcher.ray.init.num_cpus=2",
                      "+hydra.launcher.ray.init.include_dashboard=false"]}[launcher]
    running = (0, 1, 2) if launcher == "submitit_local" else (0, 1)
    proc = subprocess.Popen([sys.executable, "-m", "evsim", "-m", *launch,
                             "scenario=workplace_day", "scenario.n_sessions=3000", "mechanism=centralised",
                             "seed=0,1,2", "output.progress=never", "output.figures=false", f"hydra.sweep.dir={out}"],
                            cwd=ROOT, env=dict(os.environ, MPLBACKEND="Agg"), start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while not all((out / str(j) / "INCOMPLETE").exists() for j in running):
            assert time.time() < deadline and proc.poll() is None, "the jobs did not start"
            time.sleep(0.05)
        time.sleep(2.0)
        workers = _descendants_of(proc.pid)
        assert proc.poll() is None and workers
        if how == "ctrl_c":
            os.killpg(proc.pid, signal.SIGINT)
        else:
            os.kill(proc.pid, signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == (130 if how == "ctrl_c" else 143), err
    assert f"{len(running)} running job(s) kept their slots" in err
    for j in running:
        marker = (out / str(j) / "INCOMPLETE").read_text()
        assert marker.startswith("interrupted at slot "), marker
        kept = load(out / str(j), allow_incomplete=True)
        assert 0 < len(kept.slots) < 96 and f"slot {len(kept.slots)} of 96" in marker
    if 2 not in running:
        third = out / "2"
        assert not (third / "slots.parquet").exists()
        if (third / "INCOMPLETE").exists():
            assert (third / "INCOMPLETE").read_text().startswith("interrupted before it started")
    time.sleep(0.5)
    alive = [w for w in workers if os.path.exists(f"/proc/{w}") and "zombie" not in
             Path(f"/proc/{w}/status").read_text().lower()]
    assert alive == [], "worker processes outlived the sweep"
