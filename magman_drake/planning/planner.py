"""The trajectory planner: Algorithms 1 and 2 of the thesis (4.5).

:func:`plan` turns a :class:`~magman_drake.scenario.Scenario` into a :class:`PlanResult`: an initial
path (RRT* or the straight line, :mod:`~magman_drake.planning.initial_path`), the per-knot coil
sets, the NLP of eq. 4.12 solved by the scenario's solver (``scp`` default, ``ipopt`` or ``snopt``),
the continuous-time check of separation and clearance between the knots (tightening
the knot margins and re-solving a few rounds if needed), and for ``horizon: min`` the
two-phase minimum-time scheme (phase 1 with the SCP is a multi-start over the initial
path and sideways detours of it, :mod:`~magman_drake.planning.min_time`; the shortest
feasible T seeds phase 2; ``solver_options: {min_time_starts: false}`` turns it off).

Several balls for which RRT* finds no path at the full margin are seeded with
their straight lines bent sideways (every ball to the same side), which the SCP's
keep-out repair makes clear.  Fixed horizons are solved coarse-to-fine
(:mod:`~magman_drake.planning.refine`); a fine problem with more than
:data:`WINDOW_MIN_ACTIVATIONS` activation variables is not re-solved whole but
repaired window by window from the refined coarse solution
(:mod:`magman_drake.planning.polish`; ``solver_options: {fine_solve: full}`` re-solves it
whole, ``window`` always repairs).

A failed solve raises :class:`PlanningError` (a MagmanError) whose ``.report`` holds
the report so far; a trajectory is never handed on unless every constraint family
holds to tolerance.  Progress goes to the ``magman_drake.planning`` loggers (INFO).
"""

from __future__ import annotations

import dataclasses
import logging
import time
import numpy as np

from magman_drake.atomic import atomic_path
from magman_drake.model.platform import Platform
from magman_drake.planning import headroom, rest
from magman_drake.planning.geometry import CONTINUOUS_TOL_M
from magman_drake.planning.initial_path import DetourPath, detour_paths, initial_path, seed_states
from magman_drake.planning.min_time import min_time_multistart, resample
from magman_drake.planning.nlp import (DEFAULT_TOLERANCES, Guess, NlpProblem, NlpSolution, StopReason, cost_si,
                                       discrete_dynamics, evaluate, worst_family)
from magman_drake.planning.polish import WINDOW_MAX_KNOTS, window_polish
from magman_drake.planning.refine import (coarse_factor, continuation_solve, on_solution_sets, optimality,
                                          refine_fine, refine_solution, with_min_current)
from magman_drake.planning.report import NOT_SET, PlanningError, PlanningTimeLimit, fail
from magman_drake.planning.scp import minimum_time_scp, solve_scp, time_scale
from magman_drake.planning.solvers import NlpSolver
from magman_drake.planning.task import COIL_MARGIN_M, PlanResult, PlanTask
from magman_drake.planning.verify import verify_plan
from magman_drake.scenario import Scenario
from magman_drake.trajectory import Trajectory, knot_count, minimum_jerk

__all__ = ["PlanResult", "PlanTask", "PlanningError", "PlanningTimeLimit", "plan", "solve_fixed_horizon",
           "window_repair", "coarse_factor", "continuation_solve", "detour_paths", "min_time_multistart",
           "refine_solution", "DetourPath", "CONTINUOUS_TOL_M", "COIL_MARGIN_M", "KNOT_MARGIN_M",
           "COARSE_WINDOW_SEPARATION_M"]

log = logging.getLogger(__name__)

MARGIN_ROUNDS = 3          # continuous-time re-solves
WINDOW_MIN_ACTIVATIONS = 6000   # fine problems with more activation variables are repaired
                                # window by window from the refined coarse solution (polish.py)
WINDOW_WARM_TRUST_MM = 3.0      # their SCP's initial trust radius [mm] (a whole-problem warm start: 1 mm)
KNOT_MARGIN_M = 1e-4       # added to the knot constraints [m]: the arcs between knots bulge ~h^2 a / 8
# ... and to the separation of a coarse grid whose refinement is repaired window by window [m]: two
# balls passing at speed v cut the chord between coarse knots h apart by ~(v h)^2 / (8 d) (16 balls
# on 8 x 8: 0.52 mm at 270 mm/s, 40 ms), which a window cannot repair next to its fixed end states;
# a refinement that still misses it re-solves the coarse grid once with a larger margin.  Measured
# (cost against 0.1 mm): 0.5 mm: eight balls +1.8 %, 10 balls +2.3 %, 14 dense +2.9 %, 16 dense
# verified in 105 s; 1 mm: +4.2 %, +5.9 %, +7.4 %, 73 s; 0.1 mm with the re-solve: +0.8 %, +1.9 %,
# +3.7 %, 117 s (too near the 120 s default limit).
COARSE_WINDOW_SEPARATION_M = 5e-4
COARSE_MARGIN_TRUST_MM = 10.0   # initial trust radius [mm] of its re-solve from the coarse solution (16 balls on 8 x 8,
                                # margin +0.87 mm: 35 iterations from 1 mm, 54 from 3 mm, 19 from 10 mm)
