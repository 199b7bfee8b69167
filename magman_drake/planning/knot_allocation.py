"""The minimum-current activations of a fixed trajectory, knot by knot.

For a trajectory (x, u) the current cost sum_n v_n'v_n separates by knot:
at knot n the cheapest activations that give the held forces are

    min  v'v   s.t.  G(r_n) v = u_n,  0 <= v <= v_max,  v_j = 0 outside the knot's coils,

the allocation QP of thesis eq. 1.17 without its regulariser and with the
force demand as an equality (``G(r_n)`` stacks the 2 force rows of every
ball over the knot's coils).  Any plan's activations can be checked against
this minimum, and replaced by it.  A least-squares fit of the force (BVLS,
what :func:`~magman_drake.planning.nlp.initial_activations` does) is not this QP: it
picks some v that gives the force, not the cheapest.

Each knot is solved through its dual: with multipliers lam of the force rows the
minimiser over the box is v(lam) = clip(G' lam / 2, 0, v_max), the dual function
q(lam) = v'v - lam'(G v - u) is concave and piecewise quadratic in the 2M multipliers,
and its gradient is u - G v(lam).  :func:`dual_newton` takes Newton steps on q for all
knots at once (a batch of 2M x 2M solves, Armijo backtracking; damped while fewer coils
are free than there are force rows).  A knot is done when |G v - u| <= ``NEWTON_TOL_MN``:
v(lam) then satisfies every optimality condition of the QP (it is on the box, it gives the
force, and it is the box's minimiser for these multipliers), so the answer is the
minimum, not an approximation of it.  Knots whose force lies outside what their coils can
give (the dual grows without bound) or that do not finish go to the elastic QP, all of
them in one block-diagonal sparse Clarabel solve through Drake: ``G v - u = s+ - s-``,
slacks charged ``DEFECT_PENALTY`` per mN, so that such a knot still gets an answer, the
least-defect one; ``defect_n`` reports it.  Clarabel runs without iterative refinement
of its KKT solves; a solve that fails is retried with it.  A whole allocation of a one-ball
task's 180 knots takes about 5 ms this way against 15 ms with Clarabel on every knot, and the
Newton answers are the more accurate (Clarabel's interior point stops ~1e-7 above in cost).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from magman_drake.planning.nlp import FORCE, NlpProblem

DEFECT_PENALTY = 1e3   # per mN of force defect, far above the multipliers (~0.1 per mN)
NEWTON_TOL_MN = 1e-9  # force residual [mN] at which the dual Newton solve of a knot is done
TOLERANCES = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10}


@dataclass
class KnotAllocation:
    """Result of :func:`min_current_allocation`.

    v: (N-1, K') activations (zero outside each knot's coil set).
    defect_n: (N-1,) worst |G(r_n) v_n - u_n| per knot [N].
    cost: sum v'v (the current cost of eq. 4.6 at these activations).
    multipliers: (N-1, M, 2) force-row multipliers d(cost)/d(u) [1/N] (the sensitivity
        of each knot's minimum cost to its held force).
    success: the QP solved.
    """

    v: np.ndarray
    defect_n: np.ndarray
    cost: float
    multipliers: np.ndarray
    success: bool


def separates_by_knot(problem: NlpProblem) -> bool:
    """Whether the problem's cost is the per-knot sum v'v this module minimises (current
    cost, fixed horizon, no eta term)."""
    return problem.cost == "current" and not problem.min_time and problem.eta == 0


def knot_force_matrices(problem: NlpProblem, x) -> np.ndarray:
    """G(r_n) of every knot over the problem's coils: (N-1, M, 2, K') [N per unit activation]."""
    N, M = problem.num_knots, problem.M
    r = np.asarray(x)[:-1][:, :, [0, 2]]
    return problem.platform.G(r.reshape(-1, 2), problem.coils).reshape(N - 1, M, 2, problem.K)


def min_current_allocation(problem: NlpProblem, x, u) -> KnotAllocation:
    """The per-knot minimum of sum v'v that gives the held forces (module docstring).

    Args:
        problem: coils, per-knot coil sets (``knot_mask``) and ``v_max``.
        x: (N, M, 4) states [m, m/s]; u: (N-1, M, 2) held forces [N].
    """
    N, M, K = problem.num_knots, problem.M, problem.K
    mask = problem.knot_mask                                   # (N-1, K)
    G = knot_force_matrices(problem, x).reshape(N - 1, 2 * M, K) * FORCE * mask[:, None, :]  # mN
    b = np.asarray(u, float).reshape(N - 1, 2 * M) * FORCE
    v, lam, done = dual_newton(G, b, problem.v_max)
    if not done.all():   # unreachable forces (or a degenerate dual): the elastic QP on those knots
        bad = ~done
        vb, lb, ok = _elastic_qp(G[bad], b[bad], mask[bad], problem.v_max)
        if not ok:
            return KnotAllocation(v=np.zeros((N - 1, K)), defect_n=np.full(N - 1, np.inf), cost=np.inf,
                                  multipliers=np.zeros((N - 1, M, 2)), success=False)
        v[bad], lam[bad] = vb, lb
    defect = np.max(np.abs(np.einsum("nrk,nk->nr", G, v) - b), axis=1) / FORCE
    return KnotAllocation(v=v, defect_n=defect, cost=float(np.sum(v * v)),
                          multipliers=lam.reshape(N - 1, M, 2) * FORCE, success=True)


def dual_newton(G, b, v_max: float, max_iterations: int = 15, tol: float = NEWTON_TOL_MN):
    """min v'v s.t. G_n v = b_n, 0 <= v <= v_max for every knot n at once, by Newton's method on
    the dual (module docstring).

    Args:
        G: (B, R, K) force rows [mN per unit activation] (zero columns: coils not in the set);
        b: (B, R) forces [mN]; v_max: activation bound.
    Returns:
        (v (B, K), lam (B, R) = d(cost)/d(b) [1/mN], done (B,): |G v - b| <= tol on that knot).
    """
    B, R, K = G.shape
    eye = np.eye(R)
    gram = np.einsum("brk,bsk->brs", G, G)
    reg = 1e-12 * np.maximum(np.einsum("brr->b", gram), 1e-300)[:, None, None] * eye
    lam = 2.0 * np.linalg.solve(gram + reg, b[..., None])[..., 0]   # the unbounded minimum
    v, g, q = _dual_point(G, b, lam, v_max)
    done = np.max(np.abs(g), axis=1) <= tol
    given_up = np.zeros(B, bool)   # multipliers beyond the elastic QP's penalty: its slacks are used
    for _ in range(max_iterations):
        if done.all():
            break
        act = ~done
        Ga, va = G[act], v[act]
        free = (va > 0.0) & (va < v_max)
        # too few free coils for the force rows: the dual is flat along some direction there,
        # so the step is damped by a share of the whole Gram matrix (Levenberg-Marquardt)
        damp = np.where(free.sum(axis=1) < R, 1e-2, 0.0)[:, None, None]
        H = 0.5 * (np.einsum("brk,bk,bsk->brs", Ga, free.astype(float), Ga) + damp * gram[act]) + reg[act]
        step = np.linalg.solve(H, g[act][..., None])[..., 0]
        la, ba, qa = lam[act], b[act], q[act]
        slope = np.einsum("br,br->b", g[act], step)
        t, pending = np.ones(len(la)), np.ones(len(la), bool)
        for _ in range(10):    # Armijo backtracking on the concave dual, knot by knot
            cand = la + t[:, None] * step
            vc, gc, qc = _dual_point(Ga, ba, cand, v_max)
            ok = qc >= qa + 1e-4 * t * slope - 1e-15 * np.abs(qa)
            new = pending & ok
            la[new], va[new] = cand[new], vc[new]
            sel = np.flatnonzero(act)[new]
            g[sel], q[sel] = gc[new], qc[new]
            pending &= ~ok
            if not pending.any():
                break
            t = np.where(pending, 0.5 * t, t)
        lam[act], v[act] = la, va
        done = np.max(np.abs(g), axis=1) <= tol
        given_up |= ~done & (np.max(np.abs(lam), axis=1) > 2.0 * DEFECT_PENALTY)
        done |= given_up
    done &= ~given_up
    return v, lam, done


def _dual_point(G, b, lam, v_max):
    """v(lam) = clip(G'lam / 2, 0, v_max), the dual's gradient b - G v and its value."""
    v = np.clip(0.5 * np.einsum("brk,br->bk", G, lam), 0.0, v_max)
    g = b - np.einsum("brk,bk->br", G, v)
    return v, g, np.einsum("bk,bk->b", v, v) + np.einsum("br,br->b", lam, g)


def _elastic_qp(G, b, mask, v_max: float):
    """The elastic allocation QP (module docstring) of the knots given, in one Clarabel solve:
    (v (B, K), lam (B, R) [1/mN], success)."""
    from pydrake.solvers import ClarabelSolver, MathematicalProgram, SolverOptions

    B, R, K = G.shape
    nV = int(mask.sum())
    idx = np.full((B, K), -1)
    idx[mask] = np.arange(nV)
    nrow = B * R
    rows = np.arange(nrow).reshape(B, R)
    # force rows: sum_j G[n, r, j] v[n, j] - s+ + s- = b[n, r]
    kn, jn = np.nonzero(mask)
    r_v = rows[kn].T.ravel()                                   # entry e, row r: order (r, e)
    c_v = np.tile(idx[kn, jn], R)
    d_v = G[kn, :, jn].T.ravel()
    A = sp.csc_matrix((np.concatenate([d_v, -np.ones(nrow), np.ones(nrow)]),
                       (np.concatenate([r_v, np.arange(nrow), np.arange(nrow)]),
                        np.concatenate([c_v, nV + np.arange(nrow), nV + nrow + np.arange(nrow)]))),
                      shape=(nrow, nV + 2 * nrow))
    prog = MathematicalProgram()
    z = prog.NewContinuousVariables(nV + 2 * nrow, "z")
    fm = prog.AddLinearEqualityConstraint(A, b.ravel(), z)
    prog.AddBoundingBoxConstraint(np.zeros(nV), np.full(nV, v_max), z[:nV])
    prog.AddBoundingBoxConstraint(0.0, np.inf, z[nV:])
    for n in range(B):   # sum v'v, one small quadratic per knot (Hessians stay sparse)
        vn = z[idx[n, mask[n]]]
        prog.AddQuadraticCost(2.0 * np.eye(vn.size), np.zeros(vn.size), vn, is_convex=True)
    prog.AddLinearCost(np.full(2 * nrow, DEFECT_PENALTY), 0.0, z[nV:])
    for refine in (0, 1):
        opts = SolverOptions()
        for k, val in {**TOLERANCES, "iterative_refinement_enable": refine}.items():
            opts.SetOption(ClarabelSolver.id(), k, val)
        res = ClarabelSolver().Solve(prog, None, opts)
        if res.is_success():
            break
    v = np.zeros((B, K))
    if not res.is_success():
        return v, np.zeros((B, R)), False
    v[mask] = np.clip(res.GetSolution(z)[:nV], 0.0, v_max)
    return v, np.asarray(res.GetDualSolution(fm)).reshape(B, R), True
