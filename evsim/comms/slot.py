"""One slot's negotiation in simulated time, as the results record it (`evsim.comms`)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["BYTES_PER_FLOAT", "NO_NEGOTIATION", "CommsSlot", "comms_columns"]

BYTES_PER_FLOAT = 8  # a message's payload: its floats (the mechanism's count), 8 bytes each, no headers


@dataclass(frozen=True, slots=True)
class CommsSlot:
    """One slot's negotiation in simulated time.

    Parameters
    ----------
    clear_ms : simulated time from the opening to the end of the negotiation (its agreement, the
        aggregator giving up, or the deadline) [ms]
    exchanges : exchanges the aggregator started
    messages_sent, messages_lost, messages_retried : messages sent (every attempt, both ways), lost,
        and sent again after a timeout
    payload_bytes : the messages' payload, ``BYTES_PER_FLOAT`` a float
    deadline_met : the negotiation ended before its deadline
    fallback : what the world applied instead of an agreed decision: ``""`` (none),
        ``last_iterate``, ``previous_plan`` or ``nothing`` (no plan to shift: every EV draws 0)
    """

    clear_ms: float
    exchanges: int
    messages_sent: int
    messages_lost: int
    messages_retried: int
    payload_bytes: int
    deadline_met: bool
    fallback: str


# a slot the world cleared without a negotiation's record (its mechanism failed inside it: the
# world's fallback, counted in the slots' ``fallback``)
NO_NEGOTIATION = CommsSlot(clear_ms=math.nan, exchanges=0, messages_sent=0, messages_lost=0, messages_retried=0,
                           payload_bytes=0, deadline_met=True, fallback="")


def comms_columns(slots: Sequence[CommsSlot]) -> dict[str, np.ndarray]:
    """The slots' columns of ``slots.parquet``: each field of `CommsSlot` (``fallback`` as
    ``comms_fallback``)."""
    out = {}
    for f in dataclasses.fields(CommsSlot):
        values = [getattr(s, f.name) for s in slots]
        kind = {"float": float, "int": np.int64, "bool": bool, "str": object}[str(f.type)]
        out["comms_fallback" if f.name == "fallback" else f.name] = np.array(values, dtype=kind)
    return out
