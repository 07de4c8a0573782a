"""Robustness: properties over random inputs, solver faults, interrupted runs."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from evsim.analysis import load_sweep
from evsim.app import run
from evsim.errors import OutputError, RunInterrupted, SolverError
from evsim.information import AnnouncedDepartures
from evsim.market import Plan, objective
from evsim.mechanisms.centralised import Centralised
from evsim.mechanisms.lagrangian_mpc import LagrangianMPC
from evsim.mechanisms.offline_optimal import OfflineOptimal
from evsim.mechanisms.uncontrolled import Uncontrolled
from evsim.recorder import Recorder
from evsim.results import IncompleteRunError, load
from evsim.testing import random_slot_problem
from evsim.world import World
from tests.conftest import ROOT, TINY, assert_energy_physical, evsim_cli, interrupt_clearing_at
from tests.kkt import check_primal
from tests.test_world import make_scenario

PROPS = settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])


@st.composite
def slot_problems(draw):
    n = draw(st.integers(0, 40))
    H = draw(st.integers(1, 24))
    return random_slot_problem(np.random.default_rng(draw(st.integers(0, 2**31))), n, H,
                               storage=draw(st.booleans()),
                               station_limit=draw(st.sampled_from(["loose", "binding", "tight"])),
                               infeasible_fraction=draw(st.sampled_from([0.0, 0.3, 1.0])))


@PROPS
@given(slot_problems())
def test_decomposition_equals_centralised_on_random_problems(pb):
    lag = LagrangianMPC(tol_kw=1e-6).clear(pb)
    cen = Centralised().clear(pb)
    assert lag.diagnostics.converged
    balanced = Plan(p_kw=lag.plan.p_kw, p_l_kw=lag.plan.p_kw.sum(axis=0), p_s_kw=lag.plan.p_s_kw, u_kwh=lag.plan.u_kwh)
    check_primal(pb, balanced)
    check_primal(pb, cen.plan)
    w_c, w_l = objective(pb, cen.plan), objective(pb, lag.plan)
    assert abs(w_c - w_l) <= 1e-6 * abs(w_c) + 1e-6 * pb.horizon * (1 + np.abs(cen.price_c_per_kwh).max())


@st.composite
def session_tables(draw):
    n = draw(st.integers(1, 12))
    arrival = np.array(draw(st.lists(st.integers(0, 150), min_size=n, max_size=n)))
    stay = np.array(draw(st.lists(st.integers(1, 200), min_size=n, max_size=n)))
    early = np.array(draw(st.lists(st.integers(-60, 60), min_size=n, max_size=n)))  # announced vs actual
    energy = np.array(draw(st.lists(st.floats(0.0, 60.0), min_size=n, max_size=n)))
    p_max = np.array(draw(st.lists(st.sampled_from([3.7, 11.0, 22.0]), min_size=n, max_size=n)))
    order = np.argsort(arrival, kind="stable")
    dep = arrival + stay
    return dict(arrival_min=arrival[order], departure_min=dep[order],
                announced_departure_min=np.maximum(dep + early, arrival + 1)[order],
                energy_kwh=energy[order], p_max_kw=p_max[order],
                plugs=draw(st.integers(1, n)), on_full=draw(st.sampled_from(["reject", "queue"])),
                limit=draw(st.sampled_from([5.0, 30.0, 500.0])), storage=draw(st.booleans()))


MECHS = [Uncontrolled, lambda: LagrangianMPC(tol_kw=1e-4), Centralised, OfflineOptimal]


@PROPS
@given(session_tables(), st.sampled_from(range(len(MECHS))))
def test_world_invariants_for_every_mechanism(t, m):
    from evsim.market import StorageState
    sc = make_scenario({k: t[k] for k in ("arrival_min", "departure_min", "announced_departure_min", "energy_kwh",
                                          "p_max_kw")}, n_slots=16, n_plugs=t["plugs"], on_full=t["on_full"],
                       limit=t["limit"])
    if t["storage"]:
        import dataclasses
        sc = dataclasses.replace(sc, storage=StorageState(50.0, 50.0, 100.0, -40.0, 40.0))
    rec = Recorder(sc)
    World(sc, MECHS[m](), rec, information=AnnouncedDepartures()).run()
    s, ev, slots = rec.sessions, rec.ev_slots_frame(), rec.slots_frame()
    assert_energy_physical(s, run_end_min=16 * 15)
    merged = ev.merge(s.reset_index(), on="ev_id")
    assert (merged["p_kw"] <= merged["p_max_kw"] + 1e-9).all()
    t0 = merged["slot"] * 15
    assert (t0 >= merged["plug_in_min"] - 14).all() and (t0 < merged["departure_min"]).all()
    plugged = slots["n_plugged"].to_numpy()
    assert (plugged <= t["plugs"]).all()
    if m != 0:  # every mechanism but uncontrolled respects the station limit
        assert (slots["load_kw"] <= t["limit"] + 1e-6).all()
    if t["storage"]:
        assert slots["storage_soc_kwh"].between(-1e-9, 100 + 1e-9).all()
        assert (slots["grid_kw"] >= -1e-6).all()


class Broken:
    """A mechanism whose solver fails at slot 3."""
    name = "broken"

    def __init__(self):
        self.inner = LagrangianMPC()

    def clear(self, problem):
        if problem.slot == 3:
            raise SolverError("injected fault", status="numerics", slot=problem.slot, n_ev=problem.n_ev)
        return self.inner.clear(problem)


def _sessions():
    return make_scenario({"arrival_min": [0, 10, 20], "departure_min": [200, 220, 230],
                          "energy_kwh": [20.0, 30.0, 10.0]}, n_slots=12, limit=15.0)


def test_solver_fault_falls_back_and_is_counted():
    rec = Recorder(_sessions())
    World(_sessions(), Broken(), rec, on_solver_failure="fallback", information=AnnouncedDepartures()).run()
    slots = rec.slots_frame()
    assert slots["fallback"].tolist() == [k == 3 for k in range(12)]
    assert slots["fallback"].sum() == 1 and slots.loc[3, "status"] == "fallback"
    assert slots.loc[3, "load_kw"] <= 15.0 + 1e-9  # the fallback still respects the station limit


def test_solver_fault_inside_a_simulated_negotiation_falls_back_and_is_counted():
    """A mechanism that does not negotiate fails inside its negotiation: the world's fallback, and
    the slot's negotiation columns say there was none (no time, no messages)."""
    from omegaconf import OmegaConf

    from evsim.comms import CommsConfig, make_comms
    comms = make_comms(OmegaConf.structured(CommsConfig(clock="simulated", latency_ms=5.0)), seed=0)
    rec = Recorder(_sessions(), comms=True)
    World(_sessions(), Broken(), rec, on_solver_failure="fallback", information=AnnouncedDepartures(),
          comms=comms).run()
    slots = rec.slots_frame()
    assert slots["fallback"].tolist() == [k == 3 for k in range(12)]
    assert np.isnan(slots.loc[3, "clear_ms"]) and slots.loc[3, "messages_sent"] == 0
    assert (slots.drop(index=3)["clear_ms"] > 0).all() and slots["deadline_met"].all()


