# One planner with full information solves each slot problem exactly.
_target_: evsim.mechanisms.centralised.Centralised
solver: ipm        # ipm: structured interior point (SQP + PIQP where it does not apply); sqp: SQP + PIQP only; or package.module.function of your own
tol: 1.0e-9        # ipm: residual and complementarity tolerance; sqp: stop when the step in p is below tol * (1 + max |z|) [kW]
max_iter: 50       # SQP steps at most
eps_abs: 1.0e-9    # PIQP tolerances (sqp)
eps_rel: 1.0e-10
