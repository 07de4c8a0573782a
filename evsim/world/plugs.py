"""Time and plugs of the SimPy world: events that fire in a fixed phase of their instant, and
the station's plugs with the queue of EVs waiting for one."""

from __future__ import annotations

import simpy
from simpy.events import Event, EventPriority

from evsim.errors import ProblemError

__all__ = ["PHASE_ARRIVE", "PHASE_DEPART", "PHASE_MARKET", "PhaseTimeout", "Plugs"]

# events of one instant run in this order: departures, arrivals, the market clock
PHASE_DEPART, PHASE_ARRIVE, PHASE_MARKET = 0, 1, 2


class PhaseTimeout(Event):
    """A timeout that fires in a given phase among the events of the same instant."""

    def __init__(self, env: simpy.Environment, delay: int, phase: int):
        if delay < 0:
            raise ProblemError(f"negative delay {delay}")
        super().__init__(env)
        self._ok = True
        self._value = None
        env.schedule(self, EventPriority(phase), delay)


class Plugs:
    """The station's plugs: how many are free, and the EVs waiting for one in order of arrival
    (``scenario.on_plugs_full=queue``)."""

    def __init__(self, n_plugs: int):
        self.free = int(n_plugs)
        self._waiting: dict[int, None] = {}  # insertion-ordered: first come, first plugged

    def take(self) -> bool:
        """Take a free plug, if there is one."""
        if self.free > 0:
            self.free -= 1
            return True
        return False

    def wait(self, i: int) -> None:
        self._waiting[i] = None

    def stop_waiting(self, i: int) -> None:
        """EV ``i`` leaves without having been plugged in."""
        del self._waiting[i]

    def release(self) -> list[int]:
        """A plug is freed: the EVs that get one now, first come first."""
        self.free += 1
        plugged = []
        while self._waiting and self.free > 0:
            i = next(iter(self._waiting))
            del self._waiting[i]
            self.free -= 1
            plugged.append(i)
        return plugged