def test_solver_fault_stops_with_a_clear_error():
    with pytest.raises(SolverError, match=r"slot 3"):
        World(_sessions(), Broken(), Recorder(_sessions()), on_solver_failure="stop",
              information=AnnouncedDepartures()).run()


def test_non_convergence_stops_with_a_clear_error_when_asked():
    mech = LagrangianMPC(price_rule="fixed", step_size=1e-6, max_iter=2)
    with pytest.raises(SolverError, match=r"did not converge.*slot"):
        World(_sessions(), mech, Recorder(_sessions()), on_solver_failure="stop",
              information=AnnouncedDepartures()).run()
    rec = Recorder(_sessions())
    World(_sessions(), mech, rec, on_solver_failure="fallback", information=AnnouncedDepartures()).run()
    assert (~rec.slots_frame()["converged"]).sum() > 0


def test_failed_run_leaves_a_marked_directory(compose, tmp_path, monkeypatch):
    import evsim.mechanisms.lagrangian_mpc as lm

    def boom(self, problem):
        raise RuntimeError("boom")
    monkeypatch.setattr(lm.LagrangianMPC, "clear", boom)
    with pytest.raises(RuntimeError):
        run(compose("output.figures=false"), tmp_path)
    assert (tmp_path / "INCOMPLETE").read_text().startswith("failed at slot 0 of 48: RuntimeError: boom")
    with pytest.raises(IncompleteRunError):
        load(tmp_path)
    assert len(load(tmp_path, allow_incomplete=True).slots) == 0


