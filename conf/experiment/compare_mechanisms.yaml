# @package _global_
# Mechanisms x seeds on a workplace day of 200 sessions, or on any scenario (a multirun):
#   python -m evsim +experiment=compare_mechanisms [scenario=acn_jpl] [hydra/launcher=joblib]
#   python -m evsim.analysis multirun/<date>/<time>
defaults:
  - override /scenario: workplace_day

output:
  figures: false

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      mechanism: uncontrolled,lagrangian_mpc,centralised
      seed: 0,1,2
