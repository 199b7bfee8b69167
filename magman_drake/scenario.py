"""Scenario files: the task (balls, goals, obstacles, plan settings), as YAML.

A scenario is validated when loaded; every problem is reported as one
:class:`ScenarioError` line naming the file and the field, e.g.
``scenarios/x.yaml: balls[1].start: off the plate ...``.

Schema (SI units, metres and seconds)::

    name: simple                     # optional, defaults to the file stem
    description: "..."               # optional, says what it reproduces
    platform: {ball_radius_m: ...}   # optional PlatformParams overrides
    balls:
      - start: [x, y]
        goal: [x, y]
        start_velocity: [vx, vy]     # optional, default 0
        goal_velocity: [vx, vy]      # optional, default 0
    obstacles:                       # optional
      - circle: {center: [x, y], radius: r}
      - rectangle: {min: [x, y], max: [x, y]}
    duration: 2.0                    # optional, simulated seconds for `magman sim`
    plan: {...}                      # see PlanConfig
"""

from __future__ import annotations

from magman_drake.errors import MagmanError
import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from magman_drake.model.platform import Platform, PlatformParams


class ScenarioError(MagmanError):
    """A scenario that cannot be used; ``str()`` is one line: file: field: reason."""


@dataclass
class Ball:
    """One ball's boundary conditions [m], [m/s]."""

    start: np.ndarray
    goal: np.ndarray
    start_velocity: np.ndarray = field(default_factory=lambda: np.zeros(2))
    goal_velocity: np.ndarray = field(default_factory=lambda: np.zeros(2))

    def start_state(self) -> np.ndarray:
        """[x, xd, y, yd] at t = 0."""
        return np.array([self.start[0], self.start_velocity[0], self.start[1], self.start_velocity[1]])

    def goal_state(self) -> np.ndarray:
        """[x, xd, y, yd] at the end of the horizon."""
        return np.array([self.goal[0], self.goal_velocity[0], self.goal[1], self.goal_velocity[1]])


@dataclass
class Circle:
    """Circular obstacle: centre [m] and radius [m]."""

    center: np.ndarray
    radius: float

    def distance(self, p) -> np.ndarray:
        """Signed distance [m] from points p (..., 2) to the circle's boundary (eq. 4.15)."""
        p = np.asarray(p, dtype=float)
        return np.linalg.norm(p - self.center, axis=-1) - self.radius


@dataclass
class Rectangle:
    """Axis-aligned rectangular obstacle [m]; the planner covers it with circles (fig. 4.2)."""

    min: np.ndarray
    max: np.ndarray

    def distance(self, p) -> np.ndarray:
        """Signed distance [m] from points p (..., 2) to the rectangle's boundary."""
        p = np.asarray(p, dtype=float)
        c = 0.5 * (self.min + self.max)
        h = 0.5 * (self.max - self.min)
        q = np.abs(p - c) - h
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        inside = np.minimum(np.max(q, axis=-1), 0.0)
        return outside + inside


PLAN_COSTS = ("current", "force")
PLAN_INITS = ("rrt_star", "straight")
PLAN_SOLVERS = ("scp", "ipopt", "snopt")