def test_killed_run_keeps_its_checkpoint_and_is_told_from_a_live_one(tmp_path):
    """``kill -9``: the frames of the last checkpoint stay (``output.checkpoint_s``), the marker
    still names the dead process, and `run_state` / the analysis tell it from a live run."""
    from evsim.results import run_state
    out = tmp_path / "job"
    env = dict(os.environ, MPLBACKEND="Agg")
    proc = subprocess.Popen([sys.executable, "-m", "evsim", "scenario=workplace_day", "scenario.n_sessions=3000",
                             "mechanism=centralised", f"hydra.run.dir={out}", "output.progress=never",
                             "output.checkpoint_s=0.5"],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 120
        while not (out / "slots.parquet").exists():
            assert time.time() < deadline and proc.poll() is None, "run did not checkpoint"
            time.sleep(0.05)
        assert run_state(out) == "running"
        assert (out / "INCOMPLETE").read_text().startswith(f"running (pid {proc.pid} on host ")
        time.sleep(0.3)
        assert proc.poll() is None, "the run finished before it could be killed"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert run_state(out) == "dead"
    assert not list(out.glob("*.tmp")) and not list(out.glob(".*.tmp"))
    kept = load(out, allow_incomplete=True)
    n = len(kept.slots)
    assert 0 < n < 96 and kept.summary["incomplete"] == f"checkpoint at slot {n} of 96"
    # the ev_slots rows streamed up to the checkpoint are kept in the stream's closed parts
    assert len(kept.ev_slots) > 0 and kept.ev_slots["slot"].max() == n - 1
    # the partial summary counts the sessions that had arrived by then, not the whole day's
    arrived = kept.sessions["arrival_min"] < n * 15
    assert kept.summary["sessions_arrived"] == int(arrived.sum()) < len(kept.sessions)
    assert kept.summary["energy_requested_kwh"] == pytest.approx(kept.sessions.loc[arrived, "requested_kwh"].sum())
    frame = load_sweep(tmp_path)
    assert frame["status"].tolist() == ["incomplete"] and frame["reason"].str.startswith("killed").all()


def test_result_files_are_readable_like_their_folders(tmp_path):
    """Every file a run writes is 0644 under the usual umask 022, as Hydra's own files are."""
    res = subprocess.run([sys.executable, "-m", "evsim", *TINY[:-2], f"hydra.run.dir={tmp_path / 'r'}",
                          "output.progress=never"], cwd=ROOT, env=dict(os.environ, MPLBACKEND="Agg"),
                         capture_output=True, text=True, timeout=300, preexec_fn=lambda: os.umask(0o022))
    assert res.returncode == 0, res.stderr
    files = [p for p in (tmp_path / "r").rglob("*") if p.is_file()]
    assert any(p.suffix == ".png" for p in files) and any(p.suffix == ".parquet" for p in files)
    assert {p.name: oct(p.stat().st_mode & 0o777) for p in files} == {p.name: "0o644" for p in files}


def test_ctrl_c_marks_the_run(compose, tmp_path, monkeypatch):
    interrupt_clearing_at(monkeypatch, 5)
    with pytest.raises(RunInterrupted, match="interrupted at slot 5 of 48"):
        run(compose("output.figures=false"), tmp_path)
    assert (tmp_path / "INCOMPLETE").read_text().strip() == "interrupted at slot 5 of 48 (SIGINT)"
    part = load(tmp_path, allow_incomplete=True)
    assert part.slots["slot"].tolist() == [0, 1, 2, 3, 4]
    assert part.summary["incomplete"] == "interrupted at slot 5 of 48 (SIGINT)"
    # what the partial run delivered is what its slots delivered
    assert part.sessions["delivered_kwh"].sum() == pytest.approx(part.slots["energy_delivered_kwh"].sum())


def _sigterm_to_self(then):
    """A stand-in for ``then`` that first sends this process SIGTERM (as ``timeout`` or a batch
    scheduler would), then carries on with ``then``."""
    def send(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)  # the handler runs at the next bytecode: here, or in ``then``
        return then(*args, **kwargs)
    return send


@pytest.mark.parametrize("where", ["composing", "building the world"])
def test_sigterm_before_the_run_started_leaves_no_directory(tmp_path, monkeypatch, where):
    """SIGTERM while Hydra composes or the world is built (the explicit run directory already
    claimed): exit 143 and no directory with a stale claim to refuse the next run into it."""
    import evsim.__main__ as entry
    import evsim.app

    out = tmp_path / "run"
    with monkeypatch.context() as patch:
        if where == "composing":
            patch.setattr(entry, "main", _sigterm_to_self(entry.main))
        else:
            patch.setattr(evsim.app, "make_world", _sigterm_to_self(evsim.app.make_world))
        res = _cli(f"hydra.run.dir={out}", *TINY)
    assert res.returncode == 143, res.stderr
    assert res.stderr.strip().splitlines()[-1] in ("evsim: interrupted",
                                                   "evsim: interrupted before the run started (SIGTERM)")
    assert not out.exists()
    assert _cli(f"hydra.run.dir={out}", *TINY).returncode == 0


def test_sigterm_while_the_results_are_written_waits_for_them(tmp_path, monkeypatch):
    """SIGTERM while the frames and summary are written: they are written whole (the directory
    loads as a complete run), and then the run stops before its figures, exit 143."""
    from evsim.results import Results

    out = tmp_path / "run"
    with monkeypatch.context() as patch:
        patch.setattr(Results, "write", _sigterm_to_self(Results.write))
        res = evsim_cli(f"hydra.run.dir={out}", *TINY[:-2], "output.figures=true", "output.progress=never")
    assert res.returncode == 143, res.stderr
    assert "interrupted after its results were written (SIGTERM), before its figures" in res.stderr
    done = load(out)
    assert done.summary["sessions_arrived"] == len(done.sessions) and not (out / "figures").exists()


def _as_in_a_terminal():
    """A run started from a terminal gets Ctrl-C; one started in the background of a shell (a
    suite run with ``make test &``) inherits SIGINT ignored, and so would the run under test."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_cli_interrupt_keeps_the_slots_computed(tmp_path, sig, code):
    out = tmp_path / "job"
    proc = subprocess.Popen([sys.executable, "-m", "evsim", "scenario=workplace_day", "scenario.n_sessions=3000",
                             "mechanism=centralised", f"hydra.run.dir={out}", "output.progress=never",
                             "output.checkpoint_s=0.5"],
                            cwd=ROOT, env=dict(os.environ, MPLBACKEND="Agg"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=_as_in_a_terminal)
    try:
        deadline = time.time() + 120
        while not (out / "slots.parquet").exists():  # its first checkpoint: some slots computed
            assert time.time() < deadline and proc.poll() is None, "run did not start"
            time.sleep(0.05)
        time.sleep(0.5)
        assert proc.poll() is None, "the run finished before it could be interrupted"
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    name = "SIGINT" if sig == signal.SIGINT else "SIGTERM"
    assert proc.returncode == code
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    reason = (out / "INCOMPLETE").read_text().strip()
    k, n = (int(x) for x in reason.removeprefix("interrupted at slot ").split(f" ({name})")[0].split(" of "))
    assert 0 < k < n == 96
    part = load(out, allow_incomplete=True)
    assert part.slots["slot"].tolist() == list(range(k)) and part.summary["incomplete"] == reason
    with pytest.raises(IncompleteRunError):
        load(out)


def test_ctrl_c_before_the_run_started_leaves_no_directory(tmp_path, monkeypatch, capsys):
    """Ctrl-C while Hydra composes (the explicit run directory already claimed): no directory
    with a stale claim is left behind to refuse the next run into it."""
    import evsim.__main__ as entry

    out = tmp_path / "run"

    def composing():
        assert (out / "INCOMPLETE").exists()  # claimed by this process
        raise KeyboardInterrupt
    monkeypatch.setattr(entry, "main", composing)
    monkeypatch.setattr(sys, "argv", ["evsim", f"hydra.run.dir={out}"])
    with pytest.raises(SystemExit) as stop:
        entry.cli()
    assert stop.value.code == 130 and capsys.readouterr().err.strip() == "evsim: interrupted"
    assert not out.exists()


@pytest.mark.parametrize("writes", [False, True])
def test_a_bug_before_the_simulation_leaves_no_stale_claim(tmp_path, monkeypatch, writes):
    """A run that stops on an error not evsim's (a plugin's own, a bug) before its world runs: its
    claimed directory does not keep a marker naming this process, which would refuse the next run
    into it; empty, it is removed, else its marker says what failed."""
    import evsim.app
    from evsim.results import run_state

    out = tmp_path / "run"

    def broken(cfg, out_dir):
        if writes:
            (Path(out_dir) / "notes.txt").write_text("a plugin's own file")
        raise RuntimeError("a plugin's own error")
    with monkeypatch.context() as patch:
        patch.setattr(evsim.app, "run", broken)
        res = _cli(f"hydra.run.dir={out}", *TINY)
    assert res.returncode == 1 and "RuntimeError: a plugin's own error" in res.stderr
    if writes:
        assert run_state(out) == "failed"
        assert (out / "INCOMPLETE").read_text().strip() == (
            "failed before the run started: RuntimeError: a plugin's own error")
        return
    assert not out.exists()
    again = _cli(f"hydra.run.dir={out}", *TINY)  # the directory is free for the next run
    assert again.returncode == 0, again.stderr
    assert run_state(out) == "complete"


def test_a_full_disk_is_one_error_and_the_marker_names_it(compose, tmp_path, monkeypatch):
    import errno

    import evsim.results as results

    def full(df, path):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))
    monkeypatch.setattr(results, "_atomic_parquet", full)
    with pytest.raises(OutputError, match="No space left on device"):
        run(compose("output.figures=false"), tmp_path)
    assert "No space left on device" in (tmp_path / "INCOMPLETE").read_text()


def _cli(*args, cwd=ROOT, process=False):
    """``evsim ARGS`` quietly, in this process, or as ``python -m evsim`` with ``process=True``
    (for what only a process shows: what a solver's C code prints, the start-up)."""
    args = (*args, "output.progress=never", "output.figures=false")
    if not process:
        return evsim_cli(*args, cwd=cwd)
    return subprocess.run([sys.executable, "-m", "evsim", *args], cwd=cwd, env=dict(os.environ, MPLBACKEND="Agg"),
                          capture_output=True, text=True, timeout=300)


def test_two_runs_started_together_get_their_own_directories(tmp_path):
    cmd = [sys.executable, "-m", "evsim", "scenario.duration_h=2", "scenario.arrival_window_h=[0,1]",
           "scenario.dwell_h=[0.5,1]", "output.progress=never", "output.figures=false"]
    procs = [subprocess.Popen([*cmd, f"seed={s}"], cwd=tmp_path, env=dict(os.environ, MPLBACKEND="Agg"),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for s in (1, 2)]
    outs = [p.communicate(timeout=300)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    dirs = [o.strip().rsplit(" -> ", 1)[1] for o in outs]
    assert dirs[0] != dirs[1]
    assert {load(d).summary["seed"] for d in dirs} == {1, 2}


def test_a_run_directory_is_never_reused(tmp_path):
    out = tmp_path / "run"
    assert _cli(f"hydra.run.dir={out}", "scenario.duration_h=2", "scenario.arrival_window_h=[0,1]").returncode == 0
    before = (out / ".hydra" / "config.yaml").read_bytes()
    again = _cli(f"hydra.run.dir={out}", "seed=5")
    assert again.returncode == 2 and again.stderr.strip().startswith("evsim: error: hydra.run.dir=")
    assert "already holds a run" in again.stderr and len(again.stderr.strip().splitlines()) == 1
    assert (out / ".hydra" / "config.yaml").read_bytes() == before  # the first run's config untouched


@pytest.mark.parametrize("args,match", [
    (["hydra.run.dir={tmp}/afile/run"], "is not a directory"),
    (["seed=-1"], "seed=-1 is invalid"),
    (["scenario=acn_jpl", "scenario.timezone=Mars/Olympus"], "IANA time zone"),
    (["scenario=acn_caltech", "scenario.n_days=200"], "at most 62 day"),
    # what Hydra refuses as it composes, in evsim's words
    (["scenario.n_sesions=10"], "scenario.n_sesions is not a known key (did you mean scenario.n_sessions?)"),
    (["scenario.ev.p_maxx_kw=3"], "scenario.ev.p_maxx_kw is not a known key (did you mean scenario.ev.p_max_kw?)"),
    (["scenario=acn_jpl", "scenario.n_sessions=4"], "scenario.n_sessions is not a known key: allowed: _target_"),
    (["seed=abc"], "seed='abc' is invalid: must be an integer"),
    (["scenario.ev.eta=fast"], "scenario.ev.eta='fast' is invalid: must be a number"),
    (["mechanism=lagrangian_mcp"], "mechanism='lagrangian_mcp' is invalid: allowed: centralised, edf, lagrangian_mpc, "
                                   "llf, offline_optimal, policy, round_robin, uncontrolled "
                                   "(did you mean lagrangian_mpc?)"),
    (["network=feeder"], "network='feeder' is invalid: allowed: acn_caltech, acn_jpl, city, feeders, single "
                         "(did you mean feeders?)"),
    (["+experiment=paper_figure"], "(did you mean paper_figures?)"),
    (["seed=[1"], "cannot read the override 'seed=[1'"),
    (["market.horizon=fixed"], "market.horizon is now information.horizon (what the market is told"),
    (["mechanism.tol=1e-4"], "mechanism.tol is not a known key (did you mean mechanism.tol_kw?): allowed: bb_memory"),
    (["information.horizn=fixed"], "information.horizn is not a known key (did you mean information.horizon?)"),
    (["mechanism=llf", "mechanism.foo=1"], "mechanism.foo is not a known key: mechanism llf takes no parameters"),
    (["information=annouced"], "information='annouced' is invalid: allowed: actual_departures, actual_requests, "
                               "announced, known_arrivals (did you mean announced?)"),
    (["information.horizon=fix"], "information.horizon='fix' is invalid: allowed: latest_departure"),
    (["-m", "mechanism=edf,lagrangian_mcp", "hydra.sweep.dir={tmp}/sweep"], "(did you mean lagrangian_mpc?)"),
])
def test_cli_errors_are_one_line(tmp_path, args, match):
    """Through the console script's function (`evsim.__main__.cli`, what ``evsim`` calls), in
    this process: the interpreter's start-up is the same for every case, so one case
    (``seed=-1``) runs as a separate ``python -m evsim`` instead."""
    (tmp_path / "afile").write_text("")
    out = tmp_path / "run"
    argv = [*[a.format(tmp=tmp_path) for a in args], f"hydra.run.dir={out}"]
    res = _cli(*argv, cwd=tmp_path, process=args == ["seed=-1"])
    code, err = res.returncode, res.stderr
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and match in err, err
    assert err.startswith("evsim: error: ") and not out.exists()  # nothing left behind


def test_version_and_help_are_evsims():
    import evsim
    version = subprocess.run([sys.executable, "-m", "evsim", "--version"], capture_output=True, text=True, timeout=60)
    assert version.returncode == 0 and version.stdout.strip() == f"evsim {evsim.__version__}"
    from importlib.metadata import version as installed
    assert evsim.__version__ == installed("evsim")
    page = subprocess.run([sys.executable, "-m", "evsim", "--help"], capture_output=True, text=True, timeout=60)
    assert page.returncode == 0
    for option in ("lagrangian_mpc", "offline_optimal", "acn_jpl", "workplace_day", "feeders", "paper_figures",
                   "real_weeks", "--version"):
        assert option in page.stdout
    assert "scenario_schema" not in page.stdout  # an internal group
    script = Path(sys.executable).parent / "evsim"
    assert script.is_file(), "the evsim console script is not installed"
    assert subprocess.run([str(script), "--version"], capture_output=True, text=True,
                          timeout=60).stdout.strip() == f"evsim {evsim.__version__}"


def test_a_failed_sweep_job_keeps_its_reason(tmp_path):
    res = _cli("-m", "seed=-1,0", "scenario.duration_h=2", "scenario.arrival_window_h=[0,1]",
               f"hydra.sweep.dir={tmp_path}")
    assert res.returncode == 1, res.stderr  # the sweep ran every job, and says one failed
    frame = load_sweep(tmp_path).set_index("seed")
    assert frame.loc[-1, "status"] == "failed" and "seed=-1 is invalid" in frame.loc[-1, "reason"]
    assert frame.loc[0, "status"] == "complete"


def test_export_allowed_prints_no_solver_warnings(tmp_path):
    for mech in ("lagrangian_mpc", "centralised"):
        res = _cli(f"mechanism={mech}", "scenario.dso.allow_export=true", "scenario.duration_h=4",
                   "scenario.arrival_window_h=[0,2]", f"hydra.run.dir={tmp_path / mech}", process=True)
        assert res.returncode == 0
        assert "infinity" not in res.stdout + res.stderr and len(res.stdout.strip().splitlines()) == 1


def test_summary_says_which_evsim_made_it(compose, tmp_path):
    import evsim
    s = run(compose("scenario.duration_h=2", "scenario.arrival_window_h=[0,1]", "output.figures=false"),
            tmp_path, write=False).summary
    assert s["evsim_version"] == evsim.__version__
    if (ROOT / ".git").exists():
        head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True).stdout
        assert s["evsim_commit"].removesuffix("+dirty") == head.strip()


def test_infeasible_requests_are_unmet_not_errors(compose, tmp_path):
    # requests far above what 22 kW can deliver in the stay, and a fleet above the station limit
    for mech in ("uncontrolled", "lagrangian_mpc", "centralised", "offline_optimal"):
        res = run(compose(f"mechanism={mech}", "scenario.energy_kwh=[150,200]", "scenario.dso.p_l_max_kw=30",
                          "output.figures=false"), tmp_path / mech, write=False)
        s = res.summary
        assert s["energy_unmet_kwh"] > 0
        assert_energy_physical(res.sessions)
        assert (res.sessions["unmet_kwh"] >= 0).all()
        assert s["slots_not_converged"] == 0, mech


def test_unwritable_output_folders_are_one_line(tmp_path):
    """The default run folder, or a sweep folder, that cannot be made: one line naming it and the
    key to choose another, exit 2 (root writes anywhere, so a file stands where a folder must go)."""
    (tmp_path / "outputs").write_text("")
    short = ["scenario.duration_h=2", "scenario.arrival_window_h=[0,1]"]
    run_ = _cli(*short, cwd=tmp_path)
    sweep = _cli("-m", "seed=0,1", *short, "hydra.sweep.dir=outputs/sweep", cwd=tmp_path)
    for res, key in ((run_, "hydra.run.dir"), (sweep, "hydra.sweep.dir")):
        assert res.returncode == 2
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("evsim: error: cannot write 'outputs/"), res.stderr
        assert f"choose a writable folder with {key}=DIR" in lines[0]


def test_a_full_disk_at_the_figures_keeps_the_frames(compose, tmp_path, monkeypatch):
    """The frames and the summary are written before the figures: a disk that fills up while
    the figures are drawn leaves a complete run that loads, and says what is missing."""
    import errno

    import evsim.plots as plots

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(plots, "save_run_figures", full)
    with pytest.raises(OutputError, match=r"the results are in .*, but its figures could not be written"):
        run(compose(*TINY[:-2], "output.progress=never"), tmp_path)
    assert len(load(tmp_path).slots) == 16


def test_the_cli_collects_garbage_again_once_its_modules_are_imported():
    """`evsim.imports_uncollected` pauses the collector only while the CLI imports its modules:
    after ``import evsim.__main__`` (as Hydra's launchers import a job's task) it collects again,
    and a collector its caller had disabled, or an import that fails, leaves it as it was."""
    code = ("import gc, evsim\n"
            "frozen = gc.get_freeze_count()\n"
            "import evsim.__main__\n"
            "assert gc.isenabled() and gc.get_freeze_count() > frozen, 'the imports stayed uncollected'\n"
            "gc.disable()\n"
            "with evsim.imports_uncollected():\n"
            "    assert not gc.isenabled()\n"
            "assert not gc.isenabled(), 'a disabled collector was enabled'\n"
            "gc.enable()\n"
            "try:\n"
            "    with evsim.imports_uncollected():\n"
            "        import evsim_no_such_module\n"
            "except ImportError:\n"
            "    pass\n"
            "assert gc.isenabled(), 'a failed import left the collector paused'\n")
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
