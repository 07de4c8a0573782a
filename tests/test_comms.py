"""The agents in simulated time (`evsim.comms`): the negotiation's clock against hand counts, the
fallbacks keep every limit, zero delays give the instant market's results, and the asynchronous
market meets the centralised optimum."""

from __future__ import annotations

import re

import numpy as np
import pandas as pd
import pytest
from omegaconf import OmegaConf

from evsim.api import compose
from evsim.app import run
from evsim.comms import CommsConfig, SimulatedComms, make_comms
from evsim.errors import ConfigError
from evsim.market import objective
from evsim.mechanisms.centralised import Centralised
from evsim.mechanisms.lagrangian_mpc import LagrangianMPC
from evsim.testing import random_slot_problem

COMMS_COLUMNS = ["clear_ms", "exchanges", "messages_sent", "messages_lost", "messages_retried", "payload_bytes",
                 "deadline_met", "comms_fallback"]
QUIET = ["output.figures=false", "output.progress=never", "output.checkpoint_s=0"]
ZERO = ["comms.latency_ms=0", "comms.ev_compute_ms=0", "comms.dso_compute_ms=0", "comms.aggregator_compute_ms=0"]
# a workplace day whose feeders bind (conf/network/feeders.yaml), small enough for the suite
FEEDERS = ["scenario=workplace_day", "scenario.n_sessions=150", "network=feeders"]


def _run(*overrides: str):
    return run(compose([*overrides, *QUIET]), "unused", write=False)


def _comms(**keys) -> SimulatedComms:
    cfg = OmegaConf.structured(CommsConfig(clock="simulated", **keys))
    comms = make_comms(cfg, seed=0)
    assert isinstance(comms, SimulatedComms)
    return comms


def _limits_kept(res) -> None:
    assert not res.slots["over_limit"].any()
    assert res.summary.get("node_slots_over_limit", 0) == 0


def test_ideal_writes_no_comms_columns():
    res = _run()
    assert not set(COMMS_COLUMNS) & set(res.slots.columns)
    assert not any(k.startswith("comms_") for k in res.summary)


@pytest.mark.parametrize("scenario", [[], ["scenario.storage.enabled=true"], FEEDERS])
def test_zero_delays_on_the_simulated_clock_give_the_instant_markets_results(scenario):
    ideal = _run(*scenario)
    lan = _run(*scenario, "comms=lan", "comms.latency=fixed", *ZERO)
    assert (lan.slots["clear_ms"] == 0).all() and lan.slots["deadline_met"].all()
    assert (lan.slots["comms_fallback"] == "").all()
    pd.testing.assert_frame_equal(lan.slots.drop(columns=COMMS_COLUMNS), ideal.slots)
    pd.testing.assert_frame_equal(lan.sessions, ideal.sessions)
    pd.testing.assert_frame_equal(lan.ev_slots, ideal.ev_slots)


@pytest.mark.parametrize("rule", ["fixed", "newton"])
def test_synchronous_time_to_clear_is_exchanges_times_round_trip_plus_compute(rule):
    """Fixed one-way latency L, EV and DSO compute C, aggregator compute A, nothing lost: every
    exchange takes A + 2L + C; the fixed rule's exchanges are its rounds (the mechanism's own
    count), the newton rule's add its queries to the DSO."""
    L, C, A = 3.0, 0.5, 0.25
    res = _run(f"mechanism.price_rule={rule}", "comms=lan", "comms.latency=fixed", f"comms.latency_ms={L}",
               f"comms.ev_compute_ms={C}", f"comms.dso_compute_ms={C}", f"comms.aggregator_compute_ms={A}")
    s = res.slots
    np.testing.assert_allclose(s["clear_ms"], s["exchanges"] * (A + 2 * L + C), rtol=0, atol=1e-9)
    if rule == "fixed":
        assert (s["exchanges"] == s["iterations"]).all()
    else:
        assert (s["exchanges"] >= s["iterations"]).all() and (s["exchanges"] > s["iterations"]).any()
    n = s["n_active"].to_numpy()
    # each round a message to each EV and the DSO and a reply from each; a DSO query two messages
    sent = 2 * (n + 1) * s["iterations"] + 2 * (s["exchanges"] - s["iterations"])
    assert (s["messages_sent"] == sent).all() and (s["messages_lost"] == 0).all()


