"""The price loop's special-case rules on the case that needs each (`evsim.mechanisms.lagrangian_mpc`).

The model step's least cosine with -r (`newton._MODEL_COSINE`): the slot after a cold start of
the tight family with the storage unit at 100,000 EVs (`benchmarks.cold_start`, a 300 MW
station), warm-started from the cold slot's prices, clears in 4 rounds; without it the DSO's
clearing steps at right angles to the imbalance (its solver's noise) are taken and it takes 7
(a scale test, marked slow). A workplace day of 10,000 sessions with the storage unit clears
every slot.

The stall rule of `newton.newton` (`_STALL`, `_STALL_STEP_C_PER_KWH`: a model step that moved no
price and left the imbalance where it was is followed by the plain Newton step) has no real case
left: a slot of one EV with the storage unit under a binding station limit (seed 24) took 2,000
rounds without it while the storage DSO answered at PIQP's tolerance, and takes 5 either way
now that the DSO answers on its active set (`evsim.agents.storage_kkt`). It stays as a
safeguard: tests/test_dso.py's DSO whose clearing prices move by 1e-9 c/kWh needs it.

The node limits' loop (`node_prices.projected_newton`): while no node is priced or overloaded and
the DSO sits at a station limit in a slot it does not balance, the step is `newton`'s model step:
the city's first slot (23 EVs under 110 slack nodes, a cold start at the 60 MW limit) clears in 3
rounds, in 270 on the plain step.
Once a step has had to be cut below half, the EVs' entries at a power limit report their secants
(`node_prices`' module docstring): a random slot with feeders and the storage unit clears in 99
rounds, in 217 on the derivatives alone. A node whose limit follows from those of the nodes
inside it keeps its price at 0 (`node_prices.node_price_box`, `evsim.network.NodeLimits.implied`):
the first problem of `benchmarks.node_limits`' tree at 20 EVs, whose transformer is rated above
its two feeders, clears in 32 rounds; with the transformer's price free, in 92.

And on random slot problems (`evsim.testing`), each of 100 EVs over 48 slots with the storage unit
and a tight station limit:

- the one flat-price rule (`newton.flat_steps`, used by both loops): with feeders, a slot whose
  prices with no curvature keep their first gradient step clears in 1,350 rounds, in 61 with the
  steps adapted;
- the model step's least damping of the EVs' curvature (`_MODEL_DAMPING`, 1e-6 of the largest):
  over twelve such slots (seeds 0-11) 690 rounds with it, 710 without; seed 10 53 with it, 93
  without. (On the cold-start benchmark's tight families it is about even: at most 35 rounds
  with it, 37 without.)

The line search's next trial inside a bracket (`newton._kinked_zero`, from the dual's values at
the bracket's ends as well as its slopes): a cold start of the tight family at 200 EVs (seed 1)
clears in 26 rounds; with regula falsi's point instead, 105 (over the twelve slots above, 690
rounds against 1,132). It made two earlier rules of the search redundant, and they went: the
Illinois rule (an end kept twice had its slope halved) and the first trial step at three times
the last step kept (every search now starts at the full step).

The flat-price rule's growth by the step taken (``4 min(t, 1)``, not 4x whatever the step): on a
cold start of 80 EVs with the storage unit, a tight station limit and feeders at 30 % of the
fleet's power, 147 rounds; 4x the step size, 370. The two safeguards
of the method: a line search against the price box with the slope still negative stops there
(a station whose least load the fleet cannot take: 2 rounds, 61 without); where the Newton arc
does not descend (the Hessian's active set leaves it ascending after the box cuts it), Armijo's
search along it returns nothing at its first trial and the projected gradient's arc is taken (a
cold start with feeders at 20 % of the fleet's power: 8 rounds; without it the loop stops after
the first, unconverged).

Without node limits, once a step has had to be cut below half, the model step takes the EVs'
secants in the slots where they report no curvature (`newton.model_step`): one EV under a 1.5 kW
station with the storage unit and a DSO 1,000 times as costly (the storage far below its
reference) jumps from one end of the price box to the other, where the EV draws nothing or its
full power and the DSO sits at the station limit: it cycles until `max_iter` (2,000 rounds)
unconverged without them, and clears in 43 rounds with them.
"""

