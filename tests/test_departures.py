"""The information model: what the market may know of departures, the departure model learned
from sessions that ended, overstays, and the peers' baselines on real data."""

import dataclasses
from typing import ClassVar

import numpy as np
import pytest

from benchmarks.information_bounds import KnowsArrivals, KnowsDistribution
from evsim.departures import DepartureModel
from evsim.information import AnnouncedDepartures
from evsim.mechanisms.lagrangian_mpc import LagrangianMPC
from evsim.recorder import Recorder
from evsim.world import World
from tests.test_world import make_scenario


class Recording(LagrangianMPC):
    """The paper's mechanism, keeping every slot problem it was given."""

    def __init__(self):
        super().__init__()
        self.seen = []

    def clear(self, problem):
        self.seen.append(problem)
        return super().clear(problem)


def _problems(sc):
    mech = Recording()
    World(sc, mech, Recorder(sc), information=AnnouncedDepartures()).run()
    return mech.seen


def _same(a, b) -> bool:
    def eq(x, y):
        if x is None or y is None:
            return x is y
        return np.array_equal(np.asarray(x), np.asarray(y))
    return all(eq(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a) if f.name != "storage")


def test_no_mechanism_sees_a_real_departure_before_it_happens():
    """Two runs whose sessions differ only in when EV 0 really leaves (both after its
    announcement): every slot problem up to that departure is the same."""
    base = dict(arrival_min=[0, 0, 30], announced_departure_min=[60, 240, 200], energy_kwh=[20.0, 10.0, 8.0])
    early = make_scenario({**base, "departure_min": [100, 240, 200]}, n_slots=16)
    late = make_scenario({**base, "departure_min": [220, 240, 200]}, n_slots=16)
    a, b = _problems(early), _problems(late)
    first_diff = next(i for i, (x, y) in enumerate(zip(a, b, strict=True)) if not _same(x, y))
    assert first_diff * 15 >= 100  # only once EV 0 has left in the first run
    # and EV 0, past its announcement (60 min), was still in the market until then
    assert all(0 in p.ev_id and p.window[list(p.ev_id).index(0)] >= 1 for p in a[5:7])


def test_actual_departure_info_is_the_upper_bound(compose):
    from evsim.app import run
    over = ["scenario=acn_jpl", "scenario.date=2019-07-22", "output.figures=false", "output.progress=never"]
    told = run(compose(*over), "unused", write=False).summary
    knows = run(compose(*over, "scenario.departure_info=actual"), "unused", write=False).summary
    assert knows["energy_delivered_kwh"] >= told["energy_delivered_kwh"]


def test_noise_announcements_are_calibrated_on_acn(compose):
    from evsim.scenario import build_scenario
    from evsim.scenario.traces import acn_overruns_min
    cfg = compose("scenario=workplace_day", "scenario.n_sessions=2000", "scenario.departure_info=noise").scenario
    sc = build_scenario(cfg, np.random.default_rng(0))
    s = sc.sessions
    d = (s["departure_min"] - s["announced_departure_min"]).to_numpy()
    ref = acn_overruns_min()
    assert np.median(d) == pytest.approx(np.median(ref), abs=15)  # the ACN overrun, up to the arrival clip
    assert (s["announced_departure_min"] > s["arrival_min"]).all()
    assert sc.history_overrun_min.size == ref.size  # the model starts from the calibration


def test_departure_model_by_hand():
    m = DepartureModel(np.arange(100.0), min_history=10)  # overruns 0, 1, ..., 99 minutes
    s = m.survival(np.array([-10.0, 50.0]), np.array([0.0, 10.0, 60.0]))
    assert s[0] == pytest.approx([1.0, 0.99, 0.49])  # P(D > 0) = 99/100, P(D > 50) = 49/100
    assert s[1] == pytest.approx([1.0, 39 / 49, 0.0])  # given D > 50: P(D > 60) = 39/49
    assert m.reestimate(np.array([49.5]), floor_min=1.0)[0] == pytest.approx(24.5)  # median of 50..99 minus 49.5
    untrained = DepartureModel(np.arange(5.0), min_history=10)
    assert untrained.survival(np.array([-30.0]), np.array([0.0, 20.0, 40.0]))[0].tolist() == [1.0, 1.0, 0.0]
    assert untrained.reestimate(np.array([10.0]), floor_min=15.0)[0] == 15.0


