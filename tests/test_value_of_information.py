"""What the market is told of requests, the models that reveal what it is not told
(`evsim.information.Revealed`), and the value-of-information study built on them."""

import io
import json
from typing import ClassVar

import numpy as np
import pandas as pd
import pytest

from evsim.errors import ConfigError
from evsim.information import AnnouncedDepartures, Revealed
from tests.conftest import evsim_cli

# three drivers on a 12 kW station for 8 h: one asks for four times what its car takes, one for
# half of it, one for what it takes; two leave before their announcement, one after
TRACE = """session_id,arrival,departure,announced_departure,energy_kwh,announced_kwh,p_max_kw
a,0,300,420,8.0,32.0,11.0
b,30,240,240,30.0,15.0,11.0
c,60,420,360,20.0,20.0,11.0
d,90,200,300,12.0,12.0,11.0
"""


def _trace(tmp_path):
    path = tmp_path / "sessions.csv"
    path.write_text(TRACE)
    return path


def _over(path, *extra):
    return ["scenario=trace", f"scenario.path={path}", "scenario.duration_h=8", "scenario.dso.p_l_max_kw=12",
            "output.figures=false", "output.progress=never", *extra]


class _Keeps:
    """An information model's every slot problem, as it tells it, kept in ``problems``."""

    problems: ClassVar[list]

    def revise(self, problem):
        told = super().revise(problem)  # type: ignore[misc]
        self.problems.append(told)
        return told


class _Told(_Keeps, AnnouncedDepartures):
    problems: ClassVar[list] = []


class _ToldRequests(_Keeps, Revealed):
    problems: ClassVar[list] = []


def test_reveal_is_checked():
    with pytest.raises(ConfigError, match=r"^information.reveal=\['weather'\] is invalid: a non-empty list"):
        Revealed(reveal=["weather"])
    with pytest.raises(ConfigError, match=r"^information.reveal=\[\] is invalid"):
        Revealed(reveal=[])
    with pytest.raises(ConfigError, match=r"^information.reveal=\['requests', 'requests'\] is invalid"):
        Revealed(reveal=["requests", "requests"])


def test_the_market_is_told_the_announced_request_less_what_was_delivered(compose, tmp_path):
    """Each slot problem's request is the driver's announcement less the energy the world's
    record says was delivered before the slot (until the car takes no more: it then leaves the
    problem); with the requests revealed, it is what the car still takes; the world delivers no
    car more than it takes either way."""
    from evsim.app import run

    path = _trace(tmp_path)
    announced = pd.read_csv(path).set_index("session_id")
    for model, reveal in ((_Told, None), (_ToldRequests, "requests")):
        model.problems.clear()
        extra = [f"information._target_={__name__}.{model.__name__}", "output.ev_slots=true"]
        if reveal:
            extra.append(f"+information.reveal=[{reveal}]")
        res = run(compose(*_over(path, *extra), "mechanism=lagrangian_mpc"), "unused", write=False)
        ids = res.sessions.set_index("ev_id")["session_id"]
        taken = res.sessions.set_index("session_id")["delivered_kwh"]
        assert (taken <= announced["energy_kwh"] + 1e-9).all()
        ev = res.ev_slots
        for problem in model.problems:
            before = ev[ev["slot"] < problem.slot].groupby("ev_id")["energy_kwh"].sum()
            done = before.reindex(problem.ev_id, fill_value=0.0).to_numpy()
            sid = ids.loc[problem.ev_id].to_numpy()
            own = announced.loc[sid, "energy_kwh" if reveal else "announced_kwh"].to_numpy()
            np.testing.assert_allclose(problem.e_kwh, np.maximum(own - done, 0.0), atol=1e-9)
            # no car that takes no more is in the problem
            assert (announced.loc[sid, "energy_kwh"].to_numpy() - done > 1e-12).all()
        # the first slot: the drivers' requests, or what the cars take
        first = model.problems[0]
        col = "energy_kwh" if reveal else "announced_kwh"
        np.testing.assert_allclose(first.e_kwh, announced.loc[ids.loc[first.ev_id], col].to_numpy())


