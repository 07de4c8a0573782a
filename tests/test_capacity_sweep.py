"""The capacity sweep of the ACN algorithm comparison (`evsim.studies.capacity_sweep`): its table
from the runs' own frames, the departure-blind mechanisms run once, its runs alike however many
run at a time, its errors."""

from pathlib import Path

import pandas as pd
import pytest

from tests.conftest import ROOT, evsim_cli

# one day of the Caltech garage at 15-minute slots: quick, the 10 kW transformer binds
DAY = ["+experiment=capacity_sweep", "scenario.n_days=1", "scenario.dt_h=0.25", "output.progress=never"]


def _sweep(out, *extra):
    res = evsim_cli(*DAY, *extra, f"hydra.run.dir={out}")
    assert res.returncode == 0, res.stderr[-2000:]
    return pd.read_csv(out / "capacity_sweep.csv")


def _over_any_limit(run_dir) -> int:
    """The slots with the station's or a node's load above its limit by more than 1e-6 kW, from
    the run's parquet files."""
    slots, nodes = pd.read_parquet(run_dir / "slots.parquet"), pd.read_parquet(run_dir / "nodes.parquet")
    over = set(slots.loc[slots["load_kw"] > slots["station_limit_kw"] + 1e-6, "slot"])
    over |= set(nodes.loc[nodes["setpoint_load_kw"] > nodes["limit_kw"] + 1e-6, "slot"])
    return len(over)


@pytest.mark.long
def test_the_table_is_what_the_runs_wrote(tmp_path):
    """Each row's energy, peak and slots over a limit are those of its run's files; the shares
    are of the row's own requests and of offline_optimal's energy at its capacity; the limits
    hold but for uncontrolled, which goes over them where they bind; lagrangian_mpc clairvoyant
    (told what offline_optimal knows, with its objective) delivers what offline_optimal does."""
    out = tmp_path / "sweep"
    table = _sweep(out, "experiment.capacities_kw=[10,60]",
                   "experiment.mechanisms=[offline_optimal,lagrangian_mpc,llf,uncontrolled]", "experiment.n_jobs=2")
    assert list(table.columns) == ["capacity_kw", "mechanism", "departure_info", "sessions", "requested_kwh",
                                   "delivered_kwh", "pct_of_requested", "pct_of_offline", "peak_kw",
                                   "slots_over_limit"]
    assert len(table) == 2 * (4 * 2 + 1)
    # offline_optimal and uncontrolled run once a capacity, the others once a departure_info,
    # lagrangian_mpc once more clairvoyant
    assert len(list((out / "runs").iterdir())) == 2 * (2 + 2 * 2 + 1)
    for r in table.itertuples():
        blind = r.mechanism in ("offline_optimal", "uncontrolled")
        d = out / "runs" / f"{r.capacity_kw:g}kW_{r.mechanism}_{'announced' if blind else r.departure_info}"
        sessions, slots = pd.read_parquet(d / "sessions.parquet"), pd.read_parquet(d / "slots.parquet")
        assert r.delivered_kwh == pytest.approx(sessions["delivered_kwh"].sum(), rel=1e-9)
        assert r.requested_kwh == pytest.approx(sessions["requested_kwh"].sum(), rel=1e-9)
        assert r.peak_kw == pytest.approx(slots["load_kw"].max(), rel=1e-9)
        assert r.slots_over_limit == _over_any_limit(d)
        offline = table[(table["mechanism"] == "offline_optimal") & (table["capacity_kw"] == r.capacity_kw)]
        assert r.pct_of_offline == pytest.approx(100 * r.delivered_kwh / offline["delivered_kwh"].iloc[0])
        assert r.pct_of_requested == pytest.approx(100 * r.delivered_kwh / r.requested_kwh)
    assert (table.loc[table["mechanism"] != "uncontrolled", "slots_over_limit"] == 0).all()
    uncontrolled = table[(table["mechanism"] == "uncontrolled") & (table["capacity_kw"] == 10)]
    assert (uncontrolled["slots_over_limit"] > 0).all()
    # the 10 kW transformer binds: less than at 60 kW for every mechanism that keeps the limits
    kept = table[table["mechanism"] != "uncontrolled"].pivot_table(index=["mechanism", "departure_info"],
                                                                     columns="capacity_kw", values="delivered_kwh")
    assert (kept[10.0] < kept[60.0]).all()
    told = table[table["departure_info"] == "clairvoyant"]
    assert list(told["mechanism"]) == ["lagrangian_mpc"] * 2 and (told["pct_of_offline"] >= 99.9).all()
    page = (out / "capacity_sweep.md").read_text()
    assert "{" not in page and "capacity_sweep.png" in page
    assert (out / "figures" / "capacity_sweep.png").stat().st_size > 10_000


def test_offline_optimal_and_uncontrolled_ignore_the_announcements(compose):
    """The study runs offline_optimal and uncontrolled once a capacity for both departure_infos:
    their runs with the announced and with the real departures are the same (but for what they
    are told and do not use: the announcement, and the horizon the world reckons from it)."""
    from evsim.app import run

    base = ["scenario=acn_caltech", "network=acn_caltech", "network.site_options.transformer_kw=10",
            "scenario.request=delivered", "information=actual_requests", "output.figures=false",
            "output.progress=never"]
    for mech in ("offline_optimal", "uncontrolled"):
        told, real = (run(compose(*base, f"mechanism={mech}", f"scenario.departure_info={info}"), "unused",
                          write=False) for info in ("announced", "actual"))
        assert (told.slots["horizon_slots"] != real.slots["horizon_slots"]).any()  # they were told otherwise
        pd.testing.assert_frame_equal(told.slots.drop(columns="horizon_slots"),
                                      real.slots.drop(columns="horizon_slots"))
        pd.testing.assert_frame_equal(told.sessions.drop(columns="announced_departure_min"),
                                      real.sessions.drop(columns="announced_departure_min"))
        pd.testing.assert_frame_equal(told.nodes, real.nodes)


