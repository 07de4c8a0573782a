# @package _global_
# What information is worth to an online mechanism (docs/value_of_information.md): the composed
# mechanism on the composed scenario with the market's information, with each piece of what no
# online market knows revealed to its planner, and offline_optimal:
#   python -m evsim +experiment=value_of_information [mechanism=llf] [scenario=acn_caltech scenario.date=...]
# The default world (scenario=acn_jpl_week): a JPL week whose station limit binds, each session taking
# the energy it really took while the market is told what its driver asked for.
defaults:
  - override /scenario: acn_jpl_week

experiment:
  _target_: evsim.studies.value_of_information.run   # studies/value_of_information.py
  docs_dir: null                 # null: the run dir only; `make docs` passes docs
  augmentation_tol: 0.01         # resource augmentation: the station-limit factor bisected to this share
  augmentation_max_factor: 2.0   # ... up to this factor

output:
  figures: false
