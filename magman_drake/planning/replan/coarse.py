"""A warm-started replan solved on a coarser knot grid, then made exact on the control grid.

The replanner's plans (:mod:`~magman_drake.planning.replan`) must be ready within a
control tick or a few; most of an ordinary warm-started plan's time goes into the SCP's QPs
on the control grid (knots every ``period_s``) and the per-step knot allocations.
:func:`plan_coarse` instead

1. solves the SCP (with the planner's continuous-time margin rounds) on every
   ``factor``-th knot (knot spacing ``factor * period_s`` [s]), warm-started from the
   given trajectory sampled there;
2. refines the coarse solution exactly onto the control grid
   (:func:`~magman_drake.planning.refine.refine_solution`: each coarse held force [N] is
   held over its ``factor`` fine steps, so the fine states are the coarse arcs sampled:
   the dynamics hold exactly and the continuous-time separation and clearance are the
   coarse plan's);
3. gives every fine knot its minimum-current activations for the held forces at its own
   positions (:func:`~magman_drake.planning.knot_allocation.min_current_allocation`),
   which removes the force-model defect of holding the coarse activations;
4. if that leaves a constraint family above tolerance (a force the coils cannot give at
   a fine knot's position), the ordinary fine-grid SCP repairs it from there.

The result is a :class:`~magman_drake.planning.planner.PlanResult` like the planner's; its cost is at most
somewhat above the fine grid's optimum (forces held ``factor`` times longer, and the coarse SCP stops earlier
than a planner's: :data:`COARSE_SCP_OPTIONS`).  It is not a verified plan:
:func:`~magman_drake.planning.replan.verified_plan.plan_and_verify` checks it
(:func:`~magman_drake.planning.verify.verify_plan`) exactly as any plan.
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np

from magman_drake.planning import headroom
from magman_drake.planning.geometry import CONTINUOUS_TOL_M
from magman_drake.planning.knot_allocation import min_current_allocation
from magman_drake.planning.nlp import Guess, NlpSolution, cost_si, evaluate, feasible
from magman_drake.planning.planner import KNOT_MARGIN_M, solve_fixed_horizon, window_repair
from magman_drake.planning.refine import refine_solution
from magman_drake.planning.task import PlanResult, PlanTask
from magman_drake.trajectory import Trajectory

log = logging.getLogger(__name__)

COARSE_KNOT_FACTOR = 3   # control periods per coarse knot interval (30 ms at 10 ms)
MIN_COARSE_INTERVALS = 6  # a horizon with fewer coarse intervals is planned on the control grid
# the coarse SCP's settings where the scenario gives none: no exact per-knot allocation after
# each step and a force-model tolerance of the plan check's 0.01 mN (step 3 gives every fine knot
# its own activations anyway); activation steps bounded by trust radius / 2 mm (at / 10 mm a
# trust radius shrunk to a fraction of a millimetre held |dv| to ~0.02 an iteration); and rtol
# 1e-2 (a replan's last iterations improve its cost by tenths of a percent)
COARSE_SCP_OPTIONS = {"exact_allocation": False, "activation_trust_length_mm": 2.0, "rtol": 1e-2,
                      "defect_tol_mN": 0.01}
COARSE_MAX_BALLS = 1     # more balls are planned on the control grid: for four balls (four_balls_current)
                         # the coarse SCP took 34-71 iterations (9-11 s) and its refinement needed a
                         # 30 s window repair, against 12 s for the ordinary warm-started plan


def coarse_factor_for(num_knots: int, factor: int = COARSE_KNOT_FACTOR, num_balls: int = 1) -> int | None:
    """``factor`` if it divides the N - 1 intervals of ``num_knots`` knots into at least
    :data:`MIN_COARSE_INTERVALS` coarse ones and there are at most :data:`COARSE_MAX_BALLS`
    balls, else None."""
    n = num_knots - 1
    ok = factor > 1 and num_balls <= COARSE_MAX_BALLS and n % factor == 0 and n // factor >= MIN_COARSE_INTERVALS
    return factor if ok else None


def coarse_guess(guess: Guess, factor: int) -> Guess:
    """The fine guess (N knots) on every ``factor``-th knot: states sampled, forces and
    activations averaged over each coarse interval."""
    x = np.asarray(guess.x, float)[::factor]
    u = np.asarray(guess.u, float)
    u = u.reshape(-1, factor, *u.shape[1:]).mean(axis=1)
    v = None if guess.v is None else np.asarray(guess.v, float).reshape(-1, factor, guess.v.shape[1]).mean(axis=1)
    return Guess(x=x, u=u, v=v, T=guess.T)


def _fine_solution(task: PlanTask, sol: NlpSolution, factor: int, N: int, T: float):
    """The coarse solution refined onto the N knots with per-knot minimum-current
    activations: (fine problem, NlpSolution (success: every family within tolerance),
    whether its activations are that allocation (False: it failed, the held ones kept))."""
    g = refine_solution(task.platform, sol, factor, task.cfg.model_drag_n_s_per_m)
    problem = task.problem(N, T, g.x, KNOT_MARGIN_M, KNOT_MARGIN_M)
    a = min_current_allocation(problem, g.x, g.u)
    v = np.where(a.success, a.v, np.where(problem.knot_mask, g.v, 0.0))
    viol = evaluate(problem, g.x, g.u, v, T)
    ok = bool(a.success) and feasible(viol)
    fine = NlpSolution(x=g.x, u=g.u, v=v, T=T, solver=sol.solver, status=f"{sol.status}; refined x{factor}, "
                       f"per-knot allocation {'exact' if ok else 'short'}", success=ok,
                       iterations=sol.iterations, wall_time_s=sol.wall_time_s, cost=cost_si(problem, g.x, g.u, v, T),
                       violations=viol, history=sol.history, ball_coils=problem.ball_coils, qp_time_s=sol.qp_time_s,
                       num_variables=sol.num_variables, num_activation_variables=int(problem.knot_mask.sum()),
                       coil_set_rebuilds=sol.coil_set_rebuilds)
    return problem, fine, bool(a.success)


def _repair(task: PlanTask, problem, fine: NlpSolution, allocated: bool):
    """The refined plan's knots that miss a constraint family repaired window by window
    (:func:`~magman_drake.planning.polish.window_polish`, the planner's repair of refined
    coarse solutions; ``allocated``: its activations are the per-knot allocation); (solution,
    continuous-time distances) (success False if that fails or leaves the separation or
    clearance short between the knots)."""
    sol = window_repair(task, problem, Guess(x=fine.x, u=fine.u, v=fine.v, T=fine.T), allocated=allocated)
    sol.iterations += fine.iterations
    sol.wall_time_s += fine.wall_time_s
    task.phases.append({"phase": "window repair", **sol.report(), "knots": problem.num_knots,
                        "windows": [[int(a), int(b)] for a, b in sol.windows]})
    cont = task.continuous(sol)
    if max(task.shortfalls(cont)) > CONTINUOUS_TOL_M:
        sol.success, sol.status = False, f"{sol.status}; continuous-time separation or clearance short"
    return sol, cont


def plan_coarse(scenario, platform, period_s: float, initial: Trajectory, factor: int = COARSE_KNOT_FACTOR,
                moving=None) -> PlanResult | None:
    """Plan ``scenario`` (a fixed horizon) warm-started from ``initial`` (on its N control
    knots, period ``period_s`` [s]) on every ``factor``-th knot, refined exactly onto the
    control grid (module docstring); ``moving``: keep-out circles moving with the knots, as
    :func:`~magman_drake.planning.planner.plan` takes them.  Returns a PlanResult, or None when the horizon has
    too few coarse intervals or too many balls (:func:`coarse_factor_for`): plan it the
    ordinary way.
    Raises PlanningError as the planner does."""
    t_start = time.perf_counter()
    task = PlanTask.from_scenario(scenario, platform, period_s, moving)
    task.configure(t_start)
    task.report.task.init = f"initial trajectory, coarse x{factor}"
    T, N, guess = task.initial_guess(initial, period_s)
    m = coarse_factor_for(N, factor, task.starts4.shape[0])
    if m is None:
        return None
    Nc = (N - 1) // m + 1
    fine_options = task.options
    task.options = dataclasses.replace(fine_options, scp=fine_options.scp.with_defaults(**COARSE_SCP_OPTIONS))
    try:
        _, sol, cont = solve_fixed_horizon(task, Nc, T, coarse_guess(guess, m))
    finally:
        task.options = fine_options
    problem, fine, allocated = _fine_solution(task, sol, m, N, T)
    task.phases.append({"phase": "refined", **fine.report(), "knots": N, "coarse_knots": Nc})
    if not fine.success:
        fine, cont = _repair(task, problem, fine, allocated)
    if not fine.success:
        log.info("coarse replan: the windowed repair failed (%s); fine-grid SCP from the refined plan", fine.status)
        problem, fine, cont = solve_fixed_horizon(task, N, T, Guess(x=fine.x, u=fine.u, v=fine.v, T=T))
    res = task.result(fine, cont, N, T, None, t_start)
    res.report.headroom = headroom.summary("off" if not scenario.plan.headroom else "warm start, as given")
    return res.with_report()