def test_stay_share_by_hand():
    """The share of a slot an EV is expected to stay, given that it is there at the slot's start."""
    m = DepartureModel(np.arange(100.0), min_history=10)  # overruns 0, 1, ..., 99 minutes
    # announced 5 min into a 15-min slot; every overrun >= 0, so it stays the first 5 minutes,
    # then minute m (middle m + 0.5) with P(D > m - 4.5) = (100 - (m - 4)) / 100 for m = 5..14
    by_hand = (5 + sum((100 - (m - 4)) / 100 for m in range(5, 15))) / 15
    assert m.stay_share(np.array([-5.0]), 15)[0] == pytest.approx(by_hand)
    # 50 min after its announcement (D > 50 known): minute m stays with P(D > 50 + m + 0.5) / P(D > 50)
    by_hand = sum((100 - (51 + m)) / 49 for m in range(15)) / 15
    assert m.stay_share(np.array([50.0]), 15)[0] == pytest.approx(by_hand)
    # announcements trusted (every overrun 0, or no history): exactly the announced share
    assert DepartureModel(np.zeros(50), min_history=10).stay_share(np.array([-7.0]), 15)[0] == pytest.approx(7 / 15)
    assert DepartureModel(np.arange(5.0), min_history=10).stay_share(np.array([-1.0]), 15)[0] == pytest.approx(1 / 15)
    # everybody gone before the slot: at least one minute's share
    assert DepartureModel(np.full(50, -60.0), min_history=10).stay_share(np.array([-5.0]), 15)[0] == 1 / 15


def test_departure_model_by_driver_by_hand():
    """A driver's own ended sessions, shrunk towards the group by DRIVER_PRIOR_SESSIONS = m:
    Fbar = (n_d Fbar_d + m Fbar_g) / (n_d + m). 40 sessions of others overran by 120 min,
    driver 7's 5 by 40 min (the pool of 45 holds both)."""
    d = np.concatenate([np.full(40, 120.0), np.full(5, 40.0)])
    who = np.concatenate([np.full(40, -1), np.full(5, 7)])
    m = DepartureModel(d, driver=who, min_history=20, driver_prior_sessions=5)
    s = m.survival(np.array([0.0, 0.0, 0.0]), np.array([0.0, 60.0]), driver=np.array([7, -1, 3]))
    # driver 7, 60 min after its announcement: own Fbar 0, pool 40/45: (5 * 0 + 5 * 40/45) / 10
    assert s[0] == pytest.approx([1.0, 0.5 * 40 / 45])
    assert s[1] == pytest.approx([1.0, 40 / 45]) and s[2] == pytest.approx([1.0, 40 / 45])  # unknown, no history
    # the median remaining stay: driver 7's survival is 4/9 < 1/2 from 40 min on; the pool's is 120
    rem = m.reestimate(np.array([0.0, 0.0]), floor_min=1.0, driver=np.array([7, -1]))
    assert rem.tolist() == [40.0, 120.0]
    assert np.array_equal(m.survival(np.array([0.0]), np.array([60.0])),  # no drivers given: the pool
                          m.survival(np.array([0.0]), np.array([60.0]), driver=np.array([-1])))
    # one ended session weighs 1 / (1 + m): driver 9 left on time once
    m.add(np.array([0.0]), driver=np.array([9]))
    s9 = m.survival(np.array([-10.0]), np.array([20.0]), driver=np.array([9]))[0, 0]
    pool = 45 / 46  # of the 46 now in the pool, all but the one on time are above 10 min
    assert s9 == pytest.approx((1 * 0.0 + 5 * pool) / 6)
    with pytest.raises(ValueError, match="driver has 2 entries for 1 EVs"):
        m.survival(np.array([0.0]), np.array([0.0]), driver=np.array([7, 7]))


