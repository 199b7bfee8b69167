"""The trajectory planner: Algorithms 1 and 2 of the thesis (4.5).

:func:`plan` turns a :class:`~magman_drake.scenario.Scenario` into a
:class:`PlanResult`: an initial path (RRT* or the straight line), the coil
set, the NLP of eq. 4.12 solved by the scenario's solver (``scp`` default,
``ipopt`` or ``snopt``), the continuous-time check of separation and
clearance between the knots (tightening the knot margins and re-solving a
few rounds if needed), and for ``horizon: min`` the two-phase minimum-time
scheme (phase 1 with the SCP is a multi-start over the initial path and sideways
detours of it, :func:`detour_paths` / :func:`min_time_multistart`; the shortest
feasible T seeds phase 2; ``solver_options: {min_time_starts: false}`` turns it off).

Several balls for which RRT* finds no path at the full margin are seeded with
their straight lines bent sideways (:data:`MULTI_BALL_DETOUR_M`, every ball to
the same side), which the SCP's keep-out repair makes clear.  Fixed horizons
are solved coarse-to-fine; a fine problem with more than
:data:`WINDOW_MIN_ACTIVATIONS` activation variables is not re-solved whole but
repaired window by window from the refined coarse solution
(:mod:`magman_drake.planning.polish`; ``solver_options: {fine_solve: full}`` re-solves it
whole, ``window`` always repairs).

A failed solve raises :class:`PlanningError` (a ValueError) whose
``.report`` holds the full report; a trajectory is never handed on unless
every constraint family holds to tolerance.
"""

from __future__ import annotations

from magman_drake.errors import MagmanError
import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from magman_drake.planning import geometry
from magman_drake.planning.nlp import (DEFAULT_TOLERANCES, Guess, NlpProblem, NlpSolution, boundary_problems, cost_si,
                  discrete_dynamics, evaluate, feasible, solve_nlp, worst_family)
from magman_drake.model.platform import Platform
from magman_drake.planning.options import FINE_SOLVE_MODES, PlanOptions, ScpOptions
from magman_drake.planning.polish import window_polish
from magman_drake.planning.report import CoilsPerKnot, OptimalityReport, PlanReport, RrtReport
from magman_drake.scenario import Scenario
from magman_drake.planning.scp import ScpProgram, minimum_time_scp, time_scale
from magman_drake.trajectory import Trajectory, jsonable, knot_count, minimum_jerk

MARGIN_ROUNDS = 3          # continuous-time re-solves
COIL_MARGIN_M = 0.01       # per-knot coil sets: made at radius + margin, remade past the margin
CONTINUOUS_TOL_M = 1e-6
WINDOW_MIN_ACTIVATIONS = 6000   # fine problems with more activation variables are repaired
                                # window by window from the refined coarse solution (polish.py)
WINDOW_WARM_TRUST_MM = 3.0      # their SCP's initial trust radius (the whole-problem warm start: 1 mm)
log = logging.getLogger(__name__)

KNOT_MARGIN_M = 1e-4       # added to the knot constraints: the arcs between knots bulge ~h^2 a / 8


class PlanningError(MagmanError):
    """Planning failed; ``str()`` is one line, ``.report`` the JSON-able report."""

    def __init__(self, message: str, report: dict | None = None):
        super().__init__(message)
        self.report = report if report is not None else {}


@dataclass
class PlanResult:
    """trajectory (v, currents (N-1, K'), coils (K', 2) filled; K' = the union of the
    per-knot coil sets, activations zero outside knot n's set; ``trajectory.report`` is
    ``report.to_dict()``, JSON-able), report (:class:`~magman_drake.planning.report.PlanReport`),
    rrt_path (P, M, 2) [m] or None, circles (obstacle cover used by the NLP),
    knot_coils (N-1, K') bool: the coils that were variables at each knot (columns as
    ``trajectory.coils``; ``report.coil_indices`` are their platform indices)."""

    trajectory: Trajectory
    report: PlanReport
    rrt_path: np.ndarray | None = None
    circles: list = field(default_factory=list)
    knot_coils: np.ndarray | None = None


def _circle_array(circles) -> np.ndarray:
    if not circles:
        return np.zeros((0, 3))
    return np.array([[c.center[0], c.center[1], c.radius] for c in circles], dtype=float)


def _seed(path, starts4, goals4, platform, N, T, clearance=None):
    """Initial states (N, M, 4) along the path (straight: minimum jerk with boundary velocities)."""
    if path is None:
        return minimum_jerk(platform, starts4, goals4, T, T / (N - 1)).x
    from magman_drake.planning import rrt
    try:
        return rrt.seed_from_path(path, N, T, clearance=clearance)
    except Exception:  # noqa: BLE001 - the fit is only a guess; fall back to the polyline
        return rrt.seed_from_path(path, N, T, method="linear")


def _resample(sol: NlpSolution, N2: int, T2: float, v_max: float = 1.0):
    """Phase-1 solution re-timed to T2 and interpolated onto N2 knots (Algorithm 2, line 6)."""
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


