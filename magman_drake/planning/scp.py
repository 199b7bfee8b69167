"""Sequential convex programming for the trajectory NLP (thesis eq. 4.12-4.13).

The only non-convex parts of eq. 4.12 are the force model u = G(x) v and
the keep-out constraints; the dynamics are linear and both costs convex
quadratics.  Each SCP iteration solves one sparse QP in a Drake
``MathematicalProgram`` that is built once (:class:`ScpProgram`) and whose
coefficients are updated between iterations:

* u = G(x) v linearised about the last iterate (x̄, v̄):
  ``u - G(x̄) v - J̄ (r - r̄) = s⁺ - s⁻`` with ``J̄ = Σ_n dG_n(x̄) v̄_n`` and
  elastic slacks s± >= 0 charged ``mu |s|_1`` (l1 exact penalty);
* separation and obstacle clearance as half-planes: for the unit direction
  e from the other ball (circle centre) to the ball at the last iterate,
  ``e·(r_i - r_j) >= r_min`` (``e·(r - c) >= R``).  By Cauchy-Schwarz
  ``|r_i - r_j| >= e·(r_i - r_j)``, so a point satisfying the half-plane
  satisfies the true constraint: the linearisation is conservative.  These
  rows are elastic too (slack >= 0, l1 penalty) so that a guess through an
  obstacle still yields a QP solution;
* eta penalty of eq. 4.8 by Gauss-Newton: auxiliary W = dG(x̄)·v +
  [d²G(x̄)·v̄](r - r̄), cost eta |W|²;
* a box trust region on the positions, adapted with the ratio of actual to
  predicted reduction of the merit ``J + mu (|u - G(x)v|_1 + keep-out
  violations)``.

Convergence is declared only when the nonlinear constraints hold to
tolerance (recomputed with ``platform.G``) and the predicted reduction is
below ``rtol`` of the merit.  Scaled units (mm, mm/s, mN) as in
:mod:`magman_drake.planning.nlp`.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import scipy.sparse as sp

from magman_drake.planning.nlp import (FORCE, POS, Guess, NlpProblem, NlpSolution, cost_si, d2G, discrete_dynamics, evaluate,
                  feasible, initial_activations)
from magman_drake.planning.options import DEFAULT_OPTIONS, ScpOptions  # noqa: F401 - DEFAULT_OPTIONS re-exported



# With many balls Clarabel spends most of each QP on equilibration and on the last digits of
# a 1e-9 gap (a 12-ball, 51-knot QP: 52 interior-point iterations); without equilibration and
# at 1e-8 the eight-ball swap plans in half the time at the same cost.
MANY_BALLS = 6
MANY_BALL_CLARABEL = {"equilibrate_enable": False, "tol_gap_abs": 1e-8, "tol_gap_rel": 1e-8, "tol_feas": 1e-8}


log = logging.getLogger(__name__)


def _say(verbose: bool, msg: str) -> None:
    """Log a progress line at INFO, or at DEBUG for a quiet inner solve."""
    log.log(logging.INFO if verbose else logging.DEBUG, msg)


class ScpError(RuntimeError):
    pass


PROJECTION_POSITION_TOL_M = 1e-3   # dynamic_projection: 1 mm of position error ...
PROJECTION_FORCE_SCALE_N = 0.02    # ... costs as much as 20 mN of held force


def dynamic_projection(problem: NlpProblem, x_guess: np.ndarray, T: float, smooth: bool = True):
    """Closest held-force trajectory to the guess positions, exact dynamics and boundary
    states: per ball and axis min sum_n (p[n] - p_guess[n])^2 + lambda sum_n u[n]^2 with
    lambda = (1 mm / 20 mN)^2 (``smooth``; else a 1e-8 relative regulariser, i.e. exact
    interpolation).  The force term keeps kinks of a polyline seed (RRT* waypoints) from
    becoming newton-sized impulses.  Returns x (N, M, 4), u (N-1, M, 2) in SI."""
    p = problem.platform
    N, M = problem.num_knots, problem.M
    h = T / (N - 1)
    # One axis (pos, vel) of the exact discretisation (double integrator or with drag):
    # [pos, vel][n] = Ad^n [p0, v0] + sum_{j<n} Ad^(n-1-j) Bd u_j.
    Ad4, Bd4 = discrete_dynamics(p, h, problem.drag)
    Ad, Bd = Ad4[:2, :2], Bd4[:2, 0]
    powB = np.zeros((N, 2))          # Ad^k Bd
    powA = np.zeros((N, 2, 2))       # Ad^k
    powA[0] = np.eye(2)
    powB[0] = Bd
    for k in range(1, N):
        powA[k] = Ad @ powA[k - 1]
        powB[k] = Ad @ powB[k - 1]
    n_idx = np.arange(N)
    C = np.zeros((N, N - 1))
    D = np.zeros((N, N - 1))
    for j in range(N - 1):
        k = n_idx - j - 1
        mask = k >= 0
        C[mask, j] = powB[k[mask], 0]
        D[mask, j] = powB[k[mask], 1]
    x = np.zeros((N, M, 4))
    u = np.zeros((N - 1, M, 2))
    reg = ((PROJECTION_POSITION_TOL_M / PROJECTION_FORCE_SCALE_N) ** 2 if smooth
           else 1e-8 * np.trace(C.T @ C) / (N - 1))
    for k in range(M):
        for a, (ip, iv) in enumerate(((0, 1), (2, 3))):
            p0, v0 = problem.x_start[k, ip], problem.x_start[k, iv]
            pf, vf = problem.x_goal[k, ip], problem.x_goal[k, iv]
            free = powA @ np.array([p0, v0])  # (N, 2)
            base_p, base_v = free[:, 0], free[:, 1]
            target = x_guess[:, k, ip] - base_p
            # min |C u - target|^2 + reg |u|^2  s.t.  C[-1] u = pf - base_p[-1], D[-1] u = vf - v0
            E = np.vstack([C[-1], D[-1]])
            e = np.array([pf - base_p[-1], vf - base_v[-1]])
            H = C.T @ C + reg * np.eye(N - 1)
            KKT = np.block([[H, E.T], [E, np.zeros((2, 2))]])
            sol = np.linalg.solve(KKT, np.concatenate([C.T @ target, e]))
            uu = sol[:N - 1]
            x[:, k, ip] = base_p + C @ uu
            x[:, k, iv] = base_v + D @ uu
            u[:, k, a] = uu
    return x, u


class ScpProgram:
    """The SCP subproblem for one (problem, N): a MathematicalProgram whose coefficients are
    updated between iterations, rebuilt only when the per-knot coil sets change.

    Force rows are sparse: the row of ball k at knot n has variables only for the coils of
    its own set (``problem.ball_coils[n, k]``); the force of the knot's other active coils
    on that ball is lagged (taken at the last iterate's activations and moved to the
    right-hand side).  At a converged iterate the lag vanishes, and every acceptance test
    and the final evaluation use the exact model over all active coils.

    ``solve(guess)`` runs the SCP loop; ``set_horizon(T)`` updates the dynamics
    coefficients (used by the minimum-time search).
    """

    def __init__(self, problem: NlpProblem, options: ScpOptions | dict | None = None):
        self.opt = ScpOptions.parse(options)
        self.h = (problem.horizon if problem.horizon is not None else 1.0) / (problem.num_knots - 1)
        self.rebuilds = 0
        t0 = time.perf_counter()
        self._build(problem)
        self.build_time_s = time.perf_counter() - t0

    # ------------------------------------------------------------------
    def _build(self, problem: NlpProblem):
        from pydrake.solvers import (BoundingBoxConstraint, ClarabelSolver, LinearConstraint,
                                     LinearCost, LinearEqualityConstraint, MathematicalProgram,
                                     OsqpSolver, SolverOptions)
        self.problem = pb = problem
        N, M, K = pb.num_knots, pb.M, pb.K
        self.N, self.M, self.K = N, M, K
        P = len(pb.pairs)
        cc_all, rad_all = pb.all_circles()       # static then moving circles, per knot
        C = len(rad_all)
        self.P, self.C = P, C
        eta = pb.eta > 0 and not pb.min_time
        self.use_eta = eta
        own = pb.own_mask()                      # (N-1, M, K)
        mask = own.any(axis=1)                   # (N-1, K)
        self.own, self.mask = own, mask
        self.far = mask[:, None, :] & ~own       # lagged coils per row
        nV = int(mask.sum())
        idxV = np.full((N - 1, K), -1)
        # ---- variable layout
        sizes = {"X": N * M * 4, "U": (N - 1) * M * 2, "V": nV, "Sp": (N - 1) * M * 2,
                 "Sm": (N - 1) * M * 2, "W": (N - 1) * M * 4 if eta else 0,
                 "Ts": (N - 2) * P, "Tc": (N - 2) * M * C}
        self.off = {}
        o = 0
        for k, s in sizes.items():
            self.off[k] = o
            o += s
        self.nz = o
        idxV[mask] = self.off["V"] + np.arange(nV)
        self.idxV = idxV
        self.iVflat = idxV[mask]
        prog = self.prog = MathematicalProgram()
        z = self.z = prog.NewContinuousVariables(self.nz, "z")
        self.iX = self.off["X"] + np.arange(sizes["X"]).reshape(N, M, 4)
        self.iU = self.off["U"] + np.arange(sizes["U"]).reshape(N - 1, M, 2)
        self.iSp = self.off["Sp"] + np.arange(sizes["Sp"])
        self.iSm = self.off["Sm"] + np.arange(sizes["Sm"])
        self.iW = self.off["W"] + np.arange(sizes["W"]).reshape(N - 1, M, 4) if eta else None
        self.iTs = self.off["Ts"] + np.arange(sizes["Ts"]).reshape(N - 2, P) if P else None
        self.iTc = self.off["Tc"] + np.arange(sizes["Tc"]).reshape(N - 2, M, C) if C else None
        self.iR = self.iX[:, :, [0, 2]]  # (N, M, 2)

        # ---- dynamics (sparse, exact): x[n+1] - Ad x[n] - Bd u[n] = 0
        A_nz = [(0, 0), (0, 1), (1, 1), (2, 2), (2, 3), (3, 3)]
        B_nz = [(0, 0), (1, 0), (2, 1), (3, 1)]
        rr = np.arange((N - 1) * M * 4).reshape(N - 1, M, 4)
        dr, dc, self._dyn_src = [rr.ravel()], [self.iX[1:].ravel()], [("one", 0, 0)]
        for (i, j) in A_nz:
            dr.append(rr[:, :, i].ravel())
            dc.append(self.iX[:-1, :, j].ravel())
            self._dyn_src.append(("A", i, j))
        for (i, j) in B_nz:
            dr.append(rr[:, :, i].ravel())
            dc.append(self.iU[:, :, j].ravel())
            self._dyn_src.append(("B", i, j))
        self._dyn_block = (N - 1) * M
        self._dyn_r = np.concatenate(dr)
        self._dyn_c = np.concatenate(dc)
        self._dyn_rows = rr.size
        self.dyn = LinearEqualityConstraint(self._dynamics_matrix(self.h), np.zeros(self._dyn_rows))
        prog.AddConstraint(self.dyn, z)

        # ---- force model rows (updated): u - G_own v - Jr r - s+ + s- = -Jr r̄ + G_far v̄
        nrow = (N - 1) * M * 2
        rf = np.arange(nrow).reshape(N - 1, M, 2)
        on, ok_, oj = np.nonzero(own)            # own entries (n, k, j)
        self._own_idx = (on, ok_, oj)
        fr = [rf.ravel(), rf.ravel(), rf.ravel()]
        fc = [self.iU.ravel(), self.iSp, self.iSm]
        fr += [rf[on, ok_, 0], rf[on, ok_, 1]]
        fc += [idxV[on, oj], idxV[on, oj]]
        fr.append(np.repeat(rf[..., None], 2, axis=-1).ravel())
        fc.append(np.broadcast_to(self.iR[:-1, :, None, :], (N - 1, M, 2, 2)).ravel())
        self._fm_rows = np.concatenate(fr)
        self._fm_cols = np.concatenate(fc)
        self._fm_fixed = np.concatenate([np.ones(nrow), -np.ones(nrow), np.ones(nrow)])
        self.nrow_fm = nrow
        self.fm = LinearEqualityConstraint(self._csc(self._fm_rows, self._fm_cols,
                                                     np.ones(len(self._fm_rows)), nrow), np.zeros(nrow))
        self.fm_binding = prog.AddConstraint(self.fm, z)

        # ---- eta rows (updated): W - dG_own v - H r = -H r̄ + dG_far v̄
        if eta:
            nre = (N - 1) * M * 4
            re = np.arange(nre).reshape(N - 1, M, 4)
            er = [re.ravel()] + [re[on, ok_, i] for i in range(4)]
            ec = [self.iW.ravel()] + [idxV[on, oj]] * 4
            er.append(np.repeat(re[..., None], 2, -1).ravel())
            ec.append(np.broadcast_to(self.iR[:-1, :, None, :], (N - 1, M, 4, 2)).ravel())
            self._eta_rows = np.concatenate(er)
            self._eta_cols = np.concatenate(ec)
            self.nrow_eta = nre
            self.etac = LinearEqualityConstraint(self._csc(self._eta_rows, self._eta_cols,
                                                           np.ones(len(self._eta_rows)), nre), np.zeros(nre))
            prog.AddConstraint(self.etac, z)

        # ---- separation rows (updated): e.(r_i - r_j) + t >= rmin
        self.rmin = pb.separation_m * POS
        if P:
            nrs = (N - 2) * P
            rs = np.arange(nrs).reshape(N - 2, P)
            pi = np.array([a for a, b in pb.pairs])
            pj = np.array([b for a, b in pb.pairs])
            self._pi, self._pj = pi, pj
            Ri = self.iR[1:-1][:, pi]  # (N-2, P, 2)
            Rj = self.iR[1:-1][:, pj]
            self._sep_rows = np.concatenate([np.repeat(rs[..., None], 2, -1).ravel(),
                                             np.repeat(rs[..., None], 2, -1).ravel(), rs.ravel()])
            self._sep_cols = np.concatenate([Ri.ravel(), Rj.ravel(), self.iTs.ravel()])
            self.nrow_sep = nrs
            self.sep = LinearConstraint(self._csc(self._sep_rows, self._sep_cols, np.ones(len(self._sep_rows)), nrs),
                                        np.full(nrs, self.rmin), np.full(nrs, np.inf))
            prog.AddConstraint(self.sep, z)

        # ---- clearance rows (updated): e.r + t >= R + e.c
        if C:
            self.cc = cc_all[1:-1] * POS                 # (N-2, C, 2)
            self.Rc = (rad_all + pb.clearance_m) * POS
            nrc = (N - 2) * M * C
            rc = np.arange(nrc).reshape(N - 2, M, C)
            Rk = np.broadcast_to(self.iR[1:-1][:, :, None, :], (N - 2, M, C, 2))
            self._clr_rows = np.concatenate([np.repeat(rc[..., None], 2, -1).ravel(), rc.ravel()])
            self._clr_cols = np.concatenate([Rk.ravel(), self.iTc.ravel()])
            self.nrow_clr = nrc
            self.clr = LinearConstraint(self._csc(self._clr_rows, self._clr_cols, np.ones(len(self._clr_rows)), nrc),
                                        np.zeros(nrc), np.full(nrc, np.inf))
            prog.AddConstraint(self.clr, z)

        # ---- bounds
        self.vbox = BoundingBoxConstraint(np.zeros(nV), np.full(nV, pb.v_max))
        prog.AddConstraint(self.vbox, z[self.iVflat])
        slack_idx = [self.iSp, self.iSm]
        if P:
            slack_idx.append(self.iTs.ravel())
        if C:
            slack_idx.append(self.iTc.ravel())
        self.iSlack = np.concatenate(slack_idx)
        prog.AddBoundingBoxConstraint(0.0, np.inf, z[self.iSlack])
        self.xbox = BoundingBoxConstraint(np.full(N * M * 4, -np.inf), np.full(N * M * 4, np.inf))
        prog.AddConstraint(self.xbox, z[self.iX.ravel()])

        # ---- costs: fixed quadratics per knot (Hessians stay sparse), l1 penalty (updated)
        scale = pb.cost_scale
        if not pb.min_time:
            if pb.cost == "force":
                w = 1.0 / (FORCE ** 2 * scale)
                Q = 2 * w * np.eye(M * 2)
                for n in range(N - 1):
                    prog.AddQuadraticCost(Q, np.zeros(M * 2), z[self.iU[n].ravel()], is_convex=True)
            else:
                w = 1.0 / scale
                for n in range(N - 1):
                    idx = idxV[n, mask[n]]
                    prog.AddQuadraticCost(2 * w * np.eye(idx.size), np.zeros(idx.size), z[idx], is_convex=True)
            self.w_cost = w
            if eta:
                self.w_eta = pb.eta / scale
                Q = 2 * self.w_eta * np.eye(M * 4)
                for n in range(N - 1):
                    prog.AddQuadraticCost(Q, np.zeros(M * 4), z[self.iW[n].ravel()], is_convex=True)
        else:
            # Feasibility (minimum-time search): a tiny current regulariser keeps the QP bounded.
            self.w_cost = 1e-6 / max(1.0, (N - 1))
            for n in range(N - 1):
                idx = idxV[n, mask[n]]
                prog.AddQuadraticCost(2 * self.w_cost * np.eye(idx.size), np.zeros(idx.size), z[idx],
                                      is_convex=True)
        self.n_force_slack = 2 * sizes["Sp"]
        self.penalty_cost = LinearCost(self._penalty_vector(self.opt.penalty), 0.0)
        prog.AddCost(self.penalty_cost, z[self.iSlack])
        self.num_variables = self.nz
        self.num_v = nV

        # ---- solver
        name = self.opt.qp_solver
        self.solver_options = SolverOptions()
        if name == "clarabel":
            self.qp = ClarabelSolver()
            settings = {"tol_gap_abs": 1e-9, "tol_gap_rel": 1e-9, "tol_feas": 1e-9,
                        **(MANY_BALL_CLARABEL if M >= MANY_BALLS else {}),
                        **dict(self.opt.clarabel_settings)}
            for k, v in settings.items():
                self.solver_options.SetOption(ClarabelSolver.id(), k, v)
            self.retry_options = SolverOptions()
            for k, v in {**settings, **dict(self.opt.clarabel_retry_settings)}.items():
                self.retry_options.SetOption(ClarabelSolver.id(), k, v)
        elif name == "osqp":
            self.qp = OsqpSolver()
            self.retry_options = None
            for k, v in {"eps_abs": 1e-7, "eps_rel": 1e-7, "max_iter": 40000,
                         "adaptive_rho_interval": 25}.items():
                self.solver_options.SetOption(OsqpSolver.id(), k, v)
        else:
            raise ValueError(f"scp qp_solver must be 'clarabel' or 'osqp', got {name!r}")
        self.qp_name = name

    # ------------------------------------------------------------------
    def _penalty_vector(self, mu):
        w = np.full(len(self.iSlack), mu * self.opt.keepout_weight)
        w[:self.n_force_slack] = mu
        return w

    def _csc(self, rows, cols, data, nrows):
        return sp.csc_matrix((data, (rows, cols)), shape=(nrows, self.nz))

    def _dynamics_matrix(self, h):
        Ad, Bd = discrete_dynamics(self.problem.platform, h, self.problem.drag)
        data = []
        for kind, i, j in self._dyn_src:
            val = 1.0 if kind == "one" else (-Ad[i, j] if kind == "A" else -Bd[i, j])
            data.append(np.full(self._dyn_block * (4 if kind == "one" else 1), val))
        return self._csc(self._dyn_r, self._dyn_c, np.concatenate(data), self._dyn_rows)

    def set_horizon(self, T: float):
        self.h = T / (self.N - 1)
        self.dyn.UpdateCoefficients(self._dynamics_matrix(self.h), np.zeros(self._dyn_rows))

    # ------------------------------------------------------------------
    def _linearise(self, R, V):
        """Update every linearised row about positions R (N, M, 2) [mm] and activations V
        (N-1, K) (zero outside the knot sets)."""
        pb, p = self.problem, self.problem.platform
        N, M, K = self.N, self.M, self.K
        on, ok_, oj = self._own_idx
        rs = (R[:-1] / POS).reshape(-1, 2)
        G = p.G(rs, pb.coils).reshape(N - 1, M, 2, K) * FORCE
        dG = p.dG(rs, pb.coils).reshape(N - 1, M, 2, 2, K)
        Jr = np.einsum("nmabk,nk->nmab", dG, V)
        Vfar = np.where(self.far, V[:, None, :], 0.0)  # (N-1, M, K)
        lag = np.einsum("nmak,nmk->nma", G, Vfar)
        data = np.concatenate([self._fm_fixed, -G[on, ok_, 0, oj], -G[on, ok_, 1, oj], -Jr.ravel()])
        rhs = (-np.einsum("nmab,nmb->nma", Jr, R[:-1]) + lag).ravel()
        self.fm.UpdateCoefficients(self._csc(self._fm_rows, self._fm_cols, data, self.nrow_fm), rhs)
        if self.use_eta:
            H = np.einsum("nmabck,nk->nmabc", d2G(p, rs, pb.coils).reshape(N - 1, M, 2, 2, 2, K), V) / POS
            dGf = dG.reshape(N - 1, M, 4, K)
            Hf = H.reshape(N - 1, M, 4, 2)
            lag_e = np.einsum("nmik,nmk->nmi", dGf, Vfar)
            data = np.concatenate([np.ones(self.nrow_eta)] + [-dGf[on, ok_, i, oj] for i in range(4)]
                                  + [-Hf.ravel()])
            rhs = (-np.einsum("nmic,nmc->nmi", Hf, R[:-1]) + lag_e).ravel()
            self.etac.UpdateCoefficients(self._csc(self._eta_rows, self._eta_cols, data, self.nrow_eta), rhs)
        if self.P:
            d = R[1:-1][:, self._pi] - R[1:-1][:, self._pj]  # (N-2, P, 2)
            e = _unit(d, self._fallback_dirs(d))
            data = np.concatenate([e.ravel(), (-e).ravel(), np.ones(self.nrow_sep)])
            self.sep.UpdateCoefficients(self._csc(self._sep_rows, self._sep_cols, data, self.nrow_sep),
                                        np.full(self.nrow_sep, self.rmin), np.full(self.nrow_sep, np.inf))
        if self.C:
            d = R[1:-1][:, :, None, :] - self.cc[:, None]  # (N-2, M, C, 2)
            e = _unit(d, np.broadcast_to(np.array([0.0, 1.0]), d.shape))
            lb = self.Rc[None, None, :] + np.einsum("nmca,nca->nmc", e, self.cc)
            data = np.concatenate([e.ravel(), np.ones(self.nrow_clr)])
            self.clr.UpdateCoefficients(self._csc(self._clr_rows, self._clr_cols, data, self.nrow_clr),
                                        lb.ravel(), np.full(self.nrow_clr, np.inf))

    def _fallback_dirs(self, d):
        # Coincident balls: separate them perpendicular to the pair's index direction.
        ang = 0.7 + 1.3 * np.arange(d.shape[1])
        return np.broadcast_to(np.stack([np.cos(ang), np.sin(ang)], -1)[None], d.shape)

    def _set_trust(self, R, delta, V):
        pb, N, M = self.problem, self.N, self.M
        vmax = pb.v_max
        # The bilinear error of u = G(x) v is ~ |dG| |dv| |dr|: bound dv with dr / length.
        dv = max(delta / self.opt.activation_trust_length_mm, self.opt.activation_trust_min)
        Va = V[self.mask]
        if dv < vmax:
            self.vbox.UpdateLowerBound(np.maximum(Va - dv, 0.0))
            self.vbox.UpdateUpperBound(np.minimum(Va + dv, vmax))
        else:
            self.vbox.UpdateLowerBound(np.zeros(Va.size))
            self.vbox.UpdateUpperBound(np.full(Va.size, vmax))
        lb = np.full((N, M, 4), -np.inf)
        ub = np.full((N, M, 4), np.inf)
        lo = pb.platform.plate_min * POS
        hi = pb.platform.plate_max * POS
        lb[:, :, [0, 2]] = np.maximum(R - delta, lo)
        ub[:, :, [0, 2]] = np.minimum(R + delta, hi)
        lb[0] = ub[0] = pb.x_start * POS
        lb[-1] = ub[-1] = pb.x_goal * POS
        self.xbox.UpdateLowerBound(lb.ravel())
        self.xbox.UpdateUpperBound(ub.ravel())

    def _full_v(self, zs):
        V = np.zeros((self.N - 1, self.K))
        V[self.mask] = zs[self.iVflat]
        return V

    @property
    def allocate(self) -> bool:
        from magman_drake.planning.knot_allocation import separates_by_knot
        return bool(self.opt.exact_allocation) and separates_by_knot(self.problem)

    def _allocate(self, Xs, Us, Vs):
        """Vs replaced, knot by knot, by the minimum-current activations that give the held
        forces at the new positions (:func:`~magman_drake.planning.knot_allocation.min_current_allocation`),
        where they give them at least as exactly as Vs."""
        from magman_drake.planning.knot_allocation import knot_force_matrices, min_current_allocation
        x, u = Xs / POS, Us / FORCE
        a = min_current_allocation(self.problem, x, u)
        if not a.success:
            return Vs
        G = knot_force_matrices(self.problem, x)
        old = np.max(np.abs(np.einsum("nmak,nk->nma", G, Vs) - u), axis=(1, 2))
        better = a.defect_n <= np.maximum(old, 1e-9)
        return np.where(better[:, None], a.v, Vs)

    def _correct_activations(self, Xs, Us, Vs, sweeps: int = 3):
        """Second-order correction: at the new positions, move v (weighted minimum norm,
        weights keep coils at their bounds, zero outside the sets) so that G(x) v matches u;
        clip to [0, v_max]."""
        pb, p = self.problem, self.problem.platform
        N, M, K = self.N, self.M, self.K
        vmax = pb.v_max
        rs = (Xs[:-1][:, :, [0, 2]] / POS).reshape(-1, 2)
        G = (p.G(rs, pb.coils).reshape(N - 1, M, 2, K) * FORCE).reshape(N - 1, 2 * M, K)
        u = Us.reshape(N - 1, 2 * M)
        V = np.where(self.mask, Vs, 0.0)
        for _ in range(sweeps):
            r = u - np.einsum("nik,nk->ni", G, V)
            w = np.where(self.mask, np.minimum(V, vmax - V) + 1e-3, 0.0)
            GW = G * w[:, None, :]
            A = np.einsum("nik,njk->nij", GW, G) + 1e-9 * np.eye(2 * M)[None]
            lam = np.linalg.solve(A, r[..., None])[..., 0]
            V = np.clip(V + np.einsum("nik,ni->nk", GW, lam), 0.0, vmax)
        return V

    # ------------------------------------------------------------------
    def merit_parts(self, Xs, Us, Vs):
        """(objective, l1 force-model defect [mN], keep-out violation [mm], max defect, max keep-out)."""
        pb, p = self.problem, self.problem.platform
        N, M, K = self.N, self.M, self.K
        R = Xs[:, :, [0, 2]]
        rs = (R[:-1] / POS).reshape(-1, 2)
        G = p.G(rs, pb.coils).reshape(N - 1, M, 2, K) * FORCE
        defect = Us - np.einsum("nmak,nk->nma", G, Vs)
        if pb.min_time:
            J = self.w_cost * float(np.sum(Vs * Vs))
        elif pb.cost == "force":
            J = self.w_cost * float(np.sum(Us * Us))
        else:
            J = self.w_cost * float(np.sum(Vs * Vs))
        if self.use_eta:
            dG = p.dG(rs, pb.coils).reshape(N - 1, M, 2, 2, K)
            Jx = np.einsum("nmabk,nk->nmab", dG, Vs)
            J += self.w_eta * float(np.sum(Jx * Jx))
        ko = np.zeros(0)
        if self.P:
            d = np.linalg.norm(R[1:-1][:, self._pi] - R[1:-1][:, self._pj], axis=-1)
            ko = np.concatenate([ko, np.maximum(self.rmin - d, 0).ravel()])
        if self.C:
            d = np.linalg.norm(R[1:-1][:, :, None, :] - self.cc[:, None], axis=-1)
            ko = np.concatenate([ko, np.maximum(self.Rc[None, None] - d, 0).ravel()])
        ad = np.abs(defect)
        return J, float(ad.sum()), float(ko.sum()), float(ad.max()), float(ko.max()) if ko.size else 0.0

    def _sets_stale(self, Xs):
        """Whether a ball has moved more than the coil margin from where the sets were made."""
        pb = self.problem
        if pb.coil_radius_m is None or self._set_positions is None:
            return False
        moved = np.max(np.linalg.norm(Xs[:-1][:, :, [0, 2]] / POS - self._set_positions, axis=-1))
        return moved > pb.coil_margin_m

    def _rebuild_sets(self, Xs, Vs=None):
        """Remake the per-knot sets at positions Xs [mm]; coils active in Vs (N-1, K) stay
        (in the set of the ball nearest to them) so that no active coil is dropped."""
        new = self.problem.with_coil_sets(Xs / POS)
        if Vs is not None and new.ball_coils is not None:
            pb = new
            r = Xs[:-1][:, :, [0, 2]] / POS                                     # (N-1, M, 2)
            cp = pb.platform.coil_positions[pb.coils]                           # (K, 2)
            near = np.argmin(np.sum((r[:, :, None, :] - cp[None, None]) ** 2, -1), axis=1)  # (N-1, K)
            n_idx, j_idx = np.nonzero(Vs > 0.0)
            new.ball_coils[n_idx, near[n_idx, j_idx], j_idx] = True
        self._build(new)
        self._set_positions = (Xs[:-1][:, :, [0, 2]] / POS).copy()
        self.rebuilds += 1

    def solve(self, guess: Guess, label: str = "scp", verbose: bool = True) -> NlpSolution:
        """Run the SCP loop from ``guess`` (SI) for the current horizon.  Never raises for an
        infeasible problem: the returned solution has success False and the reason in status.

        Without ``guess.v`` the activations start from the allocator-like bounded least
        squares of :func:`~magman_drake.planning.nlp.initial_activations` on the held forces of the
        dynamically projected guess, so the initial force defect is what the coils cannot
        produce there.  With per-knot coil sets (``problem.coil_radius_m``) the sets are
        made at the projected guess and remade whenever a ball moves past the margin.
        Each iteration is logged (INFO, or DEBUG unless ``verbose``) with ``label``."""
        t0 = time.perf_counter()
        opt = self.opt
        T = self.h * (self.N - 1)
        x0 = u0 = None
        if guess.u is not None and guess.x.shape[0] == self.N:
            # A dynamically consistent warm start (a previous solution, re-timed or
            # interpolated exactly) is used as it is; anything else is projected.
            chk = evaluate(self.problem, np.asarray(guess.x, float), np.asarray(guess.u, float),
                           np.zeros((self.N - 1, self.K)), T)
            if chk["dynamics"] <= 1e-9 and chk["boundary"] <= 1e-9:
                x0, u0 = np.asarray(guess.x, float).copy(), np.asarray(guess.u, float).copy()
        if x0 is None:
            x0, u0 = dynamic_projection(self.problem, guess.x, T)
        self.repair_info = None
        if guess.v is None and opt.keepout_repair:
            v0 = evaluate(self.problem, x0, u0, np.zeros((self.N - 1, self.K)), T)
            if max(v0["separation"], v0["clearance"]) > 1e-3 * opt.keepout_tol_mm:
                xr, ur, self.repair_info = keepout_repair(self.problem, x0, T, verbose=verbose)
                if ur is not None:
                    x0, u0 = xr, ur
        if self.problem.coil_radius_m is not None:
            self._rebuild_sets(x0 * POS)
            self.rebuilds = 0
        else:
            self._set_positions = None
        pb = self.problem
        N, K = self.N, self.K
        Xs = x0 * POS
        Us = u0 * FORCE
        if guess.v is None:
            if opt.initial_activations == "lsq":
                Vs = initial_activations(pb, x0, u0)
            elif opt.initial_activations == "zero":
                Vs = np.zeros((N - 1, K))
            else:
                raise ValueError(f"scp initial_activations must be 'zero' or 'lsq', "
                                 f"got {opt.initial_activations!r}")
        else:
            Vs = np.where(self.mask, np.clip(np.asarray(guess.v, float), 0, pb.v_max), 0.0)
        mu = float(opt.penalty)
        delta = float(opt.trust_radius_mm)
        if guess.v is not None:  # warm start from a previous solution: start local
            delta = min(delta, float(opt.warm_trust_radius_mm))
        self.penalty_cost.UpdateCoefficients(self._penalty_vector(mu), 0.0)

        kw = float(opt.keepout_weight)

        def merit(parts):
            return parts[0] + mu * (parts[1] + kw * parts[2])

        parts = self.merit_parts(Xs, Us, Vs)
        phi = merit(parts)
        status, success, it = "iteration limit", False, 0
        history = []
        relinearise = True
        qp_time = 0.0
        expansions = 0
        deadline = opt.deadline_s
        for it in range(1, int(opt.max_iterations) + 1):
            if deadline is not None and time.perf_counter() > deadline:
                status = "time limit"
                break
            delta_used = delta
            R = Xs[:, :, [0, 2]]
            if relinearise:
                self._linearise(R, Vs)
            self._set_trust(R, delta, Vs)
            tq = time.perf_counter()
            res = self.qp.Solve(self.prog, None, self.solver_options)
            if not res.is_success() and self.retry_options is not None \
                    and res.get_solution_result().name == "kSolverSpecificError":
                res = self.qp.Solve(self.prog, None, self.retry_options)
            qp_time += time.perf_counter() - tq
            if not res.is_success():
                delta *= 0.3
                relinearise = False
                history.append({"iteration": it, "qp": res.get_solution_result().name})
                _say(verbose, f"  {label} it {it}: QP {res.get_solution_result().name}, trust -> {delta:.3g} mm")
                if delta < opt.trust_radius_min_mm:
                    status = f"QP failed ({res.get_solution_result().name})"
                    break
                continue
            zs = res.GetSolution(self.z)
            model = float(res.get_optimal_cost())
            Xn, Un, Vn = zs[self.iX], zs[self.iU], np.clip(self._full_v(zs), 0.0, pb.v_max)
            dv_bound = max(delta_used / opt.activation_trust_length_mm, opt.activation_trust_min)
            v_limited = dv_bound < pb.v_max and float(np.max(np.abs(Vn - Vs), initial=0.0)) > 0.9 * dv_bound
            Vn = self._correct_activations(Xn, Un, Vn)
            if self.allocate:
                Vn = self._allocate(Xn, Un, Vn)
            slack = float(np.sum(zs[self.iSlack]))
            pn = self.merit_parts(Xn, Un, Vn)
            phin = merit(pn)
            pred = phi - model
            ared = phi - phin
            step = float(np.max(np.abs(Xn[:, :, [0, 2]] - R)))
            rho = ared / pred if pred > 1e-14 else (1.0 if ared >= -1e-12 else -1.0)
            accepted = rho > 0.1
            history.append({"iteration": it, "merit": phin, "pred": pred, "ared": ared, "rho": rho,
                            "trust_mm": delta, "defect_mN": pn[3], "keepout_mm": pn[4], "mu": mu,
                            "accepted": bool(accepted)})
            _say(verbose, f"  {label} it {it:2d}: cost {pn[0]:.6g} merit {phin:.6g} "
                          f"defect {pn[3]:.2e} mN keep-out {pn[4]:.2e} mm trust {delta:.3g} mm "
                          f"rho {rho:.2f}{'' if accepted else ' (rejected)'}")
            if accepted:
                Xs, Us, Vs, parts, phi = Xn, Un, Vn, pn, phin
                relinearise = True
                if rho > 0.5 and step > 0.9 * delta:
                    delta = min(2.0 * delta, opt.trust_radius_max_mm)
                if self._sets_stale(Xs):
                    self._rebuild_sets(Xs, Vs)
                    pb = self.problem
                    Vs = self._correct_activations(Xs, Us, np.where(self.mask, Vs, 0.0))
                    self.penalty_cost.UpdateCoefficients(self._penalty_vector(mu), 0.0)
                    parts = self.merit_parts(Xs, Us, Vs)
                    phi = merit(parts)
                    _say(verbose, f"  {label}: coil sets remade ({self.num_v} activation variables)")
                    continue
            else:
                delta = 0.3 * min(delta, max(step, 1e-3))
                relinearise = False
            ok = parts[3] <= opt.defect_tol_mN and parts[4] <= opt.keepout_tol_mm
            if ok and accepted and opt.penalty_reset and not opt.stop_when_feasible and self.qp_name == "clarabel":
                # An l1 penalty far above the multipliers makes every step that trades cost
                # against a tiny defect look bad (the SCP stalls short of the optimum);
                # exactness needs only mu > |lambda|.
                lam = float(np.max(np.abs(res.GetDualSolution(self.fm_binding)), initial=0.0))
                mu_new = max(2.0 * lam, float(opt.penalty) * 1e-2)
                if mu_new < 0.5 * mu:
                    mu = mu_new
                    self.penalty_cost.UpdateCoefficients(self._penalty_vector(mu), 0.0)
                    phi = merit(parts)
                    pred = phi  # re-evaluate convergence on the next iteration
            if ok and opt.stop_when_feasible:
                status, success = "feasible", True
                break
            if ok and abs(pred) <= opt.rtol * max(abs(phi), 1e-9):
                limited = ((step > 0.9 * delta_used or v_limited)
                           and delta_used < opt.trust_radius_max_mm)
                if limited and expansions < int(opt.trust_expansions):
                    # Small predicted reduction only because the step hit a small trust
                    # region: not yet a KKT point; widen the region and continue.
                    expansions += 1
                    delta = min(4.0 * max(delta, delta_used), opt.trust_radius_max_mm)
                    continue
                # The current (feasible) iterate cannot be improved by the model: a KKT point.
                status, success = "converged", True
                break
            if (not ok and slack > 1e-6 and step < 0.5 * delta and mu < opt.penalty_max):
                # The QP preferred violating the linearised constraints: raise the penalty.
                mu = min(mu * 10.0, opt.penalty_max)
                self.penalty_cost.UpdateCoefficients(self._penalty_vector(mu), 0.0)
                phi = merit(parts)
            if delta < opt.trust_radius_min_mm:
                status = "converged" if ok else "trust region collapsed (locally infeasible)"
                success = ok
                break
        x, u, v = Xs / POS, Us / FORCE, Vs
        viol = evaluate(pb, x, u, v, T)
        success = success and feasible(viol)
        if not success and status in ("converged", "feasible"):
            status = "constraint tolerance not met"
        sol = NlpSolution(x=x, u=u, v=v, T=T, solver=f"scp/{self.qp_name}", status=status,
                          success=success, iterations=it, wall_time_s=time.perf_counter() - t0,
                          cost=cost_si(pb, x, u, v, T) if not pb.min_time else T,
                          violations=viol, history=history, ball_coils=pb.ball_coils, qp_time_s=qp_time,
                          num_variables=self.num_variables, num_activation_variables=self.num_v,
                          coil_set_rebuilds=self.rebuilds, repair=self.repair_info)
        return sol


def _unit(d, fallback):
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    small = n < 1e-9
    return np.where(small, fallback, d / np.where(small, 1.0, n))


def solve_scp(problem: NlpProblem, guess: Guess, options: ScpOptions | dict | None = None,
              verbose: bool = True) -> NlpSolution:
    """Fixed-horizon SCP solve of eq. 4.12 (see the module docstring); iterations are
    logged at INFO (DEBUG unless ``verbose``)."""
    prog = ScpProgram(problem, options)
    sol = prog.solve(guess, verbose=verbose)
    sol.wall_time_s += prog.build_time_s
    return sol


def time_scale(sol_x, sol_u, sol_v, T_from, T_to, v_max: float = 1.0):
    """Re-time a held-force trajectory from horizon T_from to T_to (exact for the double
    integrator, a warm start with drag): velocities scale by c = T_from/T_to, forces and
    activations by c^2 (activations clipped to [0, v_max])."""
    c = T_from / T_to
    x = sol_x.copy()
    x[:, :, [1, 3]] *= c
    return x, sol_u * c * c, np.clip(sol_v * c * c, 0.0, v_max)


def force_bound(problem: NlpProblem, samples: int = 40) -> float:
    """An upper bound [N] on the force magnitude any activation in [0,1]^K' gives on the plate."""
    p = problem.platform
    g = np.linspace(p.plate_min, p.plate_max, samples)
    pts = np.array(np.meshgrid(g[:, 0], g[:, 1])).reshape(2, -1).T
    G = p.G(pts, problem.coils)  # (S, 2, K)
    fb = problem.v_max * np.sum(np.linalg.norm(G, axis=1), axis=1)
    # The grid may miss the peak slightly: pad by 25 %.
    return 1.25 * float(fb.max())


