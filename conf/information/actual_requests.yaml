# the announced model with the energy each session really takes revealed as its request
# (evsim.information.Revealed; differs from the announced one where scenario.request=delivered or a
# trace's announced_kwh column); the value-of-information study's `actual_requests`
defaults:
  - announced
  - _self_

_target_: evsim.information.Revealed
reveal: [requests]     # departures | requests | arrivals, any of them
