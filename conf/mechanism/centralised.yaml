# One planner with full information solves each slot problem exactly (SQP + PIQP).
_target_: mechanisms.centralised.Centralised
tol: 1.0e-9        # SQP stops when the step in p is below tol * (1 + max |z|) [kW]
max_iter: 50       # SQP steps at most
eps_abs: 1.0e-9    # PIQP tolerances
eps_rel: 1.0e-10
