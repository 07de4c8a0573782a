"""A structure-exploiting primal-dual interior-point method for the welfare problem.

Same problem as `evsim.solvers.sqp` (its module docstring has the formulation), solved
directly with the exact log utility instead of by SQP over a generic sparse QP solver. Each
Newton step of the barrier problem is reduced, without approximation, to one ``H x H``
symmetric positive-definite system in the balance multipliers (the prices):

- each EV entry ``p_i,tau`` has a diagonal Hessian ``D = w / (1 + p)^2`` + its bound barriers;
- each EV's energy row couples its own entries only, so its multiplier ``nu_i`` is eliminated
  in closed form (a diagonal-plus-rank-one block per EV);
- the DSO and storage variables (``P_l``, ``P_s``, ``2H`` at most) form one small dense block.

The price system is ``S = diag(sum_i 1/D_i) - sum_i v_i v_i' / beta_i + [K2^-1]_ll`` with
``v_i = c_i / D_i``; it costs one ``(n x H)' (n x H)`` product and a few passes over the
``n x H`` array per step, so a step at 1,000 EVs and H = 96 takes about 10 ms, where PIQP's
sparse factorisation of the same KKT system alone takes about 17. Steps follow Mehrotra's
centring rule (an affine predictor sets the barrier target; the factorisations are reused) with
fraction-to-boundary step lengths; the DSO's inequality rows carry slacks, so the start need
not be feasible.

The solution is exact to the tolerances below; `evsim.solvers.central.solve_welfare` falls back
to the SQP path when this method reports that it cannot be applied (an EV whose power is fixed
while it still has freedom in its request) or did not converge. With storage the state-of-charge
rows are often degenerate at the optimum (several active at once, their slacks far below the
rounding level of ``G z2 - h``); the DSO block is therefore factorised on its unit-diagonal
scaling and solved with one step of iterative refinement (without it more than half of 40 random storage
problems stalled on their dual residual; with it all 40 converge).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import LinAlgError, cho_factor, cho_solve

from evsim.formulation import marginal_cost, storage_qp_blocks
from evsim.solvers.problem import MethodNotApplicable, SolveOptions, WelfareProblem, WelfareSolution

__all__ = ["IpmNotApplicable", "solve", "solve_welfare_ipm"]

_FRACTION = 0.995  # fraction-to-boundary factor
_SPD_RIDGE = 1e-14  # added to the unit diagonal of a scaled SPD matrix before its Cholesky factor
# the start: each EV's power a share of its range within [_START_LO, _START_HI], its unmet energy
# _START_UNMET of its request (at least _START_UNMET x _START_KWH kWh) above what that plan leaves
_START_LO, _START_HI, _START_UNMET, _START_KWH = 0.05, 0.95, 0.1, 1e-3
# Mehrotra's centring: sigma = (affine gap / gap)^_CENTRING; the barrier target at least
# _MU_FLOOR of the tolerance
_CENTRING, _MU_FLOOR = 3, 0.1


class IpmNotApplicable(MethodNotApplicable):
    """The problem has no interior (a fixed variable) or the method did not converge."""


def _dso_blocks(wp: WelfareProblem, empty: np.ndarray):
    """Hessian ``H2`` and inequality rows ``G z2 >= h`` of the DSO part. In ``empty`` slots (no
    EV can draw) the balance row alone fixes ``P_l``; its bounds are left out there, since a
    bound that the balance holds exactly would leave the barrier problem without interior."""
    H = wp.horizon
    st = wp.storage
    a = wp.a_c_per_kw2h
    I = np.eye(H)
    rows, rhs = [], []

    def add(mat, h):
        ok = np.isfinite(h)
        if np.any(ok):
            rows.append(mat[ok])
            rhs.append(h[ok])

    l_min = np.where(empty, -np.inf, np.asarray(wp.p_l_min_kw, dtype=float))
    l_max = np.where(empty, np.inf, np.asarray(wp.p_l_max_kw, dtype=float))
    if st is None:
        H2 = 2.0 * a * I
        add(I, l_min)
        add(-I, -l_max)
        add(I, np.where(empty, -np.inf, wp.g_min_kw))  # g = P_l without storage
        K = None
    else:
        blocks = storage_qp_blocks(st, a, wp.b_c_per_kwh, wp.dt_h)
        K, H2 = blocks.K, blocks.P
        Z = np.zeros((H, H))
        add(np.hstack([I, Z]), l_min)
        add(np.hstack([-I, Z]), -l_max)
        add(np.hstack([I, -I]), np.full(H, wp.g_min_kw))
        add(np.hstack([Z, I]), np.full(H, st.p_min_kw))
        add(np.hstack([Z, -I]), np.full(H, -st.p_max_kw))
        add(np.hstack([Z, -K]), np.full(H, -st.x_kwh))  # x >= 0
        add(np.hstack([Z, K]), np.full(H, st.x_kwh - st.capacity_kwh))  # x <= capacity
    G = np.vstack(rows) if rows else np.zeros((0, H2.shape[0]))
    h = np.concatenate(rhs) if rhs else np.zeros(0)
    return H2, G, h, K


def _max_step(x: np.ndarray, dx: np.ndarray) -> float:
    """Largest ``t`` with ``x + t dx >= 0`` (x > 0), inf if dx >= 0 everywhere."""
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(dx < 0, x / -dx, np.inf)
    return float(np.min(r, initial=np.inf))


def _spd_factor(A: np.ndarray):
    """Cholesky factor of a symmetric positive-definite matrix whose diagonal spans many orders
    of magnitude (active rows near the solution), computed on the unit-diagonal scaled matrix."""
    d = np.sqrt(np.maximum(np.diag(A), 1e-300))
    As = A / d[:, None] / d[None, :]
    As[np.diag_indices(A.shape[0])] += _SPD_RIDGE
    return cho_factor(As), d


def _spd_solve(f, b: np.ndarray) -> np.ndarray:
    fac, d = f
    dd = d if b.ndim == 1 else d[:, None]
    return cho_solve(fac, b / dd) / dd


def solve_welfare_ipm(wp: WelfareProblem, *, tol: float = 1e-9, max_iter: int = 150) -> WelfareSolution:
    """Maximise welfare with the interior-point method; raise `IpmNotApplicable` if it cannot."""
    if wp.nodes is not None:
        raise IpmNotApplicable("node limits below the station (its price system has the station's only)")
    ipm = _Ipm(wp, tol)
    for it in range(1, max_iter + 1):
        if ipm.converged():
            return ipm.solution(it)
        ipm.factorise()
        ipm.step()
        if not (np.all(np.isfinite(ipm.p)) and np.all(np.isfinite(ipm.lam))):
            raise IpmNotApplicable(f"non-finite iterate at step {it}")
    raise IpmNotApplicable(f"no convergence in {max_iter} steps")


class _Ipm:
    """The iterate of the interior-point method and its steps. EVs without freedom (no window, or
    a request that ``p_min`` meets exactly) are set aside; ``k`` EVs with freedom remain, as
    ``(k, H)`` arrays masked to their windows (``Mk``)."""

    def __init__(self, wp: WelfareProblem, tol: float):
        self.wp, self.tol = wp, tol
        H = wp.horizon
        self.H = H
        self.st = st = wp.storage
        M = wp.mask
        Wt = wp.weights  # share of each slot an entry is planned for (1, a fraction in a last slot)
        win = Wt.sum(axis=1)
        c_all = wp.eta * wp.dt_h
        e_all, pmin_all, pmax_all = wp.e_kwh, wp.p_min_kw, wp.p_max_kw
        # EVs without a window, or whose request is exactly what p_min delivers, have no freedom
        floor_e = c_all * pmin_all * win
        self.fixed = fixed = (win == 0) | (e_all - floor_e <= 1e-12 * np.maximum(1.0, e_all))
        self.act = act = np.flatnonzero(~fixed)
        if np.any((pmax_all[act] - pmin_all[act]) <= 1e-9):
            raise IpmNotApplicable("an EV with p_min = p_max has no interior")
        if st is not None and not st.p_min_kw < st.p_max_kw:
            raise IpmNotApplicable("a storage with p_min = p_max has no interior")
        self.P_fix = (np.where(M[fixed], pmin_all[fixed, None], 0.0)).sum(axis=0)
        self.u_fix = np.maximum(e_all[fixed] - floor_e[fixed], 0.0)

        self.Mk = Mk = M[act].astype(float)
        self.k = act.size
        self.e = e_all[act]
        self.C = c_all[act][:, None] * Wt[act]  # energy per kW of each entry [h]
        self.w = wp.w[act][:, None] * np.where(Mk > 0, Wt[act], 1.0)  # utility weight of each entry (masked outside)
        self.lo, self.hi = pmin_all[act][:, None], pmax_all[act][:, None]
        self.pi = wp.pi_rate * (1.0 if wp.unmet_weight is None else np.asarray(wp.unmet_weight)[act])
        early = wp.early_rate()
        self.E = early[act] * Mk if early is not None else 0.0  # the early value of a kW per entry
        self.H2, self.G, self.h, self.K = _dso_blocks(wp, Mk.sum(axis=0) == 0)
        self.nz2 = self.H2.shape[0]
        self.b_lin = np.asarray(wp.b_c_per_kwh, dtype=float)
        self._start(c_all[act], pmin_all[act], win[act])

    def grad2(self, z2: np.ndarray) -> np.ndarray:
        """Gradient of the DSO part (its cost, the storage penalty) at ``z2 = (P_l, P_s)``."""
        wp, st, H = self.wp, self.st, self.H
        if st is None:
            return marginal_cost(wp.a_c_per_kw2h, z2, self.b_lin)
        g = z2[:H] - z2[H:]
        mc = marginal_cost(wp.a_c_per_kw2h, g, self.b_lin)
        x = st.x_kwh - self.K @ z2[H:]
        return np.concatenate([mc, -mc - 2 * st.rho * (self.K.T @ (x - st.x_ref_kwh))])

    def _start(self, c: np.ndarray, pmin: np.ndarray, win: np.ndarray) -> None:
        """Each EV spreads its request; unmet energy and slacks strictly positive."""
        lo, hi, Mk, e, H = self.lo, self.hi, self.Mk, self.e, self.H
        width = hi - lo
        theta = np.clip(((e - c * pmin * win) / (c * np.maximum(win, 1e-3)))[:, None] / width, _START_LO, _START_HI)
        self.p = p = (lo + theta * width) * Mk
        self.u = u = np.maximum(e - (self.C * p).sum(axis=1), 0.0) + _START_UNMET * np.maximum(e, _START_KWH)
        self.z2 = z2 = np.zeros(self.nz2)
        z2[:H] = p.sum(axis=0) + self.P_fix
        self.s = np.maximum(self.G @ z2 - self.h, 1.0)
        self.lam = self.grad2(z2)[:H].copy()
        self.nu = np.zeros(self.k)
        mu0 = 10.0
        self.zl = mu0 / np.where(Mk > 0, p - lo, 1.0) * Mk
        self.zh = mu0 / np.where(Mk > 0, hi - p, 1.0) * Mk
        self.zu = np.full(self.k, mu0) / u
        self.zeta = mu0 / self.s
        self.n_compl = 2 * Mk.sum() + self.k + self.s.size
        # distances to the bounds are state (1 outside the windows): recomputing them from p would
        # round a distance of 1e-15 kW at p_max = 22 kW to zero
        self.dl = np.where(Mk > 0, p - lo, 1.0)
        self.dh = np.where(Mk > 0, hi - p, 1.0)

    def converged(self) -> bool:
        """Compute the residuals at the iterate (kept for the step) and test them."""
        p, u, z2, s, lam, nu, Mk, H, tol = self.p, self.u, self.z2, self.s, self.lam, self.nu, self.Mk, self.H, self.tol
        self.gp = -self.w / (1.0 + p) - self.E
        r_stat = (self.gp + self.C * nu[:, None] + lam[None, :] - self.zl + self.zh) * Mk
        r_u = self.pi + nu - self.zu
        self.g2 = self.grad2(z2)
        lam_scale = 1.0 + float(np.max(np.abs(lam), initial=0.0))
        self.A_lam = np.concatenate([-lam, np.zeros(self.nz2 - H)])
        r_d2 = self.g2 + self.A_lam - self.G.T @ self.zeta
        self.r_e = (self.C * p).sum(axis=1) + u - self.e
        self.r_b = p.sum(axis=0) + self.P_fix - z2[:H]
        self.r_s = self.G @ z2 - s - self.h
        self.gap = (float(np.sum(self.dl * self.zl * Mk) + np.sum(self.dh * self.zh * Mk) + u @ self.zu
                          + s @ self.zeta)) / max(self.n_compl, 1)
        def small(r, scale):
            return np.max(np.abs(r), initial=0.0) <= tol * scale

        return bool(self.gap <= tol and small(r_stat, lam_scale) and small(r_u, lam_scale) and small(r_d2, lam_scale)
                    and small(self.r_e, 1.0 + float(np.max(self.e, initial=0.0)))
                    and small(self.r_b, 1.0 + float(np.max(np.abs(z2[:H]), initial=0.0)))
                    and small(self.r_s, 1.0 + float(np.max(np.abs(self.h), initial=0.0))))

    def factorise(self) -> None:
        """EV diagonals, the DSO block and the price system of this step."""
        Mk, C, G, s, H = self.Mk, self.C, self.G, self.s, self.H
        D = self.w / (1.0 + self.p) ** 2 + self.zl / self.dl + self.zh / self.dh
        self.invD = invD = Mk / D
        self.sig_u = self.zu / self.u
        self.V = V = C * invD
        self.beta = beta = (C * V).sum(axis=1) + 1.0 / self.sig_u
        try:
            self.K2m = self.H2 + G.T @ ((self.zeta / s)[:, None] * G)
            # without storage the DSO block is diagonal (its rows are bounds on P_l)
            if self.st is None:
                self.K2f = None
                self.K2inv = np.diag(1.0 / np.diag(self.K2m))
            else:
                self.K2f = _spd_factor(self.K2m)
                self.K2inv = _spd_solve(self.K2f, np.eye(self.nz2))
            Vs = V / np.sqrt(beta)[:, None]
            S = np.diag(invD.sum(axis=0)) - Vs.T @ Vs + self.K2inv[:H, :H]
            self.S_f = _spd_factor(S)
        except (LinAlgError, ValueError) as exc:
            raise IpmNotApplicable(f"the Newton system is not positive definite ({exc})") from exc

    def direction(self, t_l, t_h, t_u, t_s):
        """Newton direction for complementarity targets ``dl zl = t_l``, ``dh zh = t_h``,
        ``u zu = t_u``, ``s zeta = t_s`` (``mu``, or ``mu`` minus the predictor's products)."""
        C, Mk, invD, V, beta = self.C, self.Mk, self.invD, self.V, self.beta
        dl, dh, u, s, zl, zh, zu, zeta = self.dl, self.dh, self.u, self.s, self.zl, self.zh, self.zu, self.zeta
        K2f, H = self.K2f, self.H
        rt_p = (self.gp + C * self.nu[:, None] + self.lam[None, :] - t_l / dl + t_h / dh) * Mk
        rt_u = self.pi + self.nu - t_u / u
        rt_2 = self.g2 + self.A_lam - self.G.T @ (t_s / s - (zeta / s) * self.r_s)
        rpd = rt_p * invD
        rho_e = self.r_e - (C * rpd).sum(axis=1) - rt_u / self.sig_u
        tmp = self.K2inv @ rt_2 if K2f is None else _spd_solve(K2f, rt_2)
        rhs = self.r_b - rpd.sum(axis=0) + tmp[:H] - V.T @ (rho_e / beta)
        d_lam = _spd_solve(self.S_f, rhs)
        d_nu = (rho_e - V @ d_lam) / beta
        d_p = -(rt_p + C * d_nu[:, None] + d_lam[None, :]) * invD
        d_u = -(rt_u + d_nu) / self.sig_u
        e_lam = np.concatenate([d_lam, np.zeros(self.nz2 - H)])
        if K2f is None:
            d_z2 = self.K2inv @ e_lam - tmp
        else:  # solve K2 d_z2 = -(rt_2 - [d_lam; 0]), with one step of iterative refinement
            rhs2 = e_lam - rt_2
            d_z2 = _spd_solve(K2f, rhs2)
            d_z2 += _spd_solve(K2f, rhs2 - self.K2m @ d_z2)
        d_s = self.G @ d_z2 + self.r_s
        d_zl = (t_l / dl - zl - zl / dl * d_p) * Mk
        d_zh = (t_h / dh - zh + zh / dh * d_p) * Mk
        d_zu = t_u / u - zu - zu / u * d_u
        d_zeta = t_s / s - zeta - zeta / s * d_s
        return d_lam, d_nu, d_p, d_u, d_z2, d_s, d_zl, d_zh, d_zu, d_zeta

    def steps(self, d) -> tuple[float, float]:
        """The largest primal and dual step lengths (at most 1) that keep the iterate interior."""
        d_p, d_u, d_s, d_zl, d_zh, d_zu, d_zeta = d[2], d[3], d[5], d[6], d[7], d[8], d[9]
        a_p = min(_max_step(self.dl, d_p), _max_step(self.dh, -d_p), _max_step(self.u, d_u), _max_step(self.s, d_s))
        a_d = min(_max_step(self.zl, d_zl), _max_step(self.zh, d_zh), _max_step(self.zu, d_zu),
                  _max_step(self.zeta, d_zeta))
        return min(1.0, a_p), min(1.0, a_d)

    def step(self) -> None:
        """Mehrotra predictor-corrector: the affine step (mu = 0) sets the centring target and its
        second-order products correct the complementarity; one factorisation for both."""
        dl, dh, u, s, zl, zh, zu, zeta = self.dl, self.dh, self.u, self.s, self.zl, self.zh, self.zu, self.zeta
        aff = self.direction(0.0, 0.0, 0.0, 0.0)
        a_p, a_d = self.steps(aff)
        gap_aff = (float(np.sum((dl + a_p * aff[2]) * (zl + a_d * aff[6]))
                         + np.sum((dh - a_p * aff[2]) * (zh + a_d * aff[7]))
                         + (u + a_p * aff[3]) @ (zu + a_d * aff[8]) + (s + a_p * aff[5]) @ (zeta + a_d * aff[9]))
                   ) / max(self.n_compl, 1)
        sigma = min(1.0, max(gap_aff / max(self.gap, 1e-300), 0.0) ** _CENTRING)
        # the barrier target stays above a tenth of the tolerance: slacks far below the rounding
        # level of G z2 - h (about 1e-13 kWh on the storage rows) would spoil the dual step
        mu = max(sigma * self.gap, _MU_FLOOR * self.tol)
        d = self.direction(mu - aff[2] * aff[6], mu + aff[2] * aff[7], mu - aff[3] * aff[8], mu - aff[5] * aff[9])
        a_p, a_d = self.steps(d)
        d_lam, d_nu, d_p, d_u, d_z2, d_s, d_zl, d_zh, d_zu, d_zeta = d
        a_p, a_d = min(1.0, _FRACTION * a_p), min(1.0, _FRACTION * a_d)
        self.p = self.p + a_p * d_p
        self.dl = dl + a_p * d_p
        self.dh = dh - a_p * d_p
        self.u = u + a_p * d_u
        self.z2 = self.z2 + a_p * d_z2
        self.s = s + a_p * d_s
        self.lam = self.lam + a_p * d_lam
        self.nu = self.nu + a_p * d_nu
        self.zl = zl + a_d * d_zl
        self.zh = zh + a_d * d_zh
        self.zu = zu + a_d * d_zu
        self.zeta = zeta + a_d * d_zeta

    def solution(self, iterations: int) -> WelfareSolution:
        wp, H, fixed = self.wp, self.H, self.fixed
        n = wp.n_ev
        P = np.zeros((n, H))
        P[self.act] = self.p
        P[fixed] = np.where(wp.mask[fixed], wp.p_min_kw[fixed, None], 0.0)
        U = np.zeros(n)
        U[self.act], U[fixed] = self.u, self.u_fix
        NU = np.full(n, np.nan)
        NU[self.act] = self.nu
        p_l = self.z2[:H].copy()
        p_s = self.z2[H:].copy() if self.st is not None else np.zeros(H)
        val = wp.welfare_c(P, U, p_l, p_s)
        res = float(np.max(np.abs(P.sum(axis=0) - p_l), initial=0.0))
        return WelfareSolution(p_kw=P, u_kwh=U, p_l_kw=p_l, p_s_kw=p_s, price=self.lam, nu=NU, objective=val,
                               iterations=iterations, qp_iterations=0, balance_residual_kw=res, converged=True,
                               method="ipm")


def solve(wp: WelfareProblem, options: SolveOptions) -> WelfareSolution:
    """The method as the dispatcher calls it (`evsim.solvers.central`): its tolerance is ``tol``."""
    return solve_welfare_ipm(wp, tol=options.tol)
