# A week of the JPL garage whose station limit binds (ACN-Data, from Monday 2019-06-24), each session
# taking the energy it really took (its driver's request is what the market is told): the
# value-of-information study's default world; any key of acn_jpl can be overridden as there.
defaults:
  - acn_jpl
  - _self_

date: "2019-06-24"
n_days: 7
request: delivered   # what a session takes; the market is told the claimed request (information=announced)
