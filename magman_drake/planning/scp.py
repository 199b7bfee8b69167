"""Sequential convex programming for the trajectory NLP (thesis eq. 4.12-4.13).

The only non-convex parts of eq. 4.12 are the force model u = G(x) v and
the keep-out constraints; the dynamics are linear and both costs convex
quadratics.  Each SCP iteration solves one sparse QP in a Drake
``MathematicalProgram`` that is built once (:class:`ScpProgram`,
:mod:`~magman_drake.planning.scp_program`) and whose coefficients are updated
between iterations (the loop: :mod:`~magman_drake.planning.trust_region`; start
points: :mod:`~magman_drake.planning.keepout`):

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

from magman_drake.planning.keepout import (PROJECTION_FORCE_SCALE_N, PROJECTION_POSITION_TOL_M,
                                           dynamic_projection, keepout_repair)
from magman_drake.planning.nlp import Guess, NlpProblem, NlpSolution
from magman_drake.planning.options import DEFAULT_OPTIONS, ScpOptions
from magman_drake.planning.scp_program import MANY_BALL_CLARABEL, MANY_BALLS, ScpProgram

__all__ = ["ScpProgram", "ScpOptions", "DEFAULT_OPTIONS", "ScpError", "solve_scp", "minimum_time_scp", "time_scale",
           "force_bound", "dynamic_projection", "keepout_repair", "PROJECTION_POSITION_TOL_M",
           "PROJECTION_FORCE_SCALE_N", "MANY_BALLS", "MANY_BALL_CLARABEL"]

log = logging.getLogger(__name__)


def _say(verbose: bool, msg: str) -> None:
    """Log a progress line at INFO, or at DEBUG for a quiet inner solve."""
    log.log(logging.INFO if verbose else logging.DEBUG, msg)


class ScpError(RuntimeError):
    pass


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
