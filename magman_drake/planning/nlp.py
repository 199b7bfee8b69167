"""The trajectory NLP of thesis eq. 4.12-4.13, shared by every solver.

This module holds the problem statement (:class:`NlpProblem`), its scaling,
the independent evaluation of cost and constraint violations
(:func:`evaluate`), and the general-NLP route through Drake's
``MathematicalProgram`` with IPOPT or SNOPT (:func:`solve_nlp`).  The
sequential convex route lives in :mod:`magman_drake.planning.scp` and uses the same
problem, scaling and evaluation.

Decision variables (thesis symbols): ``x[n]`` (N, M, 4) ball states
[x, xd, y, yd], ``u[n]`` (N-1, M, 2) held forces, ``v[n]`` (N-1, K')
activations of the K' listed coils, and the horizon ``T`` for minimum time.

Coil sets per knot: with ``coil_radius_m`` set, ball k at knot n may use
only the coils within that radius of its position at the linearisation
point (``ball_coils`` (N-1, M, K') bool, computed by
:meth:`NlpProblem.with_coil_sets`); knot n's activations are variables only
for the union over its balls (``knot_mask``), zero elsewhere.  The force on
every ball still sums over every active coil (exact model).

Dynamics: m_eff xdd = u - b xd per axis (``drag`` = b [N s/m], 0 for the
thesis's double integrator), discretised exactly under the held force
(:func:`discrete_dynamics`, matrix exponential), so the dynamics stay
linear equalities.

Scaling (inside the solvers only; every input and output is SI): positions
in mm, velocities in mm/s, forces in mN.  Because positions and forces are
scaled by the same factor, the discrete double integrator keeps its SI
matrices, ``G`` becomes mN per unit activation and ``dG`` keeps its SI
numbers (N/m = mN/mm).  The objective is divided by ``cost_scale`` so that it
is O(1).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from magman_drake.model.platform import Platform

log = logging.getLogger(__name__)

POS = 1e3    # mm per m
FORCE = 1e3  # mN per N

FAMILIES = ("dynamics", "force_model", "v_bounds", "plate", "separation", "clearance", "boundary")

# Worst violation accepted per family (SI: m or m/s, N, 1, m, m, m, m or m/s).
DEFAULT_TOLERANCES = {
    "dynamics": 1e-7,
    "force_model": 1e-5,
    "v_bounds": 1e-6,
    "plate": 1e-6,
    "separation": 1e-6,
    "clearance": 1e-6,
    "boundary": 1e-7,
}


@dataclass
class NlpProblem:
    """One instance of eq. 4.12.

    Attributes:
        platform: the force model and plate.
        x_start, x_goal: (M, 4) boundary states [m, m/s].
        num_knots: N.
        horizon: T [s]; ``None`` makes T a variable and the cost minimum time (eq. 4.1).
        cost: ``force`` (sum u'u [N^2], eq. 4.4) or ``current`` (sum v'v, eq. 4.6);
            ignored for minimum time.
        eta: weight of sum ||du/dx||_F^2 [(N/m)^2] (eq. 4.8), 0 = off.
        circles: (C, 3) obstacle circles [cx, cy, radius] [m].
        separation_m: required centre distance between balls [m] (2 r_ball + r_eps [+ extra]).
        clearance_m: required distance from each circle's boundary [m] (r_ball + r_eps [+ extra]).
        coils: (K',) indices of the coils whose activations may be variables.
        horizon_bounds: [T_min, T_max] [s] for minimum time.
        v_max: upper bound on every activation (plan.activation_limit, <= 1).
        drag: viscous drag b [N s/m] of the planning model (m_eff xdd = u - b xd).
        coil_radius_m: per-knot coil sets: coils within this distance [m] of each
            ball's position (None = every listed coil at every knot).
        coil_margin_m: the sets are computed with radius coil_radius_m + margin and
            recomputed by the SCP once a ball has moved more than the margin [m].
        ball_coils: (N-1, M, K') bool, the per-knot per-ball sets (None = all).
        moving_circles: (N, C2, 3) [m] keep-out circles that move with the knots
            ([cx, cy, radius] at knot n, radius constant over n; e.g. balls already
            planned, prioritized planning); held at ``clearance_m`` like ``circles``.
            SCP only.
    """

    platform: Platform
    x_start: np.ndarray
    x_goal: np.ndarray
    num_knots: int
    horizon: float | None
    cost: str = "force"
    eta: float = 0.0
    circles: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    separation_m: float = 0.02
    clearance_m: float = 0.01
    coils: np.ndarray | None = None
    horizon_bounds: tuple = (0.05, 10.0)
    v_max: float = 1.0
    drag: float = 0.0
    coil_radius_m: float | None = None
    coil_margin_m: float = 0.01
    ball_coils: np.ndarray | None = None
    moving_circles: np.ndarray | None = None

    def __post_init__(self):
        self.x_start = np.atleast_2d(np.asarray(self.x_start, dtype=float))
        self.x_goal = np.atleast_2d(np.asarray(self.x_goal, dtype=float))
        self.circles = np.asarray(self.circles, dtype=float).reshape(-1, 3)
        if self.coils is None:
            self.coils = np.arange(self.platform.num_coils)
        self.coils = np.asarray(self.coils, dtype=int)
        if self.num_knots < 3:
            raise ValueError(f"num_knots must be >= 3, got {self.num_knots}")
        if self.cost not in ("force", "current"):
            raise ValueError(f"cost must be 'force' or 'current', got {self.cost!r}")
        if not 0.0 < self.v_max <= 1.0:
            raise ValueError(f"activation limit must be in (0, 1], got {self.v_max!r}")
        if not self.drag >= 0.0:
            raise ValueError(f"model drag must be >= 0 N s/m, got {self.drag!r}")
        if self.ball_coils is not None:
            self.ball_coils = np.asarray(self.ball_coils, dtype=bool)
            want = (self.num_knots - 1, self.M, self.K)
            if self.ball_coils.shape != want:
                raise ValueError(f"ball_coils must be {want}, got {self.ball_coils.shape}")
        if self.moving_circles is not None:
            self.moving_circles = np.asarray(self.moving_circles, dtype=float)
            if self.moving_circles.ndim != 3 or self.moving_circles.shape[0] != self.num_knots \
                    or self.moving_circles.shape[2] != 3:
                raise ValueError(f"moving_circles must be (N={self.num_knots}, C, 3), "
                                 f"got {self.moving_circles.shape}")

    def all_circles(self):
        """Keep-out circles per knot: centres (N, C + C2, 2) [m] and radii (C + C2,) [m]
        of the static ``circles`` followed by the ``moving_circles``."""
        N = self.num_knots
        cc = np.broadcast_to(self.circles[None, :, :2], (N, len(self.circles), 2))
        rad = self.circles[:, 2]
        if self.moving_circles is not None and self.moving_circles.shape[1]:
            cc = np.concatenate([cc, self.moving_circles[:, :, :2]], axis=1)
            rad = np.concatenate([rad, self.moving_circles[0, :, 2]])
        return np.ascontiguousarray(cc), np.asarray(rad)

    @property
    def knot_mask(self) -> np.ndarray:
        """(N-1, K') bool: coils whose activation is a variable at each knot."""
        if self.ball_coils is None:
            return np.ones((self.num_knots - 1, self.K), dtype=bool)
        return self.ball_coils.any(axis=1)

    def own_mask(self) -> np.ndarray:
        """(N-1, M, K') bool: the per-ball sets (all True without sets)."""
        if self.ball_coils is None:
            return np.ones((self.num_knots - 1, self.M, self.K), dtype=bool)
        return self.ball_coils

    def with_coil_sets(self, x) -> "NlpProblem":
        """A copy whose per-knot sets are the coils within coil_radius_m + coil_margin_m of
        each ball at the positions of x (N, M, 4) [m] (no-op copy without coil_radius_m)."""
        import dataclasses
        if self.coil_radius_m is None:
            return dataclasses.replace(self, ball_coils=None)
        return dataclasses.replace(self, ball_coils=knot_coil_sets(
            self.platform, self.coils, np.asarray(x)[:-1][:, :, [0, 2]],
            self.coil_radius_m + self.coil_margin_m))

    @property
    def M(self) -> int:
        return self.x_start.shape[0]

    @property
    def K(self) -> int:
        return len(self.coils)

    @property
    def min_time(self) -> bool:
        return self.horizon is None

    @property
    def pairs(self) -> list[tuple[int, int]]:
        return [(i, j) for i in range(self.M) for j in range(i)]

    @property
    def cost_scale(self) -> float:
        """Divisor of the SI objective so that the scaled objective is O(1)."""
        n = self.num_knots - 1
        return n * (1e-4 if self.cost == "force" else 1e-2)


@dataclass
class Guess:
    """Initial guess (SI): x (N, M, 4); u (N-1, M, 2), v (N-1, K') may be None; T [s]."""

    x: np.ndarray
    u: np.ndarray | None = None
    v: np.ndarray | None = None
    T: float | None = None


@dataclass
class NlpSolution:
    """A solver's answer (SI).  ``success`` is True only when every family holds to tolerance.

    Optimality reached (general NLP route, None where not computed), in the scaled problem's
    units (mm, mm/s, mN, objective O(1)): ``dual_infeasibility`` max |grad of the Lagrangian|,
    ``kkt_residual`` the same relative to max(1, max |grad f|), ``complementarity`` the
    largest multiplier times the distance to its bound.  ``iterations`` are the solver's own.

    SCP only (None otherwise): ``qp_time_s`` [s] spent in the QP solver, ``num_variables`` and
    ``num_activation_variables`` of the last QP, ``coil_set_rebuilds`` (times the per-knot
    coil sets were remade), ``repair`` (the keep-out repair's info dict, None if it did not
    run).  ``windows``: the (first, last) knots of each window that the windowed repair
    (:func:`~magman_drake.planning.polish.window_polish`) solved and spliced in.
    """

    x: np.ndarray
    u: np.ndarray
    v: np.ndarray
    T: float
    solver: str
    status: str
    success: bool
    iterations: int
    wall_time_s: float
    cost: float
    violations: dict
    history: list = field(default_factory=list)
    ball_coils: np.ndarray | None = None
    kkt_residual: float | None = None
    dual_infeasibility: float | None = None
    complementarity: float | None = None
    qp_time_s: float | None = None
    num_variables: int | None = None
    num_activation_variables: int | None = None
    coil_set_rebuilds: int | None = None
    repair: dict | None = None
    windows: list = field(default_factory=list)

    def report(self) -> dict:
        worst = worst_family(self.violations)

        def opt(val):
            return None if val is None else float(val)
        return {"solver": self.solver, "status": self.status, "success": bool(self.success),
                "iterations": int(self.iterations), "wall_time_s": float(self.wall_time_s),
                "cost": float(self.cost), "horizon_s": float(self.T),
                "violations": {k: float(v) for k, v in self.violations.items()},
                "worst_violation": worst, "kkt_residual": opt(self.kkt_residual),
                "dual_infeasibility": opt(self.dual_infeasibility),
                "complementarity": opt(self.complementarity)}


# ---------------------------------------------------------------------------
# Force model derivatives beyond platform.dG.

def d2G(platform: Platform, r, coils=None) -> np.ndarray:
    """Second position derivative of G: ``H[k, a, b, c, n] = d^2 G_{a,n}(r_k) / dr_b dr_c``.

    r: (M, 2) [m].  Returns (M, 2, 2, 2, K') [N/m^2 per unit activation].
    """
    r = np.atleast_2d(np.asarray(r, dtype=float))
    cp = platform.coil_positions if coils is None else platform.coil_positions[coils]
    d = r[:, None, :] - cp[None, :, :]  # (M, K, 2)
    s = np.einsum("mka,mka->mk", d, d) + platform.d2
    s4 = (s ** -4)[:, :, None, None, None]
    s5 = (s ** -5)[:, :, None, None, None]
    eye = np.eye(2)
    da = d[:, :, :, None, None]
    db = d[:, :, None, :, None]
    dc = d[:, :, None, None, :]
    e_ab = eye[None, None, :, :, None]
    e_ac = eye[None, None, :, None, :]
    e_bc = eye[None, None, None, :, :]
    out = platform.c * (-6.0 * (e_ab * dc + e_ac * db + e_bc * da) * s4 + 48.0 * da * db * dc * s5)
    return np.transpose(out, (0, 2, 3, 4, 1))


def force_jacobian(platform: Platform, r, v, coils=None) -> np.ndarray:
    """du/dr = sum_n dG_n(r) v_n per ball: (M, 2, 2) [N/m] for r (M, 2) [m], v (K',)."""
    return np.einsum("mabn,n->mab", platform.dG(r, coils), v)


# ---------------------------------------------------------------------------
# Independent evaluation.

def knot_coil_sets(platform: Platform, coils, r, radius: float) -> np.ndarray:
    """(N-1, M, K') bool: coil ``coils[j]`` within ``radius`` [m] of ball k at knot n, for
    positions r (N-1, M, 2) [m].  Every ball keeps at least its nearest coil."""
    cp = platform.coil_positions[np.asarray(coils, dtype=int)]
    d2 = np.sum((np.asarray(r)[:, :, None, :] - cp[None, None]) ** 2, axis=-1)
    own = d2 <= radius * radius
    nearest = np.argmin(d2, axis=-1)
    np.put_along_axis(own, nearest[..., None], True, axis=-1)
    return own


def discrete_dynamics(platform: Platform, h: float, drag: float = 0.0):
    """Exact ZOH discretisation (Ad (4, 4), Bd (4, 2)) of m_eff xdd = u - b xd, b = ``drag``
    [N s/m], step h [s], state [x, xd, y, yd]: the matrix exponential of the augmented
    system.  For b = 0 it is the double integrator (= RK4 of eq. 4.10)."""
    if drag == 0.0:
        return platform.discrete_double_integrator(h)
    from scipy.linalg import expm
    A, B = platform.double_integrator()
    A = A.copy()
    A[1, 1] = A[3, 3] = -drag / platform.m_eff
    aug = np.zeros((6, 6))
    aug[:4, :4] = A
    aug[:4, 4:] = B
    E = expm(aug * h)
    return E[:4, :4], E[:4, 4:]


def drag_dynamics_and_derivative(m: float, b: float, h: float):
    """Closed form of :func:`discrete_dynamics` for one axis [p, v] and its h-derivative:
    (Ad (2, 2), Bd (2,), dAd/dh, dBd/dh).  Used where h is a variable (minimum time)."""
    if b == 0.0:
        Ad = np.array([[1.0, h], [0.0, 1.0]])
        Bd = np.array([0.5 * h * h / m, h / m])
        return Ad, Bd, np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([h / m, 1.0 / m])
    a = b / m
    e = math.exp(-a * h)
    g = (1.0 - e) / a
    Ad = np.array([[1.0, g], [0.0, e]])
    Bd = np.array([(h - g) / b, g / m])
    return (Ad, Bd, np.array([[0.0, e], [0.0, -a * e]]), np.array([(1.0 - e) / b, e / m]))


def discrete_matrices(platform: Platform, h: float, drag: float = 0.0):
    return discrete_dynamics(platform, h, drag)


def cost_si(problem: NlpProblem, x, u, v, T) -> float:
    """The objective of eq. 4.12a in SI: T (minimum time) or sum L (+ eta sum ||du/dx||_F^2)."""
    if problem.min_time:
        return float(T)
    if problem.cost == "force":
        j = float(np.sum(u * u))
    else:
        j = float(np.sum(v * v))
    if problem.eta > 0:
        j += problem.eta * eta_term(problem, x, v)
    return j


def eta_term(problem: NlpProblem, x, v) -> float:
    """sum_n sum_k ||du_k/dr_k [n]||_F^2 [(N/m)^2] over the N-1 force knots."""
    total = 0.0
    for n in range(x.shape[0] - 1):
        J = force_jacobian(problem.platform, x[n][:, [0, 2]], v[n], problem.coils)
        total += float(np.sum(J * J))
    return total


def evaluate(problem: NlpProblem, x, u, v, T=None) -> dict:
    """Worst violation of each constraint family (SI), recomputed with platform.G.

    Knot-wise (the continuous-time check is the planner's).  Keys: FAMILIES.
    """
    p = problem.platform
    T = problem.horizon if T is None else T
    N = problem.num_knots
    h = T / (N - 1)
    Ad, Bd = discrete_dynamics(p, h, problem.drag)
    pred = np.einsum("ij,nmj->nmi", Ad, x[:-1]) + np.einsum("ij,nmj->nmi", Bd, u)
    dyn = float(np.max(np.abs(x[1:] - pred))) if N > 1 else 0.0
    r = x[:, :, [0, 2]]
    G = np.stack([p.G(r[n], problem.coils) for n in range(N - 1)])  # (N-1, M, 2, K)
    fm = float(np.max(np.abs(u - np.einsum("nmak,nk->nma", G, v))))
    outside = np.abs(v[~problem.knot_mask]) if problem.ball_coils is not None else np.zeros(1)
    vb = float(max(0.0, np.max(-v), np.max(v - problem.v_max), np.max(outside, initial=0.0)))
    plate = float(max(0.0, np.max(p.plate_min - r), np.max(r - p.plate_max)))
    sep = 0.0
    for i, j in problem.pairs:
        dist = np.linalg.norm(r[:, i] - r[:, j], axis=-1)
        sep = max(sep, float(np.max(problem.separation_m - dist)))
    clr = 0.0
    cc, rads = problem.all_circles()
    for c, rad in enumerate(rads):
        dist = np.linalg.norm(r - cc[:, None, c], axis=-1) - rad
        clr = max(clr, float(np.max(problem.clearance_m - dist)))
    bnd = float(max(np.max(np.abs(x[0] - problem.x_start)), np.max(np.abs(x[-1] - problem.x_goal))))
    return {"dynamics": dyn, "force_model": fm, "v_bounds": vb, "plate": plate,
            "separation": max(sep, 0.0), "clearance": max(clr, 0.0), "boundary": bnd}


def worst_family(violations: dict, tolerances: dict | None = None) -> str | None:
    """Name of the family that most exceeds its tolerance (ratio), or None if all hold."""
    tol = DEFAULT_TOLERANCES if tolerances is None else tolerances
    worst, ratio = None, 1.0
    for k, val in violations.items():
        q = val / tol[k]
        if q > ratio:
            worst, ratio = k, q
    return worst


def feasible(violations: dict, tolerances: dict | None = None) -> bool:
    return worst_family(violations, tolerances) is None


def boundary_problems(problem: NlpProblem) -> list[str]:
    """Human-readable reasons why the boundary states violate the keep-out constraints."""
    out = []
    for name, xs in (("start", problem.x_start), ("goal", problem.x_goal)):
        r = xs[:, [0, 2]]
        for k in range(problem.M):
            for c, (cx, cy, rad) in enumerate(problem.circles):
                dist = float(np.hypot(r[k, 0] - cx, r[k, 1] - cy) - rad)
                if dist < problem.clearance_m - 1e-9:
                    out.append(f"ball {k} {name} is {dist * 1e3:.1f} mm from obstacle circle {c} "
                               f"(needs {problem.clearance_m * 1e3:.1f} mm)")
        for i, j in problem.pairs:
            dist = float(np.linalg.norm(r[i] - r[j]))
            if dist < problem.separation_m - 1e-9:
                out.append(f"balls {i} and {j} {name} are {dist * 1e3:.1f} mm apart "
                           f"(need {problem.separation_m * 1e3:.1f} mm)")
        if not np.all(problem.platform.on_plate(r)):
            out.append(f"a ball {name} is off the plate")
    return out


def initial_activations(problem: NlpProblem, x, u, regularisation: float = 1e-4) -> np.ndarray:
    """Allocator-like warm start: per knot, min |G(x) v - u|^2 + lambda |v|^2 over the knot's
    coil set, 0 <= v <= v_max (bounded least squares), so the initial force-model defect is
    what the coils cannot produce.  lambda = ``regularisation`` x mean diag(G'G).
    Returns (N-1, K') (zeros outside the sets)."""
    from scipy.optimize import lsq_linear
    N = x.shape[0]
    v = np.zeros((N - 1, problem.K))
    mask = problem.knot_mask
    for n in range(N - 1):
        cols = np.flatnonzero(mask[n])
        G = problem.platform.G(x[n][:, [0, 2]], problem.coils[cols]).reshape(-1, cols.size)
        lam = regularisation * float(np.mean(np.sum(G * G, axis=0)))
        A = np.vstack([G, math.sqrt(lam) * np.eye(cols.size)])
        b = np.concatenate([u[n].reshape(-1), np.zeros(cols.size)])
        v[n, cols] = lsq_linear(A, b, bounds=(0.0, problem.v_max), method="bvls").x
    return np.clip(v, 0.0, problem.v_max)


# ---------------------------------------------------------------------------
# General NLP through Drake (IPOPT / SNOPT).

# IPOPT through Drake has only a limited-memory Hessian: from the SCP's converged point it
# gets the primal feasibility to 1e-9 in a few iterations but the dual infeasibility only
# slowly, so it stops at an "acceptable" point (IPOPT's own criteria, counted as success by
# Drake) once the objective no longer moves; ``NlpSolution.kkt_residual`` says how close to
# stationary that point is.  Units of the tolerances: the scaled problem (mm, mm/s, mN,
# objective O(1)).
IPOPT_DEFAULTS = {
    "max_iter": 3000, "tol": 1e-7, "print_level": 0,
    "constr_viol_tol": 1e-6, "compl_inf_tol": 1e-6,
    "acceptable_tol": 1e-2, "acceptable_iter": 5, "acceptable_constr_viol_tol": 1e-6,
    "acceptable_compl_inf_tol": 1e-6, "acceptable_obj_change_tol": 1e-6,
}
# From a start that already holds every constraint (a Guess with x, u and v): keep IPOPT from
# pushing the start into the interior of the bounds (the default bound_push of 1e-2 lifts
# every inactive coil to 0.01 and breaks u = G(x) v by up to 0.6 mN) and start the barrier
# small (measured from the SCP's solution: the current cost converges fastest from mu 1e-8,
# 179 iterations against 448 from 1e-6 and 615 from 1e-4 on a 31-knot task; the force cost
# from mu 1e-4: 27 iterations against 72 from 1e-8 on the 101-knot simple task, where the
# SCP's point is 0.25 % above the optimum, but 21 against 2 on a two-ball swap whose SCP
# point is already optimal; see IPOPT_WARM_MU).  ``warm_start_init_point`` is not used: Drake does not hand IPOPT initial
# multipliers.
IPOPT_WARM = {
    "bound_push": 1e-8, "bound_frac": 1e-8, "slack_bound_push": 1e-8, "slack_bound_frac": 1e-8,
    "mu_strategy": "monotone",
}
IPOPT_WARM_MU = {"current": 1e-8, "force": 1e-4, "time": 1e-4}
SNOPT_DEFAULTS = {
    "Major iterations limit": 3000, "Iterations limit": 1000000,
    "Major feasibility tolerance": 1e-7, "Major optimality tolerance": 1e-6,
}
SNOPT_INFO = {
    1: "optimality conditions satisfied", 2: "feasible point found", 3: "requested accuracy could not be achieved",
    11: "infeasible linear constraints", 12: "infeasible linear equalities", 13: "nonlinear infeasibilities minimized",
    14: "infeasibilities minimized", 31: "iteration limit reached", 32: "major iteration limit reached",
    33: "the superbasics limit is too small", 34: "time limit reached", 41: "current point cannot be improved",
    42: "singular basis", 43: "cannot satisfy the general constraints", 44: "ill-conditioned null-space basis",
}


class _TimeLimit(Exception):
    """Raised inside a constraint evaluation once the wall-clock deadline has passed (SNOPT
    stops when a user function raises; Drake re-raises it from Solve)."""


def _ad_wrap(z, fun):
    """Evaluate ``fun(values) -> (value, jacobian)``; for AutoDiff input apply the chain rule."""
    from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
    if z.dtype == float:
        return fun(z)[0]
    zv = ExtractValue(z).ravel()
    val, J = fun(zv)
    return InitializeAutoDiff(np.atleast_1d(val), J @ ExtractGradient(z)).ravel()


def knot_constraint(platform: Platform, coils, M: int, pairs, circles_mm, force: bool, keepout: bool):
    """All nonlinear constraints of one knot in one binding, with its Jacobian sparsity.

    Variables z (scaled): positions of the M balls [mm] (2M), then if ``force`` the held
    forces u [mN] (2M) and the activations of the knot's coils ``coils`` (K').  Rows: u_k - G(r_k) v
    [mN] (2M, equalities) if ``force``; if ``keepout`` the squared pair distances [mm^2]
    (len(pairs)) and the squared distances of every ball to every circle centre
    ``circles_mm`` (C, 2) [mm] (M C).  Returns (fun, rows, sparsity): fun(z) -> (value,
    dense Jacobian), fun(z, jacobian=False) -> (value, None); ``sparsity`` lists the
    (row, column) pairs that can be non-zero.
    """
    cp = platform.coil_positions[np.asarray(coils, dtype=int)]
    K = cp.shape[0]
    c, d2 = platform.c * FORCE, platform.d2   # G in mN per unit activation
    P, C = len(pairs), len(circles_mm) if keepout else 0
    P = P if keepout else 0
    nf = 2 * M if force else 0
    nrow = nf + P + M * C
    nvar = 2 * M + (2 * M + K if force else 0)
    pi = np.array([i for i, _ in pairs], dtype=int)
    pj = np.array([j for _, j in pairs], dtype=int)
    cc = np.asarray(circles_mm, dtype=float).reshape(-1, 2)
    eye = np.eye(2)
    sparsity = []
    if force:
        for k in range(M):
            for a in range(2):
                row = 2 * k + a
                sparsity += [(row, 2 * k), (row, 2 * k + 1), (row, 2 * M + 2 * k + a)]
                sparsity += [(row, 4 * M + n) for n in range(K)]
    if keepout:
        for q in range(P):
            row = nf + q
            i, j = pi[q], pj[q]
            sparsity += [(row, 2 * i), (row, 2 * i + 1), (row, 2 * j), (row, 2 * j + 1)]
        for k in range(M):
            for ci in range(C):
                row = nf + P + k * C + ci
                sparsity += [(row, 2 * k), (row, 2 * k + 1)]

    def fun(z, jacobian=True):
        val = np.empty(nrow)
        J = np.zeros((nrow, nvar)) if jacobian else None
        rm = z[:2 * M].reshape(M, 2)
        if force:
            uu = z[2 * M:4 * M].reshape(M, 2)
            vv = z[4 * M:]
            delta = rm[:, None, :] / POS - cp[None]          # (M, K, 2) [m]
            s = np.einsum("mka,mka->mk", delta, delta) + d2  # (M, K) [m^2]
            s3 = s ** -3
            g = c * delta * s3[:, :, None]                   # (M, K, 2) [mN]
            val[:nf] = (uu - np.einsum("mka,k->ma", g, vv)).ravel()
        if force and jacobian:
            w3 = s3 * vv
            w4 = w3 / s
            # d(G v)/dr [mN/mm] = c (I sum s^-3 v - 6 sum delta delta' s^-4 v) (N/m = mN/mm)
            Jr = c / FORCE * (eye[None] * w3.sum(axis=1)[:, None, None]
                              - 6.0 * np.einsum("mka,mkb,mk->mab", delta, delta, w4))
            for k in range(M):
                J[2 * k:2 * k + 2, 2 * k:2 * k + 2] = -Jr[k]
                J[2 * k:2 * k + 2, 2 * M + 2 * k:2 * M + 2 * k + 2] = eye
                J[2 * k:2 * k + 2, 4 * M:] = -g[k].T
        if P:
            d = rm[pi] - rm[pj]                              # (P, 2) [mm]
            val[nf:nf + P] = np.einsum("pa,pa->p", d, d)
        if P and jacobian:
            rows = nf + np.arange(P)
            J[rows, 2 * pi] = 2 * d[:, 0]
            J[rows, 2 * pi + 1] = 2 * d[:, 1]
            J[rows, 2 * pj] = -2 * d[:, 0]
            J[rows, 2 * pj + 1] = -2 * d[:, 1]
        if C:
            d = rm[:, None, :] - cc[None]                    # (M, C, 2) [mm]
            val[nf + P:] = np.einsum("mca,mca->mc", d, d).ravel()
        if C and jacobian:
            for k in range(M):
                rows = nf + P + k * C + np.arange(C)
                J[rows, 2 * k] = 2 * d[k, :, 0]
                J[rows, 2 * k + 1] = 2 * d[k, :, 1]
        return val, J

    return fun, nrow, sparsity


def _print_summary(path: str, solver: str):
    """(iterations, text) from the solver's print file (None where it is not found)."""
    import re
    try:
        with open(path, errors="replace") as f:
            text = f.read()
    except OSError:
        return None, ""
    pat = r"Number of Iterations\.*:\s*(\d+)" if solver == "ipopt" else r"No\. of major iterations\s+(\d+)"
    m = re.findall(pat, text)
    return (int(m[-1]) if m else None), text


def kkt_measures(prog, result) -> dict:
    """First-order optimality of a Drake solve from its own multipliers (scaled problem units).

    With the shadow-price sign convention of ``MathematicalProgramResult.GetDualSolution``
    (grad f = sum_i lambda_i grad g_i), returns ``dual_infeasibility`` = max |grad f - J' lambda|,
    ``kkt_residual`` = that divided by max(1, max |grad f|), ``complementarity`` = max over
    inequality rows of |lambda_i| times the distance to the bound that lambda's sign selects,
    and ``multiplier_sign_error`` = the largest multiplier of the wrong sign (a lower bound
    with lambda < 0 or an upper bound with lambda > 0, equalities excluded).
    """
    from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
    z = result.get_x_val()
    grad = np.zeros(z.size)
    for b in prog.GetAllCosts():
        idx = np.asarray(prog.FindDecisionVariableIndices(b.variables()))
        y = b.evaluator().Eval(InitializeAutoDiff(z[idx]))
        grad[idx] += ExtractGradient(np.atleast_1d(y))[0]
    gl = grad.copy()
    compl = sign = 0.0
    for b in prog.GetAllConstraints():
        ev = b.evaluator()
        idx = np.asarray(prog.FindDecisionVariableIndices(b.variables()))
        lam = np.asarray(result.GetDualSolution(b), dtype=float).ravel()
        y = np.atleast_1d(ev.Eval(InitializeAutoDiff(z[idx])))
        val, J = ExtractValue(y).ravel(), ExtractGradient(y)
        if lam.size != val.size:
            continue
        gl[idx] -= J.T @ lam
        lb, ub = np.asarray(ev.lower_bound()), np.asarray(ev.upper_bound())
        eq = lb == ub
        with np.errstate(invalid="ignore"):
            gap = np.where(lam >= 0, val - lb, ub - val)
        gap = np.where(np.isfinite(gap), np.abs(gap), 0.0)
        ineq = ~eq
        if np.any(ineq):
            compl = max(compl, float(np.max(np.abs(lam[ineq]) * gap[ineq])))
            wrong = np.where(lam > 0, ~np.isfinite(lb), np.where(lam < 0, ~np.isfinite(ub), False))
            wrong &= ineq
            if np.any(wrong):
                sign = max(sign, float(np.max(np.abs(lam[wrong]))))
    dual = float(np.max(np.abs(gl))) if gl.size else 0.0
    return {"dual_infeasibility": dual, "kkt_residual": dual / max(1.0, float(np.max(np.abs(grad), initial=0.0))),
            "complementarity": compl, "multiplier_sign_error": sign}


def solve_nlp(problem: NlpProblem, guess: Guess, solver: str = "ipopt", options: dict | None = None,
              tolerances: dict | None = None, time_limit_s: float | None = None) -> NlpSolution:
    """Solve eq. 4.12 as a general NLP with Drake's IPOPT or SNOPT.

    Dynamics are linear equalities (fixed T) or per-knot nonlinear constraints with analytic
    gradients (T variable).  Every other nonlinear constraint of a knot (u = G(x) v for all its
    balls, the squared pair distances and the squared distances to the obstacle circles) is
    one small binding with an analytic Jacobian and its sparsity pattern
    (:func:`knot_constraint`); costs are per knot (a quadratic cost over all knots would be
    evaluated in AutoDiff with one derivative per variable); the eta penalty is a per-knot,
    per-ball cost with its analytic gradient.

    A guess with x, u and v (e.g. the SCP's converged solution, stated on the SCP's final
    ``ball_coils``) is a warm start for IPOPT (:data:`IPOPT_WARM`); SNOPT uses its defaults
    from any start.  ``options`` are passed to the solver verbatim over
    :data:`IPOPT_DEFAULTS` / :data:`SNOPT_DEFAULTS` (``output_file`` for IPOPT or
    ``print_file`` for SNOPT keeps the solver's print file there).
    ``time_limit_s`` [s] bounds the wall time of build and solve (IPOPT ``max_wall_time``;
    SNOPT ``Time limit``, which the bundled SNOPT 7.4 does not enforce, so the Python
    functions also stop it at the deadline); hitting it returns success False, a status
    starting "time limit of ... s reached" and the last iterate.  ``iterations`` are the
    solver's own (IPOPT iterations, SNOPT major iterations, read from its print file);
    ``kkt_residual`` and friends are computed from the returned multipliers
    (:func:`kkt_measures`).
    """
    import os
    import shutil
    import tempfile
    from pydrake.solvers import (CommonSolverOption, IpoptSolver, IpoptSolverDetails, MathematicalProgram,
                                 SnoptSolver, SolverOptions)

    if solver not in ("ipopt", "snopt"):
        raise ValueError(f"solve_nlp: solver must be 'ipopt' or 'snopt', got {solver!r}")
    if problem.moving_circles is not None:
        raise ValueError("moving_circles (keep-out circles that move with the knots) are supported by the scp solver only")
    if time_limit_s is not None and not time_limit_s > 0:
        raise ValueError(f"solve_nlp: time_limit_s must be > 0, got {time_limit_s!r}")
    t0 = time.perf_counter()
    p = problem.platform
    N, M, K = problem.num_knots, problem.M, problem.K
    # SNOPT 7.4 accepts "Time limit" but does not stop on it: every Python function checks
    # this deadline and raises, which stops SNOPT; the last point it evaluated is returned.
    deadline = [math.inf]

    def wrap(fun, value_only=False):
        def f(z):
            if time.perf_counter() > deadline[0]:
                raise _TimeLimit()
            if value_only and z.dtype == float:
                return fun(z, jacobian=False)[0]
            return _ad_wrap(z, fun)
        return f

    prog = MathematicalProgram()
    X = prog.NewContinuousVariables(N * M * 4, "x").reshape(N, M, 4)
    U = prog.NewContinuousVariables((N - 1) * M * 2, "u").reshape(N - 1, M, 2)
    mask = problem.knot_mask
    cols_n = [np.flatnonzero(mask[n]) for n in range(N - 1)]
    Vn = [prog.NewContinuousVariables(len(c), f"v{n}") for n, c in enumerate(cols_n)]
    Tvar = prog.NewContinuousVariables(1, "T")[0] if problem.min_time else None

    # Dynamics.
    if not problem.min_time:
        Ad, Bd = discrete_dynamics(p, problem.horizon / (N - 1), problem.drag)
        A = np.hstack([-Ad, np.eye(4), -Bd])
        for n in range(N - 1):
            for k in range(M):
                prog.AddLinearEqualityConstraint(A, np.zeros(4), np.concatenate([X[n, k], X[n + 1, k], U[n, k]]))
    else:
        m, b = p.m_eff, problem.drag
        inv = 1.0 / (N - 1)

        def dyn(z):
            xa, xb, uu, T = z[:4], z[4:8], z[8:10], z[10]
            a2, b2, da2, db2 = drag_dynamics_and_derivative(m, b, T * inv)
            Ad = np.zeros((4, 4)); Ad[:2, :2] = a2; Ad[2:, 2:] = a2
            Bd = np.zeros((4, 2)); Bd[:2, 0] = b2; Bd[2:, 1] = b2
            dAd = np.zeros((4, 4)); dAd[:2, :2] = da2 * inv; dAd[2:, 2:] = da2 * inv
            dBd = np.zeros((4, 2)); dBd[:2, 0] = db2 * inv; dBd[2:, 1] = db2 * inv
            val = xb - Ad @ xa - Bd @ uu
            J = np.hstack([-Ad, np.eye(4), -Bd, (-(dAd @ xa) - dBd @ uu)[:, None]])
            return val, J

        for n in range(N - 1):
            for k in range(M):
                prog.AddConstraint(wrap(dyn), np.zeros(4), np.zeros(4),
                                   np.concatenate([X[n, k], X[n + 1, k], U[n, k], [Tvar]]))
        lo, hi = problem.horizon_bounds
        prog.AddBoundingBoxConstraint(lo, hi, Tvar)
        prog.AddLinearCost(np.array([1.0]), 0.0, [Tvar])

    # Per knot: u = G(x) v for every ball, separation (squared distances, mm^2) and clearance
    # (squared distances to the circle centres) in one binding with its sparsity pattern.
    pairs = problem.pairs
    cc = problem.circles[:, :2] * POS
    need2 = ((problem.circles[:, 2] + problem.clearance_m) * POS) ** 2
    rmin2 = (problem.separation_m * POS) ** 2
    keep_lb = np.concatenate([np.full(len(pairs), rmin2), np.tile(need2, M)])
    for n in range(N):
        force = n < N - 1
        keepout = 0 < n < N - 1 and keep_lb.size > 0
        if not (force or keepout):
            continue
        fun, nrow, sparsity = knot_constraint(p, problem.coils[cols_n[n]] if force else [], M, pairs, cc,
                                              force, keepout)
        lb = np.concatenate([np.zeros(2 * M if force else 0), keep_lb if keepout else []])
        ub = np.concatenate([np.zeros(2 * M if force else 0), np.full(keep_lb.size if keepout else 0, np.inf)])
        zvars = [X[n][:, [0, 2]].ravel()]
        if force:
            zvars += [U[n].ravel(), Vn[n]]
        binding = prog.AddConstraint(wrap(fun, value_only=True), lb, ub, np.concatenate(zvars))
        binding.evaluator().SetGradientSparsityPattern(sparsity)

    # Bounds.
    for n in range(N - 1):
        prog.AddBoundingBoxConstraint(0.0, problem.v_max, Vn[n])
    lo = p.plate_min * POS
    hi = p.plate_max * POS
    for n in range(1, N - 1):
        for k in range(M):
            prog.AddBoundingBoxConstraint(lo, hi, X[n, k, [0, 2]])
    prog.AddBoundingBoxConstraint(problem.x_start.ravel() * POS, problem.x_start.ravel() * POS, X[0].ravel())
    prog.AddBoundingBoxConstraint(problem.x_goal.ravel() * POS, problem.x_goal.ravel() * POS, X[-1].ravel())

    # Costs, per knot.
    if not problem.min_time:
        scale = problem.cost_scale
        if problem.cost == "force":
            w = 1.0 / (FORCE ** 2 * scale)
            for n in range(N - 1):
                prog.AddQuadraticCost(2 * w * np.eye(2 * M), np.zeros(2 * M), U[n].ravel(), is_convex=True)
        else:
            w = 1.0 / scale
            for n in range(N - 1):
                kn = len(cols_n[n])
                prog.AddQuadraticCost(2 * w * np.eye(kn), np.zeros(kn), Vn[n], is_convex=True)
        if problem.eta > 0:
            we = problem.eta / scale

            def make_eta(coils):
                def eta_cost(z):
                    r, vv = z[:2] / POS, z[2:]
                    dG = p.dG(r[None], coils)[0]  # (2, 2, K)
                    H = d2G(p, r[None], coils)[0]  # (2, 2, 2, K) per m
                    J = np.einsum("abn,n->ab", dG, vv)
                    g_r = 2 * np.einsum("ab,abcn,n->c", J, H, vv) / POS
                    g_v = 2 * np.einsum("ab,abn->n", J, dG)
                    return np.array([we * np.sum(J * J)]), (we * np.concatenate([g_r, g_v]))[None, :]

                def eta_fun(z):
                    out = _ad_wrap(z, eta_cost)
                    return out[0] if z.dtype != float else float(np.asarray(out).ravel()[0])
                return eta_fun

            for n in range(N - 1):
                ef = make_eta(problem.coils[cols_n[n]])
                for k in range(M):
                    prog.AddCost(ef, np.concatenate([X[n, k, [0, 2]], Vn[n]]))

    # Initial guess.
    xg = guess.x * POS
    prog.SetInitialGuess(X.ravel(), xg.ravel())
    if guess.u is not None:
        prog.SetInitialGuess(U.ravel(), (guess.u * FORCE).ravel())
    warm = guess.u is not None and guess.v is not None
    vg = guess.v if guess.v is not None else (
        initial_activations(problem, guess.x, guess.u) if guess.u is not None else np.zeros((N - 1, K)))
    vg = np.clip(np.asarray(vg), 0.0, problem.v_max)
    for n in range(N - 1):
        prog.SetInitialGuess(Vn[n], vg[n, cols_n[n]])
    if Tvar is not None:
        prog.SetInitialGuess(Tvar, guess.T if guess.T is not None else 1.0)

    calls = [0]
    last = [time.perf_counter()]
    if log.isEnabledFor(logging.INFO):  # a progress line at most every second
        def cb(z):
            calls[0] += 1
            now = time.perf_counter()
            if now - last[0] > 1.0:
                last[0] = now
                log.info(f"  {solver}: {calls[0]} function evaluations, {now - t0:.1f} s")
        prog.AddVisualizationCallback(cb, X[N // 2].ravel())

    all_vars = prog.decision_variables()
    last_z = [None]
    if solver == "snopt":
        def keep(z):
            last_z[0] = np.array(z, dtype=float)
        prog.AddVisualizationCallback(keep, all_vars)

    opts = SolverOptions()
    user = dict(options or {})
    tmpdir = tempfile.mkdtemp(prefix="magman_nlp_")
    print_file = os.path.join(tmpdir, f"{solver}.out")
    remaining = None
    if time_limit_s is not None:
        remaining = max(time_limit_s - (time.perf_counter() - t0), 1e-3)
    if solver == "ipopt":
        sid = IpoptSolver.id()
        settings = dict(IPOPT_DEFAULTS)
        if warm:
            kind = "time" if problem.min_time else problem.cost
            settings.update(IPOPT_WARM, mu_init=IPOPT_WARM_MU[kind])
        if remaining is not None:
            settings["max_wall_time"] = remaining
        if "output_file" in user:
            print_file = str(user["output_file"])
        else:
            settings.update({"output_file": print_file, "file_print_level": 3})
        impl = IpoptSolver()
    else:
        sid = SnoptSolver.id()
        settings = dict(SNOPT_DEFAULTS)
        if remaining is not None:
            settings["Time limit"] = remaining
            deadline[0] = t0 + time_limit_s
        if "print_file" in user:
            print_file = str(user.pop("print_file"))
        opts.SetOption(CommonSolverOption.kPrintFileName, print_file)
        impl = SnoptSolver()
    for k, v in {**settings, **user}.items():
        if isinstance(v, bool):
            v = int(v)
        opts.SetOption(sid, k, v)
    result = None
    try:
        result = impl.Solve(prog, None, opts)
    except RuntimeError as err:
        if "_TimeLimit" not in str(err) or last_z[0] is None:
            raise
    finally:
        deadline[0] = math.inf
        iterations, _ = _print_summary(print_file, solver)
        shutil.rmtree(tmpdir, ignore_errors=True)
    elapsed = time.perf_counter() - t0
    if result is None:   # SNOPT stopped by the deadline: the last point it evaluated
        sol_z = last_z[0]

        def value(vars_):
            return sol_z[np.asarray(prog.FindDecisionVariableIndices(np.atleast_1d(vars_)))]
        u = value(U.ravel()).reshape(U.shape) / FORCE
        v = np.zeros((N - 1, K))
        for n in range(N - 1):
            v[n, cols_n[n]] = value(Vn[n])
        if Tvar is not None:
            T = float(value(Tvar)[0])
            x = value(X.ravel()).reshape(X.shape) / POS
        else:
            # SNOPT hands the user functions only its nonlinear variables (the others read 0
            # there): the states are the held forces rolled out from the start.
            T = problem.horizon
            x = np.empty(X.shape)
            x[0] = problem.x_start
            for n in range(N - 1):
                x[n + 1] = x[n] @ Ad.T + u[n] @ Bd.T
        viol = evaluate(problem, x, u, v, T)
        status = (f"time limit of {time_limit_s:g} s reached after {elapsed:.1f} s "
                  f"(snopt stopped after {iterations if iterations is not None else '?'} major iterations)")
        return NlpSolution(x=x, u=u, v=v, T=T, solver=solver, status=status, success=False,
                           iterations=int(iterations) if iterations is not None else calls[0],
                           wall_time_s=time.perf_counter() - t0, cost=cost_si(problem, x, u, v, T),
                           violations=viol, ball_coils=problem.ball_coils)
    details = result.get_solver_details()
    if solver == "ipopt":
        status = f"{result.get_solution_result().name} (ipopt: {IpoptSolverDetails.ConvertStatusToString(details)})"
        timed_out = "wall" in IpoptSolverDetails.ConvertStatusToString(details).lower() or \
            "cpu" in IpoptSolverDetails.ConvertStatusToString(details).lower()
    else:
        info = int(details.info)
        status = f"{result.get_solution_result().name} (snopt info {info}: {SNOPT_INFO.get(info, 'see the SNOPT manual')})"
        timed_out = info == 34
    if time_limit_s is not None and not result.is_success() and (timed_out or elapsed >= time_limit_s):
        timed_out = True
        status = f"time limit of {time_limit_s:g} s reached after {elapsed:.1f} s: " + status
    x = result.GetSolution(X.ravel()).reshape(X.shape) / POS
    u = result.GetSolution(U.ravel()).reshape(U.shape) / FORCE
    v = np.zeros((N - 1, K))
    for n in range(N - 1):
        v[n, cols_n[n]] = result.GetSolution(Vn[n])
    T = float(result.GetSolution(Tvar)) if Tvar is not None else problem.horizon
    viol = evaluate(problem, x, u, v, T)
    ok = result.is_success() and not timed_out and feasible(viol, tolerances)
    try:
        kkt = kkt_measures(prog, result)
    except Exception:  # noqa: BLE001 - optimality measures are a report, never a failure
        kkt = {}
    return NlpSolution(x=x, u=u, v=v, T=T, solver=solver, status=status, success=ok,
                       iterations=int(iterations) if iterations is not None else calls[0],
                       wall_time_s=time.perf_counter() - t0,
                       cost=cost_si(problem, x, u, v, T), violations=viol, ball_coils=problem.ball_coils,
                       kkt_residual=kkt.get("kkt_residual"), dual_infeasibility=kkt.get("dual_infeasibility"),
                       complementarity=kkt.get("complementarity"))