MARGIN_GROWTH = 1.5        # a margin round adds this multiple of the shortfall ...
MARGIN_STEP_M = 1e-4       # ... plus this [m] to the knot margin
PHASE2_STRETCHES = (1.02, 1.05)  # minimum time: phase 2 tried again on phase 1's T times these


def _failure_message(name: str, sol: NlpSolution) -> str:
    fam = worst_family(sol.violations)
    if fam is None:
        return f"{name}: {sol.solver} did not converge ({sol.status}, {sol.iterations} iterations)"
    return (f"{name}: no feasible trajectory: {fam} constraint violated by {sol.violations[fam]:.3g} "
            f"(tolerance {DEFAULT_TOLERANCES[fam]:.0e}) after {sol.iterations} {sol.solver} iterations "
            f"({sol.status})")


def _solve_nlp(task: PlanTask, problem: NlpProblem, sol: NlpSolution) -> NlpSolution:
    """IPOPT/SNOPT from the SCP's solution ``sol`` with the user's options, stopped at the
    plan's deadline."""
    solver = NlpSolver(task.nlp_solver, dict(task.options.nlp))
    return solver.solve(on_solution_sets(problem, sol), Guess(x=sol.x, u=sol.u, v=sol.v, T=sol.T),
                        task.options.deadline_s)


def _initial_path_step(task: PlanTask, rrt_path_out: str | None):
    """The initial path (None: the straight lines) and its clearance checker (or None)."""
    path = clearance = None
    rrt_info = None
    if task.cfg.init == "rrt_star":
        res, rrt_info = initial_path(task.name, task.platform, task.circles, task.starts4[:, [0, 2]],
                                     task.goals4[:, [0, 2]], task.cfg, task.report)
        path, clearance = res.path, res.clearance
        if rrt_path_out is not None and path is not None:
            with atomic_path(rrt_path_out) as tmp, open(tmp, "wb") as fh:
                np.save(fh, path)
    task.report.rrt = rrt_info
    return path, clearance


def _minimum_time_phase1(task: PlanTask, path, clearance, period_s: float):
    """Phase 1 of Algorithm 2 (the shortest feasible T on phase1_knots knots, SCP, then
    IPOPT/SNOPT from it if configured) and its solution resampled onto the control grid.
    Returns (T [s], N, guess)."""
    cfg, report, scp_options = task.cfg, task.report, task.options.scp
    N1, T_seed = cfg.phase1_knots, 1.0
    g1 = Guess(x=seed_states(path, task.starts4, task.goals4, task.platform, N1, T_seed, clearance), T=T_seed)
    p1 = NlpProblem(task.platform, task.starts4, task.goals4, N1, None, separation_m=task.sep_req,
                    clearance_m=task.clr_req, **task.common).with_coil_sets(g1.x)
    log.info(f"minimum time, phase 1: {N1} knots, scp")
    if task.options.min_time_starts:
        paths = detour_paths(task.starts4[:, [0, 2]], task.goals4[:, [0, 2]], path)
        log.info(f"  multi-start over {len(paths)} initial paths")
        s1, trials, rows, _ = min_time_multistart(p1, paths, task.starts4, task.goals4, scp_options, T_seed)
        report.min_time.min_time_starts = rows
    else:
        s1, trials = minimum_time_scp(p1, g1, scp_options)
    task.phases.append({"phase": 1, **s1.report(), "knots": N1, "trials": trials})
    if task.nlp_solver is not None and s1.success:
        n1 = _solve_nlp(task, p1, s1)
        task.phases.append({"phase": 1, **n1.report(), "knots": N1, "started_from": "scp"})
        log.info(f"phase 1, {task.nlp_solver} from the SCP's T = {s1.T * 1e3:.1f} ms: {n1.status}"
                 + (f", T = {n1.T * 1e3:.1f} ms" if n1.success else ""))
        if n1.success and n1.T <= s1.T + 1e-9:
            s1 = n1
    task.check_deadline("minimum time, phase 1")
    if not s1.success:
        fail(_failure_message(f"{task.name} (minimum time, phase 1)", s1), report)
    T = (knot_count(s1.T, period_s) - 1) * period_s
    N = knot_count(T, period_s)
    report.min_time.phase1_horizon_s = s1.T
    log.info(f"phase 1: T = {s1.T * 1e3:.1f} ms in {s1.wall_time_s:.2f} s; "
             f"phase 2 on {N} knots, T = {T * 1e3:.0f} ms")
    return T, N, s1


