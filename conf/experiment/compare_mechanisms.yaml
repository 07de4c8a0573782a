# @package _global_
# Mechanisms x seeds on a workplace day (a multirun):
#   python -m evsim +experiment=compare_mechanisms [hydra/launcher=joblib]
#   python -m evsim.analysis multirun/<date>/<time>
defaults:
  - override /scenario: workplace_day

scenario:
  n_sessions: 200

output:
  figures: false

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      mechanism: uncontrolled,lagrangian_mpc,centralised
      seed: 0,1,2
