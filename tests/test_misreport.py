"""The incentive audit (`evsim.studies.misreport`): a driver's gain in true terms by hand, and the
audit through the CLI on hand-made stations where the answer is known."""

from __future__ import annotations

import subprocess
import sys

import pandas as pd
import pytest

from evsim.studies.misreport import PROFIT_EUR, gains, true_value_c

THREE = "session_id,arrival,departure,energy_kwh\na,0,240,20\nb,0,240,20\nc,0,240,20\n"


def test_a_drivers_true_value_counts_only_what_it_needed():
    ses = pd.DataFrame({"delivered_kwh": [30.0], "utility_c": [50.0], "paid_c": [400.0], "requested_kwh": [30.0]})
    # it needed 20 kWh: the 10 more are worth nothing to it, though paid for
    assert true_value_c(ses, 0, 20.0, 69.0) == pytest.approx(50.0 + 69.0 * 20 - 400.0)
    truthful = pd.DataFrame({"delivered_kwh": [20.0], "utility_c": [40.0], "paid_c": [260.0],
                             "requested_kwh": [20.0]})
    assert gains(truthful, ses, 0, 69.0) == pytest.approx(((50 + 1380 - 400) - (40 + 1380 - 260)) / 100)


def _audit(tmp_path, limit_kw: float, mechanisms: str, reports: str, launcher: str = "pool") -> pd.DataFrame:
    from tests.conftest import ROOT
    (tmp_path / "three.csv").write_text(THREE)
    out = tmp_path / f"audit_{launcher}"
    res = subprocess.run([sys.executable, "-m", "evsim", "+experiment=misreport", "scenario=trace",
                          f"scenario.path={tmp_path / 'three.csv'}", "scenario.duration_h=6",
                          f"scenario.dso.p_l_max_kw={limit_kw}", f"experiment.mechanisms={mechanisms}",
                          f"experiment.reports={reports}", "experiment.n_jobs=1", f"experiment.launcher={launcher}",
                          f"hydra.run.dir={out}",
                          "output.progress=never"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    assert (out / "misreport.md").is_file() and (out / "figures" / "misreport.png").is_file()
    return pd.read_csv(out / "misreport.csv")


def test_under_edf_announcing_an_earlier_departure_pays_at_a_congested_station(tmp_path):
    """Three EVs arrive together, each asking 20 kWh by the same departure; the station gives 11 kW,
    one EV at a time: edf serves the earliest announced departure first, ties in the sessions'
    order, so the last EV gets the least, and gains by announcing that it leaves sooner."""
    t = _audit(tmp_path, 11.0, "[edf]", "[{departure_shift_h:-1,request_factor:1}]")
    gain = t.set_index("session_id")["gain_eur"]
    assert gain["c"] > 1.0  # EUR: the energy it gets ahead of the others, at pi = 69 c/kWh
    assert gain["a"] <= PROFIT_EUR  # served first already: nothing to gain


def test_an_uncongested_station_leaves_no_misreport_profitable(tmp_path):
    """Room for every EV at full power: each is charged whatever it reports, so a misreport can
    only cost it (less energy than it needs, or energy it does not need, paid for)."""
    t = _audit(tmp_path, 100.0, "[edf,lagrangian_mpc]", "[{departure_shift_h:-2,request_factor:1},"
               "{departure_shift_h:0,request_factor:0.5},{departure_shift_h:0,request_factor:1.5}]")
    assert len(t) == 2 * 3 * 3 and (t["gain_eur"] <= PROFIT_EUR).all()
    assert (t.loc[t["request_factor"] == 0.5, "gain_eur"] < -1.0).all()  # 10 kWh short, at 69 c/kWh


@pytest.mark.long
def test_the_audit_through_hydras_joblib_launcher_is_the_pools(tmp_path):
    reports = "[{departure_shift_h:-1,request_factor:1},{departure_shift_h:0,request_factor:1.5}]"
    pool = _audit(tmp_path, 11.0, "[edf,llf]", reports)
    hydra = _audit(tmp_path, 11.0, "[edf,llf]", reports, launcher="joblib")
    pd.testing.assert_frame_equal(hydra, pool)
    assert len(list((tmp_path / "audit_joblib" / "runs").glob("*/*/summary.json"))) == 2 + 2 * 3 * 2


@pytest.mark.parametrize(("stem", "overrides", "sessions"), [
    ("misreport", [], 20),  # the paper case: every session
    ("misreport_acn_week", ["scenario=acn_jpl_week", "experiment.sample=10", "experiment.page=misreport_acn_week"], 10),
])
def test_the_committed_audit_pages_are_their_tables(stem, overrides, sessions):
    from evsim.api import compose
    from evsim.studies.misreport import page
    from tests.conftest import ROOT
    table = pd.read_csv(ROOT / "docs" / f"{stem}.csv", dtype={"session_id": str})
    assert page(table, compose(["+experiment=misreport", *overrides])) == (ROOT / "docs" / f"{stem}.md").read_text()
    assert len(table) == sessions * 6 * 5 and table.groupby("mechanism")["ev_id"].nunique().eq(sessions).all()
    assert (ROOT / "docs" / "figures" / f"{stem}.png").is_file()