def _minimum_time_phase2(task: PlanTask, T: float, N: int, s1: NlpSolution, period_s: float):
    """Phase 2 of Algorithm 2 on the control grid from phase 1's solution re-timed to T; if it
    fails there (phase 1's coarse knots at the force limit can leave the fine grid no slack), again
    on T longer by each of :data:`PHASE2_STRETCHES` in turn.  Returns (problem, solution,
    continuous-time distances, T [s], N)."""
    limit = task.cfg.activation_limit
    for k, stretch in enumerate((1.0,) + PHASE2_STRETCHES):
        if k:
            T = max(T + period_s, (knot_count(s1.T * stretch, period_s) - 1) * period_s)
            N = knot_count(T, period_s)
            log.info(f"phase 2 failed ({failure}); again on T = {T * 1e3:.0f} ms ({N} knots)")
        try:
            return solve_fixed_horizon(task, N, T, resample(s1, N, T, limit), False) + (T, N)
        except PlanningError as e:
            if k == len(PHASE2_STRETCHES) or isinstance(e, PlanningTimeLimit):
                raise
            failure = str(e)
            task.report.outcome.error = NOT_SET  # the failed attempt stays in report.phases


def _fixed_horizon_seed(task: PlanTask, path, clearance, period_s: float, initial: Trajectory | None = None):
    """The fine grid's start for a fixed horizon: the ``initial`` trajectory if given, else
    the seed or the refined solution of the coarse grid (multi-resolution).
    Returns (T [s], N, guess, from_coarse): from_coarse, whether the guess is a dynamically
    exact solution with activations that a large fine problem repairs window by window (a
    refined coarse solution, or a warm start whose report says ``repair: true``, the
    replanner's exact one: :func:`~magman_drake.planning.replan.warm.warm_start`)."""
    if initial is not None:
        T, N, guess = task.initial_guess(initial, period_s)
        repair = isinstance(initial.report, dict) and bool(initial.report.get("repair"))
        return T, N, guess, repair and guess.v is not None and _dynamically_exact(task, guess)
    T = task.cfg.horizon
    N = knot_count(T, period_s)
    guess = Guess(x=seed_states(path, task.starts4, task.goals4, task.platform, N, T, clearance), T=T)
    if path is None:
        guess.u = minimum_jerk(task.platform, task.starts4, task.goals4, T, T / (N - 1)).u
    m = coarse_factor(N) if task.options.multires else None
    if m is None:
        return T, N, guess, False
    windowed = _repairs_by_windows(task, task.problem(N, T, guess.x, KNOT_MARGIN_M, KNOT_MARGIN_M))
    refined, from_coarse = _coarse_phase(task, path, clearance, T, N, m, windowed)
    return T, N, (guess if refined is None else refined), from_coarse


def _dynamically_exact(task: PlanTask, guess: Guess) -> bool:
    """Whether the guess's states follow from its forces on its knots (to 1e-9 m, 1e-9 m/s):
    then, like a refined coarse solution, it can be repaired window by window."""
    N = guess.x.shape[0]
    Ad, Bd = discrete_dynamics(task.platform, guess.T / (N - 1), task.cfg.model_drag_n_s_per_m)
    step = guess.x[1:] - (guess.x[:-1] @ Ad.T + guess.u @ Bd.T)
    return bool(np.max(np.abs(step), initial=0.0) < 1e-9)


