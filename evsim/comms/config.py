"""The schema of ``comms`` (conf/comms/ has the presets; `evsim.config.validate` checks its values)."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

__all__ = ["Clock", "CommsConfig", "ComputeTime", "LatencyModel", "OnDeadline", "UpdateMode"]


class Clock(StrEnum):
    """``comms.clock`` (the values: `CommsConfig.clock`'s docstring)."""

    instant = "instant"
    simulated = "simulated"


class LatencyModel(StrEnum):
    """``comms.latency`` (the values: `CommsConfig.latency`'s docstring)."""

    fixed = "fixed"
    lognormal = "lognormal"


class UpdateMode(StrEnum):
    """``comms.update_mode`` (the values: `CommsConfig.update_mode`'s docstring)."""

    synchronous = "synchronous"
    asynchronous = "asynchronous"


class OnDeadline(StrEnum):
    """``comms.on_deadline`` (the values: `CommsConfig.on_deadline`'s docstring)."""

    last_iterate = "last_iterate"
    previous_plan = "previous_plan"


class ComputeTime(StrEnum):
    """``comms.compute`` (the values: `CommsConfig.compute`'s docstring)."""

    model = "model"
    measured = "measured"


@dataclass
class CommsConfig:
    """How the agents talk in simulated time (``comms.*``, `evsim.comms`; docs/comms.md)."""

    name: str = "ideal"
    """the preset's name."""
    clock: Clock = Clock.instant
    """`instant`: every exchange answered at once and nothing lost (the mechanism's ``clear`` as it
    is; the keys below are not used); `simulated`: each message delivered on the negotiation's
    clock, with the latency, loss, compute times and deadline below."""
    latency: LatencyModel = LatencyModel.fixed
    """the one-way delay of a message: `fixed`, ``latency_ms`` each; `lognormal`, median
    ``latency_ms`` and shape ``latency_sigma`` (heavy-tailed), drawn for every message."""
    latency_ms: float = 0.0
    """>= 0 [ms]: the one-way delay (``fixed``) or its median (``lognormal``)."""
    latency_sigma: float = 0.5
    """>= 0: the lognormal's shape, the standard deviation of the delay's logarithm (1.0: the 99th
    percentile about 10x the median)."""
    loss: float = 0.0
    """in [0, 1]: each message is lost with this probability, independently of the others."""
    ev_compute_ms: float = 0.0
    """>= 0 [ms]: an EV agent's time to answer a message (``compute=model``)."""
    dso_compute_ms: float = 0.0
    """>= 0 [ms]: the DSO's time to answer a message (``compute=model``)."""
    aggregator_compute_ms: float = 0.0
    """>= 0 [ms]: the aggregator's time to compute each message it sends (``compute=model``); a
    mechanism that does not negotiate (centralised, llf, ...) is charged it once, for its solve."""
    compute: ComputeTime = ComputeTime.model
    """`model`: the compute times above (reproducible); `measured`: the aggregator's measured wall
    time before each message, the agents' answers included (a run is then not reproducible to the
    microsecond, and a slot may meet its deadline on one machine and miss it on another)."""
    deadline_s: float = 60.0
    """> 0 [s]: the time the negotiation has, from its opening on the state at the slot's start
    (as if it were held that long before the slot, on a state known that far ahead); at most the
    slot's length."""
    timeout_ms: float = 1000.0
    """> 0 [ms]: synchronous: a reply not in this long after its message is asked for again;
    asynchronous: the longest the aggregator waits for a quorum."""
    retries: int = 3
    """>= 0: synchronous: how many times a message is sent again before the negotiation gives up
    (the slot then falls back as at a missed deadline)."""
    update_mode: UpdateMode = UpdateMode.synchronous
    """`synchronous`: the aggregator waits for every reply (or gives up); `asynchronous`: it steps
    the prices once a quorum of the agents answered its last broadcast, each agent counting with
    its latest reply (the projected gradient, `evsim.mechanisms.lagrangian_mpc.asynchronous`)."""
    quorum: float = 0.5
    """in (0, 1]: asynchronous: the share of the agents whose replies to the last broadcast the
    aggregator waits for (or for ``timeout_ms``)."""
    on_deadline: OnDeadline = OnDeadline.last_iterate
    """what the world applies when the negotiation has not agreed by its deadline (or gave up):
    `last_iterate`, the aggregator's last accepted prices and the EVs' answers to them (the
    world's enforcement keeps the station and node limits; a negotiation with no iterate yet takes
    the previous plan); `previous_plan`, the last slot's plan shifted by one slot (an EV not in
    it draws nothing)."""
