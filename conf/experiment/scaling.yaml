# @package _global_
# Fleet sizes x mechanisms on a workplace day (a multirun): how time and outcomes scale.
#   python -m evsim +experiment=scaling
defaults:
  - override /scenario: workplace_day

output:
  figures: false

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      scenario.n_sessions: 100,300,1000
      mechanism: uncontrolled,lagrangian_mpc
      seed: 0
