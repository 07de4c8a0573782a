# A 24 h workplace day from the ElaadNL statistics: arrivals per quarter hour, connection
# times and energy per session by inverse transform; a mix of charger powers.
defaults:
  - /scenario_schema/elaad@_here_   # the keys of this source and their types (evsim.scenario)
  - _self_

name: workplace_day
profile: workplace
dt_h: 0.25
duration_h: 24
start_hour: 0
n_sessions: 200
n_plugs: null
ev:
  p_max_kw: 11.0
  p_max_choices_kw: [3.7, 7.4, 11.0, 22.0]
  p_max_weights: [0.15, 0.45, 0.3, 0.1]
  eta: 1.0
  w: 10.0
  # with battery=taper (scenario.ev.battery): capacities drawn from these weights (evsim's assumption
  # of a mix of small, mid-size and large EVs; the data give none), arrival state of charge from the request
  battery_capacity_weights: [0.1, 0.25, 0.35, 0.2, 0.1]   # for battery_capacity_choices_kwh [24, 40, 60, 75, 100]
dso:
  a_c_per_kw2h: null            # scaled with the station: marginal cost at the limit 12.9 c/kWh, as the paper's
  b_c_per_kwh: 0.9
  p_l_max_kw: null
  p_l_max_kw_per_session: 2.0   # station limit = 2 kW x sessions of the day
storage:
  enabled: false
