"""What a force-set platform (DEPMan, AcouMan; thesis 4.6, 7.1) is asked to plan.

:class:`ForceSetTask` holds the platform (a
:class:`~magman_drake.model.force_set_platform.ForceSetPlatform`), the objects' start and goal
states, the horizon, the obstacle circles, the safety margin and how to start and bound the
search; it checks all of it when made (a :class:`ForceSetTaskError` naming the field, before any
long work) and derives what the transcription needs: the knots (eq. 4.16), the centre distance
two objects must keep and the clearance from a circle's boundary (the platform's, plus the safety
margin, like MagMan's r_eps), in SI units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from magman_drake.errors import MagmanError
from magman_drake.model.force_set_platform import ForceSetPlatform, ObjectDynamics
from magman_drake.model.obstacles import Circle
from magman_drake.planning.clearance import Clearance
from magman_drake.planning.geometry import circle_array, obstacle_circles
from magman_drake.planning.rrt import DEFAULT_ITERATIONS
from magman_drake.trajectory import knot_count

COSTS = ("force",)                 # sum over knots and objects of |u|^2 [N^2]
INITS = ("rrt_star", "straight")   # the initial guess: an RRT* joint path, or the straight lines
DEFAULT_TIME_LIMIT_S = 60.0        # the whole plan's safety cap [s]
# Starts and goals exactly at a bound are accepted up to this [m] (round-off of a scenario's numbers).
ENDPOINT_TOL_M = 1e-12


class ForceSetTaskError(MagmanError):
    """A task that cannot be planned as given: ``str()`` is one line ``FIELD: message``;
    ``field`` is the task's field it is about."""

    def __init__(self, field_name: str, message: str):
        super().__init__(f"{field_name}: {message}")
        self.field = field_name


def length_text(platform: ForceSetPlatform, metres) -> str:
    """A length [m] (or an array of them) in the platform's display unit, e.g. ``12.5 um``."""
    scale, unit = platform.display_unit
    v = np.asarray(metres, dtype=float) / scale
    if v.ndim == 0:
        return f"{float(v):.4g} {unit}"
    return "[" + ", ".join(f"{float(c):.4g}" for c in v.ravel()) + f"] {unit}"


def force_text(newtons: float) -> str:
    """A force [N] with the largest SI prefix that leaves it >= 0.1 (``0.9 nN``, ``13.7 uN``)."""
    a = abs(float(newtons))
    for scale, unit in ((1.0, "N"), (1e-3, "mN"), (1e-6, "uN"), (1e-9, "nN"), (1e-12, "pN")):
        if a >= 0.1 * scale or scale == 1e-12:
            return f"{newtons / scale:.4g} {unit}"
    return f"{newtons:.4g} N"   # unreachable