def test_revealed_departures_plan_up_to_the_real_departure(compose, tmp_path):
    """With the departures revealed, every EV is planned up to its real departure: the
    planned load of the last slot problem before it leaves ends inside the slot it leaves in."""
    from evsim.app import run

    path = _trace(tmp_path)
    _ToldRequests.problems.clear()
    run(compose(*_over(path, f"information._target_={__name__}._ToldRequests",
                       "+information.reveal=[departures]")), "unused", write=False)
    trace = pd.read_csv(path)
    dt_min = 15
    for problem in _ToldRequests.problems:
        leave = trace["departure"].to_numpy()[problem.ev_id]
        # the window ends at the slot holding the departure, with the share of it the EV stays
        np.testing.assert_array_equal(problem.window, np.minimum(-(-leave // dt_min) - problem.slot, problem.horizon))
        part = leave % dt_min != 0
        inside = problem.window == -(-leave // dt_min) - problem.slot
        np.testing.assert_allclose(problem.last_fraction[part & inside], (leave % dt_min / dt_min)[part & inside])
        assert problem.unmet_weight is None


def test_the_study_changes_only_what_it_reveals(tmp_path):
    """The study through the CLI on a trace of one's own, with another mechanism: every variant
    runs on the same sessions, limits and prices; the table is each run's summary; the
    decomposition's terms add up to the gap; offline_optimal's welfare is the highest; the
    augmented limit is the smallest that delivers offline_optimal's energy, to the tolerance."""
    from evsim.studies.value_of_information import AUGMENTED, UNHURRIED, VARIANTS, decompose

    path = _trace(tmp_path)
    out = tmp_path / "voi"
    res = evsim_cli("+experiment=value_of_information", *_over(path, "mechanism=llf"), f"hydra.run.dir={out}")
    assert res.returncode == 0, res.stderr[-2000:]
    table = pd.read_csv(out / "value_of_information.csv")
    assert list(table.columns) == ["variant", "mechanism", "station_limit_factor", "sessions", "requested_kwh",
                                   "delivered_kwh", "welfare_eur", "share_of_offline_delivered",
                                   "share_of_offline_welfare", "delivers_offline_energy"]
    assert list(table["variant"]) == [*VARIANTS, UNHURRIED, "offline_optimal", AUGMENTED]
    assert list(table["mechanism"]) == ["llf"] * (len(VARIANTS) + 1) + ["offline_optimal", "llf"]
    augmented = table.iloc[-1]
    table = table.iloc[:-1]
    sessions, slots, summaries = {}, {}, {}
    for v in table["variant"]:
        run_dir = out / "runs" / v
        sessions[v] = pd.read_parquet(run_dir / "sessions.parquet")
        slots[v] = pd.read_parquet(run_dir / "slots.parquet")
        summaries[v] = json.loads((run_dir / "summary.json").read_text())
    world = ["session_id", "arrival_min", "departure_min", "announced_departure_min", "p_max_kw", "requested_kwh"]
    for v in table["variant"]:
        pd.testing.assert_frame_equal(sessions[v][world], sessions["announced"][world])
        pd.testing.assert_frame_equal(slots[v][["t_min", "station_limit_kw", "b_c_per_kwh"]],
                                      slots["announced"][["t_min", "station_limit_kw", "b_c_per_kwh"]])
    # the runs differ: each revealed piece changes what llf does on this trace
    delivered = {v: s["energy_delivered_kwh"] for v, s in summaries.items()}
    assert len({round(d, 6) for d in delivered.values()}) >= 3
    t = table.set_index("variant")
    for v, s in summaries.items():
        assert t.loc[v, "delivered_kwh"] == pytest.approx(s["energy_delivered_kwh"], rel=1e-12)
        assert t.loc[v, "welfare_eur"] == pytest.approx(s["social_welfare_eur"], rel=1e-12)
        assert s["slots_over_limit"] == 0
    terms = decompose(table)
    gap = delivered["offline_optimal"] - delivered["announced"]
    assert sum(v for k, v in terms.items() if k != "total") == pytest.approx(gap, abs=1e-9)
    assert terms["mechanism"] == pytest.approx(delivered["offline_optimal"] - delivered[UNHURRIED], abs=1e-9)
    welfare = {v: s["social_welfare_eur"] for v, s in summaries.items()}
    assert welfare["offline_optimal"] >= max(welfare.values()) - 1e-6
    assert (out / "figures" / "value_of_information.png").stat().st_size > 10_000
    text = (out / "value_of_information.md").read_text()
    assert "`llf` delivers" in text and "{" not in text
    # told less than some cars take, llf never delivers offline_optimal's energy: not at twice the limit
    assert not augmented["delivers_offline_energy"] and augmented["station_limit_factor"] == 2.0
    assert "does not deliver what `offline_optimal` delivers at the station's limit at any limit up to x2" in text


def test_the_augmented_limit_is_the_smallest_that_delivers_offlines_energy(tmp_path):
    """On the trace with truthful requests, llf with the announced departures needs a larger
    station limit: the study's factor is the smallest of its runs that delivers offline_optimal's
    energy (less the stopping slack), the next smaller one tried within 1 % of the limit short of
    it, and every run's limit the factor times the station's."""
    path = tmp_path / "sessions.csv"
    pd.read_csv(io.StringIO(TRACE)).drop(columns="announced_kwh").to_csv(path, index=False)
    out = tmp_path / "voi"
    res = evsim_cli("+experiment=value_of_information", *_over(path, "mechanism=llf"), f"hydra.run.dir={out}")
    assert res.returncode == 0, res.stderr[-2000:]
    table = pd.read_csv(out / "value_of_information.csv").set_index("variant")
    tried = {float(d.name.removeprefix("limit_x")): pd.read_parquet(d / "slots.parquet")
             for d in (out / "runs").glob("limit_x*")}
    # (a run's directory names its factor to 4 decimals)
    assert all(s["station_limit_kw"].iloc[0] == pytest.approx(12.0 * f, abs=1e-3) for f, s in tried.items())
    target = table.loc["offline_optimal", "delivered_kwh"] - 1e-3 * 8  # tol_kw over the run's hours
    reached = sorted(f for f, s in tried.items() if s["energy_delivered_kwh"].sum() >= target)
    factor = table.loc["augmented_limit", "station_limit_factor"]
    assert table.loc["augmented_limit", "delivers_offline_energy"]
    assert 1.0 < factor == pytest.approx(reached[0], abs=1e-4)
    assert 0 < reached[0] - max(f for f in tried if f < reached[0]) <= 0.01 + 1e-4
    assert not table.loc["announced", "delivers_offline_energy"]
    assert f"once that limit is {100 * (factor - 1):.0f} % larger" in (out / "value_of_information.md").read_text()


def test_the_study_refuses_what_it_cannot_vary(tmp_path):
    path = _trace(tmp_path)
    res = evsim_cli("+experiment=value_of_information", *_over(path, "mechanism=offline_optimal"),
                    f"hydra.run.dir={tmp_path / 'x'}")
    assert res.returncode != 0
    assert res.stderr.strip().splitlines() == [
        "evsim: error: mechanism=offline_optimal is invalid for experiment=value_of_information: it is the "
        "study's reference; choose an online mechanism (lagrangian_mpc, llf, ...)"]
    assert not (tmp_path / "x" / "runs").exists()


ARRIVALS = """session_id,arrival,departure,energy_kwh,p_max_kw
first,0,120,10.0,11.0
second,60,120,10.0,11.0
"""


@pytest.mark.parametrize("mechanism", ["lagrangian_mpc", "centralised"])
def test_a_planner_that_knows_the_arrivals_leaves_room_for_them(compose, tmp_path, mechanism):
    """Hand-solvable: a 10 kW station, one EV for 2 h and a second that arrives after 1 h, each
    asking 10 kWh. Told nothing of the second, the planner spreads the first over its 2 h (5 kW),
    and the last hour has 15 kWh to deliver at 10 kW: 15 kWh in all. Told of it, it charges the
    first in the first hour: 20 kWh, what offline_optimal delivers."""
    from evsim.app import run

    path = tmp_path / "two.csv"
    path.write_text(ARRIVALS)
    over = ["scenario=trace", f"scenario.path={path}", "scenario.duration_h=2", "scenario.dso.p_l_max_kw=10",
            "scenario.ev.time_preference_c_per_kwh_h=0", "output.figures=false", "output.progress=never",
            f"mechanism={mechanism}"]
    blind = run(compose(*over), "unused", write=False).summary
    told = run(compose(*over, "information=known_arrivals"), "unused", write=False).summary
    best = run(compose(*over[:-1], "mechanism=offline_optimal"), "unused", write=False).summary
    assert blind["energy_delivered_kwh"] == pytest.approx(15.0, abs=0.05)
    assert told["energy_delivered_kwh"] == pytest.approx(20.0, abs=1e-3)
    assert best["energy_delivered_kwh"] == pytest.approx(20.0, abs=1e-3)
    assert told["slots_over_limit"] == blind["slots_over_limit"] == 0


def test_sessions_to_come_enter_the_problem_from_the_slot_they_join_at(compose, tmp_path):
    """With the arrivals revealed, each slot problem holds the plugged-in EVs, then every session
    that joins inside the horizon, its window starting at the boundary after its arrival; none of
    them is given power before it arrives, and the world records the plugged-in ones only."""
    from evsim.app import run

    path = _trace(tmp_path)
    _ToldRequests.problems.clear()
    res = run(compose(*_over(path, f"information._target_={__name__}._ToldRequests",
                             "+information.reveal=[arrivals]", "output.ev_slots=true")), "unused", write=False)
    arrival = pd.read_csv(path)["arrival"].to_numpy()
    saw_future = False
    for problem in _ToldRequests.problems:
        now = problem.slot * 15
        future = arrival[problem.ev_id] > now
        saw_future |= bool(future.any())
        joins = -(-arrival[problem.ev_id] // 15)  # the slot boundary after the arrival
        np.testing.assert_array_equal(problem.start, np.where(future, joins - problem.slot, 0))
        assert (problem.p_min_kw[future] == 0).all()
        # the plugged-in EVs first, in the world's order
        assert not np.any(np.diff(future.astype(int)) < 0)
    assert saw_future
    ev = res.ev_slots.merge(res.sessions[["ev_id", "arrival_min"]], on="ev_id")
    assert (ev["slot"] * 15 + 15 > ev["arrival_min"]).all()  # no energy in a slot before the arrival
    assert (res.slots["n_active"] <= res.slots["n_plugged"]).all()


def test_slot_problem_window_start_is_checked_and_kept_by_take():
    from evsim.errors import ProblemError
    from evsim.market import SlotDecision
    from evsim.testing import random_slot_problem

    rng = np.random.default_rng(3)
    base = random_slot_problem(rng, 4, 6, storage=False)
    p = base.replace(window=np.array([6, 6, 6, 6]), p_min_kw=np.zeros(4), window_start=np.array([0, 2, 0, 5]))
    np.testing.assert_array_equal(p.mask.sum(axis=1), [6, 4, 6, 1])
    np.testing.assert_allclose(p.planned_slots, [6 - 1 + f for f in p.last_fraction] - p.start)
    sub = p.take(np.array([3, 0]))
    np.testing.assert_array_equal(sub.window_start, [5, 0])
    np.testing.assert_array_equal(sub.ev_id, p.ev_id[[3, 0]])
    with pytest.raises(ProblemError, match="window_start must be in"):
        p.replace(window_start=np.array([0, 6, 0, 0]))
    with pytest.raises(ProblemError, match="p_min_kw must be 0 for an EV not yet arrived"):
        p.replace(p_min_kw=np.full(4, 0.1 * p.p_max_kw.min()))
    with pytest.raises(ProblemError, match="p_kw is not 0 for an EV not yet arrived"):
        SlotDecision(p_kw=np.array([1.0, 1.0, 0.0, 0.0]), p_s_kw=0.0, price_c_per_kwh=np.ones(6)).check_against(p)
