"""The price loop's special-case rules on the case that needs each (`evsim.mechanisms.lagrangian_mpc`).

A workplace day of 10,000 sessions with the storage unit: its slots 3-6 and 48-50 are where two
rules of `newton.model_direction` / `newton.newton` decide whether the slot clears. Measured on
this day (rounds a slot, with the rule / without it):

- the model step's least cosine with -r (`_MODEL_COSINE`): slots 3-6 clear in 1-6 rounds; without
  it the DSO's clearing step at right angles to the imbalance (solver noise) is taken, and they
  stop at `max_iter` (2000 rounds) unconverged;
- the stall rule (`_STALL`, `_STALL_STEP_C_PER_KWH`: a model step that moved no price and left the
  imbalance where it was is followed by the plain Newton step): slots 48 and 50 clear in 5 rounds;
  without it in 15.

And the one flat-price rule (`newton.flat_steps`, used by both loops): a slot with feeders and the
storage unit whose prices with no curvature keep their first gradient step clears in 1,250 rounds,
in 75 with the steps adapted.
"""

import numpy as np
import pytest

from evsim.app import run
from evsim.mechanisms.lagrangian_mpc import LagrangianMPC
from evsim.mechanisms.lagrangian_mpc.newton import flat_steps
from evsim.testing import random_slot_problem, with_feeders


@pytest.fixture(scope="module")
def storage_day_slots():
    """The slots frame of the day (about 10 s: the module's tests that use it are marked long)."""
    from hydra import compose, initialize_config_dir

    import evsim.config  # noqa: F401  (schemas and resolvers)
    from tests.conftest import CONF

    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="config", overrides=[
            "scenario=workplace_day", "scenario.n_sessions=10000", "scenario.storage.enabled=true",
            "output.figures=false", "output.progress=never"])
    return run(cfg, "unused", write=False).slots


@pytest.mark.long
def test_every_slot_of_the_storage_day_clears(storage_day_slots):
    s = storage_day_slots
    assert len(s) == 96 and s["converged"].all()
    assert int(s["iterations"].max()) <= 100  # the loop's max_iter is 2000: no slot comes near it


@pytest.mark.long
def test_the_model_steps_least_cosine_clears_the_early_slots(storage_day_slots):
    rounds = storage_day_slots["iterations"].to_numpy()
    assert rounds[3:7].max() <= 20, rounds[3:7]  # without the rule: 2000 each, unconverged


@pytest.mark.long
def test_the_stall_rule_takes_the_plain_step(storage_day_slots):
    rounds = storage_day_slots["iterations"].to_numpy()
    assert max(rounds[48], rounds[50]) <= 10, rounds[46:52]  # without the rule: 15 each


def test_flat_prices_steps_adapt():
    pb = with_feeders(random_slot_problem(np.random.default_rng(53), 60, 48, storage=True, station_limit="binding"),
                      np.random.default_rng(2003), load_share=0.3)
    d = LagrangianMPC().clear(pb)
    assert d.diagnostics.converged and d.diagnostics.iterations <= 200  # with alpha fixed: 1,250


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
