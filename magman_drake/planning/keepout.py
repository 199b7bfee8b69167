"""Start points of the SCP: the dynamically exact projection of a guess and the keep-out repair.

:func:`dynamic_projection` gives the held-force trajectory (exact dynamics and boundary
states) closest to a guess's positions; :func:`keepout_repair` moves a seed that violates
the separation or clearance constraints to a minimum-force trajectory that satisfies
them (convex-concave procedure with Clarabel QPs).  Inputs and outputs in SI; the QPs in
the scaled units of :mod:`magman_drake.planning.nlp` (mm, mN).
"""

from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp

from magman_drake.planning.nlp import FORCE, POS, NlpProblem, discrete_dynamics

log = logging.getLogger(__name__)

KEEPOUT_NEAR_MM = 40.0           # keep-out rows only for pairs / circles within this of the bound [mm]
KEEPOUT_FORCE_WEIGHT = 1e-6      # weight of sum |u|^2 [mN^2] in the repair QP
KEEPOUT_STEP_TOL_M = 1e-3 * 1e-3 * 50   # the repair stops when no position moves more than this [m] (0.05 mm)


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


def _keepout_rows(pb: NlpProblem, R: np.ndarray):
    """The separation and clearance half-planes about positions R (N, M, 2) [mm] as a
    sparse (rows, N M 4) matrix over the states and its lower bounds (None if no pair or
    circle is near its bound)."""
    N, M = pb.num_knots, pb.M
    cc_all, rad_all = pb.all_circles()
    C = len(rad_all)
    rows, cols, vals, lbs = [], [], [], []
    idx = np.arange(N * M * 4).reshape(N, M, 4)[:, :, [0, 2]]
    r = 0
    for n in range(1, N - 1):
        for i, j in pb.pairs:
            d = R[n, i] - R[n, j]
            nd = np.linalg.norm(d)
            e = d / nd if nd > 1e-9 else np.array([1.0, 0.0])
            if nd > pb.separation_m * POS + KEEPOUT_NEAR_MM:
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
                if nd > need + KEEPOUT_NEAR_MM:
                    continue
                e = d / nd if nd > 1e-9 else np.array([0.0, 1.0])
                rows += [r] * 2
                cols += [idx[n, k, 0], idx[n, k, 1]]
                vals += [e[0], e[1]]
                lbs.append(need + e @ cc)
                r += 1
    if not r:
        return None, None
    return sp.csc_matrix((vals, (rows, cols)), shape=(r, N * M * 4)), np.array(lbs)


def _repair_qp(pb: NlpProblem, Ad, Bd, Xs: np.ndarray):
    """One QP of the keep-out repair about the states Xs (N, M, 4) [m]: (program, X, U)."""
    from pydrake.solvers import MathematicalProgram
    p = pb.platform
    N, M = pb.num_knots, pb.M
    lo, hi = p.plate_min * POS, p.plate_max * POS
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
    Ak, lbs = _keepout_rows(pb, Xs[:, :, [0, 2]] * POS)
    if Ak is not None:
        prog.AddLinearConstraint(Ak, lbs, np.full(len(lbs), np.inf), X.ravel())
    for n in range(N - 1):
        prog.AddQuadraticCost(2 * KEEPOUT_FORCE_WEIGHT * np.eye(2 * M), np.zeros(2 * M), U[n].ravel(), is_convex=True)
    prog.SetInitialGuess(X.ravel(), (Xs * POS).ravel())
    return prog, X, U


def keepout_repair(problem: NlpProblem, x: np.ndarray, T: float, max_iterations: int = 15,
                   verbose: bool = True):
    """Phase 0 for seeds that violate the keep-out constraints (reduced-margin RRT* paths,
    straight lines through obstacles): the minimum-force double-integrator trajectory
    (forces unconstrained by the coils) with exact dynamics, plate bounds, boundary states
    and the separation and clearance constraints as conservative half-planes about the
    last iterate (convex-concave procedure; each QP's solution satisfies the true
    constraints, so the iterates are feasible from the first QP that is).  Progress is
    logged at INFO (DEBUG unless ``verbose``).  Returns (x (N, M, 4), u (N-1, M, 2), info
    dict) in SI; the input if no QP succeeds."""
    from pydrake.solvers import ClarabelSolver
    pb = problem
    N, M = pb.num_knots, pb.M
    Ad, Bd = discrete_dynamics(pb.platform, T / (N - 1), pb.drag)
    Xs = x.copy()
    info = {"iterations": 0, "success": False}
    for it in range(1, max_iterations + 1):
        prog, X, U = _repair_qp(pb, Ad, Bd, Xs)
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
        log.log(logging.INFO if verbose else logging.DEBUG,
                f"  keep-out repair it {it}: step {step * 1e3:.3f} mm, max force {info['max_force_n'] * 1e3:.1f} mN")
        if step < KEEPOUT_STEP_TOL_M:
            break
    if not info["success"]:
        return x, None, info
    return Xs, Us, info
