"""The force-set transcription and its SCP: plans for DEPMan and AcouMan (thesis 4.6, 7.1).

On a :class:`~magman_drake.model.force_set_platform.ForceSetPlatform` the planner plans the
lateral force u itself, in the disc the platform's allocator reaches everywhere in its workspace,
and leaves the inputs to the allocation pass (:mod:`~magman_drake.planning.input_allocation`).
The transcription (eq. 4.12 with u free in the force set instead of u = G(x) v) is then convex
but for the keep-out constraints:

    min  sum_n sum_m |u_n,m|^2                                  [N^2]
    s.t. x_n+1,m = Ad x_n,m + Bd u_n,m                          exact ZOH (ObjectDynamics.discrete)
         A u_n,m <= b                                           the disc's inscribed 16-gon
         workspace_min <= r_n,m <= workspace_max
         x_0 = x_start, x_N-1 = x_goal
         |r_n,i - r_n,j| >= separation, |r_n,m - c| - R_c >= clearance     (non-convex)

Each SCP iteration is one QP in a Drake ``MathematicalProgram`` (Clarabel; OSQP if Clarabel
fails numerically).  The keep-out constraints are half-planes about the last iterate, per step
(segment r_n -> r_n+1) and pair: with e the unit direction of the segment's closest approach
(of the pair's relative positions to each other, of an object to a circle's centre),
``e . (r_n,i - r_n,j) + s >= d`` and the same at n+1, one slack s >= 0 per segment charged
``mu s``.  By Cauchy-Schwarz a QP point meeting them meets the true constraints, and since the
relative motion along a first-order step is a straight line, along the whole step, not only at
the knots; a feasible iterate meets its own rows (the closest-point property), so the cost never
increases once feasible (a convex-concave procedure).  A box trust region on the positions guards
the steps (the ratio of actual to predicted l1-merit decrease); mu grows while the QP prefers
violating the rows and the iterate violates the true constraints.  The loop stops when the true
constraints hold (:func:`keepout_violation`) and the cost decreases by less than ``COST_RTOL``
relative, at most ``MAX_ITERATIONS``.

The rows also carry an allowance ``planning_allowance_m`` per object: the drift the
allocator's tolerance (:data:`ALLOCATION_RTOL` of the disc, held over the horizon) can give
the rolled-out plan, and for second-order dynamics how far a step's arc can bulge from its chord
(a_max h^2 / 8 plus the drag's bound), so the rolled-out, allocated plan keeps the constraints in
continuous time.

Scaling: positions in the platform's display unit (um for DEPMan, mm for AcouMan), velocities in
that unit per second, forces in units of the disc radius (|u| <= 1), so the QP is well
conditioned; SI in and out.

Initial guess: the straight lines, or OMPL's RRT* joint path in the workspace
(:func:`~magman_drake.planning.rrt.rrt_star_search`, seeded and bounded by iterations), timed
with the minimum-jerk law (:meth:`~magman_drake.planning.rrt.RrtResult.seed`).

:func:`solve_force_set` returns the SCP's plan before allocation (:class:`ForceSetSolution`);
:func:`plan_force_set` allocates it, checks it (:func:`~magman_drake.planning.force_set_verify.verify_force_set_plan`)
and returns the :class:`~magman_drake.trajectory.Trajectory`.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.optimize import linprog

from magman_drake.model.force_set_platform import disc_polygon
from magman_drake.planning import rrt
from magman_drake.planning.force_set_task import ForceSetTask, ForceSetTaskError, force_text, length_text
from magman_drake.planning.force_set_verify import verify_force_set_plan
from magman_drake.planning.input_allocation import allocate_rollout
from magman_drake.planning.nlp import StopReason
from magman_drake.planning.report import ForceSetInfeasible, PlanningError, PlanningTimeLimit
from magman_drake.trajectory import Trajectory, jsonable, knot_count

__all__ = ["ForceSetTask", "ForceSetTaskError", "ForceSetSolution", "solve_force_set", "plan_force_set",
           "required_force", "keepout_violation", "planning_allowance_m"]

log = logging.getLogger(__name__)

POLYGON_SIDES = 16          # the force disc's inscribed polygon
MAX_ITERATIONS = 50         # SCP iterations
COST_RTOL = 1e-4            # converged: feasible and the cost decreased by less than this, relative
FEASIBILITY_TOL = 1e-6      # keep-out violation accepted [display units: 1 pm DEPMan, 1 nm AcouMan]
PENALTY_START = 1e3         # mu [per display unit of violation, with the cost in disc units^2]
PENALTY_MAX = 1e8
PENALTY_GROWTH = 10.0
ACCEPT_RATIO = 0.1          # a step is accepted when the actual merit decrease is this of the predicted
SHRINK = 0.3                # the trust radius after a rejected step or a failed QP
MIN_TRUST_FRACTION = 1e-6   # the trust radius below this of the workspace: the SCP stops
# The rolled-out plan may drift from the plan by the allocator's tolerance: its force error is
# at most this of the disc radius (DepAllocator and PressureAllocator stop at 1e-4 of their
# targets); held over the horizon it gives the allowance of planning_allowance_m.
ALLOCATION_RTOL = 2e-4
CLARABEL_SETTINGS = {"tol_gap_abs": 1e-9, "tol_gap_rel": 1e-9, "tol_feas": 1e-9}
OSQP_SETTINGS = {"eps_abs": 1e-8, "eps_rel": 1e-8, "max_iter": 40000, "polish": True}


@dataclass
class ForceSetSolution:
    """The SCP's plan before allocation (SI units).

    t (N,) [s], x (N, M, w) states, u (N-1, M, 2) [N] the planned forces; cost [N^2] = sum |u|^2;
    iterations; stop (:class:`~magman_drake.planning.nlp.StopReason`), status (one line);
    violation_m [m] the keep-out violation left (0 when feasible); wall_time_s [s] of the SCP;
    history: one dict per iteration; init: the initial guess's record (``planner``, ``straight``,
    ``iterations``, ``solve_time_s``, ``rrt_star_failed``); allowance_m [m] the planning allowance
    per object; qp_solver: the solver of the last QP.
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    cost: float
    iterations: int
    stop: StopReason
    status: str
    violation_m: float
    wall_time_s: float
    history: list = field(default_factory=list)
    init: dict = field(default_factory=dict)
    allowance_m: float = 0.0
    qp_solver: str = "clarabel"


