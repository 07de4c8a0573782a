# A CSV trace of your own: columns arrival, departure, energy_kwh (+ optional session_id,
# announced_departure, p_max_kw). Times: minutes from the start, or ISO 8601 timestamps.
#   python -m evsim scenario=trace scenario.path=my_sessions.csv scenario.duration_h=24
defaults:
  - /scenario_schema/trace@_here_   # the keys of this source and their types (evsim.scenario)
  - _self_

name: trace
path: ???
date: null
dt_h: 0.25
duration_h: 24
start_hour: 0
timezone: UTC
n_plugs: null
ev:
  p_max_kw: 11.0
  eta: 1.0
  w: 10.0
dso:
  a_c_per_kw2h: 0.06
  b_c_per_kwh: 0.9
  p_l_max_kw: 100.0
storage:
  enabled: false