def test_a_drivers_history_is_what_has_ended():
    """EV 0 and EV 2 are one driver's; the 30 sessions before the run all left on time. No slot
    problem before EV 0 really leaves depends on when it does; once it has left an hour early,
    EV 2 (arriving at 120 min, announced 240) is planned on that: the survival to its last slot
    (offset 105 min, 15 min before its announcement) is (1 * 0 + 5 * 30/31) / 6 with its
    driver known, 30/31 from the pool alone."""
    base = dict(arrival_min=[0, 0, 120], announced_departure_min=[100, 240, 240], energy_kwh=[20.0, 10.0, 30.0])

    def problems(departure_0, driver):
        sc = make_scenario({**base, "departure_min": [departure_0, 240, 240], "driver": driver}, n_slots=16)
        return _problems(dataclasses.replace(sc, history_overrun_min=np.zeros(30)))

    early, late = problems(40, [5, -1, 5]), problems(100, [5, -1, 5])
    first_diff = next(i for i, (x, y) in enumerate(zip(early, late, strict=True)) if not _same(x, y))
    assert first_diff * 15 >= 40

    def s_last(probs):  # EV 2's weight of unmet energy at slot 8, when it arrives
        p = probs[8]
        return 1.0 if p.unmet_weight is None else p.unmet_weight[list(p.ev_id).index(2)]
    assert s_last(early) == pytest.approx(5 * 30 / 31 / 6)
    assert s_last(problems(40, [5, -1, -1])) == pytest.approx(30 / 31)
    assert s_last(late) == pytest.approx(1.0)  # its driver left on time: as everybody did


def test_departure_model_by_announced_stay():
    """Short announced stays overrun (+30 min), long ones leave early (-60 min): each EV is told
    by its own bin; a bin with too little history, and an unknown stay, use the pool."""
    short = np.full(40, 30.0)
    long_ = np.full(40, -60.0)
    few = np.full(5, 0.0)
    stays = np.concatenate([np.full(40, 60.0), np.full(40, 11 * 60.0), np.full(5, 5 * 60.0)])
    m = DepartureModel(np.concatenate([short, long_, few]), stays, min_history=20)
    s = m.survival(np.array([-120.0, -120.0, -120.0, -120.0]), np.array([0.0, 80.0]),
                   stay_min=np.array([90.0, 12 * 60.0, 5.5 * 60.0, np.nan]))
    assert s[0].tolist() == [1.0, 1.0]  # 2 h before its announcement: short stays all overrun
    assert s[1].tolist() == [1.0, 0.0]  # long stays are gone 60 min before theirs
    pooled = 45 / 85  # of the 85 in the pool, 40 short and 5 on time are still there 40 min before
    assert s[2] == pytest.approx([1.0, pooled]) and s[3] == pytest.approx([1.0, pooled])
    assert m.reestimate(np.array([10.0]), floor_min=1.0, stay_min=np.array([60.0]))[0] == pytest.approx(20.0)
    # no stays: one pooled history, as before
    p = DepartureModel(np.concatenate([short, long_, few]), min_history=20)
    assert np.array_equal(p.survival(np.array([-120.0]), np.array([0.0, 80.0])),
                          m.survival(np.array([-120.0]), np.array([0.0, 80.0]), stay_min=np.array([np.nan])))
    m.add(np.full(30, -30.0), np.full(30, 5 * 60.0))  # the 4-6 h bin fills up: its own 35 now
    s = m.survival(np.array([-120.0]), np.array([0.0, 100.0]), stay_min=np.array([300.0]))
    assert s[0, 1] == pytest.approx(5 / 35)  # 20 min before: only the 5 on time are left


def test_sorted_baselines_by_hand():
    from evsim.mechanisms.baselines import allocate_in_order, equal_share
    need = np.array([5.0, 3.0, 4.0])
    assert allocate_in_order(need, np.array([1, 2, 0]), 8.0).tolist() == [1.0, 3.0, 4.0]
    assert allocate_in_order(need, np.array([0, 1, 2]), 100.0).tolist() == need.tolist()
    assert equal_share(need, 9.0).tolist() == [3.0, 3.0, 3.0]
    assert equal_share(need, 10.0) == pytest.approx([3.5, 3.0, 3.5])  # 3 met, the others share 7
    assert equal_share(need, 20.0).tolist() == need.tolist()