def test_a_mechanism_that_does_not_negotiate_is_charged_two_round_trips_and_its_solve():
    L, C, A = 4.0, 1.0, 30.0
    ideal = _run("mechanism=centralised")
    res = _run("mechanism=centralised", "comms=lan", "comms.latency=fixed", f"comms.latency_ms={L}",
               f"comms.ev_compute_ms={C}", f"comms.dso_compute_ms={C}", f"comms.aggregator_compute_ms={A}")
    np.testing.assert_allclose(res.slots["clear_ms"], 2 * (2 * L + C) + A, rtol=0, atol=1e-9)
    pd.testing.assert_frame_equal(res.sessions, ideal.sessions)


def test_every_message_lost_every_slot_falls_back_and_no_limit_is_broken():
    res = _run(*FEEDERS, "comms=cellular", "comms.loss=1.0", "comms.retries=1", "comms.timeout_ms=200")
    s = res.slots
    assert (s["comms_fallback"] == "nothing").all()  # never an iterate, never a plan to shift
    # the aggregator gave up 2 x 200 ms after its first broadcast, which it computed in 2 ms
    assert s["deadline_met"].all()
    np.testing.assert_allclose(s["clear_ms"], 2.0 + 2 * 200.0)
    assert (s["messages_lost"] == s["messages_sent"]).all()
    assert res.summary["comms_fallback_slots"] == len(s) and res.sessions["delivered_kwh"].sum() == 0
    _limits_kept(res)


@pytest.mark.parametrize("on_deadline", ["last_iterate", "previous_plan"])
def test_deadlines_too_short_are_counted_and_no_limit_is_broken(on_deadline):
    """100 ms each way: a round trip takes 200 ms, and 0.9 s lets the loop run a few rounds only."""
    res = _run(*FEEDERS, "comms=lan", "comms.latency=fixed", "comms.latency_ms=100", "comms.deadline_s=0.9",
               f"comms.on_deadline={on_deadline}")
    s = res.slots
    missed = ~s["deadline_met"]
    assert missed.sum() == res.summary["comms_deadline_misses"] > 0
    np.testing.assert_allclose(s.loc[missed, "clear_ms"], 900.0)
    assert not s.loc[missed, "converged"].any()
    assert set(s.loc[missed, "comms_fallback"]) <= {on_deadline, "previous_plan", "nothing"}
    assert (s.loc[missed, "comms_fallback"] == on_deadline).any()
    assert (s.loc[~missed, "comms_fallback"] == "").all()
    _limits_kept(res)


def test_the_previous_plan_shifted_by_one_slot():
    """Slot 0 agreed on the instant clock; slot 1 with no time at all: each EV of slot 0 draws its
    plan's second entry, the EV new in slot 1 nothing."""
    rng = np.random.default_rng(3)
    pb0 = random_slot_problem(rng, 6, 8, storage=True)
    comms = _comms(deadline_s=1e-6, latency_ms=1.0, on_deadline="previous_plan")
    first = LagrangianMPC().clear(pb0)
    comms._last = (pb0, first)
    keep = np.array([0, 2, 3, 5])
    pb1 = pb0.take(keep)
    newcomer = random_slot_problem(rng, 1, 8, storage=True)
    ids = np.concatenate([pb1.ev_id, [pb0.ev_id.max() + 1]])
    pb1 = pb1.replace(ev_id=ids, e_kwh=np.append(pb1.e_kwh, newcomer.e_kwh), p_max_kw=np.append(pb1.p_max_kw, 7.0),
                      p_min_kw=np.append(pb1.p_min_kw, 0.0), eta=np.append(pb1.eta, newcomer.eta),
                      w=np.append(pb1.w, newcomer.w), window=np.append(pb1.window, newcomer.window),
                      last_fraction=np.append(pb1.last_fraction, 1.0))
    decision, slot = comms.clear(LagrangianMPC(), pb1)
    assert slot.fallback == "previous_plan" and not slot.deadline_met
    np.testing.assert_array_equal(decision.p_kw, np.append(first.plan.p_kw[keep, 1], 0.0))
    assert decision.p_s_kw == first.plan.p_s_kw[1]


@pytest.mark.parametrize(("storage", "seed", "loss"), [(False, 0, 0.0), (True, 1, 0.0), (False, 0, 0.2),
                                                      (True, 1, 0.2)])
