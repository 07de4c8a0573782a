"""What a run counts as it goes: the world's corrections of the mechanisms' decisions and what
the information model re-estimated."""

from __future__ import annotations

from dataclasses import dataclass, fields

__all__ = ["RunCounts"]


@dataclass
class RunCounts:
    """The counters of a run. Integer counts go to ``summary.counts``, energy amounts [kWh] to
    summary keys of their own; every field is in every summary, zero where it never happened."""

    setpoints_clipped_to_power_limits: int = 0  # EV setpoints outside [0, p_max] (each one)
    slots_station_limit_enforced_by_world: int = 0  # the decision overdrew the station: scaled down
    slots_node_limit_enforced_by_world: int = 0  # ... a node of the network
    setpoints_rounded_down_by_pilot: int = 0  # setpoints rounded down to an EVSE's pilot steps
    storage_setpoints_clipped: int = 0  # storage setpoints outside its power or energy limits
    storage_reduced_after_early_departures: int = 0  # else the station would have exported
    slots_price_set_to_marginal_cost: int = 0  # the station drew nothing (any price clears)
    overstay_reestimates: int = 0  # departures re-estimated for EVs past their announcement
    pilot_rounding_kwh: float = 0.0  # the energy the pilot's rounding cost, were the EVs there all slot
    battery_curve_shortfall_kwh: float = 0.0  # what the batteries' curves refused of the setpoints

    def counts(self) -> dict[str, int]:
        """The integer counts, by name."""
        return {f.name: int(getattr(self, f.name)) for f in fields(self) if f.type == "int"}

    def amounts_kwh(self) -> dict[str, float]:
        """The energy amounts [kWh], by name."""
        return {f.name: float(getattr(self, f.name)) for f in fields(self) if f.type == "float"}