@pytest.mark.parametrize("name", ["edf", "llf", "round_robin"])
def test_baselines_order_and_limit(name):
    from evsim.market import SlotProblem
    from evsim.mechanisms.baselines import EarliestDeadlineFirst, LeastLaxityFirst, RoundRobin
    from evsim.testing import random_slot_problem
    mech = {"edf": EarliestDeadlineFirst, "llf": LeastLaxityFirst, "round_robin": RoundRobin}[name]()
    # two EVs, room for one: EV 1 leaves first (edf), EV 0 has the least slack (llf: 2 h - 20/10 = 0)
    pb = SlotProblem(slot=0, dt_h=0.25, horizon=16, ev_id=[0, 1], e_kwh=[20.0, 2.0], p_max_kw=[10.0, 10.0],
                     p_min_kw=[0.0, 0.0], eta=[1.0, 1.0], w=[10.0, 10.0], window=[8, 4], a_c_per_kw2h=0.06,
                     b_c_per_kwh=0.9, p_l_min_kw=0.0, p_l_max_kw=10.0)
    p = mech.clear(pb).p_kw
    assert p.sum() == pytest.approx(10.0)
    expected = {"edf": [2.0, 8.0], "llf": [10.0, 0.0], "round_robin": [5.0, 5.0]}[name]
    assert p.tolist() == pytest.approx(expected)
    for seed in range(5):
        rp = random_slot_problem(np.random.default_rng(seed), 60, 24, storage=False, station_limit="binding",
                                 partial_fraction=0.5)
        d = mech.clear(rp)
        assert d.p_kw.sum() <= rp.p_l_max_kw[0] * (1 + 1e-12) and np.all(d.p_kw >= 0)
        assert np.all(d.p_kw <= rp.p_max_kw + 1e-12)


class _WatchedDistribution(KnowsDistribution):
    """KnowsDistribution, its history's size kept at the start and at every slot."""

    seen: ClassVar[dict] = {}

    def start(self, scenario):
        super().start(scenario)
        self.seen.update(start=self.departures.n, sessions=len(scenario.sessions), later=set())

    def plan(self, k, rows):
        self.seen["later"].add(self.departures.n)
        return super().plan(k, rows)


class _WatchedArrivals(KnowsArrivals):
    """KnowsArrivals, each revised problem's limits kept with the number of EVs still to come."""

    limits: ClassVar[list] = []

    def revise(self, problem):
        revised = super().revise(problem)
        coming = int(np.sum(self.arrival > problem.slot * self.sc.dt_min))
        self.limits.append((revised.p_l_max_kw[0], revised.p_l_max_kw[1:], coming))
        return revised


def test_information_bounds_models(compose, tmp_path):
    """benchmarks/information_bounds.py's information models, named by ``information._target_``:
    one fits the departure model on the run's own sessions and never adds to it; the other lowers
    the future slots' limit by the load still to come, and keeps the slot being cleared at its
    limit."""
    import pandas as pd

    from evsim.app import run

    over = ["scenario=acn_jpl", "scenario.date=2019-07-22", "output.figures=false", "output.progress=never"]
    run(compose(*over, f"information._target_={__name__}._WatchedDistribution"), "unused", write=False)
    seen = _WatchedDistribution.seen
    assert seen["later"] == {seen["start"]} and seen["start"] == seen["sessions"]

    # a stand-in uncontrolled run: every EV draws 10 kW in every slot
    plain = run(compose(*over, "mechanism=uncontrolled"), "unused", write=False)
    n, n_slots = len(plain.sessions), len(plain.slots)
    (tmp_path / "u").mkdir()
    pd.DataFrame({"ev_id": np.repeat(np.arange(n), n_slots), "slot": np.tile(np.arange(n_slots), n),
                  "p_kw": 10.0}).to_parquet(tmp_path / "u" / "ev_slots.parquet")
    res = run(compose(*over, f"information._target_={__name__}._WatchedArrivals",
                      f"+information.uncontrolled_run={tmp_path / 'u'}"), "unused", write=False)
    assert res.summary["slots_over_limit"] == 0
    limits = _WatchedArrivals.limits
    assert limits and all(first == 150.0 and np.allclose(rest, max(150.0 - 10.0 * coming, 0.0))
                          for first, rest, coming in limits)
