"""Every scenario loads; real data loaders; bad data gives errors naming file, row and column."""

import numpy as np
import pandas as pd
import pytest

from evsim.errors import DataError
from evsim.scenario import SESSION_COLUMNS, build_scenario
from evsim.scenario.prices import load_price_file, slot_prices
from evsim.scenario.synthetic import elaad_tables
from evsim.scenario.traces import ACN_BUNDLED, load_acn, load_trace

SCENARIOS = ["paper", "workplace_day", "acn_caltech", "acn_jpl"]


@pytest.mark.parametrize("name", SCENARIOS)
def test_each_scenario_loads(compose, name):
    cfg = compose(f"scenario={name}")
    sc = build_scenario(cfg.scenario, np.random.default_rng(0))
    s = sc.sessions
    assert list(s.columns) == list(SESSION_COLUMNS)
    assert len(s) > 0
    assert (s["departure_min"] > s["arrival_min"]).all()
    assert (s["arrival_min"] >= 0).all() and (s["arrival_min"] < sc.n_slots * sc.dt_min).all()
    assert (s["energy_kwh"] >= 0).all() and (s["p_max_kw"] > 0).all()
    assert s["arrival_min"].is_monotonic_increasing


def test_paper_scenario_matches_the_table(compose):
    sc = build_scenario(compose("scenario=paper").scenario, np.random.default_rng(0))
    assert sc.n_slots == 48 and sc.dt_min == 15 and len(sc.sessions) == 20
    assert (sc.sessions["p_max_kw"] == 22).all() and (sc.sessions["w"] == 10).all()
    assert sc.a_c_per_kw2h == 0.06 and sc.b_c_per_kwh[0] == 0.9 and sc.p_l_max_kw == 100
    assert sc.storage.x_kwh == 100 and sc.storage.p_min_kw == -100 and sc.storage.p_max_kw == 100