# --- what the task needs before any QP -------------------------------------------

def planning_allowance_m(task: ForceSetTask) -> float:
    """[m] per object: the rolled-out plan's worst drift from the allocator's tolerance
    (``ALLOCATION_RTOL`` x the disc, of one sign over the whole horizon) plus, for second-order
    dynamics, a step's arc bulge from its chord a_max h^2 / 8 and the drag's arc bound
    a_max d h^3 / 6 (geometry.continuous_min_distances), a_max = gain F_max + d v_max."""
    dyn, p = task.dynamics, task.platform
    fmax = float(p.max_lateral_force_n)
    _, Bd_T = dyn.discrete(task.horizon_s)
    drift = ALLOCATION_RTOL * fmax * float(Bd_T[0, 0])
    if dyn.order == 1:
        return drift
    h, d, g = task.step_s, dyn.drag_per_s, dyn.gain
    v0 = float(np.linalg.norm(task.x_start[:, [1, 3]], axis=-1).max())
    v_max = max(v0, g * fmax / d) if d > 0 else v0 + g * fmax * task.horizon_s
    a_max = g * fmax + d * v_max
    return drift + a_max * h * h / 8.0 + a_max * d * h ** 3 / 6.0


def _polygon_support(direction: np.ndarray, fmax: float) -> float:
    """[N]: how far the inscribed polygon reaches along the unit ``direction`` (its vertices are
    on the circle at angles 2 pi k / sides)."""
    ang = 2.0 * np.pi * np.arange(POLYGON_SIDES) / POLYGON_SIDES
    return float(fmax * np.max(np.cos(ang) * direction[0] + np.sin(ang) * direction[1]))


def required_force(dynamics, distance_m: float, speed_along_mps: float, horizon_s: float, step_s: float) -> float:
    """[N]: the least peak force (along the line) that moves an object ``distance_m`` along a
    line in ``horizon_s`` with forces held for ``step_s`` (the ZOH knots), from the speed
    ``speed_along_mps`` along it (second order) to rest: the linear programme
    min t s.t. the 1-D dynamics, |F_n| <= t.  First order: exactly distance / (gain T)."""
    n = max(round(horizon_s / step_s), 1)
    if dynamics.order == 1:
        return distance_m / (dynamics.gain * n * step_s)
    Ad, Bd = dynamics.discrete(step_s)
    a, b = Ad[:2, :2], Bd[:2, 0]
    cols = np.empty((2, n))
    power = np.eye(2)
    for k in range(n - 1, -1, -1):          # column k: a^(n-1-k) b
        cols[:, k] = power @ b
        power = power @ a
    free = power @ np.array([0.0, speed_along_mps])   # a^n s_0
    target = np.array([distance_m, 0.0]) - free
    scale = max(abs(distance_m), 1e-30)
    # variables [F_0 .. F_n-1, t] in units of the disc-free scale (F / F_ref)
    f_ref = max(float(np.abs(np.linalg.lstsq(cols, target, rcond=None)[0]).max()), 1e-30)
    c = np.zeros(n + 1)
    c[-1] = 1.0
    A_eq = np.hstack([cols * f_ref / scale, np.zeros((2, 1))])
    A_ub = np.vstack([np.hstack([np.eye(n), -np.ones((n, 1))]), np.hstack([-np.eye(n), -np.ones((n, 1))])])
    res = linprog(c, A_ub=A_ub, b_ub=np.zeros(2 * n), A_eq=A_eq, b_eq=target / scale,
                  bounds=[(None, None)] * (n + 1), method="highs")
    if res.status != 0:
        return math.inf
    return float(res.x[-1]) * f_ref