def minimum_time_scp(problem: NlpProblem, guess: Guess, options: ScpOptions | dict | None = None,
                     t_tol: float = 0.002, t_upper: float | None = None, verbose: bool = True):
    """Phase 1 of Algorithm 2 by bisection on T with fixed-horizon SCP feasibility solves.

    ``problem.horizon`` must be None.  Starts from ``guess`` (with ``guess.T`` a horizon
    believed feasible, doubled until feasible), then bisects between the physical lower
    bound 2 sqrt(D m / F_max) and the best feasible T until the bracket is below ``t_tol``.
    Each solve is warm-started by re-timing the best feasible trajectory.
    Returns (NlpSolution at the smallest feasible T, list of (T, feasible)).
    """
    if not problem.min_time:
        raise ValueError("minimum_time_scp needs problem.horizon = None")
    t0 = time.perf_counter()
    opts = ScpOptions.parse(options).override(stop_when_feasible=True).with_defaults(max_iterations=30)
    prog = ScpProgram(problem, opts)
    p = problem.platform
    dist = float(np.max(np.linalg.norm(problem.x_goal[:, [0, 2]] - problem.x_start[:, [0, 2]], axis=1)))
    zero_v = np.allclose(problem.x_start[:, [1, 3]], 0) and np.allclose(problem.x_goal[:, [1, 3]], 0)
    lo = 2.0 * np.sqrt(dist * p.m_eff / force_bound(problem)) if zero_v else problem.horizon_bounds[0]
    lo = max(lo, problem.horizon_bounds[0])
    T_hi = guess.T if guess.T is not None else (t_upper or 1.0)
    trials = []
    best = None
    total_it = 0
    xg, ug, vg, Tg = guess.x, guess.u, guess.v, T_hi

    def attempt(T, x, u, v, T_from):
        nonlocal total_it
        prog.set_horizon(T)
        if T_from is not None and u is not None:
            x, u, v = time_scale(x, u, v if v is not None else np.zeros((problem.num_knots - 1, problem.K)),
                                 T_from, T, problem.v_max)
        sol = prog.solve(Guess(x=x, u=u, v=v), label=f"scp T={T * 1e3:.1f} ms", verbose=verbose)
        total_it += sol.iterations
        trials.append((float(T), bool(sol.success)))
        _say(verbose, f"  min-time: T = {T * 1e3:.1f} ms {'feasible' if sol.success else 'not feasible'} "
                      f"({sol.iterations} it)")
        return sol

    # Find a feasible upper bound.
    for _ in range(6):
        sol = attempt(T_hi, xg, ug, vg, Tg if ug is not None else None)
        if sol.success:
            best = sol
            break
        lo = T_hi
        T_hi *= 2.0
        if T_hi > problem.horizon_bounds[1]:
            break
    if best is None:
        sol.wall_time_s = time.perf_counter() - t0
        sol.iterations = total_it
        sol.status = f"no feasible horizon up to {T_hi / 2 * 1e3:.0f} ms"
        return sol, trials
    hi = best.T
    while hi - lo > t_tol:
        mid = 0.5 * (lo + hi)
        sol = attempt(mid, best.x, best.u, best.v, best.T)
        if sol.success:
            best, hi = sol, mid
        else:
            lo = mid
    best.iterations = total_it
    best.wall_time_s = time.perf_counter() - t0 + prog.build_time_s
    best.status = f"minimum time by bisection, bracket [{lo * 1e3:.1f}, {hi * 1e3:.1f}] ms"
    best.cost = best.T
    return best, trials