def test_asynchronous_agents_reach_the_centralised_optimum(storage, seed, loss):
    """Jittered delays, the aggregator stepping on half of the replies, a fifth of the messages
    lost or none: given time, the same welfare as the centralised optimum of the slot."""
    pb = random_slot_problem(np.random.default_rng(seed), 10, 8, storage=storage, station_limit="binding")
    best = objective(pb, Centralised().clear(pb).plan)
    comms = _comms(latency="lognormal", latency_ms=5.0, latency_sigma=0.5, update_mode="asynchronous",
                   quorum=0.5, timeout_ms=50.0, deadline_s=900.0, loss=loss)
    decision, slot = comms.clear(LagrangianMPC(max_iter=100_000), pb)
    assert decision.diagnostics.converged and slot.deadline_met and slot.fallback == ""
    # stale replies were used: more broadcasts than the synchronous fixed rule's rounds
    assert decision.diagnostics.iterations > LagrangianMPC(price_rule="fixed", max_iter=100_000).clear(
        pb).diagnostics.iterations
    assert abs(objective(pb, decision.plan) - best) <= 1e-6 * abs(best)


def test_asynchronous_with_every_reply_in_time_is_the_fixed_rule():
    pb = random_slot_problem(np.random.default_rng(7), 8, 6, storage=False, station_limit="binding")
    comms = _comms(latency_ms=1.0, update_mode="asynchronous", quorum=1.0, timeout_ms=50.0)
    decision, _ = comms.clear(LagrangianMPC(max_iter=10_000), pb)
    fixed = LagrangianMPC(price_rule="fixed", price_floor_c_per_kwh=None, max_iter=10_000).clear(pb)
    assert fixed.diagnostics.converged and decision.diagnostics.converged
    assert decision.diagnostics.iterations == fixed.diagnostics.iterations
    np.testing.assert_array_equal(decision.price_c_per_kwh, fixed.price_c_per_kwh)


def test_same_seed_same_messages():
    a, b = (_run("comms=cellular", "seed=3") for _ in range(2))
    pd.testing.assert_frame_equal(a.slots, b.slots)


@pytest.mark.parametrize(("key", "value", "allowed"), [("loss", 1.5, "in [0, 1]"), ("quorum", 0.0, "> 0"),
                                                       ("deadline_s", 901.0, "at most the slot's length"),
                                                       ("retries", -1, "integer >= 0")])
def test_a_bad_value_is_one_line_naming_it(key, value, allowed):
    with pytest.raises(ConfigError, match=rf"comms\.{key}={value!r} is invalid: .*{re.escape(allowed)}"):
        _run("comms=lan", f"comms.{key}={value}")


def test_the_sweep_through_the_cli_keeps_every_limit(tmp_path):
    import subprocess
    import sys

    from evsim.studies.common import compose_group
    from evsim.studies.comms_sweep import page
    from tests.conftest import ROOT
    out = tmp_path / "sweep"
    res = subprocess.run([sys.executable, "-m", "evsim", "+experiment=comms_sweep", f"hydra.run.dir={out}",
                          "output.progress=never", "experiment.latency_ms=[200]", "experiment.loss=[0.1]",
                          "experiment.deadline_s=[1]", "experiment.workplace_sessions=0", "experiment.n_jobs=1"],
                         cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    table = pd.read_csv(out / "comms_sweep.csv")
    ideal, cell = table.iloc[0], table.iloc[1]
    assert len(table) == 2 and ideal["delivered_share_of_ideal"] == 1.0 and ideal["deadline_misses"] == 0
    # 200 ms each way and a tenth of the messages lost: most negotiations cannot agree in 1 s
    assert cell["deadline_misses"] > cell["slots"] / 2 and (table["slots_over_limit"] == 0).all()
    cfg = compose(["+experiment=comms_sweep", "experiment.latency_ms=[200]", "experiment.loss=[0.1]",
                   "experiment.deadline_s=[1]", "experiment.workplace_sessions=0"])
    assert page(table, cfg, compose_group("comms", "cellular")) == (out / "comms_sweep.md").read_text()


def test_the_committed_sweep_page_is_its_table():
    from evsim.studies.common import compose_group
    from evsim.studies.comms_sweep import page
    from tests.conftest import ROOT
    table = pd.read_csv(ROOT / "docs" / "comms_sweep.csv")
    assert (table["slots_over_limit"] == 0).all()
    assert page(table, compose(["+experiment=comms_sweep"]), compose_group("comms", "cellular")) == (
        ROOT / "docs" / "comms_sweep.md").read_text()


def test_measured_compute_charges_the_aggregators_wall_time():
    res = _run("comms=lan", "comms.latency=fixed", *ZERO, "comms.compute=measured")
    assert (res.slots["clear_ms"] > 0).all()  # nothing but the aggregator's own time
    pd.testing.assert_frame_equal(res.sessions, _run().sessions)