def test_the_runs_do_not_depend_on_how_many_run_at_once(tmp_path):
    """One run at a time here, or two in worker processes: the same table, byte for byte."""
    over = ["experiment.capacities_kw=[10]", "experiment.mechanisms=[offline_optimal,llf]"]
    _sweep(tmp_path / "one", *over, "experiment.n_jobs=1")
    _sweep(tmp_path / "two", *over, "experiment.n_jobs=2")
    one, two = (tmp_path / d / "capacity_sweep.csv" for d in ("one", "two"))
    assert one.read_bytes() == two.read_bytes()


def test_a_users_file(tmp_path):
    """``scenario.path``: an ACN-Data export of one's own (here the bundled sessions of one day)
    gives the table the bundled file gives for that day."""
    bundled = pd.read_csv(ROOT / "evsim" / "data" / "caltech_2019-05-01_2019-08-31.csv.gz")
    path = tmp_path / "mine.csv"
    bundled[bundled["arrival"].str.startswith("2019-07-02")].to_csv(path, index=False)
    over = ["scenario.date=2019-07-02", "experiment.capacities_kw=[10]", "experiment.mechanisms=[offline_optimal,edf]",
            "experiment.departure_info=[actual]"]
    mine = _sweep(tmp_path / "mine", f"scenario.path={path}", *over)
    assert list(mine["mechanism"]) == ["offline_optimal", "edf"] and (mine["sessions"] > 10).all()
    pd.testing.assert_frame_equal(mine, _sweep(tmp_path / "bundled", *over))


@pytest.mark.parametrize(("override", "message"), [
    ("experiment.capacities_kw=[10,-5]", "experiment.capacities_kw=[10, -5] is invalid: allowed: distinct positive"),
    ("experiment.mechanisms=[llf,edf]", "experiment.mechanisms=['llf', 'edf'] is invalid: distinct mechanisms, "
                                        "offline_optimal among them"),
    ("experiment.departure_info=[psychic]", "experiment.departure_info=['psychic'] is invalid: allowed: distinct"),
    ("experiment.clairvoyant=[uncontrolled]", "experiment.clairvoyant=['uncontrolled'] is invalid: allowed: distinct"),
    ("experiment.n_jobs=0", "experiment.n_jobs=0 is invalid: allowed: null (one run a core) or a positive"),
    ("experiment.capacity_key=network.site_options.pod_kw", "experiment.capacity_key='network.site_options.pod_kw' "
                                                            "is invalid: no such key"),
])
def test_errors_name_the_key(tmp_path, override, message):
    res = evsim_cli(*DAY, override, f"hydra.run.dir={tmp_path / 'x'}")
    assert res.returncode != 0
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"evsim: error: {message}"), lines
    assert not (tmp_path / "x" / "runs").exists()


def _alive(pid: str) -> bool:
    """A process that exists and is not a zombie (Linux /proc)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the workers' state from Linux's /proc")
def test_killed_study_leaves_no_worker_writing(tmp_path):
    """The study's process killed (SIGKILL: no handler runs) while its workers run: each worker
    interrupts its run, which keeps its slots marked INCOMPLETE, and ends; no run starts after."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "killed"
    over = ["scenario.n_days=3", "experiment.n_jobs=2", "experiment.capacities_kw=[10,20,30]",
            "experiment.mechanisms=[offline_optimal,lagrangian_mpc]", f"hydra.run.dir={out}"]
    proc = subprocess.Popen([sys.executable, "-m", "evsim", *DAY, *over], cwd=ROOT,
                            env=dict(os.environ, MPLBACKEND="Agg"), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    runs = out / "runs"
    deadline = time.monotonic() + 120
    while not (runs.exists() and len(list(runs.iterdir())) >= 2) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert runs.exists(), "no run started"
    workers = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    # a worker inside one solver call (offline_optimal's QP of the three days) takes the signal
    # when the call returns: seconds, tens of seconds on a loaded machine
    deadline = time.monotonic() + 180
    while any(map(_alive, workers)) and time.monotonic() < deadline:
        time.sleep(0.2)
    started = sorted(d.name for d in runs.iterdir())
    assert not any(map(_alive, workers)), "a worker outlived the study"
    time.sleep(2)
    assert sorted(d.name for d in runs.iterdir()) == started  # nothing started after
    for d in runs.iterdir():  # each run finished, or kept what it had and says why
        assert (d / "summary.json").exists()
        if (d / "INCOMPLETE").exists():
            assert "SIGTERM" in (d / "INCOMPLETE").read_text()


def test_the_clairvoyant_runs_add_the_arrivals_to_what_the_model_reveals(compose):
    from evsim.studies.capacity_sweep import _clairvoyant

    for information, told in (("announced", ["arrivals"]), ("actual_requests", ["requests", "arrivals"]),
                              ("known_arrivals", ["arrivals"])):
        cfg = compose("+experiment=capacity_sweep", f"information={information}")
        over = _clairvoyant(cfg, ["lagrangian_mpc"])["lagrangian_mpc"]
        assert over["information"]._target_ == "evsim.information.Revealed"
        assert list(over["information"].reveal) == told, information
        assert over["scenario.departure_info"] == "actual" and over["scenario.ev.time_preference_c_per_kwh_h"] == 0.0
