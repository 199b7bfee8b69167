"""The trajectory planner: Algorithms 1 and 2 of the thesis (4.5).

:func:`plan` turns a :class:`~magman_drake.scenario.Scenario` into a
:class:`PlanResult`: an initial path (RRT* or the straight line), the coil
set, the NLP of eq. 4.12 solved by the scenario's solver (``scp`` default,
``ipopt`` or ``snopt``), the continuous-time check of separation and
clearance between the knots (tightening the knot margins and re-solving a
few rounds if needed), and for ``horizon: min`` the two-phase minimum-time
scheme.  A failed solve raises :class:`PlanningError` (a ValueError) whose
``.report`` holds the full report; a trajectory is never handed on unless
every constraint family holds to tolerance.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from . import geometry
from .nlp import DEFAULT_TOLERANCES, Guess, NlpProblem, NlpSolution, boundary_problems, solve_nlp, worst_family
from .platform import Platform
from .scenario import Scenario
from .scp import ScpProgram, minimum_time_scp, time_scale
from .trajectory import Trajectory, knot_count, minimum_jerk

MARGIN_ROUNDS = 3          # continuous-time re-solves
CONTINUOUS_TOL_M = 1e-6
KNOT_MARGIN_M = 1e-4       # added to the knot constraints: the arcs between knots bulge ~h^2 a / 8


class PlanningError(ValueError):
    """Planning failed; ``str()`` is one line, ``.report`` the JSON-able report."""

    def __init__(self, message: str, report: dict | None = None):
        super().__init__(message)
        self.report = report if report is not None else {}


@dataclass
class PlanResult:
    """trajectory (v, currents (N-1, K'), coils (K', 2) filled), report (JSON-able),
    rrt_path (P, M, 2) [m] or None, circles (obstacle cover used by the NLP)."""

    trajectory: Trajectory
    report: dict
    rrt_path: np.ndarray | None = None
    circles: list = field(default_factory=list)


def _say(progress, msg):
    if progress is not None:
        progress(msg)


def _jsonable(o):
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    if isinstance(o, (np.floating, float)):
        v = float(o)
        return v if math.isfinite(v) else (None if math.isnan(v) else ("inf" if v > 0 else "-inf"))
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.bool_,)):
        return bool(o)
    return o


def _circle_array(circles) -> np.ndarray:
    if not circles:
        return np.zeros((0, 3))
    return np.array([[c.center[0], c.center[1], c.radius] for c in circles], dtype=float)


def _seed(path, starts4, goals4, platform, N, T, clearance=None):
    """Initial states (N, M, 4) along the path (straight: minimum jerk with boundary velocities)."""
    if path is None:
        return minimum_jerk(platform, starts4, goals4, T, T / (N - 1)).x
    from . import rrt
    try:
        return rrt.seed_from_path(path, N, T, clearance=clearance)
    except Exception:  # noqa: BLE001 - the fit is only a guess; fall back to the polyline
        return rrt.seed_from_path(path, N, T, method="linear")


def _resample(sol: NlpSolution, N2: int, T2: float):
    """Phase-1 solution re-timed to T2 and interpolated onto N2 knots (Algorithm 2, line 6)."""
    x, u, v = time_scale(sol.x, sol.u, sol.v, sol.T, T2)
    N1 = x.shape[0]
    s1 = np.linspace(0.0, 1.0, N1)
    s2 = np.linspace(0.0, 1.0, N2)
    x2 = np.empty((N2,) + x.shape[1:])
    for k in range(x.shape[1]):
        for c in range(4):
            x2[:, k, c] = np.interp(s2, s1, x[:, k, c])
    idx = np.minimum((s2[:-1] * (N1 - 1)).astype(int), N1 - 2)
    return Guess(x=x2, u=u[idx], v=v[idx], T=T2)


def _solve_fixed(problem: NlpProblem, guess: Guess, solver: str, options: dict, progress):
    if solver == "scp":
        prog = ScpProgram(problem, options)
        sol = prog.solve(guess, progress)
        sol.wall_time_s += prog.build_time_s
        return sol
    return solve_nlp(problem, guess, solver, options, progress)


def _continuous(platform, circles, sol: NlpSolution):
    traj = Trajectory(t=np.linspace(0.0, sol.T, sol.x.shape[0]), x=sol.x, u=sol.u)
    return geometry.continuous_min_distances(traj, circles, platform.ball_radius, m_eff=platform.m_eff,
                                             plate_min=platform.plate_min, plate_max=platform.plate_max)


def _fail(message: str, report: dict):
    report["success"] = False
    report["error"] = message
    raise PlanningError(message, _jsonable(report))


def _failure_message(name: str, sol: NlpSolution) -> str:
    fam = worst_family(sol.violations)
    if fam is None:
        return f"{name}: {sol.solver} did not converge ({sol.status}, {sol.iterations} iterations)"
    return (f"{name}: no feasible trajectory: {fam} constraint violated by {sol.violations[fam]:.3g} "
            f"(tolerance {DEFAULT_TOLERANCES[fam]:.0e}) after {sol.iterations} {sol.solver} iterations "
            f"({sol.status})")


def plan(scenario: Scenario, platform: Platform | None = None, period_s: float = 0.01, progress=None,
         rrt_path_out: str | None = None) -> PlanResult:
    """Plan the scenario's trajectory (thesis Algorithm 1, or Algorithm 2 for ``horizon: min``).

    Args:
        scenario: the task (balls, obstacles, ``plan:`` settings).
        platform: the platform (default: ``Platform(scenario.platform_params())``).
        period_s: control period Ts [s]; the result has knots every <= Ts (eq. 4.16).
        progress: callable taking one-line strings (e.g. ``print``), or None.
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
    report = {"scenario": name, "balls": M, "cost_kind": "time" if cfg.horizon is None else cfg.cost,
              "eta": cfg.force_derivative_weight, "safety_margin_m": reps, "init": cfg.init,
              "solver": cfg.solver, "num_circles": len(circles),
              "required_separation_m": sep_req, "required_clearance_m": clr_req}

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
        from . import rrt
        try:
            res = rrt.rrt_star_path(platform, circles, starts4[:, [0, 2]], goals4[:, [0, 2]], reps,
                                    seed=cfg.seed, time_budget_s=cfg.rrt_time_s, progress=progress)
        except rrt.RrtError as e:
            _fail(f"{name}: RRT*: {e}", report)
        path = res.path
        clearance = res.clearance
        rrt_info = {"solve_time_s": res.solve_time_s, "length_m": res.length_m, "waypoints": int(path.shape[0]),
                    "iterations": res.iterations, "straight": res.straight}
        if rrt_path_out is not None:
            np.save(rrt_path_out, path)
    report["rrt"] = rrt_info

    # ---- coil set from the initial path
    T_seed = cfg.horizon if cfg.horizon is not None else 1.0
    dense = _seed(path, starts4, goals4, platform, 101, T_seed)[:, :, [0, 2]].reshape(-1, 2)
    if cfg.coil_radius_m is None:
        coils = np.arange(platform.num_coils)
    else:
        coils = platform.coils_near(dense, cfg.coil_radius_m)
        if coils.size == 0:
            _fail(f"{name}: no coil within plan.coil_radius_m = {cfg.coil_radius_m} m of the path", report)
    report["num_coils"] = int(coils.size)
    report["coil_indices"] = coils.tolist()
    options = dict(cfg.solver_options)
    phases = []

    # ---- minimum time: phase 1
    if cfg.horizon is None:
        N1 = cfg.phase1_knots
        p1 = NlpProblem(platform, starts4, goals4, N1, None, cost=cfg.cost, circles=carr,
                        separation_m=sep_req, clearance_m=clr_req, coils=coils)
        _say(progress, f"minimum time, phase 1: {N1} knots, {cfg.solver}, {coils.size} coils")
        g1 = Guess(x=_seed(path, starts4, goals4, platform, N1, T_seed, clearance), T=T_seed)
        if cfg.solver == "scp":
            s1, trials = minimum_time_scp(p1, g1, options, progress)
        else:
            s1 = solve_nlp(p1, g1, cfg.solver, options, progress)
            trials = []
        phases.append({"phase": 1, **s1.report(), "knots": N1, "trials": trials})
        if not s1.success:
            report["phases"] = phases
            _fail(_failure_message(f"{name} (minimum time, phase 1)", s1), report)
        T = (knot_count(s1.T, period_s) - 1) * period_s
        N = knot_count(T, period_s)
        guess = _resample(s1, N, T)
        report["phase1_horizon_s"] = s1.T
        _say(progress, f"phase 1: T = {s1.T * 1e3:.1f} ms in {s1.wall_time_s:.2f} s; "
                       f"phase 2 on {N} knots, T = {T * 1e3:.0f} ms")
    else:
        T = cfg.horizon
        N = knot_count(T, period_s)
        guess = Guess(x=_seed(path, starts4, goals4, platform, N, T, clearance), T=T)
        if path is None:
            guess.u = minimum_jerk(platform, starts4, goals4, T, T / (N - 1)).u

    # ---- fixed horizon (phase 2) with continuous-time margin rounds
    extra_sep = extra_clr = KNOT_MARGIN_M
    sol = None
    cont = None
    for rnd in range(MARGIN_ROUNDS + 1):
        problem = NlpProblem(platform, starts4, goals4, N, T, cost=cfg.cost, eta=cfg.force_derivative_weight,
                             circles=carr, separation_m=sep_req + extra_sep, clearance_m=clr_req + extra_clr,
                             coils=coils)
        _say(progress, f"solving: {N} knots, T = {T:.3f} s, {M} ball(s), {coils.size} coils, "
                       f"{len(circles)} circles, {cfg.solver}, cost {cfg.cost}"
                       + (f", eta {cfg.force_derivative_weight:g}" if cfg.force_derivative_weight else "")
                       + (f" (margin round {rnd}: +{extra_sep * 1e3:.2f} mm)" if rnd else ""))
        sol = _solve_fixed(problem, guess, cfg.solver, options, progress)
        phases.append({"phase": 2 if cfg.horizon is None else 0, "round": rnd, **sol.report(),
                       "knots": N, "extra_separation_m": extra_sep, "extra_clearance_m": extra_clr})
        _say(progress, f"{sol.solver}: {sol.status}, {sol.iterations} iterations, {sol.wall_time_s:.2f} s, "
                       f"cost {sol.cost:.6g}")
        if not sol.success:
            report["phases"] = phases
            report.update(sol.report())
            _fail(_failure_message(name, sol), report)
        cont = _continuous(platform, circles, sol)
        sep_def = sep_req - cont["min_separation_m"] if M > 1 else -1.0
        clr_def = clr_req - cont["min_clearance_m"] if circles else -1.0
        if sep_def <= CONTINUOUS_TOL_M and clr_def <= CONTINUOUS_TOL_M:
            break
        if rnd == MARGIN_ROUNDS:
            report["phases"] = phases
            report.update(sol.report())
            report["continuous"] = cont
            what = "separation" if sep_def > clr_def else "clearance"
            _fail(f"{name}: continuous-time {what} below the required value by "
                  f"{max(sep_def, clr_def) * 1e3:.3f} mm after {MARGIN_ROUNDS} margin rounds", report)
        if sep_def > CONTINUOUS_TOL_M:
            extra_sep += 1.5 * sep_def + 1e-4
        if clr_def > CONTINUOUS_TOL_M:
            extra_clr += 1.5 * clr_def + 1e-4
        _say(progress, f"continuous-time check: separation short by {max(sep_def, 0) * 1e3:.3f} mm, "
                       f"clearance short by {max(clr_def, 0) * 1e3:.3f} mm: tightening and re-solving")
        guess = Guess(x=sol.x, u=sol.u, v=sol.v, T=T)

    report.update(sol.report())
    report["phases"] = phases
    report["continuous"] = cont
    report["knots"] = N
    report["period_s"] = T / (N - 1)
    report["total_wall_time_s"] = time.perf_counter() - t_start
    report["wall_time_s"] = sum(p["wall_time_s"] for p in phases)
    report["iterations"] = sum(p["iterations"] for p in phases)
    report["success"] = True
    traj = Trajectory(t=np.linspace(0.0, T, N), x=sol.x, u=sol.u, v=sol.v,
                      currents=platform.activation_to_current(sol.v),
                      coils=platform.coil_positions[coils], report=_jsonable(report))
    return PlanResult(trajectory=traj, report=traj.report, rrt_path=path, circles=circles)
