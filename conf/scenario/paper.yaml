# The paper's base case (Table "Load Area Simulation Scenario 3"): 20 EVs, 12 h in 48 slots
# of 15 min, p in [0, 22] kW, w = 10, C = 0.06 g^2 + 0.9 g, P_l_max = 100 kW, storage +-100 kW,
# x0 = x_ref = 100 kWh. Arrival, dwell and request distributions are evsim's (the paper gives none).
# The paper writes its weights per slot of 15 min; evsim's are rates per hour (docs/formulation.md):
# its storage weight rho = 1 per slot is 4 c/(kWh^2 h). Its terminal condition e(t_f) = 0 is hard:
# a large value of unmet energy (1000 c/kWh) stands for it.
defaults:
  - /scenario_schema/paper@_here_   # the keys of this source and their types (evsim.scenario)
  - _self_

name: paper
dt_h: 0.25
duration_h: 12
start_hour: 7
n_sessions: 20
n_plugs: null
arrival_window_h: [0.0, 6.0]
dwell_h: [2.0, 6.0]
energy_kwh: [10.0, 30.0]
ev:
  p_max_kw: 22.0
  p_min_kw: 0.0
  eta: 1.0
  w: 10.0
  # with battery=taper (scenario.ev.battery): capacities drawn from these weights (evsim's assumption
  # of a mix of small, mid-size and large EVs; the data give none), arrival state of charge from the request
  battery_capacity_weights: [0.1, 0.25, 0.35, 0.2, 0.1]   # for battery_capacity_choices_kwh [24, 40, 60, 75, 100]
  pi_c_per_kwh: 1000.0
  time_preference_c_per_kwh_h: 0.0   # the paper's drivers are indifferent to when they charge
dso:
  a_c_per_kw2h: 0.06
  b_c_per_kwh: 0.9
  p_l_min_kw: 0.0
  p_l_max_kw: 100.0
storage:
  enabled: true
  capacity_kwh: 200.0
  x0_kwh: 100.0
  x_ref_kwh: 100.0
  p_min_kw: -100.0
  p_max_kw: 100.0
  delta: 1.0
  rho: 4.0             # the paper's rho = 1 per 15-min slot
