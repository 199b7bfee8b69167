"""Phase 1 of the minimum-time scheme (thesis Algorithm 2) from several initial paths.

:func:`min_time_multistart` runs the SCP's bisection over T
(:func:`~magman_drake.planning.scp.minimum_time_scp`) from the initial path and sideways
detours of it (:func:`~magman_drake.planning.initial_path.detour_paths`); the shortest
feasible T seeds phase 2 through :func:`resample`.
"""

from __future__ import annotations

import logging

import numpy as np

from magman_drake.planning.initial_path import seed_states
from magman_drake.planning.nlp import Guess, NlpProblem, NlpSolution
from magman_drake.planning.options import ScpOptions
from magman_drake.planning.scp import minimum_time_scp, time_scale

log = logging.getLogger(__name__)

# No new start after this many phase-1 SCP iterations: an iteration count, not wall time,
# so that the plan does not depend on the machine's load.
MIN_TIME_BUDGET_ITERATIONS = 1600


def resample(sol: NlpSolution, N2: int, T2: float, v_max: float = 1.0) -> Guess:
    """Phase-1 solution re-timed to T2 [s] and interpolated onto N2 knots (Algorithm 2,
    line 6); activations clipped to [0, v_max]."""
    x, u, v = time_scale(sol.x, sol.u, sol.v, sol.T, T2, v_max)
    N1 = x.shape[0]
    s1 = np.linspace(0.0, 1.0, N1)
    s2 = np.linspace(0.0, 1.0, N2)
    x2 = np.empty((N2,) + x.shape[1:])
    for k in range(x.shape[1]):
        for c in range(4):
            x2[:, k, c] = np.interp(s2, s1, x[:, k, c])
    idx = np.minimum((s2[:-1] * (N1 - 1)).astype(int), N1 - 2)
    return Guess(x=x2, u=u[idx], v=v[idx], T=T2)


def min_time_multistart(problem: NlpProblem, paths, starts4, goals4, options: ScpOptions | dict, T_seed: float = 1.0,
                        budget_iterations: int = MIN_TIME_BUDGET_ITERATIONS):
    """Phase 1 of Algorithm 2 from several initial paths: :func:`minimum_time_scp` (bisection
    over T with fixed-horizon feasibility solves) from each path's seed timed at ``T_seed``
    [s]; paths not started within ``budget_iterations`` SCP iterations of phase 1 are skipped.

    problem: the phase-1 problem (horizon None, N' knots); paths: as :func:`detour_paths`;
    starts4, goals4: (M, 4) boundary states [m, m/s].
    Returns (best NlpSolution (shortest feasible T; the first start's solution if none is
    feasible), trials of the best start, rows [{path, T_s, status, success, iterations,
    wall_time_s}], solutions (one NlpSolution or None per path))."""
    N1 = problem.num_knots
    rows, sols = [], []
    best, best_trials = None, []
    spent = 0
    for label, path in paths:
        if sols and spent > budget_iterations:
            rows.append({"path": label, "T_s": None, "status": "skipped (phase-1 iteration budget)",
                         "success": False, "iterations": 0, "wall_time_s": 0.0})
            sols.append(None)
            continue
        x = seed_states(path, starts4, goals4, problem.platform, N1, T_seed)
        s, trials = minimum_time_scp(problem.with_coil_sets(x), Guess(x=x, T=T_seed), options, verbose=False)
        rows.append({"path": label, "T_s": float(s.T) if s.success else None, "status": s.status,
                     "success": bool(s.success), "iterations": int(s.iterations),
                     "wall_time_s": float(s.wall_time_s)})
        sols.append(s)
        spent += int(s.iterations)
        log.info(f"  phase 1 from {label}: "
                 + (f"T = {s.T * 1e3:.1f} ms" if s.success else f"failed ({s.status})")
                 + f", {s.iterations} it, {s.wall_time_s:.2f} s")
        if best is None or (s.success and (not best.success or s.T < best.T - 1e-12)):
            best, best_trials = s, trials
    return best, best_trials, rows, sols