def _solve_scp(problem: NlpProblem, guess: Guess, options: ScpOptions, verbose: bool = True) -> NlpSolution:
    """One fixed-horizon SCP solve; the wall time includes building the QP.  ``verbose``:
    its iterations are logged at INFO (else DEBUG)."""
    prog = ScpProgram(problem, options)
    sol = prog.solve(guess, verbose=verbose)
    sol.wall_time_s += prog.build_time_s
    return sol


def _solve_nlp(problem: NlpProblem, guess: Guess, solver: str, options: PlanOptions) -> NlpSolution:
    """One IPOPT/SNOPT solve with the user's options, stopped at the plan's deadline."""
    deadline = options.deadline_s
    limit = None if deadline is None else max(deadline - time.perf_counter(), 1e-3)
    return solve_nlp(problem, guess, solver, dict(options.nlp), time_limit_s=limit)


def _optimality(problem: NlpProblem, sol: NlpSolution):
    """What the returned plan is known to be optimal to, and the plan with its activations
    at the per-knot minimum (current cost).  Returns (sol, dict):

    * ``per_knot_min_cost`` / ``allocation_gap``: for the current cost, the cost of the
      per-knot minimum-current activations for the plan's trajectory
      (:func:`~magman_drake.planning.knot_allocation.min_current_allocation`) and how far the returned
      activations are above it, relative (0 = optimal; ``allocation_gap_before``: the
      solver's own activations, before they were replaced by that minimum);
    * ``predicted_decrease``: the last SCP step's predicted decrease of the merit, relative
      to the merit (how much the convex model could still gain within the trust region
      ``trust_radius_mm`` of that step)."""
    info = OptimalityReport(cost_before_allocation=float(sol.cost))
    problem = _on_solution_sets(problem, sol)
    if sol.kkt_residual is not None:
        info.kkt_residual = float(sol.kkt_residual)
    from magman_drake.planning.knot_allocation import separates_by_knot
    if separates_by_knot(problem):
        sol, a = _with_min_current(problem, sol)
        if a.success:
            info.per_knot_min_cost = a.cost
            info.allocation_gap_before = float(info.cost_before_allocation / max(a.cost, 1e-300) - 1.0)
            info.allocation_gap = float(sol.cost / max(a.cost, 1e-300) - 1.0)
    steps = [h for h in sol.history if "pred" in h and h.get("accepted")]
    if steps:
        last = steps[-1]
        info.predicted_decrease = float(last["pred"] / max(abs(last["merit"]), 1e-12))
        info.trust_radius_mm = float(last["trust_mm"])
    return sol, info


def _check_deadline(deadline: float | None, limit_s: float, name: str, what: str, report: PlanReport):
    """Fail cleanly (PlanningError) once ``plan.time_limit_s`` has passed."""
    if deadline is not None and time.perf_counter() > deadline:
        report.time_limit_reached = True
        _fail(f"{name}: plan.time_limit_s: planning stopped at the time limit of {limit_s:g} s "
              f"({what}); raise plan.time_limit_s or simplify the task", report)


def _on_solution_sets(problem: NlpProblem, sol: NlpSolution) -> NlpProblem:
    """The problem with the per-knot coil sets the solver ended with (the SCP remakes them
    when the balls move past the margin)."""
    if sol.ball_coils is None or problem.ball_coils is None:
        return problem
    return dataclasses.replace(problem, ball_coils=sol.ball_coils)


def _with_min_current(problem: NlpProblem, sol: NlpSolution):
    """``sol`` with its activations replaced by the per-knot minimum-current ones
    (:func:`~magman_drake.planning.knot_allocation.min_current_allocation`) where they give the held
    forces, if the result is feasible and cheaper (else ``sol`` itself).  Returns
    (solution, KnotAllocation)."""
    from magman_drake.planning.knot_allocation import min_current_allocation
    a = min_current_allocation(problem, sol.x, sol.u)
    if not a.success:
        return sol, a
    v = np.where(a.defect_n[:, None] <= 0.1 * DEFAULT_TOLERANCES["force_model"], a.v, sol.v)
    viol = evaluate(problem, sol.x, sol.u, v, sol.T)
    cost = cost_si(problem, sol.x, sol.u, v, sol.T)
    if not (feasible(viol) and cost < sol.cost):
        return sol, a
    return dataclasses.replace(sol, v=v, violations=viol, cost=cost), a


