# @package _global_
# Storage size x penalty weight rho on the paper scenario (a multirun).
#   python -m evsim +experiment=storage_sensitivity
defaults:
  - override /scenario: paper

output:
  figures: false

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      scenario.storage.capacity_kwh: 100,200,400
      scenario.storage.rho: 0.4,4.0
      seed: 0,1
