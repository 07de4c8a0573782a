# A policy as a mechanism (docs/gym.md): a callable obs -> action, an object to import
# (package.module:name, a class instantiated without arguments) or a saved Stable-Baselines3 model (.zip)
_target_: evsim.gym.policy.PolicyMechanism
policy: evsim.gym.policy:MechanismPrices   # default: the expert, lagrangian_mpc's prices answered by the agents
action: prices                 # prices | price_offset | setpoints (evsim.gym.actions)
price_slots: full              # prices: full (a price per slot of the horizon) | next (one price)
horizon_h: 24.0                # the price horizon shown and priced [h], at most the run
per_ev: false                  # the observation with the per-EV table
max_evs: null                  # the per-EV rows and setpoints (null: the most EVs plugged in at once)
price_range_c_per_kwh: null    # the prices action's bounds (null: [-pi, pi])
max_offset_c_per_kwh: 20.0     # the price_offset action's bound
sb3_algorithm: PPO             # the Stable-Baselines3 class of a saved model
market: evsim.mechanisms.lagrangian_mpc.LagrangianMPC   # the mechanism whose prices price_offset shifts