@dataclass
class PlanConfig:
    """The scenario's ``plan:`` section (thesis 4; read by the planner).

    horizon: control horizon T [s], or None for minimum time (``horizon: min``).
    cost: ``current`` (sum v'v, eq. 4.6) or ``force`` (sum u'u, eq. 4.4).
    force_derivative_weight: eta of eq. 4.8 (0 = off).
    safety_margin: r_eps [m] of eq. 3.8 and 3.14.
    init: ``rrt_star`` or ``straight`` initial guess.
    solver: ``scp``, ``ipopt`` or ``snopt``.
    seed: RRT* random seed.
    phase1_knots: N' of Algorithm 2 (minimum time).
    rrt_time_s: RRT* time budget [s].
    coil_radius_m: only coils within this distance of the initial path are
        optimisation variables (None = all coils).
    solver_options: passed to the solver (name -> value); for ``scp`` the keys of
        ``scp.DEFAULT_OPTIONS`` plus the planner's own ``multires`` (coarse-to-fine,
        default true), ``min_time_starts`` (multi-start phase 1, default true) and
        ``fine_solve`` (``auto``: large fine problems are repaired window by window from
        the coarse solution, ``full``: always re-solved whole, ``window``: always repaired).
    activation_limit: upper bound on every coil activation v in the plan (<= 1);
        below 1 it leaves the tracker force headroom (issue #6).
    model_drag_n_s_per_m: eddy-current drag b the planner's dynamics include
        (m_eff xdd = u - b xd), e.g. from `magman identify` (0 = the thesis model).
    rrt_iterations: if set, RRT* runs exactly this many iterations instead of
        its time budget, so the seed is reproducible on any machine.
    time_limit_s: wall-clock limit of the whole plan [s]; past it the planner stops
        with a clean failure (checked between solver iterations, and passed to
        IPOPT/SNOPT as their own time limit).
    """

    horizon: float | None = 1.0
    cost: str = "current"
    force_derivative_weight: float = 0.0
    safety_margin: float = 0.005
    init: str = "rrt_star"
    solver: str = "scp"
    seed: int = 0
    phase1_knots: int = 40
    rrt_time_s: float = 1.0
    coil_radius_m: float | None = 0.04
    solver_options: dict = field(default_factory=dict)
    activation_limit: float = 1.0
    model_drag_n_s_per_m: float = 0.0
    rrt_iterations: int | None = None
    time_limit_s: float = 600.0


@dataclass
class Scenario:
    """A validated task.  ``platform`` is the Platform with this scenario's overrides."""

    name: str
    path: str
    description: str
    balls: list[Ball]
    obstacles: list[Circle | Rectangle]
    plan: PlanConfig
    platform_overrides: dict
    duration: float | None
    extra: dict = field(default_factory=dict)

    @property
    def num_balls(self) -> int:
        return len(self.balls)

    def platform_params(self, base: PlatformParams | None = None) -> PlatformParams:
        """The platform parameters: ``base`` (or the defaults) with this scenario's overrides."""
        params = dataclasses.replace(base) if base is not None else PlatformParams()
        for k, v in self.platform_overrides.items():
            setattr(params, k, v)
        return params

    def start_states(self) -> np.ndarray:
        """(M, 4) start states."""
        return np.array([b.start_state() for b in self.balls])

    def goal_states(self) -> np.ndarray:
        """(M, 4) goal states."""
        return np.array([b.goal_state() for b in self.balls])


# ---------------------------------------------------------------------------
# Parsing with one-line errors.

class _Where:
    def __init__(self, path: str, limits: bool = True):
        self.path = path
        self.limits = limits  # False: internal scenarios (xylophone segments) may be shorter

    def error(self, fieldname: str, msg: str) -> ScenarioError:
        return ScenarioError(f"{self.path}: {fieldname}: {msg}" if fieldname else f"{self.path}: {msg}")


def _as_float(value: Any) -> Any:
    """A YAML scalar as a float if it is a number (PyYAML reads 1e-3, with no decimal point, as a
    string); other values unchanged.  Integers too large for a float become inf (rejected later)."""
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            return value
    if isinstance(value, int) and not isinstance(value, bool):
        try:
            return float(value)
        except OverflowError:
            return math.inf
    return value


def _number(w: _Where, name: str, value: Any, *, positive=False, nonneg=False,
            lo: float | None = None, hi: float | None = None, why: str = "") -> float:
    """A finite number; ``positive``/``nonneg`` or the closed range [lo, hi] (``why`` says why)."""
    value = _as_float(value)
    if isinstance(value, bool) or not isinstance(value, float) or not math.isfinite(value):
        raise w.error(name, f"expected a finite number, got {value!r}")
    reason = f" ({why})" if why else ""
    if positive and value <= 0:
        raise w.error(name, f"must be > 0{reason}, got {value!r}")
    if nonneg and value < 0:
        raise w.error(name, f"must be >= 0{reason}, got {value!r}")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        if lo is not None and hi is not None:
            rng = f"in [{lo:g}, {hi:g}]"
        else:
            rng = f">= {lo:g}" if lo is not None else f"<= {hi:g}"
        raise w.error(name, f"must be {rng}{reason}, got {value!r}")
    return float(value)


