# the announced model with each session's real departure revealed to the planner (evsim.information.Revealed):
# no departure risk, no overstay; the value-of-information study's `actual_departures`
defaults:
  - announced
  - _self_

_target_: evsim.information.Revealed
reveal: [departures]   # departures | requests (the energy each session really takes) | arrivals, any of them