def _coarse_phase(task: PlanTask, path, clearance, T: float, N: int, m: int, windowed: bool = False):
    """The coarse grid (every m-th knot, horizon continuation if needed) refined exactly
    onto the fine grid (``windowed``: to be repaired window by window; with the force cost its
    separation margin is then COARSE_WINDOW_SEPARATION_M and its refinement is checked between
    the coarse knots, :func:`_clear_between_coarse_knots`).  Returns (guess or None, solved):
    the refined coarse solution at T (solved True), or the refined re-timed one at the shortest
    horizon the continuation reached (False), or None."""
    cfg = task.cfg
    Nc = (N - 1) // m + 1
    # Not for the current cost: its windows need only be feasible before the whole grid is refined,
    # and on 12 balls on 12 x 12 the plan at the 150 s limit cost 138.7 with the larger margin (and
    # chunks), 116.4 with chunks alone, 103.8 with neither.
    wide = windowed and cfg.cost == "force"
    sep_margin = COARSE_WINDOW_SEPARATION_M if wide else KNOT_MARGIN_M

    def make_coarse(Nk, Tk, x):
        return task.problem(Nk, Tk, x, sep_margin, KNOT_MARGIN_M)

    def seed_coarse(Tk):
        return seed_states(path, task.starts4, task.goals4, task.platform, Nc, Tk, clearance)

    log.info(f"coarse phase: {Nc} knots (h = {T / (Nc - 1) * 1e3:.0f} ms), T = {T:.3f} s")
    scp = task.options.scp
    copts = scp.override(max_iterations=min(int(scp.max_iterations if "max_iterations" in scp.explicit else 60), 60))
    if task.options.force_first(cfg.cost, task.starts4.shape[0]):
        sc, trials, closest = _coarse_force_first(task, make_coarse, Nc, T, seed_coarse, copts, sep_margin)
    else:
        sc, trials, closest = continuation_solve(make_coarse, Nc, T, seed_coarse, copts, "coarse ")
        task.phases.append({"phase": "coarse", **sc.report(), "knots": Nc, "trials": trials,
                            "extra_separation_m": sep_margin})
    task.check_deadline("coarse phase")
    if sc.success:
        if not wide:
            return refine_solution(task.platform, sc, m, cfg.model_drag_n_s_per_m), True
        return _clear_between_coarse_knots(task, sc, m, N, T, copts, sep_margin), True
    if closest is None:
        return None, False
    # The coarse grid (forces held 3-6x longer) is more restrictive than the fine
    # one: hand the fine solve the shortest feasible coarse horizon, re-timed to T.
    x, u, v = time_scale(closest.x, closest.u, closest.v, closest.T, T, cfg.activation_limit)
    closest = NlpSolution(x=x, u=u, v=v, T=T, solver=closest.solver, status=closest.status,
                          success=False, iterations=0, wall_time_s=0.0, cost=0.0, violations={})
    log.info(f"coarse phase reached {trials[-1]['horizon_s'] * 1e3:.0f} ms; fine solve from it")
    return refine_solution(task.platform, closest, m, cfg.model_drag_n_s_per_m), False


def _clear_between_coarse_knots(task: PlanTask, sc: NlpSolution, m: int, N: int, T: float, copts,
                                sep_margin: float = KNOT_MARGIN_M) -> Guess:
    """The coarse solution ``sc`` (its separation margin ``sep_margin`` [m]) refined onto the N
    fine knots; where the fine problem is repaired window by window and the refined knots between
    the coarse ones still miss the fine problem's separation or clearance (balls passing each other
    fast cut the chord between coarse knots: COARSE_WINDOW_SEPARATION_M), the coarse problem once
    more from ``sc`` with its margins raised by MARGIN_GROWTH x the shortfall + MARGIN_STEP_M,
    refined (kept if it converges; on 16 balls on 8 x 8 from a 0.1 mm margin, 19 iterations, 43 s,
    against 14 for the first solve with the larger margin).  A window cannot repair such a pass
    next to its fixed end states (there, with the 0.1 mm margin: 12 windows of <= 24 intervals,
    3 failed, 488 s; with 1 mm all 11 converged, 17 s)."""
    drag = task.cfg.model_drag_n_s_per_m
    refined = refine_solution(task.platform, sc, m, drag)
    fine = task.problem(N, T, refined.x, KNOT_MARGIN_M, KNOT_MARGIN_M)
    if not _repairs_by_windows(task, fine):
        return refined
    viol = evaluate(fine, refined.x, refined.u, refined.v, T)
    sep, clr = viol["separation"], viol["clearance"]
    if max(sep, clr) <= DEFAULT_TOLERANCES["separation"]:
        return refined
    task.check_deadline("coarse phase")
    extra_sep = sep_margin + (MARGIN_GROWTH * sep + MARGIN_STEP_M if sep > DEFAULT_TOLERANCES["separation"] else 0.0)
    extra_clr = KNOT_MARGIN_M + (MARGIN_GROWTH * clr + MARGIN_STEP_M if clr > DEFAULT_TOLERANCES["clearance"] else 0.0)
    Nc = sc.x.shape[0]
    problem = task.problem(Nc, T, sc.x, extra_sep, extra_clr)
    s2 = solve_scp(problem, Guess(x=sc.x, u=sc.u, v=sc.v, T=T),
                   copts.with_defaults(warm_trust_radius_mm=COARSE_MARGIN_TRUST_MM), verbose=False)
    task.phases.append({"phase": "coarse (keep-out margin)", **s2.report(), "knots": Nc,
                        "extra_separation_m": extra_sep, "extra_clearance_m": extra_clr})
    log.info(f"  the refined coarse knots miss separation by {sep * 1e3:.3f} mm, clearance by {clr * 1e3:.3f} mm: "
             f"coarse again with margins {extra_sep * 1e3:.2f} / {extra_clr * 1e3:.2f} mm: {s2.status}, "
             f"{s2.iterations} it, {s2.wall_time_s:.2f} s, cost {sc.cost:.6g} -> {s2.cost:.6g}")
    task.check_deadline("coarse phase")
    return refine_solution(task.platform, s2, m, drag) if s2.success else refined