def _int(w: _Where, name: str, value: Any, minimum: int | None = None, maximum: int | None = None,
         why: str = "") -> int:
    if isinstance(value, str):
        value = _as_float(value)
    if isinstance(value, float) and math.isfinite(value) and value.is_integer():
        value = int(value)  # 1e6 or 1000.0: an integer written as a float
    if isinstance(value, bool) or not isinstance(value, int):
        raise w.error(name, f"expected an integer, got {value!r}")
    reason = f" ({why})" if why else ""
    if (minimum is not None and value < minimum) or (maximum is not None and value > maximum):
        rng = (f"in {minimum}..{maximum}" if minimum is not None and maximum is not None
               else f">= {minimum}" if minimum is not None else f"<= {maximum}")
        raise w.error(name, f"must be {rng}{reason}, got {value}")
    return int(value)


def _vec2(w: _Where, name: str, value: Any) -> np.ndarray:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise w.error(name, f"expected [x, y] (two numbers in metres), got {value!r}")
    return np.array([_number(w, f"{name}[{i}]", x) for i, x in enumerate(value)])


def _coords(w: _Where, name: str, p: np.ndarray) -> None:
    for i, x in enumerate(p):
        _number(w, f"{name}[{i}]", x, lo=-10.0, hi=10.0, why="metres")


def _mapping(w: _Where, name: str, value: Any, allowed: set[str], required: set[str] = frozenset()) -> dict:
    if not isinstance(value, dict):
        raise w.error(name, f"expected a mapping, got {type(value).__name__}")
    for k in value:
        if k not in allowed:
            where = f"{name}.{k}" if name else str(k)
            raise w.error(where, f"unknown key (allowed: {', '.join(sorted(allowed))})")
    for k in sorted(required):
        if k not in value:
            raise w.error(f"{name}.{k}" if name else k, "missing")
    return value


def _choice(w: _Where, name: str, value: Any, options) -> str:
    if value not in options:
        raise w.error(name, f"must be one of {', '.join(options)}, got {value!r}")
    return value


# Ranges of the plan: section (the reason is part of the message).
HORIZON_RANGE_S = (0.05, 60.0)
HORIZON_WHY = ("at least 5 control periods of 10 ms for the direct transcription, at most 60 s "
               "(6001 knots)")
SEED_MAX = 2 ** 32 - 2          # OMPL's RNG seed is 32-bit unsigned and rrt.py seeds it with seed + 1
RRT_TIME_MAX_S = 300.0
RRT_ITERATIONS_MAX = 1_000_000
TIME_LIMIT_MAX_S = 86400.0
PHASE1_KNOTS_MAX = 500
MAX_BALLS = 64
MAX_OBSTACLES = 200
SPEED_MAX_MPS = 5.0
DURATION_RANGE_S = (0.01, 600.0)
DURATION_WHY = "simulated seconds; at most 10 minutes"
MIN_KNOT_INTERVALS = 5
MAX_KNOTS = 6001

# solver_options the planner itself reads (scp): option -> allowed values (None: a bool)
PLANNER_OPTIONS = {"multires": None, "min_time_starts": None, "fine_solve": ("auto", "full", "window")}
SCP_CHOICES = {"qp_solver": ("clarabel", "osqp"), "initial_activations": ("zero", "lsq")}
SCP_INTERNAL = {"deadline_s"}  # set by the planner from plan.time_limit_s


def _scalar_option(w: _Where, name: str, value: Any):
    """An IPOPT/SNOPT option value: a string, a finite number or a bool."""
    if isinstance(value, (bool, str)):
        return value
    if isinstance(value, int):
        return _int(w, name, value)
    if isinstance(value, float):
        return _number(w, name, value)
    raise w.error(name, f"expected a number or a string, got {type(value).__name__}")


