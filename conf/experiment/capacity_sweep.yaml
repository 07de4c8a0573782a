# @package _global_
# The ACN algorithm comparison's capacity sweep (docs/capacity_sweep.md): a month of the Caltech
# garage on its three-phase network, the transformer's capacity swept, every mechanism with the
# announced and with the real departures:
#   python -m evsim +experiment=capacity_sweep [experiment.capacities_kw=[20,40]] [scenario.path=FILE]
# Each session takes the energy it really took and the market is told it (as in the published
# comparison, whose requests are the energy delivered). 15-minute slots: the published comparison's
# 5-minute periods are scenario.dt_h=0.08333333333333333, slower (docs/capacity_sweep.md says how much).
defaults:
  - override /scenario: acn_caltech
  - override /network: acn_caltech
  - override /information: actual_requests

scenario:
  date: "2019-07-01"
  n_days: 31
  dt_h: 0.25
  request: delivered

experiment:
  _target_: evsim.studies.capacity_sweep.run   # studies/capacity_sweep.py
  docs_dir: null                 # null: the run dir only; `make docs` passes docs
  capacity_key: network.site_options.transformer_kw   # the limit swept (scenario.dso.p_l_max_kw on network=single)
  capacities_kw: [10, 25, 40, 55, 70, 85, 100, 115]   # every third capacity of the published sweep (10-125 kW by 5)
  mechanisms: [offline_optimal, lagrangian_mpc, centralised, llf, edf, round_robin, uncontrolled]
  departure_info: [announced, actual]   # scenario.departure_info of each run
  clairvoyant: [lagrangian_mpc]  # also run told what offline_optimal knows, with its objective (departure_info clairvoyant)
  n_jobs: null                   # runs at a time (null: one a core)
  # the published comparison (ACN-Sim, caltech-netlab/acnportal-experiments; Caltech, March 2019, 5-minute
  # periods, three-phase, departures known to the planners): % of the requested energy, means over its sweep
  anchor: {offline_optimal: 95.26, mpc: 95.06, llf: 93.21, edf: 93.10, round_robin: 92.29}

output:
  figures: false
