"""Resource augmentation (`evsim.augmentation`): the factor found delivers the offline energy,
one step below it does not, both checked by runs of their own."""

import pytest

import evsim
from evsim.augmentation import resource_augmentation
from evsim.errors import ConfigError

# twelve EVs on a 30 kW station: the limit binds, and llf, without the arrivals the offline
# optimum knows, delivers 135 of its 150 kWh
BINDING = ["scenario.n_sessions=12", "scenario.duration_h=6", "scenario.arrival_window_h=[0,4]",
           "scenario.dwell_h=[1,2]", "scenario.energy_kwh=[10,30]", "scenario.dso.p_l_max_kw=30",
           "scenario.storage.enabled=false"]
QUIET = ["output.figures=false", "output.progress=never"]


def _delivered(tmp_path, name, *overrides):
    return evsim.run([*overrides, *QUIET], run_dir=tmp_path / name).summary["energy_delivered_kwh"]


@pytest.mark.long
def test_the_factor_is_the_smallest_that_delivers_the_offline_energy(tmp_path):
    r = resource_augmentation(BINDING, mechanism="llf", tol=0.05)
    offline = _delivered(tmp_path, "offline", *BINDING, "mechanism=offline_optimal")
    assert r.offline_delivered_kwh == pytest.approx(offline, rel=1e-9) and r.limit_kw == 30.0
    assert r.factor is not None and 1.0 < r.factor <= 2.0
    # a run of its own at the factor delivers the offline energy; at the factor less the
    # bisection's resolution it does not (the DSO's cost coefficient stays the original's)
    at = _delivered(tmp_path, "at", *BINDING, "mechanism=llf", f"scenario.dso.p_l_max_kw={30 * r.factor}")
    below = _delivered(tmp_path, "below", *BINDING, "mechanism=llf",
                       f"scenario.dso.p_l_max_kw={30 * (r.factor - 0.05)}")
    assert at >= offline - r.tolerance_kwh > below
    assert at == pytest.approx(r.delivered_kwh, rel=1e-12)
    assert len(r.steps) <= 2 + 5  # factor 1, max_factor, then halvings down to 0.05 of [1, 2]


def test_a_mechanism_that_already_delivers_it_needs_no_augmentation():
    r = resource_augmentation([*BINDING[:-2], "scenario.dso.p_l_max_kw=300", "scenario.storage.enabled=false"])
    assert r.factor == 1.0 and len(r.steps) == 1
    assert r.delivered_kwh >= r.offline_delivered_kwh - r.tolerance_kwh


def test_not_within_max_factor_is_none():
    # the offline optimum at a 30 kW limit knows the arrivals; llf at 30.3 kW does not catch up
    r = resource_augmentation(BINDING, mechanism="llf", max_factor=1.01)
    assert r.factor is None and r.delivered_kwh is None and [f for f, _ in r.steps] == [1.0, 1.01]


@pytest.mark.parametrize("kwargs,match", [
    ({"mechanism": "offline_optimal"}, "mechanism='offline_optimal' is invalid"),
    ({"tol": 0}, "tol=0 is invalid"),
    ({"max_factor": 1}, "max_factor=1 is invalid"),
])
def test_bad_arguments_are_one_line(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        resource_augmentation(BINDING, **kwargs)