def _scp_options(w: _Where, name: str, raw: dict) -> dict:
    from magman_drake.planning.scp import DEFAULT_OPTIONS

    allowed = (set(DEFAULT_OPTIONS) - SCP_INTERNAL) | set(PLANNER_OPTIONS)
    raw = _mapping(w, name, raw, allowed)
    out = {}
    for k, v in raw.items():
        kn = f"{name}.{k}"
        default = DEFAULT_OPTIONS.get(k)
        if k in PLANNER_OPTIONS and PLANNER_OPTIONS[k] is not None:
            out[k] = _choice(w, kn, v, PLANNER_OPTIONS[k])
        elif k in SCP_CHOICES:
            out[k] = _choice(w, kn, v, SCP_CHOICES[k])
        elif k in PLANNER_OPTIONS or isinstance(default, bool):
            if not isinstance(v, bool):
                raise w.error(kn, f"expected true or false, got {v!r}")
            out[k] = v
        elif isinstance(default, dict):
            body = _mapping(w, kn, v, set(v) if isinstance(v, dict) else set())
            out[k] = {str(sk): _scalar_option(w, f"{kn}.{sk}", sv) for sk, sv in body.items()}
        elif isinstance(default, int):
            out[k] = _int(w, kn, v, 1 if k == "max_iterations" else 0, 100_000)
        else:
            out[k] = _number(w, kn, v, lo=0.0, hi=1e12)
    return out


def _parse_plan(w: _Where, raw: Any) -> PlanConfig:
    allowed = {f.name for f in dataclasses.fields(PlanConfig)}
    raw = _mapping(w, "plan", raw if raw is not None else {}, allowed)
    plan = PlanConfig()
    for k in ("solver",):  # solver_options depend on it
        if k in raw:
            plan.solver = _choice(w, "plan.solver", raw[k], PLAN_SOLVERS)
    for k, v in raw.items():
        name = f"plan.{k}"
        if k == "horizon":
            if v == "min":
                plan.horizon = None
            elif w.limits:
                plan.horizon = _number(w, name, v, lo=HORIZON_RANGE_S[0], hi=HORIZON_RANGE_S[1], why=HORIZON_WHY)
            else:
                plan.horizon = _number(w, name, v, positive=True)
        elif k == "cost":
            plan.cost = _choice(w, name, v, PLAN_COSTS)
        elif k == "init":
            plan.init = _choice(w, name, v, PLAN_INITS)
        elif k == "solver":
            pass
        elif k == "force_derivative_weight":
            plan.force_derivative_weight = _number(w, name, v, lo=0.0, hi=100.0)
        elif k == "safety_margin":
            plan.safety_margin = _number(w, name, v, lo=0.0, hi=0.05, why="metres")
        elif k == "rrt_time_s":
            plan.rrt_time_s = _number(w, name, v, positive=True)
            _number(w, name, v, hi=RRT_TIME_MAX_S, why="seconds of RRT* search")
        elif k == "time_limit_s":
            plan.time_limit_s = _number(w, name, v, positive=True)
            _number(w, name, v, hi=TIME_LIMIT_MAX_S, why="seconds, at most a day")
        elif k == "coil_radius_m":
            if v is not None:
                plan.coil_radius_m = _number(w, name, v, positive=True)
                _number(w, name, v, hi=1.0, why="metres; null for all coils")
            else:
                plan.coil_radius_m = None
        elif k == "seed":
            plan.seed = _int(w, name, v, 0, SEED_MAX, "OMPL's random seed is 32-bit")
        elif k == "phase1_knots":
            plan.phase1_knots = _int(w, name, v, 3, PHASE1_KNOTS_MAX)
        elif k == "activation_limit":
            plan.activation_limit = _number(w, name, v, positive=True)
            if plan.activation_limit > 1.0:
                raise w.error(name, f"must be <= 1 (v = f(i)^2 is at most 1), got {v!r}")
        elif k == "model_drag_n_s_per_m":
            plan.model_drag_n_s_per_m = _number(w, name, v, lo=0.0, hi=10.0, why="N s/m")
        elif k == "rrt_iterations":
            plan.rrt_iterations = None if v is None else _int(w, name, v, 1, RRT_ITERATIONS_MAX)
        elif k == "solver_options":
            if v is None:
                v = {}
            if plan.solver == "scp":
                plan.solver_options = _scp_options(w, name, v)
            else:
                body = _mapping(w, name, v, set(v) if isinstance(v, dict) else set())
                plan.solver_options = {str(sk): _scalar_option(w, f"{name}.{sk}", sv) for sk, sv in body.items()}
    return plan