def _check_force_disc(task: ForceSetTask) -> None:
    """ForceSetInfeasible if some object needs more force along its start-goal line than the
    force polygon has in that direction (a lower bound: obstacles and other objects only add)."""
    p, dyn = task.platform, task.dynamics
    fmax = float(p.max_lateral_force_n)
    for k in range(task.num_objects):
        chord = task.goal_positions[k] - task.start_positions[k]
        dist = float(np.linalg.norm(chord))
        v0 = dyn.velocities(task.x_start[k]) if dyn.order == 2 else np.zeros(2)
        if dist <= 0.0 and not np.any(v0):
            continue
        e = chord / dist if dist > 0 else v0 / np.linalg.norm(v0)
        need = required_force(dyn, dist, float(v0 @ e), task.horizon_s, task.step_s)
        have = _polygon_support(e, fmax)
        if need > have * (1.0 + 1e-9):
            hint = _horizon_hint(task, dist, float(v0 @ e), have)
            if not math.isfinite(need):
                raise ForceSetInfeasible(
                    f"{p.name}: object {k} cannot come to rest at its goal in {task.num_knots - 1} held "
                    f"step(s) of {task.step_s:g} s whatever the force; {hint}",
                    {"success": False, "object": k})
            raise ForceSetInfeasible(
                f"{p.name}: object {k} must move {length_text(p, dist)} in {task.horizon_s:g} s: that needs at "
                f"least {force_text(need)} along its start-goal line, but the force disc gives at most "
                f"{force_text(have)} in that direction (max_lateral_force_n {force_text(fmax)}, inscribed "
                f"{POLYGON_SIDES}-gon); {hint}",
                {"success": False, "needed_force_n": need, "disc_force_n": have, "object": k})


def _horizon_hint(task: ForceSetTask, dist: float, v_along: float, have: float) -> str:
    """'lengthen the horizon to at least T s' (bisection on the horizon with required_force)."""
    dyn, period = task.dynamics, task.platform.control_period_s

    def need(T):
        n = knot_count(T, period) - 1
        return required_force(dyn, dist, v_along, T, T / n)

    lo, hi = task.horizon_s, task.horizon_s
    for _ in range(40):
        hi *= 2.0
        if need(hi) <= have:
            break
    else:
        return "lengthen the horizon"
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if need(mid) <= have else (mid, hi)
        if hi - lo < 1e-4 * hi:
            break
    return f"lengthen the horizon to at least {hi:.4g} s"


# --- the initial guess -------------------------------------------------------------

def _smoothstep(tau):
    """Minimum-jerk time law sigma(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 and its derivative."""
    return tau ** 3 * (10.0 + tau * (-15.0 + 6.0 * tau)), 30.0 * tau * tau * (1.0 - tau) ** 2


