# Real sessions of the NASA JPL ACN garage (ACN-Data, bundled May-Aug 2019).
defaults:
  - /scenario_schema/acn@_here_   # the keys of this source and their types (evsim.scenario)
  - _self_

name: acn_jpl
path: null            # null: the bundled file; or any ACN-Data export with the same columns
date: "2019-07-01"
n_days: 1
duration_h: ${evsim_mul:24,${.n_days}}
start_hour: 0
timezone: US/Pacific
dt_h: 0.25
n_plugs: null         # null: the site's real number of plugs (distinct station_id)
ev:
  p_max_kw: 6.6
  eta: 1.0
  w: 1.0             # the paper's 10 spreads charging: these drivers value energy (pi) and time
  time_preference_c_per_kwh_h: 9.0   # [c/kWh per h]; w and this: the best on held-out weeks (docs/departures.md)
evse:
  voltage_v: 208.0    # the ACN sites' chargers are on 208 V (scenario.evse.pilot=deadband|steps uses it)
dso:
  a_c_per_kw2h: 0.06
  b_c_per_kwh: 0.9
  p_l_max_kw: 150.0
storage:
  enabled: false