def _refine_fine(problem: NlpProblem, sol: NlpSolution, options: ScpOptions) -> NlpSolution:
    """The whole fine grid re-solved from a feasible repaired solution (current cost):
    activations first re-allocated knot by knot at their minimum current, then the SCP
    (with the exact per-knot allocation after each step) from there, 1 mm trust region.
    Returns the better feasible of the two (``sol`` if the refinement fails)."""
    problem = _on_solution_sets(problem, sol)
    start, _ = _with_min_current(problem, sol)
    if start is not sol:
        log.info(f"  per-knot minimum-current allocation: cost {sol.cost:.6g} -> {start.cost:.6g}")
    ropts = options.override(warm_trust_radius_mm=1.0)
    ref = _solve_scp(problem, Guess(x=start.x, u=start.u, v=start.v, T=start.T), ropts)
    log.info(f"  whole-grid refinement: {ref.status}, {ref.iterations} it, {ref.wall_time_s:.2f} s, "
                   f"cost {ref.cost:.6g}")
    best = ref if ref.success and ref.cost <= start.cost else start
    best.iterations = sol.iterations + ref.iterations
    best.wall_time_s = sol.wall_time_s + ref.wall_time_s
    best.status = f"{sol.status}; refined on the whole grid: {ref.status}"
    if best is ref:
        best.windows = sol.windows
    return best


COARSE_FACTORS = (3, 4, 5, 2)     # fine steps per coarse step (coarse h = 30-60 ms at 10 ms)
COARSE_MIN_INTERVALS = 10
CONTINUATION_START = 2.0          # horizon continuation starts at this multiple of T
CONTINUATION_SHRINK = 0.75        # T_next = max(T, shrink * T_current); refined on failure
CONTINUATION_MAX_SOLVES = 14


def coarse_factor(num_knots: int) -> int | None:
    """Fine steps per coarse step for the multi-resolution solve: the first of
    COARSE_FACTORS dividing N-1 with at least COARSE_MIN_INTERVALS coarse intervals."""
    for m in COARSE_FACTORS:
        if (num_knots - 1) % m == 0 and (num_knots - 1) // m >= COARSE_MIN_INTERVALS:
            return m
    return None


def refine_solution(platform, sol: NlpSolution, factor: int, drag: float = 0.0) -> Guess:
    """A coarse solution on ``factor`` times finer knots, exactly: each coarse held force is
    held over its ``factor`` fine steps, so the fine states are the coarse arcs sampled
    (dynamics exact); activations are repeated (the force-model defect is what G(x) changes
    within a coarse step)."""
    N1, M = sol.x.shape[0], sol.x.shape[1]
    h = sol.T / ((N1 - 1) * factor)
    Ad, Bd = discrete_dynamics(platform, h, drag)
    N2 = (N1 - 1) * factor + 1
    x = np.empty((N2, M, 4))
    u = np.repeat(sol.u, factor, axis=0)
    x[0] = sol.x[0]
    for n in range(N2 - 1):
        if n % factor == 0:
            x[n] = sol.x[n // factor]
        x[n + 1] = x[n] @ Ad.T + u[n] @ Bd.T
    x[-1] = sol.x[-1]
    return Guess(x=x, u=u, v=np.repeat(sol.v, factor, axis=0), T=sol.T)


def continuation_solve(make_problem, N: int, T: float, seed, options: ScpOptions | dict, label: str = ""):
    """Fixed-horizon SCP solve at T with horizon continuation as the fallback (idea: the
    force a trajectory needs scales as 1/T^2, and re-timing T1 -> T2 is exact for the
    dynamics with u, v scaled by (T1/T2)^2).  First the direct solve from ``seed(T)``; if
    it fails, a solve at CONTINUATION_START * T, then shrinking steps towards T, each
    warm-started by the re-timed last success (the step is refined after a failure).

    make_problem(N, T, x) -> NlpProblem; seed(T) -> x (N, M, 4).
    Returns (NlpSolution, trials list of dicts, closest): the solution is the direct
    attempt's when the continuation does not reach T; ``closest`` is then the successful
    solution at the shortest horizon reached (None if none), a warm start for a finer grid."""
    options = ScpOptions.parse(options)
    trials = []
    total = {"it": 0, "wall": 0.0}

    def run(Tk, guess):
        prob = make_problem(N, Tk, guess.x)
        sol = _solve_scp(prob, guess, options, verbose=False)
        total["it"] += sol.iterations
        total["wall"] += sol.wall_time_s
        trials.append({"horizon_s": float(Tk), "success": bool(sol.success), "iterations": int(sol.iterations),
                       "status": sol.status})
        log.info(f"  {label}T = {Tk * 1e3:.0f} ms: {sol.status}, {sol.iterations} it")
        return sol

    def finish(sol, closest=None):
        sol.iterations, sol.wall_time_s = total["it"], total["wall"]
        return sol, trials, closest

    direct = run(T, Guess(x=seed(T), T=T))
    if direct.success:
        return finish(direct)
    Tc = CONTINUATION_START * T
    cur = run(Tc, Guess(x=seed(Tc), T=Tc))
    if not cur.success:
        return finish(direct)

    shrink = CONTINUATION_SHRINK
    while len(trials) < CONTINUATION_MAX_SOLVES:
        Tn = max(T, Tc * shrink)
        x, u, v = time_scale(cur.x, cur.u, cur.v, Tc, Tn, make_problem(N, Tn, cur.x).v_max)
        sol = run(Tn, Guess(x=x, u=u, v=v, T=Tn))
        if sol.success:
            cur, Tc = sol, Tn
            if Tn <= T:
                return finish(cur)
        else:
            shrink = math.sqrt(shrink)
            if shrink > 0.985:
                break
    direct.status += f"; horizon continuation reached {Tc * 1e3:.0f} ms only"
    return finish(direct, cur)


# Multi-start phase 1 (minimum time): detours of the initial path, perpendicular to each
# ball's start-goal chord, as (label, profile kind, peak offset [m]).  "bump": one via point
# at mid-path (d sin(pi s)); "plateau": a flat detour (the 12.5 mm ones run over the coil
# rows of a path between two rows, 25 mm pitch); "S": two via points on opposite sides.
MIN_TIME_DETOURS = (("bump", 0.010), ("bump", 0.015), ("bump", 0.020), ("plateau", 0.0125), ("S", 0.015))
MIN_TIME_BUDGET_ITERATIONS = 1600   # no new start after this many phase-1 SCP iterations (an
                                    # iteration count, not wall time, so that the plan does not
                                    # depend on the machine's load; the simple task's 11 starts
                                    # take about 1400)
MIN_TIME_PATH_SAMPLES = 41


def _detour_profile(kind: str, s: np.ndarray) -> np.ndarray:
    if kind == "bump":
        return np.sin(np.pi * s)
    if kind == "plateau":
        return np.clip(2.0 * np.sin(np.pi * s), 0.0, 1.0)
    if kind == "S":
        return np.sin(2.0 * np.pi * s)
    raise ValueError(f"unknown detour kind {kind!r}")


def detour_paths(starts: np.ndarray, goals: np.ndarray, base: np.ndarray | None = None,
                 detours=MIN_TIME_DETOURS, samples: int = MIN_TIME_PATH_SAMPLES):
    """Initial paths for the multi-start minimum-time search: the base path (None = the
    straight line) first, then each detour in both directions.

    A detour adds ``offset * profile(s)`` along the unit normal of each ball's start-goal
    chord (balls with a zero-length chord stay put), s in [0, 1] the normalised arc length
    of the base path; profiles: see MIN_TIME_DETOURS.
    Args:
        starts, goals: (M, 2) [m]; base: (P, M, 2) [m] or None; detours: (kind, offset [m]) pairs.
    Returns:
        list of (label, path (P', M, 2) [m] or None for the straight line)."""
    starts, goals = np.asarray(starts, float), np.asarray(goals, float)
    if base is None:
        s = np.linspace(0.0, 1.0, samples)
        pts = starts[None] + s[:, None, None] * (goals - starts)[None]
        label0 = "straight"
    else:
        pts = np.asarray(base, float)
        seg = np.linalg.norm(np.diff(pts, axis=0).reshape(pts.shape[0] - 1, -1), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)]) / max(float(seg.sum()), 1e-12)
        label0 = "initial path"
    chord = goals - starts
    length = np.linalg.norm(chord, axis=1, keepdims=True)
    normal = np.where(length > 1e-9, np.stack([-chord[:, 1], chord[:, 0]], 1) / np.maximum(length, 1e-9), 0.0)
    out = [(label0, None if base is None else pts)]
    for kind, off in detours:
        prof = _detour_profile(kind, s)
        for sign in (1.0, -1.0):
            path = pts + sign * off * prof[:, None, None] * normal[None]
            out.append((f"{kind} {sign * off * 1e3:+.1f} mm", path))
    return out