def _positions_to_states(task: ForceSetTask, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
    """(N, M, w) states from positions and velocities (N, M, 2) [m, m/s]; ends exactly the task's."""
    N, M = pos.shape[:2]
    x = np.zeros((N, M, task.dynamics.state_width))
    if task.dynamics.order == 1:
        x[:] = pos
    else:
        x[:, :, 0], x[:, :, 2] = pos[:, :, 0], pos[:, :, 1]
        x[:, :, 1], x[:, :, 3] = vel[:, :, 0], vel[:, :, 1]
    x[0], x[-1] = task.x_start, task.x_goal
    return x


def initial_guess(task: ForceSetTask, deadline_s: float | None = None) -> tuple[np.ndarray, dict]:
    """((N, M, w) states [SI], record): the straight lines or RRT*'s joint path (``task.init``),
    timed with the minimum-jerk law.  RRT* that finds no path falls back to the straight lines
    (the SCP's elastic keep-out rows repair them), saying so in the record."""
    N, T = task.num_knots, task.horizon_s
    s, g = task.start_positions, task.goal_positions
    record = {"planner": "straight", "straight": True}
    if task.init == "rrt_star":
        cap = rrt.DEFAULT_TIME_LIMIT_S if deadline_s is None else max(deadline_s - time.perf_counter(), 1e-3)
        try:
            res = rrt.rrt_star_search(task.clearance(), s, g, seed=task.seed, iterations=task.rrt_iterations,
                                      time_limit_s=min(rrt.DEFAULT_TIME_LIMIT_S, task.time_limit_s, cap))
        except rrt.RrtError as e:
            if "no collision-free path" not in str(e):
                raise PlanningError(f"{task.platform.name}: RRT*: {e}", {"success": False, "error": str(e)}) from None
            log.info(f"RRT*: no path ({e}); the straight lines instead")
            record.update(planner="straight", straight=True, rrt_star_failed=str(e))
        else:
            x4 = res.seed(N, T)
            record = {"planner": "rrtstar", "straight": bool(res.straight), "iterations": int(res.iterations),
                      "solve_time_s": float(res.solve_time_s), "length_m": float(res.length_m),
                      "waypoints": int(res.path.shape[0]), "time_limit_reached": bool(res.time_limited)}
            return _positions_to_states(task, x4[:, :, [0, 2]], x4[:, :, [1, 3]]), record
    t = np.linspace(0.0, T, N)
    sig, dsig = _smoothstep(t / T)
    pos = s[None] + sig[:, None, None] * (g - s)[None]
    vel = (dsig / T)[:, None, None] * (g - s)[None]
    return _positions_to_states(task, pos, vel), record


# --- the keep-out geometry --------------------------------------------------------

def _closest(a: np.ndarray, b: np.ndarray, fallback: np.ndarray):
    """Closest approach to the origin of the segments a -> b (..., 2): (distance (...,), unit
    direction e (..., 2) of the closest point, or perpendicular to the segment (then
    ``fallback``) where it passes through the origin)."""
    d = b - a
    dd = np.einsum("...i,...i", d, d)
    with np.errstate(divide="ignore", invalid="ignore"):
        tau = np.where(dd > 0, np.clip(-np.einsum("...i,...i", a, d) / dd, 0.0, 1.0), 0.0)
    q = a + tau[..., None] * d
    dist = np.linalg.norm(q, axis=-1)
    perp = np.stack([-d[..., 1], d[..., 0]], axis=-1)
    pn = np.linalg.norm(perp, axis=-1, keepdims=True)
    perp = np.where(pn > 0, perp / np.where(pn > 0, pn, 1.0), fallback)
    small = dist <= 1e-12 * np.maximum(1.0, np.sqrt(dd))
    e = np.where(small[..., None], perp, q / np.where(small, 1.0, dist)[..., None])
    return dist, e


def keepout_violation(task: ForceSetTask, r: np.ndarray, allowance_m: float = 0.0) -> dict:
    """The keep-out violations [m] of positions ``r`` (N, M, 2) [m] along the segments between
    knots (the SCP's true constraints): per step and pair / object-circle
    ``max(req_n - |d_n|, req_n+1 - |d_n+1|, min(req) - min_tau |d(tau)|, 0)`` with the
    requirement plus ``allowance_m`` (twice for a pair) at the interior knots.  Returns
    ``{"separation": (N-1, P), "clearance": (N-1, M, C), "total": float, "worst": float}``."""
    N, M = r.shape[:2]
    allow = np.full(N, float(allowance_m))
    allow[0] = allow[-1] = 0.0
    out = {"separation": np.zeros((N - 1, 0)), "clearance": np.zeros((N - 1, M, 0))}
    i, j = np.triu_indices(M, 1)
    if i.size:
        d = r[:, i] - r[:, j]                                  # (N, P, 2)
        req = task.separation_m + 2.0 * allow[:, None]         # (N, 1)
        out["separation"] = _segment_violation(d, req, np.broadcast_to([1.0, 0.0], d[:-1].shape))
    if len(task.circles):
        c = task.circles
        d = r[:, :, None, :] - c[None, None, :, :2]            # (N, M, C, 2)
        req = task.clearance_m + c[None, None, :, 2] + allow[:, None, None]
        out["clearance"] = _segment_violation(d, req, np.broadcast_to([0.0, 1.0], d[:-1].shape))
    out["total"] = float(out["separation"].sum() + out["clearance"].sum())
    out["worst"] = float(max(out["separation"].max(initial=0.0), out["clearance"].max(initial=0.0)))
    return out


def _segment_violation(d, req, fallback):
    """Per segment of the relative positions d (N, ..., 2) with requirements req (N, ...):
    the shortfall of keep-out_violation's definition."""
    req = np.broadcast_to(req, d.shape[:-1])
    n0, n1 = np.linalg.norm(d[:-1], axis=-1), np.linalg.norm(d[1:], axis=-1)
    mid, _ = _closest(d[:-1], d[1:], fallback)
    v = np.maximum.reduce([req[:-1] - n0, req[1:] - n1, np.minimum(req[:-1], req[1:]) - mid])
    return np.maximum(v, 0.0)


# --- the QP ---------------------------------------------------------------------------

class _Qp:
    """The SCP subproblem for one task: built once, its keep-out rows, boxes and penalty
    updated per iteration.  Variables z = [X (N, M, w), U (N-1, M, 2), Ssep (N-1, P),
    Sclr (N-1, M, C)] in scaled units (module docstring)."""

    def __init__(self, task: ForceSetTask, allowance_m: float):
        from pydrake.solvers import MathematicalProgram
        self.task = task
        p, dyn = task.platform, task.dynamics
        self.L = float(p.display_unit[0])              # m per scaled length
        self.Fs = float(p.max_lateral_force_n)         # N per scaled force
        N, M, w = task.num_knots, task.num_objects, dyn.state_width
        self.N, self.M, self.w = N, M, w
        self.pi, self.pj = np.triu_indices(M, 1)
        P, C = self.pi.size, len(task.circles)
        self.P, self.C = P, C
        sizes = {"X": N * M * w, "U": (N - 1) * M * 2, "S": (N - 1) * P, "T": (N - 1) * M * C}
        off, o = {}, 0
        for k, s in sizes.items():
            off[k], o = o, o + s
        self.nz = o
        self.iX = off["X"] + np.arange(sizes["X"]).reshape(N, M, w)
        self.iU = off["U"] + np.arange(sizes["U"]).reshape(N - 1, M, 2)
        self.iS = off["S"] + np.arange(sizes["S"]).reshape(N - 1, P)
        self.iT = off["T"] + np.arange(sizes["T"]).reshape(N - 1, M, C)
        self.iSlack = np.arange(off["S"], self.nz)
        self.iR = self.iX[:, :, dyn.position_index]                    # (N, M, 2)
        self.prog = prog = MathematicalProgram()
        self.z = prog.NewContinuousVariables(self.nz, "z")
        # allowance per knot (scaled): none at the fixed ends
        self.allow = np.full(N, allowance_m / self.L)
        self.allow[0] = self.allow[-1] = 0.0
        self._add_dynamics()
        self._add_force_polygon()
        self.box = prog.AddBoundingBoxConstraint(np.full(self.nz, -np.inf), np.full(self.nz, np.inf), self.z)
        self.sep = self.clr = None
        if P:
            self.sep = prog.AddLinearConstraint(sp.csc_matrix((2 * (N - 1) * P, self.nz)),
                                                np.full(2 * (N - 1) * P, -np.inf), np.full(2 * (N - 1) * P, np.inf),
                                                self.z)
        if C:
            rows = 2 * (N - 1) * M * C
            self.clr = prog.AddLinearConstraint(sp.csc_matrix((rows, self.nz)), np.full(rows, -np.inf),
                                                np.full(rows, np.inf), self.z)
        for n in range(N - 1):
            prog.AddQuadraticCost(2.0 * np.eye(2 * M), np.zeros(2 * M), self.z[self.iU[n].ravel()], is_convex=True)
        self.penalty = None
        if self.iSlack.size:
            self.penalty = prog.AddLinearCost(np.full(self.iSlack.size, PENALTY_START), 0.0, self.z[self.iSlack])
        self.x_start = task.x_start / self.L
        self.x_goal = task.x_goal / self.L
        lo, hi = np.asarray(p.workspace_min, float) / self.L, np.asarray(p.workspace_max, float) / self.L
        self.lo, self.hi = lo, hi
        self.extent = float(np.max(hi - lo))
        self.cc = task.circles[:, :2] / self.L
        self.rc = task.circles[:, 2] / self.L
        self.sep_req = task.separation_m / self.L + 2.0 * self.allow        # (N,)
        self.clr_req = (task.clearance_m / self.L + self.rc)[None, :] + self.allow[:, None]   # (N, C)

    def _add_dynamics(self):
        """X[n+1] - Ad X[n] - Bd' U[n] = 0 (Bd' = Bd Fs / L)."""
        N, M, w = self.N, self.M, self.w
        Ad, Bd = self.task.dynamics.discrete(self.task.step_s)
        Bd = Bd * self.Fs / self.L
        blocks = (N - 1) * M
        eye = sp.identity(blocks, format="csc")
        nX = N * M * w
        Ax = sp.hstack([sp.kron(eye, -Ad), sp.csc_matrix((blocks * w, M * w))]) + \
            sp.hstack([sp.csc_matrix((blocks * w, M * w)), sp.identity(blocks * w)])
        Au = sp.kron(eye, -Bd)
        rest = sp.csc_matrix((blocks * w, self.nz - nX - Au.shape[1]))
        A = sp.hstack([Ax, Au, rest]).tocsc()
        self.prog.AddLinearEqualityConstraint(A, np.zeros(blocks * w), self.z)

    def _add_force_polygon(self):
        """A u <= b per knot and object (scaled: the disc radius is 1)."""
        A, b = disc_polygon(1.0, POLYGON_SIDES)
        n = (self.N - 1) * self.M
        self.prog.AddLinearConstraint(sp.kron(sp.identity(n), A).tocsc(), np.full(n * POLYGON_SIDES, -np.inf),
                                      np.tile(b, n), self.z[self.iU.ravel()])

    # ------------------------------------------------------------------
    def linearise(self, R: np.ndarray) -> float:
        """Set the keep-out rows about positions R (N, M, 2) [scaled]; returns their model
        violation at R (sum of the per-segment shortfalls the rows give there)."""
        N, M, P, C = self.N, self.M, self.P, self.C
        model = 0.0
        if P:
            d = R[:, self.pi] - R[:, self.pj]                       # (N, P, 2)
            ang = 0.7 + 1.3 * np.arange(P)
            fb = np.broadcast_to(np.stack([np.cos(ang), np.sin(ang)], -1), d[:-1].shape)
            _, e = _closest(d[:-1], d[1:], fb)                      # (N-1, P, 2)
            seg = np.arange(N - 1)
            rows, cols, vals = [], [], []
            lower = np.empty(2 * (N - 1) * P)
            sep_model = np.zeros((N - 1, P))
            for end in (0, 1):
                n = seg + end
                base = (2 * seg + end)[:, None] * P + np.arange(P)[None, :]   # (N-1, P) row index
                for a in range(2):
                    rows += [base.ravel(), base.ravel()]
                    cols += [self.iR[n][:, self.pi, a].ravel(), self.iR[n][:, self.pj, a].ravel()]
                    vals += [e[:, :, a].ravel(), -e[:, :, a].ravel()]
                rows.append(base.ravel())
                cols.append(self.iS.ravel())
                vals.append(np.ones(base.size))
                lower[base.ravel()] = np.repeat(self.sep_req[n], P)
                gap = np.maximum(self.sep_req[n][:, None] - np.einsum("npa,npa->np", e, d[n]), 0.0)
                sep_model = np.maximum(sep_model, gap)
            model += float(sep_model.sum())
            A = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                              shape=(lower.size, self.nz))
            self.sep.evaluator().UpdateCoefficients(A, lower, np.full(lower.size, np.inf))
        if C:
            d = R[:, :, None, :] - self.cc[None, None]              # (N, M, C, 2)
            fb = np.broadcast_to([0.0, 1.0], d[:-1].shape)
            _, e = _closest(d[:-1], d[1:], fb)                      # (N-1, M, C, 2)
            seg = np.arange(N - 1)
            rows, cols, vals = [], [], []
            lower = np.empty(2 * (N - 1) * M * C)
            clr_model = np.zeros((N - 1, M, C))
            for end in (0, 1):
                n = seg + end
                base = ((2 * seg + end)[:, None, None] * M + np.arange(M)[None, :, None]) * C \
                    + np.arange(C)[None, None, :]                    # (N-1, M, C)
                for a in range(2):
                    rows.append(base.ravel())
                    cols.append(np.broadcast_to(self.iR[n][:, :, None, a], base.shape).ravel())
                    vals.append(e[..., a].ravel())
                rows.append(base.ravel())
                cols.append(self.iT.ravel())
                vals.append(np.ones(base.size))
                lower[base.ravel()] = (self.clr_req[n][:, None, :] + np.einsum("nmca,ca->nmc", e, self.cc)).ravel()
                gap = np.maximum(self.clr_req[n][:, None, :] - np.einsum("nmca,nmca->nmc", e, d[n]), 0.0)
                clr_model = np.maximum(clr_model, gap)
            model += float(clr_model.sum())
            A = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                              shape=(lower.size, self.nz))
            self.clr.evaluator().UpdateCoefficients(A, lower, np.full(lower.size, np.inf))
        return model

    def set_box(self, R: np.ndarray, delta: float):
        """Bounds: the ends fixed, positions in the workspace (shrunk by the allowance at the
        interior knots) and within ``delta`` of R (scaled), slacks >= 0."""
        lb = np.full(self.nz, -np.inf)
        ub = np.full(self.nz, np.inf)
        lo = self.lo[None, None, :] + self.allow[:, None, None]
        hi = self.hi[None, None, :] - self.allow[:, None, None]
        rl = np.minimum(np.maximum(R - delta, lo), hi)
        ru = np.maximum(np.minimum(R + delta, hi), lo)
        lb[self.iR.ravel()], ub[self.iR.ravel()] = rl.ravel(), ru.ravel()
        lb[self.iX[0].ravel()] = ub[self.iX[0].ravel()] = self.x_start.ravel()
        lb[self.iX[-1].ravel()] = ub[self.iX[-1].ravel()] = self.x_goal.ravel()
        lb[self.iSlack] = 0.0
        self.box.evaluator().UpdateLowerBound(lb)
        self.box.evaluator().UpdateUpperBound(ub)

    def set_penalty(self, mu: float):
        if self.penalty is not None:
            self.penalty.evaluator().UpdateCoefficients(np.full(self.iSlack.size, mu), 0.0)

    def solve(self):
        """(z or None, solver name, status) of the QP: Clarabel, OSQP if Clarabel fails numerically."""
        from pydrake.solvers import ClarabelSolver, OsqpSolver, SolutionResult, SolverOptions
        opts = SolverOptions()
        for k, v in CLARABEL_SETTINGS.items():
            opts.SetOption(ClarabelSolver.id(), k, v)
        res = ClarabelSolver().Solve(self.prog, None, opts)
        if res.is_success():
            return res.GetSolution(self.z), "clarabel", "solved"
        status = res.get_solution_result()
        if status in (SolutionResult.kInfeasibleConstraints, SolutionResult.kInfeasibleOrUnbounded):
            return None, "clarabel", status.name
        opts = SolverOptions()
        for k, v in OSQP_SETTINGS.items():
            opts.SetOption(OsqpSolver.id(), k, v)
        res = OsqpSolver().Solve(self.prog, None, opts)
        if res.is_success():
            return res.GetSolution(self.z), "osqp", "solved"
        return None, "osqp", res.get_solution_result().name

    def unpack(self, zs):
        """(X (N, M, w), U (N-1, M, 2), slack sum) of a QP solution (scaled)."""
        return zs[self.iX], zs[self.iU], float(np.maximum(zs[self.iSlack], 0.0).sum())