@dataclass
class ForceSetTask:
    """A planning task on a force-set platform (SI units).

    platform: the :class:`~magman_drake.model.force_set_platform.ForceSetPlatform`.
    x_start, x_goal: (M, w) the objects' states, w = ``platform.dynamics.state_width``
        (first order [x, y] [m]; second order [x, xd, y, yd] [m, m/s]); the goals at rest.
        :meth:`from_positions` makes them from (M, 2) positions.
    horizon_s: T [s]; the plan has N = ceil(T / control_period_s) + 1 knots, h = T / (N - 1).
    circles: (C, 3) [cx, cy, radius] [m] obstacle circles.
    safety_margin_m: [m] added to the platform's separation and to the clearance (r_eps).
    init: ``rrt_star`` (OMPL's RRT* in the joint space, seeded by ``seed``, ``rrt_iterations``
        iterations) or ``straight`` (the straight lines), timed with a minimum-jerk profile.
    seed: the random seed (RRT*, the allocator's random starts): the same task and seed give
        the same plan, bit for bit.
    rrt_iterations: RRT*'s iteration budget.
    time_limit_s: [s] safety cap of the whole plan (RRT* and the SCP).
    cost: ``force``, sum |u|^2 [N^2] (the only cost without MagMan's currents).
    """

    platform: ForceSetPlatform
    x_start: np.ndarray
    x_goal: np.ndarray
    horizon_s: float
    circles: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    safety_margin_m: float = 0.0
    init: str = "rrt_star"
    seed: int = 0
    rrt_iterations: int = DEFAULT_ITERATIONS
    time_limit_s: float = DEFAULT_TIME_LIMIT_S
    cost: str = "force"

    @classmethod
    def from_scenario(cls, scenario, platform: ForceSetPlatform) -> "ForceSetTask":
        """The task of a scenario (scenario.Scenario) on ``platform``: its balls' starts and goals,
        its obstacles (rectangles covered by circles, as for MagMan) and its ``plan:`` settings."""
        plan = scenario.plan
        return cls.from_positions(
            platform, np.array([b.start for b in scenario.balls]), np.array([b.goal for b in scenario.balls]),
            plan.horizon, circles=circle_array(obstacle_circles(scenario.obstacles)),
            safety_margin_m=plan.safety_margin, init=plan.init, seed=plan.seed, rrt_iterations=plan.rrt_iterations,
            time_limit_s=plan.time_limit_s)

    @classmethod
    def from_positions(cls, platform: ForceSetPlatform, starts, goals, horizon_s: float, **kwargs) -> "ForceSetTask":
        """The task from start and goal positions (M, 2) [m], the objects at rest at both."""
        dyn = platform.dynamics
        st = np.atleast_2d(np.asarray(starts, dtype=float))
        gl = np.atleast_2d(np.asarray(goals, dtype=float))
        for name, a in (("x_start", st), ("x_goal", gl)):
            if a.ndim != 2 or a.shape[1] != 2:
                raise ForceSetTaskError(name, f"expected (M, 2) positions [m], got shape {a.shape}")
        return cls(platform=platform, x_start=np.array([dyn.state(p) for p in st]),
                   x_goal=np.array([dyn.state(p) for p in gl]), horizon_s=horizon_s, **kwargs)

    def __post_init__(self):
        p = self.platform
        if not isinstance(p, ForceSetPlatform):
            raise ForceSetTaskError("platform", f"{type(p).__name__} is not a force-set platform")
        if self.cost not in COSTS:
            raise ForceSetTaskError("cost", f"unknown cost {self.cost!r} for {p.name}: one of {', '.join(COSTS)} "
                                    f"(sum |u|^2 [N^2]; the current and time costs need MagMan's coils)")
        if self.init not in INITS:
            raise ForceSetTaskError("init", f"unknown initial guess {self.init!r}: one of {', '.join(INITS)}")
        for name, least in (("seed", 0), ("rrt_iterations", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < least:
                raise ForceSetTaskError(name, f"expected an integer >= {least}, got {v!r}")
        for name in ("horizon_s", "time_limit_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v) \
                    or not v > 0:
                raise ForceSetTaskError(name, f"expected a finite number > 0 s, got {v!r}")
        m = self.safety_margin_m
        if isinstance(m, bool) or not isinstance(m, (int, float, np.floating, np.integer)) or not math.isfinite(m) \
                or not m >= 0:
            raise ForceSetTaskError("safety_margin_m", f"expected a finite number >= 0 m, got {m!r}")
        self.horizon_s, self.time_limit_s, self.safety_margin_m = (float(self.horizon_s), float(self.time_limit_s),
                                                                   float(self.safety_margin_m))
        self.seed, self.rrt_iterations = int(self.seed), int(self.rrt_iterations)
        w = p.dynamics.state_width
        self.x_start = self._states("x_start", self.x_start, w)
        self.x_goal = self._states("x_goal", self.x_goal, w)
        if self.x_goal.shape != self.x_start.shape:
            raise ForceSetTaskError("x_goal", f"{self.x_goal.shape[0]} goals for {self.x_start.shape[0]} objects")
        if p.dynamics.order == 2 and np.any(self.x_goal[:, [1, 3]] != 0.0):
            k = int(np.flatnonzero(np.any(self.x_goal[:, [1, 3]] != 0.0, axis=1))[0])
            raise ForceSetTaskError("x_goal", f"object {k}: a goal must be at rest (velocity "
                                    f"{self.x_goal[k, [1, 3]].tolist()} m/s)")
        c = np.asarray(self.circles, dtype=float)
        c = np.zeros((0, 3)) if c.size == 0 else c
        if c.ndim != 2 or c.shape[1] != 3 or not np.all(np.isfinite(c)):
            raise ForceSetTaskError("circles", f"expected (C, 3) finite [cx, cy, radius] [m], got shape {c.shape}")
        if np.any(c[:, 2] <= 0):
            raise ForceSetTaskError("circles", f"circle {int(np.flatnonzero(c[:, 2] <= 0)[0])}: radius must be > 0 m")
        self.circles = c
        for name, x in (("x_start", self.x_start), ("x_goal", self.x_goal)):
            msg = self.describe_violation(p.dynamics.positions(x))
            if msg is not None:
                raise ForceSetTaskError(name, msg)

    @staticmethod
    def _states(name, x, w) -> np.ndarray:
        a = np.asarray(x, dtype=float)
        if a.ndim == 1 and a.size == w:
            a = a[None]
        if a.ndim != 2 or a.shape[1] != w or a.shape[0] < 1:
            layout = "[x, y] [m]" if w == 2 else "[x, xd, y, yd] [m, m/s]"
            raise ForceSetTaskError(name, f"expected (M, {w}) states {layout}, got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ForceSetTaskError(name, "states must be finite")
        return a.copy()

    # --- what the transcription needs ----------------------------------------
    @property
    def dynamics(self) -> ObjectDynamics:
        return self.platform.dynamics

    @property
    def num_objects(self) -> int:
        return self.x_start.shape[0]

    @property
    def num_knots(self) -> int:
        """N = ceil(T / control_period_s) + 1 (eq. 4.16)."""
        return knot_count(self.horizon_s, self.platform.control_period_s)

    @property
    def step_s(self) -> float:
        """h = T / (N - 1) [s]: the knot spacing (at most the control period)."""
        return self.horizon_s / (self.num_knots - 1)

    @property
    def separation_m(self) -> float:
        """[m]: the centre distance two objects must keep (the platform's plus the margin)."""
        return float(self.platform.min_separation_m) + self.safety_margin_m

    @property
    def clearance_m(self) -> float:
        """[m]: how far a centre must stay from a circle's boundary (object radius plus margin)."""
        return float(self.platform.object_radius_m) + self.safety_margin_m

    @property
    def start_positions(self) -> np.ndarray:
        """(M, 2) [m]."""
        return self.dynamics.positions(self.x_start)

    @property
    def goal_positions(self) -> np.ndarray:
        """(M, 2) [m]."""
        return self.dynamics.positions(self.x_goal)

    def circle_list(self) -> list[Circle]:
        """The obstacle circles as :class:`~magman_drake.model.obstacles.Circle` objects."""
        return [Circle(np.array(c[:2]), float(c[2])) for c in self.circles]

    def clearance(self) -> Clearance:
        """The keep-out constraints as RRT* checks them
        (:func:`~magman_drake.planning.rrt.rrt_star_search`)."""
        p = self.platform
        return Clearance(self.circles[:, :2], self.circles[:, 2], float(p.object_radius_m), self.safety_margin_m,
                         np.asarray(p.workspace_min, float), np.asarray(p.workspace_max, float),
                         separation_m=float(p.min_separation_m))

    def describe_violation(self, r: np.ndarray) -> str | None:
        """One line naming the first constraint positions ``r`` (M, 2) [m] violate, or None."""
        p = self.platform
        lo, hi = np.asarray(p.workspace_min, float), np.asarray(p.workspace_max, float)
        L = lambda v: length_text(p, v)  # noqa: E731
        for k, q in enumerate(r):
            if np.any(q < lo - ENDPOINT_TOL_M) or np.any(q > hi + ENDPOINT_TOL_M):
                return f"object {k} at {L(q)} is outside {p.name}'s workspace {L(lo)}..{L(hi)}"
        for k, q in enumerate(r):
            for c, (cx, cy, rad) in enumerate(self.circles):
                d = float(np.hypot(q[0] - cx, q[1] - cy)) - rad
                if d < self.clearance_m - ENDPOINT_TOL_M:
                    return (f"object {k} at {L(q)} is {L(d)} from the boundary of circle {c}, need >= "
                            f"{L(self.clearance_m)} (object radius {L(p.object_radius_m)} + safety margin "
                            f"{L(self.safety_margin_m)})")
        for a in range(len(r)):
            for b in range(a + 1, len(r)):
                d = float(np.linalg.norm(r[a] - r[b]))
                if d < self.separation_m - ENDPOINT_TOL_M:
                    return (f"objects {a} and {b} are {L(d)} apart, need >= {L(self.separation_m)} "
                            f"({p.name}'s separation {L(p.min_separation_m)} + safety margin "
                            f"{L(self.safety_margin_m)})")
        return None