def keepout_repair(problem: NlpProblem, x: np.ndarray, T: float, max_iterations: int = 15,
                   verbose: bool = True):
    """Phase 0 for seeds that violate the keep-out constraints (reduced-margin RRT* paths,
    straight lines through obstacles): the minimum-force double-integrator trajectory
    (forces unconstrained by the coils) with exact dynamics, plate bounds, boundary states
    and the separation and clearance constraints as conservative half-planes about the
    last iterate (convex-concave procedure; each QP's solution satisfies the true
    constraints, so the iterates are feasible from the first QP that is).  Returns
    (x (N, M, 4), u (N-1, M, 2), info dict) in SI; the input if no QP succeeds."""
    from pydrake.solvers import ClarabelSolver, MathematicalProgram
    pb, p = problem, problem.platform
    N, M = pb.num_knots, pb.M
    pairs = pb.pairs
    cc_all, rad_all = pb.all_circles()
    C = len(rad_all)
    Ad, Bd = discrete_dynamics(p, T / (N - 1), pb.drag)
    Xs = x.copy()
    info = {"iterations": 0, "success": False}
    lo, hi = p.plate_min * POS, p.plate_max * POS
    for it in range(1, max_iterations + 1):
        prog = MathematicalProgram()
        X = prog.NewContinuousVariables(N * M * 4, "x").reshape(N, M, 4)
        U = prog.NewContinuousVariables((N - 1) * M * 2, "u").reshape(N - 1, M, 2)
        nr, m4 = (N - 1) * M * 4, M * 4
        Ax = (sp.hstack([sp.kron(sp.eye((N - 1) * M), -Ad), sp.csc_matrix((nr, m4))])
              + sp.hstack([sp.csc_matrix((nr, m4)), sp.eye(nr)]))
        A = sp.hstack([Ax, sp.kron(sp.eye((N - 1) * M), -Bd)]).tocsc()
        prog.AddLinearEqualityConstraint(A, np.zeros(nr), np.concatenate([X.ravel(), U.ravel()]))
        prog.AddBoundingBoxConstraint(pb.x_start.ravel() * POS, pb.x_start.ravel() * POS, X[0].ravel())
        prog.AddBoundingBoxConstraint(pb.x_goal.ravel() * POS, pb.x_goal.ravel() * POS, X[-1].ravel())
        prog.AddBoundingBoxConstraint(np.tile(lo, (N - 2) * M), np.tile(hi, (N - 2) * M),
                                      X[1:-1][:, :, [0, 2]].ravel())
        R = Xs[:, :, [0, 2]] * POS
        rows, cols, vals, lbs = [], [], [], []
        idx = np.arange(N * M * 4).reshape(N, M, 4)[:, :, [0, 2]]
        r = 0
        for n in range(1, N - 1):
            for i, j in pairs:
                d = R[n, i] - R[n, j]
                nd = np.linalg.norm(d)
                e = d / nd if nd > 1e-9 else np.array([1.0, 0.0])
                if nd > pb.separation_m * POS + 40.0:
                    continue
                rows += [r] * 4
                cols += [idx[n, i, 0], idx[n, i, 1], idx[n, j, 0], idx[n, j, 1]]
                vals += [e[0], e[1], -e[0], -e[1]]
                lbs.append(pb.separation_m * POS)
                r += 1
            for k in range(M):
                for c in range(C):
                    cc = cc_all[n, c] * POS
                    d = R[n, k] - cc
                    nd = np.linalg.norm(d)
                    need = (rad_all[c] + pb.clearance_m) * POS
                    if nd > need + 40.0:
                        continue
                    e = d / nd if nd > 1e-9 else np.array([0.0, 1.0])
                    rows += [r] * 2
                    cols += [idx[n, k, 0], idx[n, k, 1]]
                    vals += [e[0], e[1]]
                    lbs.append(need + e @ cc)
                    r += 1
        if r:
            Ak = sp.csc_matrix((vals, (rows, cols)), shape=(r, N * M * 4))
            prog.AddLinearConstraint(Ak, np.array(lbs), np.full(r, np.inf), X.ravel())
        for n in range(N - 1):
            prog.AddQuadraticCost(2e-6 * np.eye(2 * M), np.zeros(2 * M), U[n].ravel(), is_convex=True)
        prog.SetInitialGuess(X.ravel(), (Xs * POS).ravel())
        res = ClarabelSolver().Solve(prog)
        info["iterations"] = it
        if not res.is_success():
            info["status"] = f"QP {res.get_solution_result().name}"
            break
        Xn = res.GetSolution(X.ravel()).reshape(N, M, 4) / POS
        Un = res.GetSolution(U.ravel()).reshape(N - 1, M, 2) / FORCE
        step = float(np.max(np.abs(Xn - Xs)[:, :, [0, 2]]))
        Xs, Us = Xn, Un
        info["success"] = True
        info["max_force_n"] = float(np.max(np.linalg.norm(Us, axis=-1)))
        _say(verbose, f"  keep-out repair it {it}: step {step * 1e3:.3f} mm, max force {info['max_force_n'] * 1e3:.1f} mN")
        if step < 1e-3 * 1e-3 * 50:  # 50 nm
            break
    if not info["success"]:
        return x, None, info
    return Xs, Us, info