def _parse_obstacle(w: _Where, i: int, raw: Any):
    name = f"obstacles[{i}]"
    raw = _mapping(w, name, raw, {"circle", "rectangle"})
    if len(raw) != 1:
        raise w.error(name, "give exactly one of circle or rectangle")
    (kind, body), = raw.items()
    if kind == "circle":
        body = _mapping(w, f"{name}.circle", body, {"center", "radius"}, {"center", "radius"})
        circle = Circle(_vec2(w, f"{name}.circle.center", body["center"]),
                        _number(w, f"{name}.circle.radius", body["radius"], positive=True))
        _number(w, f"{name}.circle.radius", circle.radius, hi=1.0, why="metres")
        _coords(w, f"{name}.circle.center", circle.center)
        return circle
    body = _mapping(w, f"{name}.rectangle", body, {"min", "max"}, {"min", "max"})
    lo = _vec2(w, f"{name}.rectangle.min", body["min"])
    hi = _vec2(w, f"{name}.rectangle.max", body["max"])
    _coords(w, f"{name}.rectangle.min", lo)
    _coords(w, f"{name}.rectangle.max", hi)
    if np.any(hi <= lo):
        raise w.error(f"{name}.rectangle", f"max {hi.tolist()} must exceed min {lo.tolist()} in x and y")
    return Rectangle(lo, hi)


# Ranges of every PlatformParams field (scenario platform: overrides and system configs):
# field -> (lo, hi, why); integers are checked as integers.
PLATFORM_RANGES = {
    "coil_rows": (1, 64, "coils per column of the array"),
    "coil_cols": (1, 64, "coils per row of the array"),
    "coil_pitch_m": (1e-3, 0.5, "metres between coil centres"),
    "coil_origin_m": (-10.0, 10.0, "metres"),
    "plate_min_m": (-10.0, 10.0, "metres"),
    "plate_max_m": (-10.0, 10.0, "metres"),
    "force_c": (-1e-6, -1e-16, "N m^5 per unit activation; negative: the coils attract the ball"),
    "force_d_m": (1e-4, 1.0, "metres"),
    "scaling_a": (0.64, 10.0, "f(i) = a atan(...) must reach 1, so a > 2/pi"),
    "scaling_b_per_a": (1e-6, 1e3, "1/A"),
    "scaling_e_per_a2": (1e-6, 1e4, "1/A^2"),
    "current_max_a": (1e-3, 10.0, "amperes"),
    "ball_radius_m": (1e-3, 0.05, "metres"),
    "ball_density_kg_m3": (100.0, 25000.0, "kg/m^3; steel is 7850"),
}


