"""Charger and car limits: the pilot currents real chargers can set, and the cars' onboard chargers."""

import numpy as np
import pytest

from evsim.evse import Pilot


def test_pilot_rounding_by_hand():
    # J1772: nothing between 0 and 6 A; at 230 V that is 1.38 kW
    dead = Pilot("deadband", min_kw=6 * 0.230)
    np.testing.assert_allclose(dead.round_down(np.array([1.0, 2.0, 1.38, 0.0])), [0.0, 2.0, 1.38, 0.0])
    # 8, 16, 24, 32 A at 230 V: 1.84, 3.68, 5.52, 7.36 kW; always down to the next one
    steps = Pilot("steps", steps_kw=tuple(i * 0.230 for i in (8, 16, 24, 32)))
    np.testing.assert_allclose(steps.round_down(np.array([5.0, 7.4, 1.0, 3.68, 11.0])), [3.68, 7.36, 0.0, 3.68, 7.36])
    assert steps.lowest_kw == pytest.approx(1.84) and dead.lowest_kw == pytest.approx(1.38)
    assert Pilot().round_down(np.array([0.3])) == pytest.approx(0.3)


def _run(compose, *over):
    from evsim.app import run
    return run(compose("scenario=workplace_day", "scenario.n_sessions=80", "output.figures=false",
                       "output.progress=never", *over), "unused", write=False)


@pytest.mark.parametrize("mechanism", ["lagrangian_mpc", "uncontrolled", "edf"])
def test_every_setpoint_is_one_the_charger_can_set(compose, mechanism):
    res = _run(compose, "scenario.evse.pilot=steps", "scenario.evse.voltage_v=230", f"mechanism={mechanism}")
    allowed = np.array([0.0, 1.84, 3.68, 5.52, 7.36])
    p_max = res.sessions.set_index("ev_id").loc[res.ev_slots["ev_id"], "p_max_kw"].to_numpy()
    sp = res.ev_slots["setpoint_kw"].to_numpy()
    on_step = np.isclose(sp[:, None], allowed[None, :], atol=1e-9).any(axis=1)
    # or the lowest current capped by a charger below it (none here: the smallest charger is 3.7 kW)
    assert on_step.all() and (sp <= p_max + 1e-9).all()
    assert res.summary["slots_over_limit"] == 0 and res.summary["pilot_rounding_kwh"] > 0
    assert res.summary["counts"]["setpoints_rounded_down_by_pilot"] > 0


def test_deadband_and_the_request_it_would_strand(compose):
    res = _run(compose, "scenario.evse.pilot=deadband", "scenario.evse.voltage_v=230")
    sp = res.ev_slots["setpoint_kw"].to_numpy()
    assert ((sp == 0) | (sp >= 1.38 - 1e-9)).all()
    # the last bit of a request below the minimum current is still delivered (the car stops when
    # full): the deadband leaves no more energy unmet than continuous setpoints do, to 1%
    cont = _run(compose)
    assert res.summary["energy_delivered_kwh"] >= 0.99 * cont.summary["energy_delivered_kwh"]


def test_the_car_caps_the_charger(compose):
    free = _run(compose, "mechanism=uncontrolled")
    capped = _run(compose, "mechanism=uncontrolled", "scenario.ev.car_p_max_choices_kw=[3.7,11]",
                  "scenario.ev.car_p_max_weights=[1,0]")
    np.testing.assert_allclose(capped.sessions["p_max_kw"], np.minimum(free.sessions["p_max_kw"], 3.7))
    assert capped.summary["data_treatments"]["sessions_limited_by_their_car"] == int(
        np.sum(free.sessions["p_max_kw"] > 3.7))
