# @package _global_
# Storage size x penalty rate rho on the paper scenario (a multirun); the storage starts at, and
# is held towards, half its capacity, so that a larger unit can move more both ways.
#   python -m evsim +experiment=storage_sensitivity
#   python -m evsim.analysis multirun/<date>/<time>   (peak grid power, storage throughput, prices)
defaults:
  - override /scenario: paper

scenario:
  storage:
    x0_kwh: ${evsim_mul:0.5,${.capacity_kwh}}
    x_ref_kwh: ${evsim_mul:0.5,${.capacity_kwh}}

output:
  figures: false

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      scenario.storage.capacity_kwh: 25,50,100,200
      scenario.storage.rho: 0.04,0.4,4.0
      seed: 0,1
