# A transformer (the station limit, scenario.dso.p_l_max_kw) over three feeders of 40 EVSEs
# each. Generated sessions are placed on an EVSE drawn uniformly, so each feeder carries about a
# third of the fleet; the feeders are rated at 25, 35 and 40 % of the station limit. On
# workplace_day (station limit 2 kW per session) feeder_a binds at the morning peak while the
# transformer, at about 83 % of its limit then, does not.
name: feeders
root: transformer
source: evsim's configuration (conf/network/feeders.yaml)
nodes:
  - {name: feeder_a, limit_share: 0.25, evses: 40}
  - {name: feeder_b, limit_share: 0.35, evses: 40}
  - {name: feeder_c, limit_share: 0.40, evses: 40}