def _repairs_by_windows(task: PlanTask, problem: NlpProblem) -> bool:
    """Whether a refined coarse solution of ``problem`` is repaired window by window
    (``fine_solve: window``, or ``auto`` and more than WINDOW_MIN_ACTIVATIONS activation variables)."""
    mode = task.options.fine_solve
    return mode == "window" or (mode != "full" and int(problem.knot_mask.sum()) > WINDOW_MIN_ACTIVATIONS)


def _coarse_force_first(task: PlanTask, make_coarse, Nc: int, T: float, seed_coarse, copts,
                        sep_margin: float = KNOT_MARGIN_M):
    """The coarse phase of a current-cost plan through the force cost: the force-cost problem
    (the same constraints; its cost convex in the forces alone, which the SCP solves in a few
    iterations where the current cost's coupling of trajectory and activations stalls it), then
    the current cost from that optimum with its activations at the per-knot minimum current.
    The force-cost solution is feasible for the current-cost problem, so it is the answer if
    the second solve fails (``sep_margin`` [m]: make_coarse's separation margin, for the report).
    Returns (solution, trials, closest) as continuation_solve."""
    def make_force(Nk, Tk, x):
        return dataclasses.replace(make_coarse(Nk, Tk, x), cost="force")

    sf, trials, closest = continuation_solve(make_force, Nc, T, seed_coarse, copts, "coarse, force cost: ")
    task.phases.append({"phase": "coarse (force cost)", **sf.report(), "knots": Nc, "trials": trials,
                        "extra_separation_m": sep_margin})
    if not sf.success:
        return sf, trials, closest
    task.check_deadline("coarse phase")
    problem = on_solution_sets(make_coarse(Nc, T, sf.x), sf)
    start, _ = with_min_current(problem, dataclasses.replace(sf, cost=cost_si(problem, sf.x, sf.u, sf.v, T)))
    sc = solve_scp(problem, Guess(x=start.x, u=start.u, v=start.v, T=T), copts, verbose=False)
    task.phases.append({"phase": "coarse", **sc.report(), "knots": Nc, "started_from": "force cost",
                        "extra_separation_m": sep_margin})
    log.info(f"  coarse, current cost from the force-cost optimum: {sc.status}, {sc.iterations} it, "
             f"cost {start.cost:.6g} -> {sc.cost:.6g}")
    if sc.success and sc.cost <= start.cost:
        return sc, trials, None
    return start, trials, None


def window_repair(task: PlanTask, problem: NlpProblem, guess: Guess, allocated: bool = False,
                  feasible_only: bool = False, max_knots: int | None = None) -> NlpSolution:
    """The knots of ``guess`` that miss a constraint family of ``problem`` repaired window by
    window (polish.window_polish, its ``allocated`` and ``max_knots``, with the SCP from
    WINDOW_WARM_TRUST_MM);
    ``feasible_only``: each window's SCP stops at its first feasible iterate (the whole grid is
    refined afterwards)."""
    wopts = task.options.scp.with_defaults(warm_trust_radius_mm=WINDOW_WARM_TRUST_MM)
    if feasible_only:
        wopts = wopts.override(stop_when_feasible=True)
    return window_polish(problem, guess, lambda sub, g: solve_scp(sub, g, wopts, verbose=False), allocated=allocated,
                         max_knots=max_knots)