def check_platform_value(error, name: str, key: str, value, ref):
    """One PlatformParams field checked against PLATFORM_RANGES; ``error(field, msg)`` makes the exception.
    Returns the value (floats as float, lists as lists of float)."""
    lo, hi, why = PLATFORM_RANGES[key]

    def num(n, v):
        v = _as_float(v)
        if isinstance(v, bool) or not isinstance(v, float) or not math.isfinite(v):
            raise error(n, f"expected a finite number, got {v!r}")
        if not lo <= v <= hi:
            raise error(n, f"must be in [{lo:g}, {hi:g}] ({why}), got {v!r}")
        return float(v)

    if isinstance(ref, list):
        if not isinstance(value, (list, tuple)) or len(value) != 2:
            raise error(name, f"expected [x, y] (two numbers in metres), got {value!r}")
        return [num(f"{name}[{i}]", x) for i, x in enumerate(value)]
    if isinstance(ref, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise error(name, f"expected an integer, got {value!r}")
        if not lo <= value <= hi:
            raise error(name, f"must be in {lo}..{hi} ({why}), got {value}")
        return int(value)
    return num(name, value)


def check_platform_params(error, where: str, params: PlatformParams) -> None:
    """Every field of ``params`` in range and the plate non-empty; ``error(field, msg)`` makes the exception."""
    for f in dataclasses.fields(PlatformParams):
        check_platform_value(error, f"{where}.{f.name}", f.name, getattr(params, f.name),
                             getattr(PlatformParams(), f.name))
    if params.plate_max_m[0] <= params.plate_min_m[0] or params.plate_max_m[1] <= params.plate_min_m[1]:
        raise error(f"{where}.plate_max_m", f"{list(params.plate_max_m)} must exceed plate_min_m "
                                            f"{list(params.plate_min_m)} in x and y")


def _parse_platform(w: _Where, raw: Any) -> dict:
    if raw is None:
        return {}
    fields = {f.name: f for f in dataclasses.fields(PlatformParams)}
    raw = _mapping(w, "platform", raw, set(fields))
    out = {}
    defaults = PlatformParams()
    for k, v in raw.items():
        out[k] = check_platform_value(w.error, f"platform.{k}", k, v, getattr(defaults, k))
    params = dataclasses.replace(defaults, **out)
    check_platform_params(w.error, "platform", params)
    try:
        Platform(params)
    except (ValueError, ArithmeticError) as e:
        raise w.error("platform", str(e)) from None
    return out


TOP_KEYS = {"name", "description", "platform", "balls", "obstacles", "plan", "duration"}
# Sections that belong to a particular command, which loads them with extra_keys.
COMMAND_SECTIONS = {"xylophone": "magman play", "song": "magman play"}


def parse_scenario(raw: Any, path: str = "<scenario>", extra_keys: set[str] = frozenset(),
                   limits: bool = True) -> Scenario:
    """Validate a scenario given as a parsed YAML mapping.  Raises ScenarioError.

    ``limits=False`` (scenarios made by the program, not read from a file) lets the horizon be
    shorter than HORIZON_RANGE_S (any > 0); every other check is the same."""
    w = _Where(path, limits)
    if raw is None:
        raise w.error("", "the file is empty")
    if isinstance(raw, dict):
        for key, command in COMMAND_SECTIONS.items():
            if key in raw and key not in extra_keys:
                raise w.error(key, f"this section is for `{command}`: run `{command} {path}`")
    raw = _mapping(w, "", raw, TOP_KEYS | set(extra_keys), {"balls"})
    overrides = _parse_platform(w, raw.get("platform"))
    platform = Platform(dataclasses.replace(PlatformParams(), **overrides))

    balls_raw = raw["balls"]
    if not isinstance(balls_raw, list) or not balls_raw:
        raise w.error("balls", "expected a non-empty list of {start, goal}")
    if len(balls_raw) > MAX_BALLS:
        raise w.error("balls", f"at most {MAX_BALLS} balls, got {len(balls_raw)}")
    balls = []
    for i, b in enumerate(balls_raw):
        name = f"balls[{i}]"
        b = _mapping(w, name, b, {"start", "goal", "start_velocity", "goal_velocity"}, {"start", "goal"})
        ball = Ball(_vec2(w, f"{name}.start", b["start"]), _vec2(w, f"{name}.goal", b["goal"]))
        for k in ("start_velocity", "goal_velocity"):
            if k in b:
                vel = _vec2(w, f"{name}.{k}", b[k])
                for c, x in enumerate(vel):
                    _number(w, f"{name}.{k}[{c}]", x, lo=-SPEED_MAX_MPS, hi=SPEED_MAX_MPS, why="m/s")
                setattr(ball, k, vel)
        balls.append(ball)

    obstacles_raw = raw.get("obstacles")
    if obstacles_raw is None:
        obstacles_raw = []
    if not isinstance(obstacles_raw, list):
        raise w.error("obstacles", f"expected a list of {{circle: ...}} or {{rectangle: ...}}, "
                                   f"got {type(obstacles_raw).__name__}")
    if len(obstacles_raw) > MAX_OBSTACLES:
        raise w.error("obstacles", f"at most {MAX_OBSTACLES} obstacles, got {len(obstacles_raw)}")
    obstacles = [_parse_obstacle(w, i, o) for i, o in enumerate(obstacles_raw)]

    plan = _parse_plan(w, raw.get("plan"))
    duration = None
    if raw.get("duration") is not None:
        duration = _number(w, "duration", raw["duration"], lo=DURATION_RANGE_S[0], hi=DURATION_RANGE_S[1],
                           why=DURATION_WHY)

    rb = platform.ball_radius
    for i, ball in enumerate(balls):
        for key in ("start", "goal"):
            p = getattr(ball, key)
            if not platform.on_plate(p)[0]:
                raise w.error(f"balls[{i}].{key}",
                              f"{p.tolist()} is off the plate "
                              f"[{platform.plate_min.tolist()}, {platform.plate_max.tolist()}] m")
            for j, obs in enumerate(obstacles):
                if obs.distance(p) < rb:
                    raise w.error(f"balls[{i}].{key}",
                                  f"{p.tolist()} overlaps obstacles[{j}] (ball radius {rb} m)")
    for key in ("start", "goal"):
        for i in range(len(balls)):
            for j in range(i):
                dist = float(np.linalg.norm(getattr(balls[i], key) - getattr(balls[j], key)))
                if dist < 2 * rb:
                    raise w.error(f"balls[{i}].{key}",
                                  f"overlaps balls[{j}].{key}: centres {dist * 1e3:.1f} mm apart, "
                                  f"need >= {2 * rb * 1e3:.1f} mm")

    name = raw.get("name", Path(path).stem)
    if not isinstance(name, str):
        raise w.error("name", "expected a string")
    description = raw.get("description", "")
    if not isinstance(description, str):
        raise w.error("description", "expected a string")
    extra = {k: raw[k] for k in extra_keys if k in raw}
    return Scenario(name=name, path=path, description=description, balls=balls, obstacles=obstacles,
                    plan=plan, platform_overrides=overrides, duration=duration, extra=extra)


MAX_FILE_BYTES = 10 * 1024 * 1024


class UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML's safe loader that rejects a key given twice in one mapping (PyYAML lets the last win)."""

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            seen = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    hash(key)
                except TypeError:
                    continue  # the base class reports unhashable keys
                if key in seen:
                    raise yaml.constructor.ConstructorError(
                        "while constructing a mapping", node.start_mark,
                        f"duplicate key {key!r} (first on line {seen[key] + 1})", key_node.start_mark)
                seen[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep=deep)


def read_yaml(path: str, error=ScenarioError) -> Any:
    """Parse one YAML file; every problem is ``error("PATH: ...")`` (one line): a missing file, a
    directory, a binary or non-UTF-8 file, invalid YAML, a duplicated key, nesting too deep."""
    try:
        with open(path, "rb") as fh:
            data = fh.read(MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise error(f"{path}: no such file") from None
    except IsADirectoryError:
        raise error(f"{path}: is a directory, expected a YAML file") from None
    except OSError as e:
        raise error(f"{path}: cannot read ({e.strerror or e})") from None
    if len(data) > MAX_FILE_BYTES:
        raise error(f"{path}: larger than {MAX_FILE_BYTES // (1024 * 1024)} MB; expected a small YAML file")
    if b"\0" in data:
        offset = data.index(b"\0")
        raise error(f"{path}: a binary file (NUL byte at offset {offset}), expected YAML text")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise error(f"{path}: not UTF-8 text (byte 0x{data[e.start]:02x} at offset {e.start}); "
                    "save the file as UTF-8") from None
    try:
        return yaml.load(text, Loader=UniqueKeyLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        problem = " ".join(str(getattr(e, "problem", None) or str(e).splitlines()[0]).split())
        raise error(f"{path}: {where}invalid YAML ({problem})") from None
    except RecursionError:
        raise error(f"{path}: nested too deeply (YAML lists or mappings inside each other)") from None
    except (ValueError, OverflowError, MemoryError) as e:  # e.g. an integer of more than 4300 digits
        msg = " ".join(str(e).split())[:200]
        raise error(f"{path}: cannot read a value ({type(e).__name__}: {msg})") from None


def load_scenario(path: str | Path, extra_keys: set[str] = frozenset()) -> Scenario:
    """Read and validate a scenario YAML file.  Raises ScenarioError (one line)."""
    path = str(path)
    raw = read_yaml(path, ScenarioError)
    try:
        return parse_scenario(raw, path, extra_keys)
    except RecursionError:
        raise ScenarioError(f"{path}: nested too deeply") from None


def check_scenario_period(scenario: Scenario, period_s: float, system_path: str) -> None:
    """Cross-field: the fixed horizon gives enough and not too many knots at the system's period."""
    w = _Where(scenario.path)
    T = scenario.plan.horizon
    if T is not None:
        intervals = T / period_s
        if intervals < MIN_KNOT_INTERVALS - 1e-9:
            raise w.error("plan.horizon", f"{T:g} s is {intervals:.2g} control periods of {period_s:g} s "
                                          f"({system_path}); need >= {MIN_KNOT_INTERVALS}")
        if intervals + 1 > MAX_KNOTS + 1e-9:
            raise w.error("plan.horizon", f"{T:g} s is {intervals:.0f} control periods of {period_s:g} s "
                                          f"({system_path}); at most {MAX_KNOTS - 1} (knots of the plan)")