def min_time_multistart(problem: NlpProblem, paths, starts4, goals4, options: ScpOptions | dict, T_seed: float = 1.0,
                        budget_iterations: int = MIN_TIME_BUDGET_ITERATIONS):
    """Phase 1 of Algorithm 2 from several initial paths: :func:`minimum_time_scp` (bisection
    over T with fixed-horizon feasibility solves) from each path's seed timed at ``T_seed``;
    paths not started within ``budget_iterations`` SCP iterations of phase 1 are skipped.

    problem: the phase-1 problem (horizon None, N' knots); paths: as :func:`detour_paths`.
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
        x = _seed(path, starts4, goals4, problem.platform, N1, T_seed)
        g = Guess(x=x, T=T_seed)
        s, trials = minimum_time_scp(problem.with_coil_sets(x), g, options, verbose=False)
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


def _continuous(platform, circles, sol: NlpSolution, drag: float = 0.0):
    traj = Trajectory(t=np.linspace(0.0, sol.T, sol.x.shape[0]), x=sol.x, u=sol.u)
    return geometry.continuous_min_distances(traj, circles, platform.ball_radius, m_eff=platform.m_eff,
                                             plate_min=platform.plate_min, plate_max=platform.plate_max,
                                             drag=drag)


RRT_FALLBACK_MARGIN_FRACTION = 1.0 / 3.0   # reduced-margin RRTConnect when RRT* finds no path
MULTI_BALL_DETOUR_M = 0.02                 # sideways detour of the multi-ball fallback seed


@dataclass
class DetourPath:
    """The multi-ball fallback seed (no RRT*): a joint path (P, M, 2) [m], not
    necessarily clear (the SCP repairs it), so no clearance to check the fit against."""

    path: np.ndarray
    clearance: object = None


def _initial_path(name, platform, circles, starts, goals, cfg, report: PlanReport):
    """RRT* at the full margin (cfg.rrt_iterations iterations if set, else cfg.rrt_time_s);
    if that finds no path: for several balls the straight lines with a sideways detour
    (:data:`MULTI_BALL_DETOUR_M`, the SCP repairs the keep-out constraints), for one ball
    RRTConnect at a third of the margin (the NLP then enforces the full margin).  Returns
    the RrtResult (or :class:`DetourPath`) and its :class:`~magman_drake.planning.report.RrtReport`."""
    from magman_drake.planning import rrt
    budget = cfg.rrt_time_s if cfg.rrt_iterations is None else max(cfg.rrt_time_s, 120.0)
    budget = min(budget, cfg.time_limit_s)
    attempts = [("rrtstar", cfg.safety_margin)]
    if cfg.safety_margin > 0:
        attempts.append(("rrtconnect", cfg.safety_margin * RRT_FALLBACK_MARGIN_FRACTION))
    if len(starts) > 1 and cfg.safety_margin > 0 and not circles:
        # Many balls: a sideways detour of the straight lines (every ball keeps to the same
        # side) breaks the head-on symmetry; the SCP's keep-out repair then makes it clear
        # at the full margin.  Tried before the reduced-margin RRTConnect.
        attempts.insert(1, ("detour", cfg.safety_margin))
    if len(starts) > 1 and circles:
        # Many balls among obstacles: the straight lines, which the SCP's keep-out repair
        # makes clear (RRT* at 8 balls finds no joint path in 20000 iterations).
        attempts.append(("straight", cfg.safety_margin))
    errors = []
    for planner_name, margin in attempts:
        if planner_name == "straight":
            log.info("initial path: the straight lines (RRT* found no path)")
            return DetourPath(path=None), RrtReport(planner="straight", margin_m=0.0, solve_time_s=0.0,
                                                    straight=True, reduced_margin=True,
                                                    rrt_star_failed=errors[0] if errors else None)
        if planner_name == "detour":
            log.info(f"initial path: straight lines with a {MULTI_BALL_DETOUR_M * 1e3:.0f} mm "
                           f"sideways detour (RRT* found no path at the full margin)")
            path = detour_paths(starts, goals, None, detours=(("bump", MULTI_BALL_DETOUR_M),))[1][1]
            res = DetourPath(path=path)
            length = float(np.sum(np.linalg.norm(np.diff(path, axis=0).reshape(path.shape[0] - 1, -1), axis=1)))
            return res, RrtReport(planner="detour", margin_m=0.0, solve_time_s=0.0, length_m=length,
                                  waypoints=int(path.shape[0]), iterations=0, straight=False,
                                  reduced_margin=True, rrt_star_failed=errors[0] if errors else None)
        try:
            res = rrt.rrt_star_path(platform, circles, starts, goals, margin, seed=cfg.seed,
                                    time_budget_s=budget, max_iterations=cfg.rrt_iterations,
                                    planner=planner_name)
        except rrt.RrtError as e:
            if "no collision-free path" not in str(e):
                _fail(f"{name}: RRT*: {e}", report)
            errors.append(str(e))
            log.info(f"{planner_name} at margin {margin * 1e3:.1f} mm: no path")
            continue
        info = RrtReport(planner=planner_name, margin_m=margin, solve_time_s=res.solve_time_s,
                         length_m=res.length_m, waypoints=int(res.path.shape[0]), iterations=res.iterations,
                         straight=res.straight, reduced_margin=bool(margin < cfg.safety_margin))
        return res, info
    _fail(f"{name}: RRT*: {errors[0]}", report)


def _fail(message: str, report: PlanReport):
    """Raise PlanningError(message) with the report so far (``success`` False, ``error``)."""
    report.success = False
    report.error = message
    raise PlanningError(message, jsonable(report.to_dict()))


def _failure_message(name: str, sol: NlpSolution) -> str:
    fam = worst_family(sol.violations)
    if fam is None:
        return f"{name}: {sol.solver} did not converge ({sol.status}, {sol.iterations} iterations)"
    return (f"{name}: no feasible trajectory: {fam} constraint violated by {sol.violations[fam]:.3g} "
            f"(tolerance {DEFAULT_TOLERANCES[fam]:.0e}) after {sol.iterations} {sol.solver} iterations "
            f"({sol.status})")


def plan(scenario: Scenario, platform: Platform | None = None, period_s: float = 0.01,
         rrt_path_out: str | None = None) -> PlanResult:
    """Plan the scenario's trajectory (thesis Algorithm 1, or Algorithm 2 for ``horizon: min``).

    Args:
        scenario: the task (balls, obstacles, ``plan:`` settings).
        platform: the platform (default: ``Platform(scenario.platform_params())``).
        period_s: control period Ts [s]; the result has knots every <= Ts (eq. 4.16).
        rrt_path_out: if given, the initial joint path (P, M, 2) [m] is saved there (.npy).
    Returns:
        :class:`PlanResult`.
    Raises:
        PlanningError: infeasible boundary states, no RRT* path, or a solve that does not
            meet every constraint family (``.report`` has the details).
    """
    t_start = time.perf_counter()
    if platform is None:
        platform = Platform(scenario.platform_params())
    cfg = scenario.plan
    name = scenario.name
    if not period_s > 0:
        raise PlanningError(f"{name}: period_s must be > 0, got {period_s!r}")
    starts4, goals4 = scenario.start_states(), scenario.goal_states()
    M = starts4.shape[0]
    circles = geometry.obstacle_circles(scenario.obstacles)
    carr = _circle_array(circles)
    rb, reps = platform.ball_radius, cfg.safety_margin
    sep_req, clr_req = 2 * rb + reps, rb + reps
    report = PlanReport(scenario=name, balls=M, cost_kind="time" if cfg.horizon is None else cfg.cost,
                        eta=cfg.force_derivative_weight, safety_margin_m=reps, init=cfg.init,
                        solver=cfg.solver, num_circles=len(circles),
                        required_separation_m=sep_req, required_clearance_m=clr_req)

    base = NlpProblem(platform, starts4, goals4, 3, 1.0, cost=cfg.cost, circles=carr,
                      separation_m=sep_req, clearance_m=clr_req)
    bad = boundary_problems(base)
    if bad:
        _fail(f"{name}: infeasible boundary states: {bad[0]}", report)

    # ---- initial path
    path = None
    rrt_info = None
    clearance = None
    if cfg.init == "rrt_star":
        res, rrt_info = _initial_path(name, platform, circles, starts4[:, [0, 2]], goals4[:, [0, 2]], cfg,
                                      report)
        path = res.path
        clearance = res.clearance
        if rrt_path_out is not None and path is not None:
            np.save(rrt_path_out, path)
    report.rrt = rrt_info

    # ---- coil sets: per knot, the coils within plan.coil_radius_m of each ball (made at the
    # projected seed and remade by the SCP when the path moves past the margin)
    coils = np.arange(platform.num_coils)
    coil_radius = cfg.coil_radius_m
    common = dict(cost=cfg.cost, circles=carr, coils=coils, v_max=cfg.activation_limit,
                  drag=cfg.model_drag_n_s_per_m, coil_radius_m=coil_radius, coil_margin_m=COIL_MARGIN_M)
    report.coil_radius_m = coil_radius
    report.activation_limit = cfg.activation_limit
    report.model_drag_n_s_per_m = cfg.model_drag_n_s_per_m
    T_seed = cfg.horizon if cfg.horizon is not None else 1.0
    deadline = t_start + cfg.time_limit_s
    # IPOPT and SNOPT start from the SCP's solution (Drake gives them no exact Hessian,
    # and from a rough seed they need minutes where the SCP needs seconds); their
    # solver_options are theirs, the SCP runs with its defaults.
    nlp_solver = None if cfg.solver == "scp" else cfg.solver
    if str(cfg.solver_options.get("fine_solve", "auto")) not in FINE_SOLVE_MODES and nlp_solver is None:
        _fail(f"{name}: plan.solver_options.fine_solve must be auto, full or window, "
              f"got {str(cfg.solver_options['fine_solve'])!r}", report)
    popt = PlanOptions.parse(cfg.solver, cfg.solver_options, deadline)
    options, multires, multistart, fine_mode = popt.scp, popt.multires, popt.min_time_starts, popt.fine_solve
    from_coarse = False
    phases = []

    # ---- minimum time: phase 1
    if cfg.horizon is None:
        N1 = cfg.phase1_knots
        g1 = Guess(x=_seed(path, starts4, goals4, platform, N1, T_seed, clearance), T=T_seed)
        p1 = NlpProblem(platform, starts4, goals4, N1, None, separation_m=sep_req, clearance_m=clr_req,
                        **common).with_coil_sets(g1.x)
        log.info(f"minimum time, phase 1: {N1} knots, scp")
        if multistart:
            paths = detour_paths(starts4[:, [0, 2]], goals4[:, [0, 2]], path)
            log.info(f"  multi-start over {len(paths)} initial paths")
            s1, trials, rows, _ = min_time_multistart(p1, paths, starts4, goals4, options, T_seed)
            report.min_time_starts = rows
        else:
            s1, trials = minimum_time_scp(p1, g1, options)
        phases.append({"phase": 1, **s1.report(), "knots": N1, "trials": trials})
        if nlp_solver is not None and s1.success:
            n1 = _solve_nlp(_on_solution_sets(p1, s1), Guess(x=s1.x, u=s1.u, v=s1.v, T=s1.T), nlp_solver,
                            popt)
            phases.append({"phase": 1, **n1.report(), "knots": N1, "started_from": "scp"})
            log.info(f"phase 1, {nlp_solver} from the SCP's T = {s1.T * 1e3:.1f} ms: {n1.status}"
                           + (f", T = {n1.T * 1e3:.1f} ms" if n1.success else ""))
            if n1.success and n1.T <= s1.T + 1e-9:
                s1 = n1
        report.phases = phases
        _check_deadline(deadline, cfg.time_limit_s, name, "minimum time, phase 1", report)
        if not s1.success:
            report.phases = phases
            _fail(_failure_message(f"{name} (minimum time, phase 1)", s1), report)
        T = (knot_count(s1.T, period_s) - 1) * period_s
        N = knot_count(T, period_s)
        guess = _resample(s1, N, T, cfg.activation_limit)
        report.phase1_horizon_s = s1.T
        log.info(f"phase 1: T = {s1.T * 1e3:.1f} ms in {s1.wall_time_s:.2f} s; "
                       f"phase 2 on {N} knots, T = {T * 1e3:.0f} ms")
    else:
        T = cfg.horizon
        N = knot_count(T, period_s)
        guess = Guess(x=_seed(path, starts4, goals4, platform, N, T, clearance), T=T)
        if path is None:
            guess.u = minimum_jerk(platform, starts4, goals4, T, T / (N - 1)).u
        m = coarse_factor(N) if multires else None
        if m is not None:
            # ---- multi-resolution: coarse grid (horizon continuation if needed), then the
            # fine grid seeded by the exactly refined coarse solution
            Nc = (N - 1) // m + 1

            def make_coarse(Nk, Tk, x):
                return NlpProblem(platform, starts4, goals4, Nk, Tk, eta=cfg.force_derivative_weight,
                                  separation_m=sep_req + KNOT_MARGIN_M, clearance_m=clr_req + KNOT_MARGIN_M,
                                  **common).with_coil_sets(x)

            def seed_coarse(Tk):
                return _seed(path, starts4, goals4, platform, Nc, Tk, clearance)

            log.info(f"coarse phase: {Nc} knots (h = {T / (Nc - 1) * 1e3:.0f} ms), T = {T:.3f} s")
            copts = options.override(max_iterations=min(int(options.max_iterations
                                                            if "max_iterations" in options.explicit else 60), 60))
            sc, trials, closest = continuation_solve(make_coarse, Nc, T, seed_coarse, copts, "coarse ")
            phases.append({"phase": "coarse", **sc.report(), "knots": Nc, "trials": trials})
            report.phases = phases
            _check_deadline(deadline, cfg.time_limit_s, name, "coarse phase", report)
            if sc.success:
                guess = refine_solution(platform, sc, m, cfg.model_drag_n_s_per_m)
                from_coarse = True
            elif closest is not None:
                # The coarse grid (forces held 3-6x longer) is more restrictive than the fine
                # one: hand the fine solve the shortest feasible coarse horizon, re-timed to T.
                x, u, v = time_scale(closest.x, closest.u, closest.v, closest.T, T, cfg.activation_limit)
                closest = NlpSolution(x=x, u=u, v=v, T=T, solver=closest.solver, status=closest.status,
                                      success=False, iterations=0, wall_time_s=0.0, cost=0.0, violations={})
                guess = refine_solution(platform, closest, m, cfg.model_drag_n_s_per_m)
                log.info(f"coarse phase reached {trials[-1]['horizon_s'] * 1e3:.0f} ms; fine solve from it")

    # ---- fixed horizon (phase 2) with continuous-time margin rounds
    extra_sep = extra_clr = KNOT_MARGIN_M
    sol = None
    cont = None
    for rnd in range(MARGIN_ROUNDS + 1):
        problem = NlpProblem(platform, starts4, goals4, N, T, eta=cfg.force_derivative_weight,
                             separation_m=sep_req + extra_sep, clearance_m=clr_req + extra_clr,
                             **common).with_coil_sets(guess.x)
        log.info(f"solving: {N} knots, T = {T:.3f} s, {M} ball(s), coil radius "
                       f"{'all' if coil_radius is None else f'{coil_radius * 1e3:.0f} mm'}, "
                       f"{len(circles)} circles, scp, cost {cfg.cost}"
                       + (f", eta {cfg.force_derivative_weight:g}" if cfg.force_derivative_weight else "")
                       + (f" (margin round {rnd}: +{extra_sep * 1e3:.2f} mm)" if rnd else ""))
        windowed = (from_coarse and fine_mode != "full" and guess.u is not None
                    and (fine_mode == "window" or int(problem.knot_mask.sum()) > WINDOW_MIN_ACTIVATIONS))
        if windowed:
            wopts = options.with_defaults(warm_trust_radius_mm=WINDOW_WARM_TRUST_MM)
            sol = window_polish(problem, guess,
                                lambda sub, g: _solve_scp(sub, g, wopts, verbose=False))
            if sol.success and problem.cost == "current":
                # Windows repair feasibility only; the current cost is then far above the
                # fine grid's optimum: refine the whole grid from the repaired plan.
                sol = _refine_fine(problem, sol, options)
        else:
            # Phase 2 of minimum time sits at the edge of feasibility, where lowering the
            # penalty lets the force defect back in and the SCP cycles: keep mu there.
            popts = options.with_defaults(penalty_reset=False) if cfg.horizon is None else options
            sol = _solve_scp(problem, guess, popts)
        if nlp_solver is not None and sol.success:
            phases.append({"phase": 2 if cfg.horizon is None else 0, "round": rnd, **sol.report(), "knots": N,
                           "role": "start of " + nlp_solver})
            nsol = _solve_nlp(_on_solution_sets(problem, sol), Guess(x=sol.x, u=sol.u, v=sol.v, T=sol.T),
                              nlp_solver, popt)
            log.info(f"{nlp_solver} from the SCP's solution (cost {sol.cost:.6g}): {nsol.status}, "
                           f"{nsol.iterations} iterations, {nsol.wall_time_s:.2f} s, cost {nsol.cost:.6g}")
            if not nsol.success:
                phases.append({"phase": 2 if cfg.horizon is None else 0, "round": rnd, **nsol.report(), "knots": N})
                report.phases = phases
                report.set_solution(nsol)
                _check_deadline(deadline, cfg.time_limit_s, name, f"{nlp_solver}, margin round {rnd}", report)
                _fail(f"{name}: {nlp_solver} did not converge from the SCP's feasible solution "
                      f"({nsol.status}); solver: scp gives that plan (cost {sol.cost:.6g})", report)
            sol = nsol
        phases.append({"phase": 2 if cfg.horizon is None else 0, "round": rnd, **sol.report(),
                       "knots": N, "extra_separation_m": extra_sep, "extra_clearance_m": extra_clr,
                       "windows": [[int(a), int(b)] for a, b in sol.windows] if windowed else None})
        log.info(f"{sol.solver}: {sol.status}, {sol.iterations} iterations, {sol.wall_time_s:.2f} s, "
                       f"cost {sol.cost:.6g}")
        if not sol.success:
            report.phases = phases
            _check_deadline(deadline, cfg.time_limit_s, name, f"fine solve, margin round {rnd}", report)
            report.phases = phases
            report.set_solution(sol)
            _fail(_failure_message(name, sol), report)
        cont = _continuous(platform, circles, sol, cfg.model_drag_n_s_per_m)
        sep_def = sep_req - cont["min_separation_m"] if M > 1 else -1.0
        clr_def = clr_req - cont["min_clearance_m"] if circles else -1.0
        if sep_def <= CONTINUOUS_TOL_M and clr_def <= CONTINUOUS_TOL_M:
            break
        if rnd == MARGIN_ROUNDS:
            report.phases = phases
            report.set_solution(sol)
            report.continuous = cont
            what = "separation" if sep_def > clr_def else "clearance"
            _fail(f"{name}: continuous-time {what} below the required value by "
                  f"{max(sep_def, clr_def) * 1e3:.3f} mm after {MARGIN_ROUNDS} margin rounds", report)
        if sep_def > CONTINUOUS_TOL_M:
            extra_sep += 1.5 * sep_def + 1e-4
        if clr_def > CONTINUOUS_TOL_M:
            extra_clr += 1.5 * clr_def + 1e-4
        log.info(f"continuous-time check: separation short by {max(sep_def, 0) * 1e3:.3f} mm, "
                       f"clearance short by {max(clr_def, 0) * 1e3:.3f} mm: tightening and re-solving")
        guess = Guess(x=sol.x, u=sol.u, v=sol.v, T=T)

    sol, report.optimality = _optimality(problem, sol)

    # ---- coil list of the trajectory: the union of the per-knot sets
    knot_mask = np.ones((N - 1, coils.size), bool) if sol.ball_coils is None else sol.ball_coils.any(axis=1)
    used = np.flatnonzero(knot_mask.any(axis=0))
    counts = knot_mask.sum(axis=1)
    v = sol.v[:, used]
    report.set_solution(sol)
    report.phases = phases
    report.continuous = cont
    report.knots = N
    report.period_s = T / (N - 1)
    report.num_coils = int(used.size)
    report.coil_indices = coils[used].tolist()
    report.coils_per_knot = CoilsPerKnot(min=int(counts.min()), mean=float(counts.mean()), max=int(counts.max()))
    report.num_variables = sol.num_variables
    report.num_activation_variables = (sol.num_activation_variables if sol.num_activation_variables is not None
                                       else int(knot_mask.sum()))
    report.coil_set_rebuilds = sol.coil_set_rebuilds if sol.coil_set_rebuilds is not None else 0
    report.max_activation = float(v.max()) if v.size else 0.0
    report.total_wall_time_s = time.perf_counter() - t_start
    report.wall_time_s = sum(p["wall_time_s"] for p in phases)
    report.iterations = sum(p["iterations"] for p in phases)
    report.success = True
    traj = Trajectory(t=np.linspace(0.0, T, N), x=sol.x, u=sol.u, v=v,
                      currents=platform.activation_to_current(v),
                      coils=platform.coil_positions[coils[used]], report=jsonable(report.to_dict()))
    return PlanResult(trajectory=traj, report=report, rrt_path=path, circles=circles,
                      knot_coils=knot_mask[:, used])
