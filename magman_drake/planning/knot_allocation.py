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

All knots are solved as one block-diagonal sparse QP in Clarabel through
Drake (one solve, no Python loop over knots).  The equality is elastic
(``G v - u = s+ - s-``, slacks charged ``DEFECT_PENALTY`` per mN) so that a
knot whose force lies outside what its coils can give still gets an answer,
the least-defect one; ``defect_n`` reports it.  Clarabel runs without iterative
refinement of its KKT solves (a third less time on a replan's 67-knot allocation, the same
activations to 2e-5 and costs to 2e-11); a solve that fails is retried with it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from magman_drake.planning.nlp import FORCE, NlpProblem

DEFECT_PENALTY = 1e3   # per mN of force defect, far above the multipliers (~0.1 per mN)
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
    from pydrake.solvers import ClarabelSolver, MathematicalProgram, SolverOptions

    N, M, K = problem.num_knots, problem.M, problem.K
    mask = problem.knot_mask                                   # (N-1, K)
    G = knot_force_matrices(problem, x) * FORCE                # mN per unit activation
    nV = int(mask.sum())
    idx = np.full((N - 1, K), -1)
    idx[mask] = np.arange(nV)
    nrow = (N - 1) * M * 2
    rows = np.arange(nrow).reshape(N - 1, M, 2)
    # force rows: sum_j G[n, k, a, j] v[n, j] - s+ + s- = u[n, k, a]
    kn, jn = np.nonzero(mask)
    r_v = rows[kn].reshape(len(kn), M * 2).T.ravel()           # entry e, row (k, a): order (k a, e)
    c_v = np.tile(idx[kn, jn], M * 2)
    d_v = np.transpose(G[kn, :, :, jn], (1, 2, 0)).ravel()
    A = sp.csc_matrix((np.concatenate([d_v, -np.ones(nrow), np.ones(nrow)]),
                       (np.concatenate([r_v, np.arange(nrow), np.arange(nrow)]),
                        np.concatenate([c_v, nV + np.arange(nrow), nV + nrow + np.arange(nrow)]))),
                      shape=(nrow, nV + 2 * nrow))
    prog = MathematicalProgram()
    z = prog.NewContinuousVariables(nV + 2 * nrow, "z")
    b = (np.asarray(u, float) * FORCE).ravel()
    fm = prog.AddLinearEqualityConstraint(A, b, z)
    prog.AddBoundingBoxConstraint(np.zeros(nV), np.full(nV, problem.v_max), z[:nV])
    prog.AddBoundingBoxConstraint(0.0, np.inf, z[nV:])
    for n in range(N - 1):   # sum v'v, one small quadratic per knot (Hessians stay sparse)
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
    v = np.zeros((N - 1, K))
    if not res.is_success():
        return KnotAllocation(v=v, defect_n=np.full(N - 1, np.inf), cost=np.inf,
                              multipliers=np.zeros((N - 1, M, 2)), success=False)
    zs = res.GetSolution(z)
    v[mask] = np.clip(zs[:nV], 0.0, problem.v_max)
    defect = np.max(np.abs(np.einsum("nmak,nk->nma", G / FORCE, v) - np.asarray(u, float)), axis=(1, 2))
    lam = np.asarray(res.GetDualSolution(fm)).reshape(N - 1, M, 2) * FORCE
    return KnotAllocation(v=v, defect_n=defect, cost=float(np.sum(v * v)), multipliers=lam, success=True)
