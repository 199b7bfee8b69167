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

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .platform import Platform, PlatformParams


class ScenarioError(ValueError):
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
    def __init__(self, path: str):
        self.path = path

    def error(self, fieldname: str, msg: str) -> ScenarioError:
        return ScenarioError(f"{self.path}: {fieldname}: {msg}" if fieldname else f"{self.path}: {msg}")


def _number(w: _Where, name: str, value: Any, *, positive=False, nonneg=False) -> float:
    if isinstance(value, str):  # PyYAML reads 1e-3 (no decimal point) as a string
        try:
            value = float(value)
        except ValueError:
            pass
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise w.error(name, f"expected a finite number, got {value!r}")
    if positive and value <= 0:
        raise w.error(name, f"must be > 0, got {value!r}")
    if nonneg and value < 0:
        raise w.error(name, f"must be >= 0, got {value!r}")
    return float(value)


def _int(w: _Where, name: str, value: Any, minimum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise w.error(name, f"expected an integer, got {value!r}")
    if minimum is not None and value < minimum:
        raise w.error(name, f"must be >= {minimum}, got {value}")
    return int(value)


def _vec2(w: _Where, name: str, value: Any) -> np.ndarray:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise w.error(name, f"expected [x, y] (two numbers in metres), got {value!r}")
    return np.array([_number(w, f"{name}[{i}]", x) for i, x in enumerate(value)])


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


def _parse_plan(w: _Where, raw: Any) -> PlanConfig:
    allowed = {f.name for f in dataclasses.fields(PlanConfig)}
    raw = _mapping(w, "plan", raw if raw is not None else {}, allowed)
    plan = PlanConfig()
    for k, v in raw.items():
        name = f"plan.{k}"
        if k == "horizon":
            plan.horizon = None if v == "min" else _number(w, name, v, positive=True)
        elif k == "cost":
            plan.cost = _choice(w, name, v, PLAN_COSTS)
        elif k == "init":
            plan.init = _choice(w, name, v, PLAN_INITS)
        elif k == "solver":
            plan.solver = _choice(w, name, v, PLAN_SOLVERS)
        elif k in ("force_derivative_weight", "safety_margin"):
            setattr(plan, k, _number(w, name, v, nonneg=True))
        elif k == "rrt_time_s":
            plan.rrt_time_s = _number(w, name, v, positive=True)
        elif k == "coil_radius_m":
            plan.coil_radius_m = None if v is None else _number(w, name, v, positive=True)
        elif k == "seed":
            plan.seed = _int(w, name, v, 0)
        elif k == "phase1_knots":
            plan.phase1_knots = _int(w, name, v, 3)
        elif k == "activation_limit":
            plan.activation_limit = _number(w, name, v, positive=True)
            if plan.activation_limit > 1.0:
                raise w.error(name, f"must be <= 1 (v = f(i)^2 is at most 1), got {v!r}")
        elif k == "model_drag_n_s_per_m":
            plan.model_drag_n_s_per_m = _number(w, name, v, nonneg=True)
        elif k == "rrt_iterations":
            plan.rrt_iterations = None if v is None else _int(w, name, v, 1)
        elif k == "solver_options":
            plan.solver_options = dict(_mapping(w, name, v, set(v) if isinstance(v, dict) else set()))
    return plan


def _parse_obstacle(w: _Where, i: int, raw: Any):
    name = f"obstacles[{i}]"
    raw = _mapping(w, name, raw, {"circle", "rectangle"})
    if len(raw) != 1:
        raise w.error(name, "give exactly one of circle or rectangle")
    (kind, body), = raw.items()
    if kind == "circle":
        body = _mapping(w, f"{name}.circle", body, {"center", "radius"}, {"center", "radius"})
        return Circle(_vec2(w, f"{name}.circle.center", body["center"]),
                      _number(w, f"{name}.circle.radius", body["radius"], positive=True))
    body = _mapping(w, f"{name}.rectangle", body, {"min", "max"}, {"min", "max"})
    lo = _vec2(w, f"{name}.rectangle.min", body["min"])
    hi = _vec2(w, f"{name}.rectangle.max", body["max"])
    if np.any(hi <= lo):
        raise w.error(f"{name}.rectangle", f"max {hi.tolist()} must exceed min {lo.tolist()} in x and y")
    return Rectangle(lo, hi)


def _parse_platform(w: _Where, raw: Any) -> dict:
    if raw is None:
        return {}
    fields = {f.name: f for f in dataclasses.fields(PlatformParams)}
    raw = _mapping(w, "platform", raw, set(fields))
    out = {}
    defaults = PlatformParams()
    for k, v in raw.items():
        ref = getattr(defaults, k)
        if isinstance(ref, list):
            out[k] = _vec2(w, f"platform.{k}", v).tolist()
        elif isinstance(ref, int):
            out[k] = _int(w, f"platform.{k}", v, 1)
        else:
            out[k] = _number(w, f"platform.{k}", v)
    try:
        Platform(dataclasses.replace(defaults, **out))
    except ValueError as e:
        raise w.error("platform", str(e)) from None
    return out


TOP_KEYS = {"name", "description", "platform", "balls", "obstacles", "plan", "duration"}
# Sections that belong to a particular command, which loads them with extra_keys.
COMMAND_SECTIONS = {"xylophone": "magman play", "song": "magman play"}


def parse_scenario(raw: Any, path: str = "<scenario>", extra_keys: set[str] = frozenset()) -> Scenario:
    """Validate a scenario given as a parsed YAML mapping.  Raises ScenarioError."""
    w = _Where(path)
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
    balls = []
    for i, b in enumerate(balls_raw):
        name = f"balls[{i}]"
        b = _mapping(w, name, b, {"start", "goal", "start_velocity", "goal_velocity"}, {"start", "goal"})
        ball = Ball(_vec2(w, f"{name}.start", b["start"]), _vec2(w, f"{name}.goal", b["goal"]))
        for k in ("start_velocity", "goal_velocity"):
            if k in b:
                setattr(ball, k, _vec2(w, f"{name}.{k}", b[k]))
        balls.append(ball)

    obstacles = [_parse_obstacle(w, i, o) for i, o in enumerate(raw.get("obstacles") or [])]
    if "obstacles" in raw and raw["obstacles"] is not None and not isinstance(raw["obstacles"], list):
        raise w.error("obstacles", "expected a list")

    plan = _parse_plan(w, raw.get("plan"))
    duration = None
    if raw.get("duration") is not None:
        duration = _number(w, "duration", raw["duration"], positive=True)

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


def load_scenario(path: str | Path, extra_keys: set[str] = frozenset()) -> Scenario:
    """Read and validate a scenario YAML file.  Raises ScenarioError (one line)."""
    path = str(path)
    try:
        with open(path, encoding="utf-8") as fh:
            raw = yaml.safe_load(fh)
    except FileNotFoundError:
        raise ScenarioError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ScenarioError(f"{path}: is a directory, expected a YAML file") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise ScenarioError(f"{path}: {where}invalid YAML ({problem})") from None
    return parse_scenario(raw, path, extra_keys)