def _fine_solve(task: PlanTask, problem: NlpProblem, guess: Guess, from_coarse: bool, rnd: int):
    """One fixed-horizon solve of margin round ``rnd``: window repair (and whole-grid
    refinement for the current cost) of a refined coarse solution, or the SCP on the whole
    grid; then IPOPT/SNOPT from it if configured.  Returns (solution, windowed)."""
    cfg, options = task.cfg, task.options.scp
    windowed = from_coarse and guess.u is not None and _repairs_by_windows(task, problem)
    if windowed:
        # With the current cost the whole grid is refined after the repair: the windows need
        # only be feasible (optimising them first cost 71 iterations, 94 s, on eight balls).
        # Long windows are cut into chunks for the force cost only: the current cost's feasible-only
        # windows take 1-3 iterations whole, and cut (6-11 chunks) the plan that the 150 s limit
        # found on 12 balls on 12 x 12 cost 116.4 against 103.8, on 6 balls 100.9 s against 71.7 s.
        current = problem.cost == "current"
        sol = window_repair(task, problem, guess, feasible_only=current,
                            max_knots=None if current else WINDOW_MAX_KNOTS)
        if not sol.success:
            log.info(f"  {sol.status}: the whole grid from the same guess instead")
            task.check_deadline("window repair")
            sol = solve_scp(problem, guess, options)
        elif problem.cost == "current":
            # Windows repair feasibility only; the current cost is then far above the
            # fine grid's optimum: refine the whole grid from the repaired plan.
            sol = refine_fine(problem, sol, options)
    else:
        # Phase 2 of minimum time sits at the edge of feasibility, where lowering the
        # penalty lets the force defect back in and the SCP cycles: keep mu there.
        popts = options.with_defaults(penalty_reset=False) if cfg.horizon is None else options
        sol = solve_scp(problem, guess, popts)
    if task.nlp_solver is not None and sol.success:
        sol = _nlp_from_scp(task, problem, sol, rnd)
    return sol, windowed


def _nlp_from_scp(task: PlanTask, problem: NlpProblem, sol: NlpSolution, rnd: int) -> NlpSolution:
    """IPOPT/SNOPT from the SCP's feasible solution; fails (PlanningError) if it does not
    converge, except at ``plan.time_limit_s``, where the SCP's feasible solution is the answer."""
    solver = task.nlp_solver
    task.phases.append({"phase": task.fine_phase, "round": rnd, **sol.report(), "knots": problem.num_knots,
                        "role": "start of " + solver})
    nsol = _solve_nlp(task, problem, sol)
    log.info(f"{solver} from the SCP's solution (cost {sol.cost:.6g}): {nsol.status}, "
             f"{nsol.iterations} iterations, {nsol.wall_time_s:.2f} s, cost {nsol.cost:.6g}")
    if not nsol.success:
        task.phases.append({"phase": task.fine_phase, "round": rnd, **nsol.report(), "knots": problem.num_knots})
        if task.deadline_passed():
            log.info(f"{solver} stopped at plan.time_limit_s: the SCP's feasible solution (cost {sol.cost:.6g}) "
                     "is the answer")
            return sol
        task.report.set_solution(nsol)
        fail(f"{task.name}: {solver} did not converge from the SCP's feasible solution "
             f"({nsol.status}); solver: scp gives that plan (cost {sol.cost:.6g})", task.report)
    return nsol


def _log_fine_problem(task: PlanTask, N: int, T: float, rnd: int, extra_sep: float) -> None:
    cfg = task.cfg
    radius = cfg.coil_radius_m
    log.info(f"solving: {N} knots, T = {T:.3f} s, {task.starts4.shape[0]} ball(s), coil radius "
             f"{'all' if radius is None else f'{radius * 1e3:.0f} mm'}, "
             f"{len(task.circles)} circles, scp, cost {cfg.cost}"
             + (f", eta {cfg.force_derivative_weight:g}" if cfg.force_derivative_weight else "")
             + (f" (margin round {rnd}: +{extra_sep * 1e3:.2f} mm)" if rnd else ""))