import numpy as np
import pytest

from evsim.app import run
from evsim.market import objective
from evsim.mechanisms.centralised import Centralised
from evsim.mechanisms.lagrangian_mpc import LagrangianMPC
from evsim.mechanisms.lagrangian_mpc.newton import flat_steps
from evsim.testing import cold_start_problem, next_slot, random_slot_problem, with_feeders


def _day_slots(*overrides: str):
    from hydra import compose, initialize_config_dir

    import evsim.config  # noqa: F401  (schemas and resolvers)
    from tests.conftest import CONF

    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="config", overrides=[*overrides, "output.figures=false", "output.progress=never"])
    return run(cfg, "unused", write=False).slots


@pytest.fixture(scope="module")
def storage_day_slots():
    """The slots frame of the day (about 10 s: the module's tests that use it are marked long)."""
    return _day_slots("scenario=workplace_day", "scenario.n_sessions=10000", "scenario.storage.enabled=true")


@pytest.mark.long
def test_every_slot_of_the_storage_day_clears(storage_day_slots):
    s = storage_day_slots
    assert len(s) == 96 and s["converged"].all()
    assert int(s["iterations"].max()) <= 100  # the loop's max_iter is 2000: no slot comes near it


@pytest.mark.slow
def test_the_model_steps_least_cosine_clears_the_warm_slot_at_100000_evs():
    pb = cold_start_problem(np.random.default_rng(0), 100_000, "tight", storage=True)
    d = LagrangianMPC().clear(pb)
    w = LagrangianMPC().clear(next_slot(pb, d))
    assert w.diagnostics.converged and w.diagnostics.iterations <= 5  # without the rule: 7


def test_entries_at_a_power_limit_take_their_secants_once_a_step_is_cut():
    pb = with_feeders(random_slot_problem(np.random.default_rng(55), 60, 48, storage=True, station_limit="binding"),
                      np.random.default_rng(2005), load_share=0.3)
    d = LagrangianMPC().clear(pb)
    assert d.diagnostics.converged and d.diagnostics.iterations <= 150  # on the derivatives: 217


def test_slots_with_no_curvature_take_the_evs_secants_in_the_model_step():
    pb = random_slot_problem(np.random.default_rng(0), 1, 12, storage=True, station_limit="tight")
    pb = pb.replace(a_c_per_kw2h=pb.a_c_per_kw2h * 1000)
    d, c = LagrangianMPC().clear(pb), Centralised().clear(pb)
    assert d.diagnostics.converged and d.diagnostics.iterations <= 100  # on the derivatives: 2,000, unconverged
    assert objective(pb, d.plan) == pytest.approx(objective(pb, c.plan), rel=1e-6)


def test_flat_prices_steps_adapt():
    pb = with_feeders(random_slot_problem(np.random.default_rng(53), 60, 48, storage=True, station_limit="binding"),
                      np.random.default_rng(2003), load_share=0.3)
    d = LagrangianMPC().clear(pb)
    assert d.diagnostics.converged and d.diagnostics.iterations <= 200  # with alpha fixed: 1,350


def test_a_node_implied_by_the_nodes_inside_it_keeps_its_price_at_zero():
    from benchmarks.node_limits import node_problem
    d = LagrangianMPC().clear(node_problem(0, 20, "tree", storage=False))
    assert d.diagnostics.converged and d.diagnostics.iterations <= 50  # with its price free: 92