def test_workplace_day_follows_the_elaad_statistics(compose):
    cfg = compose("scenario=workplace_day", "scenario.n_sessions=5000")
    s = build_scenario(cfg.scenario, np.random.default_rng(0)).sessions
    arr, conn, energy = elaad_tables("workplace")
    assert np.median(s["energy_kwh"]) == pytest.approx(energy[50], rel=0.08)
    dwell_h = (s["departure_min"] - s["arrival_min"]) / 60
    assert np.median(dwell_h) == pytest.approx(conn[50], rel=0.08)
    peak_quarter = np.bincount(s["arrival_min"] // 15, minlength=96).argmax()
    assert abs(peak_quarter - arr.argmax()) <= 3
    assert set(np.unique(s["p_max_kw"])) <= {3.7, 7.4, 11.0, 22.0}


def test_acn_loader_on_the_real_files():
    s, treat, start, plugs = load_acn(ACN_BUNDLED["acn_caltech"], "2019-07-01", 0, "US/Pacific", 24 * 60, 6.6)
    raw = pd.read_csv(ACN_BUNDLED["acn_caltech"])
    arr = pd.to_datetime(raw["arrival"], utc=True).dt.tz_convert("US/Pacific")
    expected = ((arr >= start) & (arr < start + pd.Timedelta(days=1))).sum()
    assert len(s) == expected > 10
    assert plugs == raw["station_id"].nunique()
    assert treat["acn_departed_after_estimate"] + treat["acn_departed_before_estimate"] <= len(s)
    assert (s["announced_departure_min"] > s["arrival_min"]).all()
    row = raw.loc[arr[(arr >= start)].index[0]]
    first = s.iloc[0]
    assert first["energy_kwh"] == pytest.approx(float(row["requested_energy (kWh)"]))
    s2, *_ = load_acn(ACN_BUNDLED["acn_jpl"], "2019-06-03", 0, "US/Pacific", 48 * 60, 6.6)
    assert len(s2) > len(s)


ACN_HEAD = ("arrival,departure,requested_energy (kWh),delivered_energy (kWh),station_id,session_id,"
            "estimated_departure,claimed\n")


def test_an_unclaimed_acn_session_is_planned_on_the_earlier_announcements_not_its_departure(tmp_path):
    """ACN-Data fills an unclaimed session's estimate from its real departure: the loader must
    not pass that on. It plans it on the median announced stay of the claimed sessions that
    arrived before it (2 h and 4 h: 3 h), and the departure history holds the overrun against
    that plan, not 0."""
    rows = [  # the day before the run (history), then the run's day
        ("2019-06-02 08:00", "2019-06-02 10:30", "2019-06-02 10:00", "True"),  # announced 2 h
        ("2019-06-02 09:00", "2019-06-02 12:00", "2019-06-02 13:00", "True"),  # announced 4 h
        ("2019-06-02 11:00", "2019-06-02 16:00", "2019-06-02 16:00", "False"),  # unclaimed: 5 h real
        ("2019-06-03 08:00", "2019-06-03 17:00", "2019-06-03 17:00", "False"),  # unclaimed, in the run
        ("2019-06-03 09:00", "2019-06-03 18:00", "2019-06-03 15:00", "True"),
    ]
    text = ACN_HEAD + "".join(f"{a}-07:00,{d}-07:00,10,10,S{i},s{i},{e}-07:00,{c}\n"
                              for i, (a, d, e, c) in enumerate(rows))
    s, treat, _start, _ = load_acn(write(tmp_path, text, "acn.csv"), "2019-06-03", 0, "US/Pacific", 1440, 6.6)
    unclaimed = s.set_index("session_id").loc["s3"]
    assert unclaimed["departure_min"] == 17 * 60
    assert unclaimed["announced_departure_min"] == 8 * 60 + 180  # 3 h after its arrival, not 17:00
    assert s.set_index("session_id").loc["s4", "announced_departure_min"] == 15 * 60  # a driver's own
    assert treat["acn_no_announcement_planned_on_earlier_median"] == 1
    assert treat["acn_request_unclaimed"] == 1
    # history: 30 min and -60 min for the claimed ones, 5 h - 3 h = +120 min for the unclaimed one
    assert sorted(s.attrs["history_overrun_min"]) == pytest.approx([-60.0, 30.0, 120.0])
    assert sorted(s.attrs["history_announced_stay_min"]) == pytest.approx([120.0, 180.0, 240.0])


def test_acn_departure_keys(tmp_path):
    """Whose session each is: by default (no user column) a claimed session's announced stay to
    the minute, -1 for an unclaimed one; the file's userID where it has one; the history carries
    the keys of the sessions that ended before the run."""
    rows = [  # (arrival, departure, estimate, claimed, user)
        ("2019-06-02 08:00", "2019-06-02 10:30", "2019-06-02 10:00", "True", "u1"),  # 120 min
        ("2019-06-02 09:00", "2019-06-02 12:00", "2019-06-02 13:00", "True", "u2"),  # 240 min
        ("2019-06-02 11:00", "2019-06-02 16:00", "2019-06-02 16:00", "False", ""),   # unclaimed
        ("2019-06-03 08:00", "2019-06-03 09:00", "2019-06-03 10:00", "True", "u1"),  # 120 min again
        ("2019-06-03 09:00", "2019-06-03 18:00", "2019-06-03 15:00", "True", "u3"),  # 360 min
    ]
    def csv(with_user: bool) -> str:
        head = ACN_HEAD.strip() + (",userID\n" if with_user else "\n")
        return head + "".join(f"{a}-07:00,{d}-07:00,10,10,S{i},s{i},{e}-07:00,{c}" + (f",{u}\n" if with_user else "\n")
                              for i, (a, d, e, c, u) in enumerate(rows))
    plain = write(tmp_path, csv(False), "plain.csv")
    s, *_ = load_acn(plain, "2019-06-03", 0, "US/Pacific", 1440, 6.6)
    assert s["driver"].tolist() == [120, 360]
    assert sorted(s.attrs["history_driver"].tolist()) == [-1, 120, 240]
    none, *_ = load_acn(plain, "2019-06-03", 0, "US/Pacific", 1440, 6.6, departure_key="none")
    assert none["driver"].tolist() == [-1, -1] and set(none.attrs["history_driver"].tolist()) == {-1}
    with pytest.raises(DataError, match="departure_key='user' needs a column userID or user_id"):
        load_acn(plain, "2019-06-03", 0, "US/Pacific", 1440, 6.6, departure_key="user")
    named = write(tmp_path, csv(True), "named.csv")
    u, *_ = load_acn(named, "2019-06-03", 0, "US/Pacific", 1440, 6.6)  # auto: the user column
    assert u["driver"].tolist() == [0, 2]  # u1 and u3 in order of first appearance (u1, u2, u3)
    assert sorted(u.attrs["history_driver"].tolist()) == [-1, 0, 1]


def test_trace_driver_column(tmp_path):
    text = "arrival,departure,energy_kwh,driver_id\n10,100,5,alice\n20,200,8,\n30,300,2,alice\n"
    s, _ = load_trace(write(tmp_path, text), None, 11.0)
    assert s["driver"].tolist() == [0, -1, 0]


def test_acn_date_outside_the_file():
    with pytest.raises(DataError, match="no session arrives"):
        load_acn(ACN_BUNDLED["acn_jpl"], "2021-01-01", 0, "US/Pacific", 1440, 6.6)


def write(tmp_path, text, name="t.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


GOOD = "session_id,arrival,departure,energy_kwh\na,10,100,5\nb,20,200,8\n"


def test_user_trace_minutes_and_timestamps(tmp_path):
    s, _ = load_trace(write(tmp_path, GOOD), None, 11.0)
    assert s["arrival_min"].tolist() == [10, 20] and s["departure_min"].tolist() == [100, 200]
    ts = "arrival,departure,energy_kwh,p_max_kw\n2024-01-02T08:00:00Z,2024-01-02T10:30:00Z,5,7.4\n"
    s, start = load_trace(write(tmp_path, ts, "ts.csv"), None, 11.0)
    assert start == pd.Timestamp("2024-01-02", tz="UTC")
    assert s["arrival_min"].tolist() == [480] and s["departure_min"].tolist() == [630]
    assert s["p_max_kw"].tolist() == [7.4]


@pytest.mark.parametrize("text,match", [
    ("arrival,energy_kwh\n1,2\n", r"missing column\(s\) \['departure'\]"),
    ("arrival,departure,energy_kwh\n2024-01-01T08:00Z,soon,3\n", r"row 2, column 'departure'"),
    ("arrival,departure,energy_kwh\n10,100,4\n50,40,3\n", r"row 3, column 'departure': departure is not after arrival"),
    ("arrival,departure,energy_kwh\n10,100,-1\n", r"row 2, column 'energy_kwh'.*>= 0"),
    ("arrival,departure,energy_kwh\n10,100,abc\n", r"row 2, column 'energy_kwh'"),
    ("session_id,arrival,departure,energy_kwh\na,1,5,1\na,2,6,1\n", r"row 3, column 'session_id': duplicate"),
    ("arrival,departure,energy_kwh\n", r"no sessions"),
])
def test_bad_trace_files(tmp_path, text, match):
    with pytest.raises(DataError, match=match):
        load_trace(write(tmp_path, text), None, 11.0)


def test_missing_trace_file(tmp_path):
    with pytest.raises(DataError, match="does not exist"):
        load_trace(tmp_path / "nope.csv", None, 11.0)


def test_price_loader_on_the_real_file():
    series = load_price_file("nl_day_ahead_2023")
    assert len(series) == 8759 and (series < 0).any()  # one hour missing; negative prices occur
    b, _filled = slot_prices(series, "2023-03-26", "Europe/Amsterdam", 0, 15, 96)  # DST day
    assert b.shape == (96,) and np.isfinite(b).all()
    raw = pd.read_csv("evsim/data/nl_day_ahead_2023.csv")
    first = raw.loc[raw["utc_start"] == "2023-06-01T00:00:00Z", "eur_per_mwh"].item()
    b, _ = slot_prices(series, "2023-06-01", "UTC", 0, 15, 8)
    assert b[:4] == pytest.approx([first * 0.1] * 4)


def test_price_loader_fills_the_missing_hour_and_rejects_dates_outside(tmp_path):
    p = write(tmp_path, "utc_start,eur_per_mwh\n2023-01-01T00:00:00Z,10\n2023-01-01T02:00:00Z,-30\n"
                        "2023-01-01T03:00:00Z,50\n")
    b, filled = slot_prices(load_price_file(str(p)), "2023-01-01", "UTC", 0, 60, 4)
    assert filled == 1 and b.tolist() == pytest.approx([1.0, 1.0, -3.0, 5.0])
    with pytest.raises(DataError, match="outside the price series"):
        slot_prices(load_price_file(str(p)), "2024-05-01", "UTC", 0, 60, 4)


@pytest.mark.parametrize("text,match", [
    ("utc_start,price\n2023-01-01T00:00:00Z,1\n", r"missing column"),
    ("utc_start,eur_per_mwh\nyesterday,1\n", r"row 2, column 'utc_start'"),
    ("utc_start,eur_per_mwh\n2023-01-01T00:00:00Z,x\n", r"row 2, column 'eur_per_mwh'"),
    ("utc_start,eur_per_mwh\n2023-01-01T00:00:00Z,1\n2023-01-01T00:00:00Z,2\n", r"row 3.*duplicate"),
    ("utc_start,eur_per_mwh\n2023-01-01T01:00:00Z,1\n2023-01-01T00:00:00Z,2\n", r"row 3.*increasing"),
])
def test_bad_price_files(tmp_path, text, match):
    with pytest.raises(DataError, match=match):
        load_price_file(str(write(tmp_path, text)))