def solve_fixed_horizon(task: PlanTask, N: int, T: float, guess: Guess, from_coarse: bool = False):
    """The fixed-horizon solve (phase 2 of minimum time) with continuous-time margin rounds:
    while separation or clearance between the knots falls short, the knot margins grow and
    the problem is re-solved from the last solution.  Returns (problem, solution,
    continuous-time distances)."""
    report = task.report
    extra_sep = extra_clr = KNOT_MARGIN_M
    for rnd in range(MARGIN_ROUNDS + 1):
        problem = task.problem(N, T, guess.x, extra_sep, extra_clr)
        _log_fine_problem(task, N, T, rnd, extra_sep)
        sol, windowed = _fine_solve(task, problem, guess, from_coarse, rnd)
        task.phases.append({"phase": task.fine_phase, "round": rnd, **sol.report(), "knots": N,
                            "extra_separation_m": extra_sep, "extra_clearance_m": extra_clr,
                            "windows": [[int(a), int(b)] for a, b in sol.windows] if windowed else None})
        log.info(f"{sol.solver}: {sol.status}, {sol.iterations} iterations, {sol.wall_time_s:.2f} s, "
                 f"cost {sol.cost:.6g}")
        if not sol.success:
            task.check_deadline(f"fine solve, margin round {rnd}")
            report.set_solution(sol)
            fail(_failure_message(task.name, sol), report)
        cont = task.continuous(sol)
        sep_def, clr_def = task.shortfalls(cont)
        if sep_def <= CONTINUOUS_TOL_M and clr_def <= CONTINUOUS_TOL_M:
            return problem, sol, cont
        if rnd == MARGIN_ROUNDS:
            report.set_solution(sol)
            report.trajectory.continuous = cont
            what = "separation" if sep_def > clr_def else "clearance"
            fail(f"{task.name}: continuous-time {what} below the required value by "
                 f"{max(sep_def, clr_def) * 1e3:.3f} mm after {MARGIN_ROUNDS} margin rounds", report)
        if sep_def > CONTINUOUS_TOL_M:
            extra_sep += MARGIN_GROWTH * sep_def + MARGIN_STEP_M
        if clr_def > CONTINUOUS_TOL_M:
            extra_clr += MARGIN_GROWTH * clr_def + MARGIN_STEP_M
        log.info(f"continuous-time check: separation short by {max(sep_def, 0) * 1e3:.3f} mm, "
                 f"clearance short by {max(clr_def, 0) * 1e3:.3f} mm: tightening and re-solving")
        guess = Guess(x=sol.x, u=sol.u, v=sol.v, T=T)


def plan(scenario: Scenario, platform: Platform | None = None, period_s: float = 0.01,
         rrt_path_out: str | None = None, initial: Trajectory | None = None, moving=None) -> PlanResult:
    """Plan the scenario's trajectory (thesis Algorithm 1, or Algorithm 2 for ``horizon: min``).

    Args:
        scenario: the task (balls, obstacles, ``plan:`` settings).
        platform: the platform (default: ``Platform(scenario.platform_params())``).
        period_s: control period Ts [s]; the result has knots every <= Ts (eq. 4.16).
        rrt_path_out: if given, the initial joint path (P, M, 2) [m] is saved there (.npy).
        initial: a warm start on the plan's knots (fixed horizon only): its x, u and v are
            the fine solve's initial guess: no initial path and no coarse phase (None: the
            initial path of ``plan.init``).
        moving: ``moving(N, T)`` -> (N, C, 3) [m] keep-out circles moving with the N knots of a
            fixed-horizon problem over T [s] (balls on plans of their own, :mod:`.replan.subset`).
    Returns: :class:`PlanResult`.
    Raises:
        PlanningError: infeasible boundary states, no RRT* path, or a solve that does not
            meet every constraint family (``.report`` has the details).
    """
    t_start = time.perf_counter()
    if initial is not None or not headroom.applies(scenario.plan):
        res = _plan_once(scenario, platform, period_s, rrt_path_out, initial, t_start, moving)
        mode = ("off" if not scenario.plan.headroom else "warm start, as given" if initial is not None
                else "user limit")
        res.report.headroom = headroom.summary(mode)
        return res.with_report()
    if scenario.plan.horizon is None:
        res = _plan_once(headroom.for_minimum_time(scenario), platform, period_s, rrt_path_out, None, t_start)
        res.report.headroom = headroom.summary("minimum time", limit=headroom.LIMIT)
        return res.with_report()
    return _plan_fixed_with_headroom(scenario, platform, period_s, rrt_path_out, t_start).with_report()