# --- the SCP ----------------------------------------------------------------------------

def solve_force_set(task: ForceSetTask, progress=None, deadline_s: float | None = None) -> ForceSetSolution:
    """The SCP of the module docstring from ``task``'s initial guess; the plan before allocation.

    ``progress``: called with one line per iteration (None: logged at INFO only);
    ``deadline_s``: a ``time.perf_counter()`` value (default: now + ``task.time_limit_s``).
    Raises :class:`~magman_drake.planning.report.ForceSetInfeasible` when the force disc cannot
    make the motion in the horizon, PlanningError when the keep-out constraints are not met
    (PlanningTimeLimit at the deadline)."""
    t0 = time.perf_counter()
    deadline = t0 + task.time_limit_s if deadline_s is None else deadline_s
    say = (lambda s: (log.info(s), progress(s))) if progress is not None else log.info  # noqa: E731
    name = task.platform.name
    _check_force_disc(task)
    allowance = planning_allowance_m(task)
    x_seed, init = initial_guess(task, deadline)
    qp = _Qp(task, allowance)
    L, Fs = qp.L, qp.Fs
    dyn = task.dynamics
    pidx = dyn.position_index
    Xb = x_seed / L
    Ub = None
    Jb = Vb = math.inf
    mu, delta = PENALTY_START, qp.extent
    history = []
    stop, status = StopReason.ITERATION_LIMIT, f"{MAX_ITERATIONS} iterations"
    solver = "clarabel"
    it = 0

    def violation(X) -> float:
        return keepout_violation(task, X[:, :, pidx] * L, allowance)["total"] / L

    for it in range(1, MAX_ITERATIONS + 1):
        if time.perf_counter() > deadline:
            stop, status = StopReason.TIME_LIMIT, f"time limit {task.time_limit_s:g} s"
            break
        Rb = Xb[:, :, pidx]
        model_b = qp.linearise(Rb)
        qp.set_box(Rb, delta)
        qp.set_penalty(mu)
        zs, solver, qstatus = qp.solve()
        if zs is None:
            if Ub is None and delta >= qp.extent:
                raise ForceSetInfeasible(
                    f"{name}: no forces within the force disc ({force_text(Fs)}, inscribed {POLYGON_SIDES}-gon) "
                    f"bring the objects to their goals in {task.horizon_s:g} s inside the workspace (the QP is "
                    f"{qstatus}); lengthen the horizon", {"success": False, "error": qstatus})
            delta *= SHRINK
            history.append({"iteration": it, "accepted": False, "qp": qstatus, "trust_m": delta * L})
            if delta < MIN_TRUST_FRACTION * qp.extent:
                stop, status = StopReason.INFEASIBLE, f"QP {qstatus} and the trust region collapsed"
                break
            continue
        X, U, slack = qp.unpack(zs)
        J = float(np.sum(U * U))
        V = violation(X)
        step = float(np.max(np.abs(X[:, :, pidx] - Rb)))
        if Ub is not None:
            actual = (Jb + mu * Vb) - (J + mu * V)
            predicted = (Jb + mu * model_b) - (J + mu * slack)
            if actual < ACCEPT_RATIO * predicted - 1e-12 * max(1.0, abs(Jb)):
                delta = min(delta, step) * SHRINK
                history.append({"iteration": it, "accepted": False, "trust_m": delta * L,
                                "actual": actual, "predicted": predicted})
                say(f"  {name} SCP it {it}: step rejected (actual {actual:.3g}, predicted {predicted:.3g}), "
                    f"trust {length_text(task.platform, delta * L)}")
                if delta < MIN_TRUST_FRACTION * qp.extent:
                    stop, status = StopReason.INFEASIBLE, "the trust region collapsed"
                    break
                continue
        J_prev, V_prev = Jb, Vb
        Xb, Ub, Jb, Vb = X, U, J, V
        if step >= 0.99 * delta:
            delta = min(2.0 * delta, qp.extent)
        history.append({"iteration": it, "accepted": True, "cost_n2": J * Fs * Fs, "violation_m": V * L,
                        "slack_m": slack * L, "step_m": step * L, "trust_m": delta * L, "penalty": mu,
                        "qp_solver": solver})
        say(f"  {name} SCP it {it}: cost {J * Fs * Fs:.4g} N^2, keep-out violation "
            f"{length_text(task.platform, V * L)}, step {length_text(task.platform, step * L)}")
        if V > FEASIBILITY_TOL and slack > FEASIBILITY_TOL and mu < PENALTY_MAX:
            # the QP preferred violating its rows and the iterate violates the true constraints
            # (a slack the true constraints do not need, e.g. a constant row at a fixed knot whose
            # direction came from a segment through the origin, does not raise mu)
            mu = min(mu * PENALTY_GROWTH, PENALTY_MAX)
        if V <= FEASIBILITY_TOL and V_prev <= FEASIBILITY_TOL and J_prev - J <= COST_RTOL * max(J, 1e-300):
            stop, status = StopReason.CONVERGED, (f"keep-out constraints hold and the cost decreased by "
                                                  f"{max(J_prev - J, 0.0) / max(J, 1e-300):.1e} relative")
            break
    if stop is StopReason.INFEASIBLE and Ub is not None and Vb <= FEASIBILITY_TOL:
        stop, status = StopReason.CONVERGED, f"{status} at a feasible plan: no step decreases the cost further"
    if Ub is None or Vb > FEASIBILITY_TOL:
        where = "" if Ub is None else f": keep-out violation {length_text(task.platform, Vb * L)} left"
        msg = (f"{name}: the SCP found no plan that keeps the objects apart and clear of the circles "
               f"({status}{where}); lengthen the horizon, lower the safety margin or use init: rrt_star")
        report = {"success": False, "error": msg, "iterations": it, "history": history}
        raise (PlanningTimeLimit if stop is StopReason.TIME_LIMIT else PlanningError)(msg, jsonable(report))
    t = np.linspace(0.0, task.horizon_s, task.num_knots)
    x = Xb * L
    x[0], x[-1] = task.x_start, task.x_goal
    return ForceSetSolution(t=t, x=x, u=Ub * Fs, cost=float(Jb * Fs * Fs), iterations=it, stop=stop, status=status,
                            violation_m=float(Vb * L), wall_time_s=time.perf_counter() - t0, history=history,
                            init=init, allowance_m=allowance, qp_solver=solver)


