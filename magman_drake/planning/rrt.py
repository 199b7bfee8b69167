"""RRT* initial paths for the trajectory optimisation (thesis 4.3.2) and the NLP seed.

:func:`rrt_star_path` plans one path in the joint configuration space of
all M balls (2M-dimensional, bounded by the plate) with OMPL's RRT* and the
path-length objective; :func:`seed_from_path` fits the waypoints and
samples positions and velocities at the NLP's knots (Algorithm 1, line 4).

Validity (eq. 3.7, 3.8, 3.14: plate bounds, obstacle circles, ball pairs) and
motions are checked *exactly* by :class:`magman_drake.planning.clearance.Clearance`,
installed as OMPL's state validity checker and motion validator; the returned
path is re-checked the same way afterwards
(:func:`magman_drake.planning.geometry.polyline_min_distances`).

Reproducibility: the search is bounded by its number of iterations
(``iterations``; OMPL 2.0.1's Python bindings do not export
``IterationTerminationCondition``, so a plain callable counts them), and OMPL's
random generator is re-seeded with ``seed + 1`` before each problem, before any
of the problem's OMPL objects (and so their generators) exist (OMPL ignores
seed 0; re-seeding after an earlier problem re-seeds OMPL's seed generator, so
every problem of a process draws the same numbers as the first one of a fresh
process).  The same task, seed and iteration count give the same path,
bit for bit, on any machine and under any load.  Time enters only as a safety
cap (``time_limit_s``, OMPL's ``timedPlannerTerminationCondition`` or-ed with the
count): when it stops the search first, the result says so
(``RrtResult.time_limited``) and a warning is logged, since that path depends on
the machine's speed.

OMPL 2 uses nanobind, which prints "nanobind: leaked ... instances" at
interpreter exit if OMPL objects are still alive then.  This module keeps
every OMPL object local to one function call (no references from the
validity callbacks back to OMPL objects, so no reference cycles through
C++), so nothing is alive at exit and no warnings appear.  nanobind's
``set_leak_warnings`` is a C++ function that ompl's module does not export.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.interpolate import CubicSpline, PchipInterpolator, make_interp_spline

from magman_drake.errors import MagmanError
from magman_drake.planning.clearance import Clearance, make_clearance  # noqa: F401 (re-exported)

log = logging.getLogger(__name__)


# RRT* iterations, about what the former 1-s budget ran on 2 cores: 12.7k-16.5k on the
# one-ball thesis scenarios (whose paths at 5000 are within 0.3 mm of the 1-s ones), 5.2k-5.3k
# for two balls trading places round a circle, 6.1k for four_balls_current.
DEFAULT_ITERATIONS = 5000
DEFAULT_TIME_LIMIT_S = 60.0     # safety cap of one search [s] (reported when it stops the search first)


class RrtError(MagmanError):
    """No usable path: ``str()`` is one line naming the ball, constraint or budget."""


# --- RRT* -----------------------------------------------------------------

@dataclass
class RrtResult:
    """A collision-free joint path.

    path: (P, M, 2) waypoints [m], path[0] = starts, path[-1] = goals exactly.
    length_m: length in the joint space, sum over segments of the norm over
        all 2M coordinates [m] (the quantity RRT* minimises).
    ball_lengths_m: (M,) each ball's own path length [m].
    solve_time_s: wall time of planning and simplification [s].
    exact: True (an exact solution; otherwise RrtError is raised).
    num_vertices: vertices in the RRT* tree (2 for the straight line).
    iterations: RRT* iterations (0 for the straight line).
    time_limited: True if the time cap stopped the search before its iterations (the path
        then depends on the machine's speed).
    straight: True if the straight joint segment start -> goal was valid and
        returned without running RRT* (it is then the shortest path).
    raw_length_m: joint length before simplification [m].
    min_separation_m, min_clearance_m, min_plate_margin_m: exact minima along
        the path (geometry module conventions).
    clearance: the constraints it was planned for (used by :meth:`seed`).
    """

    path: np.ndarray
    length_m: float
    ball_lengths_m: np.ndarray
    solve_time_s: float
    exact: bool
    num_vertices: int
    iterations: int
    straight: bool
    raw_length_m: float
    min_separation_m: float
    min_clearance_m: float
    min_plate_margin_m: float
    clearance: Clearance | None = None
    time_limited: bool = False

    def seed(self, num_knots: int, horizon: float, **kwargs) -> np.ndarray:
        """:func:`seed_from_path` of this path, verified against its own constraints."""
        kwargs.setdefault("clearance", self.clearance)
        return seed_from_path(self.path, num_knots, horizon, **kwargs)


def _joint_length(path: np.ndarray) -> float:
    if path.shape[0] < 2:
        return 0.0
    return float(np.sum(np.linalg.norm((path[1:] - path[:-1]).reshape(path.shape[0] - 1, -1), axis=1)))


def _dedupe(path: np.ndarray) -> np.ndarray:
    keep = [0]
    for k in range(1, path.shape[0]):
        if np.max(np.abs(path[k] - path[keep[-1]])) > 1e-12:
            keep.append(k)
    if keep[-1] != path.shape[0] - 1 and path.shape[0] > 1:
        keep[-1] = path.shape[0] - 1  # keep the exact goal
    return path[keep]


def _make_validator_class():
    from ompl import base as ob

    class _ExactMotionValidator(ob.MotionValidator):
        """Exact straight-motion check; holds only NumPy data (no OMPL references)."""

        def __init__(self, si, clearance: Clearance, m: int):
            super().__init__(si)
            self._c = clearance
            self._n = 2 * m

        def checkMotion(self, s1, s2):  # noqa: N802 (OMPL API)
            n = self._n
            return bool(self._c.motion_ok_flat([s1[i] for i in range(n)], [s2[i] for i in range(n)]))

    return _ExactMotionValidator


_VALIDATOR_CLASS = None


_PLANNERS = {"rrtstar": "RRTstar", "informed_rrtstar": "InformedRRTstar", "aorrtc": "AORRTC",
             "bitstar": "BITstar", "rrtconnect": "RRTConnect"}


def _solution_paths(ss, n: int, simplify: bool):
    """(exact, raw (P, n), simplified (P', n) or None) of a solved OMPL SimpleSetup."""
    exact = bool(ss.haveExactSolutionPath())
    raw = simplified = None
    if exact:
        p = ss.getSolutionPath()
        raw = np.array([[p.getState(k)[i] for i in range(n)] for k in range(p.getStateCount())])
        if simplify:
            ss.simplifySolution()
            p = ss.getSolutionPath()
            simplified = np.array([[p.getState(k)[i] for i in range(n)]
                                   for k in range(p.getStateCount())])
        del p
    return exact, raw, simplified


def _ompl_solve(clearance: Clearance, starts, goals, seed, iterations, time_limit_s, range_m, simplify,
                planner_name="rrtstar"):
    """Run OMPL for ``iterations`` iterations (or until ``time_limit_s`` [s], the cap);
    returns plain data only (so no OMPL object outlives this call)."""
    from ompl import base as ob, geometric as og, util as ou

    global _VALIDATOR_CLASS
    if _VALIDATOR_CLASS is None:
        _VALIDATOR_CLASS = _make_validator_class()

    m = starts.shape[0]
    n = 2 * m
    level = ou.getLogLevel()
    ou.setLogLevel(ou.LOG_NONE)  # "changing seed now" notice and planner chatter
    try:
        ou.RNG.setSeed(int(seed) + 1)  # before the problem's first OMPL object (and generator)
        space = ob.RealVectorStateSpace(n)
        bounds = ob.RealVectorBounds(n)
        for k in range(m):
            for a in range(2):
                bounds.setLow(2 * k + a, float(clearance.plate_min[a]))
                bounds.setHigh(2 * k + a, float(clearance.plate_max[a]))
        space.setBounds(bounds)
        ss = og.SimpleSetup(space)

        def state_valid(s, _c=clearance, _n=n):
            return bool(_c.configuration_ok_flat([s[i] for i in range(_n)]))

        ss.setStateValidityChecker(state_valid)
        si = ss.getSpaceInformation()
        si.setMotionValidator(_VALIDATOR_CLASS(si, clearance, m))
        space.setup()
        # Only used by code paths that discretise motions (the motion validator is exact).
        si.setStateValidityCheckingResolution(min(1.0, 1e-3 / max(space.getMaximumExtent(), 1e-9)))
        start = space.allocState()
        goal = space.allocState()
        for i in range(n):
            start[i] = float(starts.reshape(-1)[i])
            goal[i] = float(goals.reshape(-1)[i])
        ss.setStartAndGoalStates(start, goal)
        ss.setOptimizationObjective(ob.PathLengthOptimizationObjective(si))
        planner = getattr(og, _PLANNERS[planner_name])(si)
        if range_m is not None:
            planner.setRange(float(range_m))
        ss.setPlanner(planner)
        ss.setup()

        t0 = time.perf_counter()
        state = {"it": 0, "next_report": t0 + 0.5}

        def count():
            """The iteration budget (called once per iteration); progress lines every 0.5 s
            (the clock only times the log, never the search)."""
            state["it"] += 1
            if log.isEnabledFor(logging.INFO) and time.perf_counter() >= state["next_report"]:
                now = time.perf_counter()
                state["next_report"] = now + 0.5
                best = planner.bestCost().value() if hasattr(planner, "bestCost") else math.inf
                txt = f"path length {best:.3f} m" if math.isfinite(best) else "no path yet"
                log.info(f"RRT*: {now - t0:.2f} s, {state['it']} of {iterations} iterations, {txt}")
            return state["it"] > iterations

        budget = ob.PlannerTerminationCondition(count)
        cap = ob.timedPlannerTerminationCondition(float(time_limit_s))
        ss.solve(ob.plannerOrTerminationCondition(budget, cap))
        # The count never said stop (it stopped at the cap, or the planner at its first
        # solution, like RRTConnect): the cap stopped it if its time is up.
        time_limited = state["it"] <= iterations and bool(cap.eval())
        done = int(planner.numIterations()) if hasattr(planner, "numIterations") else state["it"]
        pd = ob.PlannerData(si)
        planner.getPlannerData(pd)
        num_vertices = int(pd.numVertices())
        del pd
        exact, raw, simplified = _solution_paths(ss, n, simplify)
        elapsed = time.perf_counter() - t0
        del ss, si, planner, space, start, goal, budget, cap
    finally:
        ou.setLogLevel(level)
    reshape = (lambda a: None if a is None else a.reshape(a.shape[0], m, 2))  # noqa: E731
    return exact, reshape(raw), reshape(simplified), done, num_vertices, elapsed, time_limited


def _checked_args(starts, goals, safety_margin, iterations, time_limit_s, planner):
    """(starts (M, 2), goals (M, 2)) after checking the arguments (RrtError)."""
    starts = np.atleast_2d(np.asarray(starts, dtype=float))
    goals = np.atleast_2d(np.asarray(goals, dtype=float))
    if starts.ndim != 2 or starts.shape[1] != 2 or goals.shape != starts.shape:
        raise RrtError(f"starts and goals must both be (M, 2), got {starts.shape} and {goals.shape}")
    if not (safety_margin >= 0):
        raise RrtError(f"safety margin must be >= 0, got {safety_margin!r}")
    if planner not in _PLANNERS:
        raise RrtError(f"unknown path planner {planner!r} (one of {', '.join(_PLANNERS)})")
    if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 1:
        raise RrtError(f"RRT* iterations must be an integer >= 1, got {iterations!r}")
    if not (time_limit_s > 0):
        raise RrtError(f"RRT* time limit must be > 0 s, got {time_limit_s!r}")
    return starts, goals


def _check_ends(clearance: Clearance, starts, goals) -> None:
    """RrtError naming the ball and constraint if a start or goal violates the constraints."""
    for what, q in (("start", starts), ("goal", goals)):
        msg = clearance.describe_violation(q, what)
        if msg is not None:
            raise RrtError(msg)


def rrt_star_path(platform, circles, starts, goals, safety_margin: float, seed: int = 0,
                  iterations: int = DEFAULT_ITERATIONS, ball_radius: float | None = None, *,
                  time_limit_s: float = DEFAULT_TIME_LIMIT_S, circle_labels: Sequence[str] | None = None,
                  try_straight: bool = True, simplify: bool = True,
                  range_m: float | None = None, planner: str = "rrtstar") -> RrtResult:
    """Shortest collision-free joint path of M balls by RRT* (OMPL, thesis 4.3.2).

    Args:
        platform: :class:`magman_drake.model.platform.Platform` (plate bounds, ball radius).
        circles: obstacle circles (:func:`magman_drake.planning.geometry.obstacle_circles`).
        starts, goals: (M, 2) ball positions [m].
        safety_margin: r_eps [m] of eq. 3.8 and 3.14.
        seed: random seed (reproducible; see the module docstring).
        iterations: RRT* (anytime) runs this many iterations: the same path on any machine.
        ball_radius: r_ball [m]; default ``platform.ball_radius``.
        time_limit_s: safety cap [s]: the search stops there even before its iterations
            (``time_limited`` in the result, and a warning; the path then depends on the
            machine's speed).
        circle_labels: names of the circles in error messages, e.g.
            ``obstacles[1]`` (default ``circle k``).
        try_straight: return the straight joint segment if it is valid (it is
            then the shortest path; RRT* is not run).
        simplify: shortcut/smooth the solution with OMPL's PathSimplifier
            (every change is checked by the exact motion validator).
        range_m: RRT* maximum extension [m] (OMPL default: 0.2 x extent).
        planner: ``rrtstar`` (thesis; default), or ``informed_rrtstar``,
            ``aorrtc``, ``bitstar``, ``rrtconnect`` (not optimal, but finds
            first solutions in crowded multi-ball problems far faster; the
            simplifier then shortens the path).
    Returns:
        :class:`RrtResult`.
    Raises:
        RrtError: a start or goal violates a constraint (message names the
            ball and the constraint), or no exact solution was found in the iterations.
    """
    starts, goals = _checked_args(starts, goals, safety_margin, iterations, time_limit_s, planner)
    clearance = make_clearance(platform, circles, safety_margin, ball_radius, circle_labels)
    _check_ends(clearance, starts, goals)
    return _search(clearance, starts, goals, seed, iterations, time_limit_s, try_straight, simplify, range_m,
                   planner)


def rrt_star_search(clearance: Clearance, starts, goals, seed: int = 0, iterations: int = DEFAULT_ITERATIONS, *,
                    time_limit_s: float = DEFAULT_TIME_LIMIT_S, try_straight: bool = True, simplify: bool = True,
                    range_m: float | None = None, planner: str = "rrtstar") -> RrtResult:
    """:func:`rrt_star_path` in the workspace and keep-out constraints of ``clearance`` (a
    :class:`~magman_drake.planning.clearance.Clearance`: any rectangle, circles, object radius and
    separation), for platforms other than MagMan's plate; the same search, seeding and
    reproducibility.  starts, goals: (M, 2) [m].  Raises RrtError as :func:`rrt_star_path`."""
    starts, goals = _checked_args(starts, goals, clearance.safety_margin, iterations, time_limit_s, planner)
    _check_ends(clearance, starts, goals)
    return _search(clearance, starts, goals, seed, iterations, time_limit_s, try_straight, simplify, range_m,
                   planner)


def _search(clearance, starts, goals, seed, iterations, time_limit_s, try_straight, simplify, range_m,
            planner) -> RrtResult:
    """The search of :func:`rrt_star_path` on checked arguments."""
    safety_margin = clearance.safety_margin
    t0 = time.perf_counter()
    if try_straight and clearance.motion_ok(starts, goals):
        path = _dedupe(np.stack([starts, goals]))
        exact, raw, done, num_vertices, straight, time_limited = True, path, 0, 2, True, False
        elapsed = time.perf_counter() - t0
    else:
        exact, raw, simplified, done, num_vertices, elapsed, time_limited = _ompl_solve(
            clearance, starts, goals, seed, int(iterations), time_limit_s, range_m, simplify, planner)
        straight = False
        if time_limited:
            log.warning(f"RRT*: stopped by its time limit of {time_limit_s:g} s after {done} of {iterations} "
                        f"iterations: this path depends on the machine's speed (raise plan.rrt_time_limit_s "
                        f"or lower plan.rrt_iterations for a reproducible plan)")
        if not exact:
            spent = (f"its time limit of {time_limit_s:g} s ({done} of {iterations} iterations)" if time_limited
                     else f"{done} iterations")
            raise RrtError(f"no collision-free path found for {starts.shape[0]} ball(s) by {_PLANNERS[planner]} "
                           f"in {spent}, safety margin {1e3 * safety_margin:g} mm; raise the iterations or "
                           f"lower the safety margin, or check that the goals are reachable")
        path = raw
        if simplified is not None:
            simplified[0], simplified[-1] = starts, goals
            if clearance.path_report(simplified)["valid"] and _joint_length(simplified) <= _joint_length(raw):
                path = simplified
    path = _dedupe(np.asarray(path, dtype=float).copy())
    if path.shape[0] < 2:  # start == goal: still two waypoints
        path = np.stack([starts, goals])
    path[0], path[-1] = starts, goals
    rep = clearance.path_report(path)
    if not rep["valid"]:  # should not happen: every motion was checked exactly
        raise RrtError(f"RRT* returned a path that violates the constraints (separation slack "
                       f"{rep['separation_slack_m']:.2e} m, clearance slack {rep['clearance_slack_m']:.2e} m, "
                       f"plate margin {rep['min_plate_margin_m']:.2e} m)")
    length = _joint_length(path)
    result = RrtResult(
        path=path, length_m=length,
        ball_lengths_m=np.sum(np.linalg.norm(np.diff(path, axis=0), axis=-1), axis=0),
        solve_time_s=elapsed, exact=exact, num_vertices=num_vertices, iterations=done,
        straight=straight, raw_length_m=_joint_length(raw),
        min_separation_m=rep["min_separation_m"], min_clearance_m=rep["min_clearance_m"],
        min_plate_margin_m=rep["min_plate_margin_m"], clearance=clearance, time_limited=time_limited)
    if straight:
        log.info(f"RRT*: straight line is collision-free, path length {length:.3f} m")
    else:
        log.info(f"RRT*: {elapsed:.2f} s, {done} iterations, {num_vertices} vertices, "
                 f"path length {length:.3f} m (raw {result.raw_length_m:.3f} m), {path.shape[0]} waypoints")
    return result


# --- NLP seed -------------------------------------------------------------

def _smoothstep(tau):
    """Minimum-jerk time law sigma(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 and d sigma / d tau."""
    s = tau * tau * tau * (10.0 + tau * (-15.0 + 6.0 * tau))
    ds = 30.0 * tau * tau * (1.0 - tau) ** 2
    return s, ds


def _interpolant(lam, q, method):
    if method == "cubic":
        return CubicSpline(lam, q, axis=0, bc_type="not-a-knot" if lam.size > 3 else "natural")
    if method == "pchip":
        return PchipInterpolator(lam, q, axis=0)
    if method == "linear":
        return make_interp_spline(lam, q, k=1, axis=0)
    raise ValueError(f"unknown seed interpolation {method!r} (cubic, pchip, linear, auto)")


def _checked_seed_path(path, num_knots, horizon) -> np.ndarray:
    path = np.asarray(path, dtype=float)
    if path.ndim != 3 or path.shape[2] != 2 or path.shape[0] < 1:
        raise ValueError(f"path must be (P, M, 2), got {path.shape}")
    if int(num_knots) < 2:
        raise ValueError(f"num_knots must be >= 2, got {num_knots}")
    if not horizon > 0:
        raise ValueError(f"horizon must be > 0 s, got {horizon!r}")
    return path


def seed_from_path(path, num_knots: int, horizon: float, *, clearance: Clearance | None = None,
                   method: str = "auto", dense_per_segment: int = 64, return_method: bool = False):
    """States at the NLP knots from a joint path: fit, time law, sample (thesis 4.3.2).

    The waypoints are parametrised by the cumulative arc length of the joint
    path, normalised to lambda in [0, 1], and fitted per coordinate by an
    interpolant q(lambda).  A minimum-jerk time law lambda = sigma(t / T),
    sigma = 10 tau^3 - 15 tau^4 + 6 tau^5, gives zero velocity (and
    acceleration) at both ends; positions q(sigma) and velocities
    q'(sigma) sigma'(tau) / T are sampled at t = linspace(0, T, N).

    Args:
        path: (P, M, 2) waypoints [m].
        num_knots: N >= 2.  horizon: T [s] > 0.
        clearance: if given, the fit is checked densely against these
            constraints (``dense_per_segment`` points per waypoint interval,
            plus the knots); ``auto`` then takes the first valid of cubic
            spline, PCHIP, linear (the linear fit lies on the path itself).
        method: ``auto``, ``cubic``, ``pchip`` or ``linear``.  ``auto``
            without ``clearance`` is ``pchip`` (shape preserving: each
            coordinate stays between its waypoint values on every interval).
            RRT* paths hug the obstacles, so with ``clearance`` the result is
            often ``linear``: positions exactly on the path, velocity
            direction jumping at the waypoints (speed stays continuous).
        return_method: also return the method used.
    Returns:
        x (N, M, 4) as [x, xd, y, yd] [m, m/s]; x[0] and x[-1] are exactly
        the path's ends with zero velocity.  With ``return_method``:
        (x, method).
    Raises:
        RrtError if an explicitly requested ``method`` leaves the constraints.
    """
    path = _checked_seed_path(path, num_knots, horizon)
    n = int(num_knots)
    m = path.shape[1]
    path = _dedupe(path)
    t = np.linspace(0.0, float(horizon), n)
    x = np.zeros((n, m, 4))
    seg = np.linalg.norm(np.diff(path, axis=0).reshape(path.shape[0] - 1, 2 * m), axis=1)
    total = float(seg.sum())
    if path.shape[0] < 2 or total <= 0.0:
        x[:, :, 0] = path[0, :, 0]
        x[:, :, 2] = path[0, :, 1]
        return (x, "constant") if return_method else x
    lam = np.concatenate([[0.0], np.cumsum(seg) / total])
    lam[-1] = 1.0
    q = path.reshape(path.shape[0], -1)
    sigma, dsigma = _smoothstep(t / horizon)
    sigma[0], sigma[-1] = 0.0, 1.0

    if method == "auto":
        order = ["cubic", "pchip", "linear"] if clearance is not None else ["pchip"]
    else:
        order = [method]
    dense = None
    if clearance is not None:
        dense = np.concatenate([np.linspace(lam[k], lam[k + 1], dense_per_segment, endpoint=False)
                                for k in range(lam.size - 1)] + [[1.0], sigma])
    for name in order:
        f = _interpolant(lam, q, name)
        if clearance is not None:
            pts = f(dense).reshape(-1, m, 2)
            if not clearance.points_ok(pts):
                if method != "auto" or name == order[-1]:
                    raise RrtError(f"the {name} fit of the RRT* path leaves the constraints "
                                   f"(obstacle, ball or plate); use method='linear'")
                continue
        pos = f(sigma).reshape(n, m, 2)
        vel = (f.derivative()(sigma) * (dsigma / horizon)[:, None]).reshape(n, m, 2)
        break
    pos[0], pos[-1] = path[0], path[-1]
    vel[0], vel[-1] = 0.0, 0.0
    x[:, :, 0], x[:, :, 2] = pos[:, :, 0], pos[:, :, 1]
    x[:, :, 1], x[:, :, 3] = vel[:, :, 0], vel[:, :, 1]
    return (x, name) if return_method else x
