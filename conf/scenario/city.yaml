# A city's public charging for a day (docs/scenarios.md): 100,000 sessions from the ElaadNL
# statistics of public chargers, one market over the city's stations and district transformers
# (network=city, chosen by this scenario).
defaults:
  - /scenario_schema/elaad@_here_   # the keys of this source and their types (evsim.scenario)
  - override /network@_global_.network: city
  - _self_

name: city
profile: public
dt_h: 0.25
duration_h: 24
start_hour: 0
n_sessions: 100000
n_plugs: null
ev:
  p_max_kw: 11.0
  p_max_choices_kw: [3.7, 7.4, 11.0, 22.0]
  p_max_weights: [0.15, 0.45, 0.3, 0.1]
  eta: 1.0
  w: 10.0
  battery_capacity_weights: [0.1, 0.25, 0.35, 0.2, 0.1]   # for battery_capacity_choices_kwh [24, 40, 60, 75, 100]
dso:
  a_c_per_kw2h: null            # scaled with the supply: marginal cost at the limit 12.9 c/kWh, as the paper's
  b_c_per_kwh: 0.9
  p_l_max_kw: null
  p_l_max_kw_per_session: 0.6   # the city's supply = 0.6 kW x sessions of the day: it binds at the day's peak
storage:
  enabled: false