def plan_force_set(task: ForceSetTask, progress=None) -> Trajectory:
    """Plan ``task``: the SCP (:func:`solve_force_set`), the allocation pass
    (:func:`~magman_drake.planning.input_allocation.allocate_rollout`) and the independent check
    (:func:`~magman_drake.planning.force_set_verify.verify_force_set_plan`).

    Returns the :class:`~magman_drake.trajectory.Trajectory`: ``x`` rolled out (dynamically exact),
    ``u`` the realised forces (the model's force of ``inputs`` at ``x``'s positions), ``inputs``
    (N-1, K), ``actuators`` (K, 2) [m], ``input_detail`` (AcouMan's ``pressure_points``) and
    ``report`` (cost [N^2], iterations, stop, the allocation's counts and errors, final position
    errors [m], times [s], the check).  Raises PlanningError (its ``report`` the same dict) when
    the plan fails its check, and as :func:`solve_force_set`."""
    t0 = time.perf_counter()
    p = task.platform
    sol = solve_force_set(task, progress)
    roll = allocate_rollout(p, task.x_start, sol.u, task.step_s, seed=task.seed)
    line = (f"  {p.name} allocation: {roll.u.shape[0]} knots in {roll.wall_time_s:.2f} s (at most "
            f"{roll.max_knot_time_s * 1e3:.1f} ms a knot, period {p.control_period_s * 1e3:g} ms), worst relative "
            f"error {roll.max_relative_error:.2g}, {roll.failures} missed")
    log.info(line)
    if progress is not None:
        progress(line)
    traj = Trajectory(t=sol.t, x=roll.x, u=roll.u, inputs=roll.inputs, actuators=p.actuator_positions,
                      input_detail=roll.detail, constants=p.plan_constants())
    check = verify_force_set_plan(task, traj)
    report = {
        "kind": "force_set", "platform": p.name, "objects": task.num_objects, "cost_kind": task.cost,
        "cost": float(np.sum(roll.u ** 2)), "cost_before_allocation": sol.cost, "solver": f"scp/{sol.qp_solver}",
        "iterations": sol.iterations, "stop": sol.stop.value, "status": sol.status, "init": task.init,
        "initial_path": sol.init, "horizon_s": task.horizon_s, "knots": task.num_knots, "period_s": task.step_s,
        "safety_margin_m": task.safety_margin_m, "required_separation_m": task.separation_m,
        "required_clearance_m": task.clearance_m, "num_circles": len(task.circles),
        "max_lateral_force_n": float(p.max_lateral_force_n), "planning_allowance_m": sol.allowance_m,
        "scp_wall_time_s": sol.wall_time_s, "allocation": roll.summary(),
        "max_allocation_relative_error": roll.max_relative_error,
        "final_position_error_m": check.final_position_error_m, "check": check.to_dict(),
        "success": check.ok, "total_wall_time_s": time.perf_counter() - t0,
    }
    if roll.failures:
        log.warning(f"{p.name}: the allocation missed its tolerance at {roll.failures} of {roll.u.shape[0]} knots "
                    f"(worst relative error {roll.max_relative_error:.2g})")
    traj.report = jsonable(report)
    if not check.ok:
        report["error"] = f"{p.name}: the plan fails its check: {check.failure}"
        if roll.failures:
            report["error"] += (f"; the allocation missed its tolerance at {roll.failures} of {roll.u.shape[0]} knots "
                                f"(worst relative error {roll.max_relative_error:.2g}): objects close together may "
                                f"need forces the actuators cannot give them independently, a larger safety margin "
                                f"keeps them apart")
        raise PlanningError(report["error"], jsonable(report))
    return traj