def test_a_cold_start_at_the_station_limit_under_slack_nodes_takes_the_model_step():
    """The city's first slot (`scenario=city`: 23 EVs under 110 station and district limits,
    none binding; the flat initial price puts the DSO at its 60 MW limit): with no node priced
    or overloaded and the DSO at a limit in a slot it does not balance, `node_prices` takes
    `newton`'s model step, 3 rounds; the plain step crawls along the DSO's kink for 270."""
    from evsim.api import compose
    from evsim.app import make_world
    from evsim.config import validate
    from evsim.market import objective
    from evsim.mechanisms.centralised import Centralised

    world = make_world(validate(compose(["scenario=city"])))
    first = world.env.event()

    def hold_at_the_first_clearing(problem):
        first.succeed(problem)
        return world.env.event()  # the clock waits for it: never released

    world.before_clear = hold_at_the_first_clearing
    world.start()
    pb = world.env.run(until=first)
    assert pb.has_nodes and pb.nodes.n_nodes == 110 and pb.n_ev == 23
    d = LagrangianMPC().clear(pb)
    assert d.diagnostics.converged and d.diagnostics.iterations <= 10
    best = objective(pb, Centralised().clear(pb).plan)
    assert abs(objective(pb, d.plan) - best) <= 1e-6 * abs(best)


def _tight_storage_slot(seed: int):
    return random_slot_problem(np.random.default_rng(seed), 100, 48, storage=True, station_limit="tight",
                               partial_fraction=0.3, departure_risk=seed % 2 == 1)


def test_the_line_search_interpolates_on_the_duals_values_at_the_brackets_ends():
    d = LagrangianMPC().clear(cold_start_problem(np.random.default_rng(1), 200, "tight"))
    assert d.diagnostics.converged and d.diagnostics.iterations <= 50  # on regula falsi's point: 105


def test_the_model_steps_least_damping_bounds_a_tight_slots_rounds():
    d = LagrangianMPC().clear(_tight_storage_slot(10))
    assert d.diagnostics.converged and d.diagnostics.iterations <= 70  # damped only as the Newton step: 93


def test_flat_steps_grow_by_the_step_taken_not_by_their_size():
    pb = with_feeders(cold_start_problem(np.random.default_rng(11), 80, "tight", storage=True),
                      np.random.default_rng(1011), load_share=0.3)
    d = LagrangianMPC(max_iter=300).clear(pb)
    assert d.diagnostics.converged and d.diagnostics.iterations <= 250  # 4x whatever the step: 370


def test_the_line_search_stops_at_the_price_box():
    """The DSO must deliver 90 kW at every price, which five EVs cannot take: the prices fall to the
    box's floor and the slot cannot clear; the search ends there, not after 60 probes."""
    pb = random_slot_problem(np.random.default_rng(0), 5, 8, storage=False)
    pb = pb.replace(p_l_max_kw=np.full(8, 100.0), p_l_min_kw=np.full(8, 90.0))
    d = LagrangianMPC(max_iter=300).clear(pb)
    assert not d.diagnostics.converged and d.diagnostics.iterations <= 5  # without the stop: 61


def test_a_newton_arc_that_does_not_descend_gives_way_to_the_projected_gradient():
    pb = with_feeders(cold_start_problem(np.random.default_rng(5), 30, "loose", horizon=24),
                      np.random.default_rng(1005), load_share=0.2)
    d = LagrangianMPC(max_iter=300).clear(pb)
    assert d.diagnostics.converged and d.diagnostics.iterations <= 20  # without the retry: 1 round, unconverged


def test_flat_steps_grow_by_the_step_taken_and_come_back_by_a_quarter():
    alpha = np.array([1.0, 1.0, 1.0, 2.0])
    flat = np.array([True, True, False, True])
    same = np.array([True, False, True, True])
    # a full step (or a stretched one): 4x; an overshoot: a quarter; a curved price: unchanged
    assert flat_steps(alpha, flat, same, 1.0, 0.0, 100.0).tolist() == [4.0, 0.25, 1.0, 8.0]
    assert flat_steps(alpha, flat, same, 3.0, 0.0, 100.0).tolist() == [4.0, 0.25, 1.0, 8.0]
    # a step cut to a tenth: 4x the step taken, 0.4 alpha
    assert flat_steps(alpha, flat, same, 0.1, 0.0, 100.0) == pytest.approx([0.4, 0.25, 1.0, 0.8])
    # within [1e-12, hi - lo]
    assert flat_steps(alpha, flat, same, 1.0, 0.0, 5.0).tolist() == [4.0, 0.25, 1.0, 5.0]
    assert flat_steps(np.full(4, 1e-12), flat, ~same, 1.0, 0.0, 5.0).min() == 1e-12
