# the announced model with the sessions still to come planned from the start of the horizon, each
# from the slot boundary it will join at (evsim.information.Revealed): a clairvoyant online planner;
# the value-of-information study's `known_arrivals`
defaults:
  - announced
  - _self_

_target_: evsim.information.Revealed
reveal: [arrivals]     # departures | requests | arrivals, any of them
