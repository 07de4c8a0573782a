# The paper's Lagrangian dual-decomposition MPC with real-time prices (docs/mechanisms.md).
_target_: evsim.mechanisms.lagrangian_mpc.LagrangianMPC
price_rule: newton        # newton (default): dual Newton | bb: Barzilai-Borwein | fixed: paper gradient step
step_size: 0.01           # gamma of the fixed rule [(c/kWh)/kW]
tol_kw: 0.001             # stop when max |P_l - sum p| <= tol_kw ...
gap_tol_rel: 1.0e-7       # ... and sum |lambda (P_l - sum p)| <= gap_tol_rel x |welfare|
max_iter: 2000            # price rounds per slot at most
warm_start: shift         # shift: previous price vector shifted one slot | paper: all = previous price
price_floor_c_per_kwh: auto  # auto: 0 for fixed (the paper's projection), none otherwise | a number | null
bb_memory: 10             # non-monotone line-search memory of the bb rule
record_iterations: true   # write iterations.parquet
cold_start: flat          # no previous slot: flat (the initial price) | spread (DSO marginal cost of evenly spread requests)
