"""A city's charging network (``network=city``): public stations under district transformers,
one market over all of it.

The root is the city's supply (the scenario's station limit, the DSO's connection). Below it
``districts`` transformers, each rated at ``district_overbooking`` times an equal share of the
supply (above 1 the districts together could draw more than the supply: the root binds when
the whole city is busy, a district when its own load is above its share). Below each district
``stations_per_district`` stations, each with its own feeder rated at ``station_overbooking``
times an equal share of its district's rating, and EVSEs in four sizes in turn (0.4, 0.8, 1.2
and 1.6 times ``evses_per_station``): sessions are placed on EVSEs uniformly, so a large station
draws about four times a small one's load on a feeder of the same rating, and binds first.
evsim's assumption of a city's layout, not a published one (there is none to cite).
"""

from __future__ import annotations

from evsim.errors import ConfigError
from evsim.network import Network, linear_network

__all__ = ["SIZES", "city"]

SIZES = (0.4, 0.8, 1.2, 1.6)  # the stations' EVSEs in turn, times evses_per_station (mean 1)
SOURCE = "evsim's assumption of a city's layout (evsim.network.city)"


def _count(value, key: str) -> int:
    if isinstance(value, bool) or not float(value).is_integer() or not value >= 1:
        raise ConfigError(f"network.site_options.{key}={value!r} is invalid: a whole number >= 1")
    return int(value)


def city(station_limit_kw: float, districts: float = 10, stations_per_district: float = 10,
         evses_per_station: float = 20, district_overbooking: float = 1.25,
         station_overbooking: float = 1.3) -> Network:
    """The city network under a supply of ``station_limit_kw`` (see the module docstring)."""
    n_d, n_s = _count(districts, "districts"), _count(stations_per_district, "stations_per_district")
    n_e = _count(evses_per_station, "evses_per_station")
    for value, key in ((district_overbooking, "district_overbooking"), (station_overbooking, "station_overbooking")):
        if not value > 0:
            raise ConfigError(f"network.site_options.{key}={value!r} is invalid: must be > 0 "
                              "(a factor on an equal share)")
    district_kw = float(district_overbooking) * station_limit_kw / n_d
    station_kw = float(station_overbooking) * district_kw / n_s
    constraints, evse_ids = [], []
    for d in range(n_d):
        district = f"d{d + 1:02d}"
        stations = []
        for s in range(n_s):
            station = f"{district}-s{s + 1:02d}"
            size = max(1, round(SIZES[(d * n_s + s) % len(SIZES)] * n_e))
            stations.append((station, [f"{station}-{j + 1:03d}" for j in range(size)]))
        under = [e for _, ids in stations for e in ids]
        evse_ids += under
        constraints.append((district, "grid", district_kw, dict.fromkeys(under, 1.0)))
        constraints += [(station, district, station_kw, dict.fromkeys(ids, 1.0)) for station, ids in stations]
    return linear_network("city", "grid", constraints, evse_ids, named=False, source=SOURCE)