def _plan_fixed_with_headroom(scenario, platform, period_s, rrt_path_out, t_start) -> PlanResult:
    """A fixed horizon with ``plan.headroom`` on: as asked, or, if that plan is tight, again on the
    stretched horizon (the first plan is kept, with a warning, if the second fails)."""
    res = _plan_once(scenario, platform, period_s, rrt_path_out, None, t_start)
    pf = platform if platform is not None else Platform(scenario.platform_params())
    util = headroom.force_utilisation(pf, res.trajectory)
    T = float(res.trajectory.duration)
    if res.report.outcome.time_limit_reached:
        res.report.headroom = headroom.summary("as asked (time limit reached)", util, T, T)
        return res
    if not headroom.is_tight(util):
        res.report.headroom = headroom.summary("as asked", util, T, T)
        return res
    T2 = headroom.stretched_horizon(T, util, period_s)
    log.warning("plan: the %.2f s horizon needs more than %.0f %% of the coils' force on %.0f %% of a ball's "
                "plan, leaving the tracker too little; planning %.2f s instead (plan.headroom: off keeps %.2f s)",
                T, 100 * headroom.TIGHT_UTILISATION, 100 * headroom.share_above_tight(util), T2, T)
    stretched = headroom.stretched_scenario(scenario, T2)
    try:
        res2 = _plan_once(stretched, platform, period_s, rrt_path_out, None, t_start)
        how = "stretched"
    except PlanningError as first:
        if isinstance(first, PlanningTimeLimit):
            return _kept_at_full_force(res, util, T, first)
        log.info("plan: the stretched plan from the initial path failed (%s); again from the first plan re-timed",
                 first)
        try:
            res2 = _plan_once(stretched, platform, period_s, None,
                              headroom.stretched_guess(res.trajectory, T2, period_s), t_start)
            how = "stretched, from the first plan re-timed"
        except PlanningError as e:
            return _kept_at_full_force(res, util, T, e)
    res2.report.headroom = headroom.summary(how, util, T, T2, headroom.LIMIT)
    return res2


def _kept_at_full_force(res: PlanResult, util, T: float, error: PlanningError) -> PlanResult:
    """The first (tight) plan kept because its stretched plan failed with ``error``."""
    log.warning("plan: the stretched plan failed (%s); keeping the %.2f s plan at full force", error, T)
    res.report.headroom = headroom.summary("tight, kept", util, T, T, note=f"stretched plan failed: {error}")
    return res


def _plan_once(scenario: Scenario, platform: Platform | None, period_s: float, rrt_path_out: str | None,
               initial: Trajectory | None, t_start: float, moving=None) -> PlanResult:
    """One run of the planner on the scenario as given (no headroom decisions)."""
    task = PlanTask.from_scenario(scenario, platform, period_s, moving)
    if moving is None and rest.at_rest(task.starts4, task.goals4):  # every ball at rest at its goal: at once
        task.configure(t_start)
        N, T, sol, cont, task.report.optimality = rest.rest_plan(task.problem, task.starts4, task.cfg.horizon,
                                                                 period_s, task.circles)
        task.report.phases = task.phases = [{"phase": task.fine_phase, **sol.report(), "knots": N}]
        return task.result(sol, cont, N, T, None, t_start)
    path, clearance = (None, None) if initial is not None else _initial_path_step(task, rrt_path_out)
    task.configure(t_start)
    if initial is not None:
        task.report.task.init = "initial trajectory"
    if task.cfg.horizon is None and initial is None:
        T, N, s1 = _minimum_time_phase1(task, path, clearance, period_s)
        problem, sol, cont, T, N = _minimum_time_phase2(task, T, N, s1, period_s)
    else:
        T, N, guess, from_coarse = _fixed_horizon_seed(task, path, clearance, period_s, initial)
        problem, sol, cont = solve_fixed_horizon(task, N, T, guess, from_coarse)
    sol, task.report.optimality = optimality(problem, sol)
    res = task.result(sol, cont, N, T, path, t_start)
    if task.deadline_passed():
        _accept_at_limit(task, scenario, res)
    return res


def _accept_at_limit(task: PlanTask, scenario: Scenario, res: PlanResult) -> None:
    """``plan.time_limit_s`` ended the plan: its best plan is the answer if it passes the
    independent check (:func:`~magman_drake.planning.verify.verify_plan`), said in one line with
    its cost and optimality measures; otherwise PlanningTimeLimit."""
    report = task.report
    report.outcome.time_limit_reached = True
    report.solve.stop = StopReason.TIME_LIMIT.value
    check = verify_plan(scenario, res, task.platform)
    if not check["ok"]:
        fail(f"{task.name}: plan.time_limit_s: the best plan at the time limit of {task.cfg.time_limit_s:g} s fails "
             f"the independent check ({check['worst']}); raise plan.time_limit_s", report, time_limit=True)
    log.warning("stopped at plan.time_limit_s = %g s: the best verified plan, cost %.6g%s", task.cfg.time_limit_s,
                report.solve.cost, optimality_text(report.optimality))


def optimality_text(info) -> str:
    """', predicted decrease ... , allocation ... above its per-knot minimum' of an OptimalityReport."""
    out = ""
    if info.predicted_decrease is not NOT_SET:
        out += f", predicted decrease {100 * info.predicted_decrease:.2g} % of the merit"
    if info.allocation_gap is not NOT_SET:
        out += f", activations {100 * info.allocation_gap:.2g} % above the per-knot minimum current"
    if info.kkt_residual is not NOT_SET:
        out += f", KKT residual {info.kkt_residual:.2g}"
    return out
