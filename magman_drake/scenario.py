"""Scenario files: the task (balls, goals, obstacles, plan settings), as YAML.

A scenario is loaded through :mod:`magman_drake.typed_config` (``yaml_load_typed`` into
:class:`ScenarioFile`, then the ranges and cross-field checks registered here); every problem
is one :class:`ScenarioError` line naming the file and the field, e.g.
``scenarios/x.yaml: balls[1].start: off the plate ...``.

Schema (SI units, metres and seconds)::

    base: other.yaml                 # optional, see below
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

``base: other.yaml`` (a path relative to this file) loads that scenario first and puts this
file's keys on top: mappings (``plan:``, ``platform:``, ``song:``) are merged key by key, anything
else (``balls:``, ``obstacles:``, scalars) is replaced.  A base may have a base; a cycle is an error.
``KEY: null`` removes the base's KEY, so its default applies (``plan: {seed: null}``), or a key
given beside it (``song: {notes: null, midi: x.mid}``).  Where null has a meaning of its own it
keeps it (``plan.coil_radius_m: null``: all coils; ``plan.horizon: null`` is refused, write
``min``).  A null over a whole section the base sets (``plan: null``) is refused: it names the
keys to remove one by one.  See :func:`magman_drake.typed_config.deep_merge`.
"""

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from magman_drake import typed_config
from magman_drake.config import apply_platform_overrides
from magman_drake.errors import MagmanError
from magman_drake.model.disturbances import DisturbanceError, parse_disturbances
from magman_drake.model.obstacles import Circle, Rectangle
from magman_drake.model.platform import Platform, PlatformParams
from magman_drake.model.platform_variants import PlatformVariant, force_set_platform, platform_name
from magman_drake.planning.geometry import obstacle_circles
from magman_drake.planning.rrt import DEFAULT_ITERATIONS as DEFAULT_RRT_ITERATIONS
from magman_drake.planning.rrt import DEFAULT_TIME_LIMIT_S as DEFAULT_RRT_TIME_LIMIT_S
from magman_drake.planning.scp import DEFAULT_OPTIONS
from magman_drake.typed_config import Check, UniqueKeyLoader, register  # noqa: F401 - UniqueKeyLoader re-exported


class ScenarioError(MagmanError):
    """A scenario that cannot be used; ``str()`` is one line: file: field: reason."""


def _zeros2() -> np.ndarray:
    return np.zeros(2)


@dataclass
class Ball:
    """One ball's boundary conditions: positions [m], velocities [m/s]."""

    start: np.ndarray = field(default_factory=_zeros2)
    goal: np.ndarray = field(default_factory=_zeros2)
    start_velocity: np.ndarray = field(default_factory=_zeros2)
    goal_velocity: np.ndarray = field(default_factory=_zeros2)

    def start_state(self) -> np.ndarray:
        """[x, xd, y, yd] at t = 0."""
        return np.array([self.start[0], self.start_velocity[0], self.start[1], self.start_velocity[1]])

    def goal_state(self) -> np.ndarray:
        """[x, xd, y, yd] at the end of the horizon."""
        return np.array([self.goal[0], self.goal_velocity[0], self.goal[1], self.goal_velocity[1]])


@dataclass
class ObstacleSpec:
    """One entry of ``obstacles:`` in a file: exactly one of ``circle`` or ``rectangle``."""

    circle: Circle | None = None
    rectangle: Rectangle | None = None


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
    rrt_time_limit_s: safety cap of the RRT* search [s] (its budget is ``rrt_iterations``);
        when it stops the search first, a warning says so and ``report.rrt.time_limit_reached``
        is true (that path depends on the machine's speed).
    coil_radius_m: only coils within this distance of the initial path are
        optimisation variables (None = all coils).
    solver_options: passed to the solver (name -> value); for ``scp`` the keys of
        ``scp.DEFAULT_OPTIONS`` plus the planner's own ``multires`` (coarse-to-fine,
        default true), ``min_time_starts`` (multi-start phase 1, default true) and
        ``fine_solve`` (``auto``: large fine problems are repaired window by window from
        the coarse solution, ``full``: always re-solved whole, ``window``: always repaired).
    activation_limit: upper bound on every coil activation v in the plan (<= 1);
        below 1 it leaves the tracker force headroom.
    headroom: true (default): plans that would use all the coils' force keep some for the
        tracker (minimum time with activations <= 0.5; a fixed horizon that is tight for its
        task planned again on a longer one, see :mod:`magman_drake.planning.headroom`);
        false (``off``): the task as written (the thesis's raw times).  Acts only with
        activation_limit 1 (a lower limit is the user's own reserve).
    model_drag_n_s_per_m: eddy-current drag b the planner's dynamics include
        (m_eff xdd = u - b xd), e.g. from `magman identify` (0 = the thesis model).
    rrt_iterations: RRT* runs this many iterations, so the initial path, and the plan, are
        the same for the same file and seed on any machine and under any load.
    time_limit_s: wall-clock limit of the whole plan [s] (default 120 s: an interactive
        answer on 2 cores); a safety cap, not part of the search: past it the planner
        returns its best plan that passes the independent check
        (:func:`~magman_drake.planning.verify.verify_plan`), saying so in one line with its
        cost and optimality measures (report ``time_limit_reached``, ``stop: time limit``),
        and fails only if no such plan exists yet (checked between solver iterations, and
        passed to IPOPT/SNOPT as their own time limit).
    """

    horizon: float | None = 1.0
    cost: str = "current"
    force_derivative_weight: float = 0.0
    safety_margin: float = 0.005
    init: str = "rrt_star"
    solver: str = "scp"
    seed: int = 0
    phase1_knots: int = 40
    rrt_time_limit_s: float = DEFAULT_RRT_TIME_LIMIT_S
    coil_radius_m: float | None = 0.04
    solver_options: dict = field(default_factory=dict)
    activation_limit: float = 1.0
    headroom: bool = True
    model_drag_n_s_per_m: float = 0.0
    rrt_iterations: int = DEFAULT_RRT_ITERATIONS
    time_limit_s: float = 120.0


@dataclass
class Scenario:
    """A validated task.

    ``platform_overrides``: the platform fields the file sets (name -> value), applied to a
    system config's platform (MagMan: by :meth:`platform_params`).  ``platform_variant``: the
    parameters of another platform the file names (``platform: !DepMan {...}``, ``!AcouMan``),
    complete with their defaults; None for MagMan.  ``duration``: simulated seconds for
    ``magman sim`` (None: the command's default).  ``extra``: the command sections asked for
    with ``extra_keys``, as parsed.
    """

    name: str
    path: str
    description: str
    balls: list[Ball]
    obstacles: list[Circle | Rectangle]
    plan: PlanConfig
    platform_overrides: dict
    duration: float | None
    extra: dict = field(default_factory=dict)
    bases: tuple = ()  # the files this one's ``base:`` chain read, nearest first
    disturbances: tuple = ()  # pushes and holds (model.disturbances) applied while it runs
    platform_variant: object = None  # DepManParams / AcouManParams, or None (MagMan)
    # which file of the chain holds each field (for messages; not part of the task)
    sources: typed_config.FieldSources | None = field(default=None, repr=False, compare=False)

    def file_of(self, field_name: str) -> str:
        """The file that holds ``field_name`` (``plan.horizon``): this one or one of its bases."""
        return self.sources(field_name) if self.sources is not None else self.path

    @property
    def num_balls(self) -> int:
        return len(self.balls)

    def platform_params(self, base: PlatformParams | None = None) -> PlatformParams:
        """The platform parameters: ``base`` (or the defaults) with this scenario's overrides."""
        return apply_platform_overrides(base, self.platform_overrides)

    def start_states(self) -> np.ndarray:
        """(M, 4) start states."""
        return np.array([b.start_state() for b in self.balls])

    def goal_states(self) -> np.ndarray:
        """(M, 4) goal states."""
        return np.array([b.goal_state() for b in self.balls])


@dataclass
class ScenarioFile:
    """A scenario file as written (after its ``base:`` chain is merged), loaded by yaml_load_typed;
    :func:`parse_scenario` turns it into a :class:`Scenario`."""

    name: str | None = None
    description: str = ""
    platform: PlatformVariant = field(default_factory=PlatformParams)
    balls: list[Ball] = field(default_factory=list)
    obstacles: list[ObstacleSpec] = field(default_factory=list)
    duration: float | None = None
    plan: PlanConfig = field(default_factory=PlanConfig)


# Ranges of the plan: section (the reason is part of the message).
HORIZON_RANGE_S = (0.05, 60.0)
HORIZON_WHY = ("at least 5 control periods of 10 ms for the direct transcription, at most 60 s "
               "(6001 knots)")
SEED_MAX = 2 ** 32 - 2          # OMPL's RNG seed is 32-bit unsigned and rrt.py seeds it with seed + 1
RRT_ITERATIONS_MAX = 1_000_000
TIME_LIMIT_MAX_S = 86400.0
PHASE1_KNOTS_MAX = 500
MAX_BALLS = 64
SEPARATION_TOL_M = 1e-9         # starts and goals exactly at the required distance [m] pass (as in the planner)
MAX_OBSTACLES = 200
SPEED_MAX_MPS = 5.0
DURATION_RANGE_S = (0.01, 600.0)
DURATION_WHY = "simulated seconds; at most 10 minutes"
MIN_KNOT_INTERVALS = 5
MAX_KNOTS = 6001
XY = "[x, y] (two numbers in metres)"

# solver_options the planner itself reads (scp): option -> allowed values (None: a bool)
PLANNER_OPTIONS = {"multires": None, "min_time_starts": None, "fine_solve": ("auto", "full", "window"),
                   "coarse_force_first": ("auto", "true", "false")}
SCP_CHOICES = {"qp_solver": ("clarabel", "osqp"), "initial_activations": ("zero", "lsq")}
SCP_INTERNAL = {"deadline_s"}  # set by the planner from plan.time_limit_s
# Sections that belong to a particular command, which loads them with extra_keys.
COMMAND_SECTIONS = {"xylophone": "magman play", "song": "magman play"}


def _positive(hi: float, why: str, **kw) -> Check:
    """(0, hi], reported as ``must be > 0`` or ``must be <= hi``."""
    return Check(lo=0.0, hi=hi, open_lo=True, bounds_style=True, why=why, **kw)


def _scalar_option(value, name: str, fail):
    """An IPOPT/SNOPT option value: a string, a finite number or a bool."""
    if isinstance(value, (bool, str)):
        return value
    if isinstance(value, int):
        return typed_config.integer(value, name, fail)
    if isinstance(value, float):
        return typed_config.number(value, name, fail)
    raise fail(name, f"expected a number or a string, got {type(value).__name__}")


def _scp_option(key: str, value, name: str, fail):
    """One ``solver_options`` entry of the scp solver, typed by ``scp.DEFAULT_OPTIONS``."""
    default = DEFAULT_OPTIONS.get(key)
    choices = PLANNER_OPTIONS.get(key) or SCP_CHOICES.get(key)
    if choices and isinstance(value, bool) and "true" in choices:   # YAML's true / false for auto|true|false
        value = "true" if value else "false"
    if choices:
        if value not in choices:
            raise fail(name, f"must be one of {', '.join(choices)}, got {value!r}")
        return value
    if key in PLANNER_OPTIONS or isinstance(default, bool):
        if not isinstance(value, bool):
            raise fail(name, f"expected true or false, got {value!r}")
        return value
    if isinstance(default, dict):
        body = typed_config.mapping(value, name, fail, set(value) if isinstance(value, dict) else set())
        return {str(k): _scalar_option(v, f"{name}.{k}", fail) for k, v in body.items()}
    if isinstance(default, int):
        return typed_config.integer(value, name, fail, Check(lo=1 if key == "max_iterations" else 0, hi=100_000))
    return typed_config.number(value, name, fail, Check(lo=0.0, hi=1e12))


def _plan_cross(plan: PlanConfig, where: str, fail, context: dict) -> None:
    """The horizon (in range for a file, > 0 for a scenario made by the program) and the
    solver_options of the chosen solver."""
    if plan.horizon is not None:
        lo, hi = HORIZON_RANGE_S if context.get("limits", True) else (0.0, None)
        c = Check(lo=lo, hi=hi, why=HORIZON_WHY) if hi else Check(lo=0.0, open_lo=True, bounds_style=True)
        typed_config.check_range(plan.horizon, f"{where}.horizon", c, fail)
    name = f"{where}.solver_options"
    raw = plan.solver_options
    if plan.solver == "scp":
        typed_config.mapping(raw, name, fail, (set(DEFAULT_OPTIONS) - SCP_INTERNAL) | set(PLANNER_OPTIONS))
        plan.solver_options = {k: _scp_option(k, v, f"{name}.{k}", fail) for k, v in raw.items()}
    else:
        plan.solver_options = {str(k): _scalar_option(v, f"{name}.{k}", fail) for k, v in raw.items()}


def _obstacle_cross(obs: ObstacleSpec, where: str, fail, context) -> None:
    if (obs.circle is None) == (obs.rectangle is None):
        raise fail(where, "give exactly one of circle or rectangle")


def _rectangle_cross(rect: Rectangle, where: str, fail, context) -> None:
    if np.any(rect.max <= rect.min):
        raise fail(where, f"max {rect.max.tolist()} must exceed min {rect.min.tolist()} in x and y")


def _mm_pair(a: float, b: float) -> tuple[str, str]:
    """Two lengths [m] as mm, to 0.1 mm unless that shows them equal (then 0.001 mm)."""
    digits = 1 if round(a * 1e3, 1) != round(b * 1e3, 1) and min(a, b) >= 1e-3 else 3
    return f"{a * 1e3:.{digits}f}", f"{b * 1e3:.{digits}f}"


def _obstacle_problem(p, circles, owners, obstacles, need: float) -> str | None:
    """Why position p [m] is closer than ``need`` [m] to an obstacle's keep-out circles
    (the planner's cover), or None."""
    for c, k in zip(circles, owners):
        d = float(np.linalg.norm(p - c.center) - c.radius)
        if d >= need - SEPARATION_TOL_M:
            continue
        where = f"obstacles[{k}]"
        if isinstance(obstacles[k], Rectangle):
            where += (f" (its planner's circle cover; the rectangle itself is "
                      f"{float(obstacles[k].distance(p)) * 1e3:.1f} mm away)")
        if d < 0:
            return f"{p.tolist()} is inside {where}"
        got, want = _mm_pair(d, need)
        return f"{p.tolist()} is {got} mm from {where}, closer than r + safety margin = {want} mm"
    return None


def _task_geometry(params, margin: float):
    """(on the area? (p) -> bool, the area as text, object radius r [m], centre separation needed
    [m], what r and the margin are, as text) of the platform ``params`` names."""
    fs = force_set_platform(params)
    if fs is None:
        platform = Platform(params)
        lo, hi = platform.plate_min, platform.plate_max
        rb, need, what = platform.ball_radius, 2 * platform.ball_radius + margin, "2 r + safety margin"
    else:
        lo, hi = fs.workspace_min, fs.workspace_max
        rb, need = fs.object_radius_m, fs.min_separation_m + margin
        what = f"{platform_name(params)}'s separation {fs.min_separation_m * 1e3:g} mm + safety margin"

    def on(p):
        return bool(np.all(p >= lo - 1e-12) and np.all(p <= hi + 1e-12))

    area = f"the {'plate' if fs is None else platform_name(params) + ' workspace'} [{lo.tolist()}, {hi.tolist()}] m"
    return on, area, rb, need, what


def _scenario_cross(spec: ScenarioFile, where: str, fail, context) -> None:
    """Every start and goal on the plate (another platform's workspace), at least r +
    plan.safety_margin from every obstacle (the circles the planner covers it with) and the
    platform's separation + plan.safety_margin from every other ball's start (goal), so that a task
    no plan can meet is refused before any work; a platform planned in its force set has the force
    cost only."""
    margin = spec.plan.safety_margin
    try:
        on, area, rb, need, what = _task_geometry(spec.platform, margin)
    except (ValueError, ArithmeticError) as e:
        raise fail("platform", str(e)) from None
    if force_set_platform(spec.platform) is not None and spec.plan.cost != "force":
        raise fail("plan.cost", f"{spec.plan.cost!r}: {platform_name(spec.platform)} is planned in the force it "
                                "can reach, with the force cost only (plan.cost: force)")
    obstacles = [o.circle if o.circle is not None else o.rectangle for o in spec.obstacles]
    circles, owners = obstacle_circles(obstacles, return_owners=True)
    sizes = f"(r = {rb * 1e3:g} mm, plan.safety_margin = {margin * 1e3:g} mm)"
    for i, ball in enumerate(spec.balls):
        for key in ("start", "goal"):
            p = getattr(ball, key)
            if not on(p):
                raise fail(f"balls[{i}].{key}", f"{p.tolist()} is off {area}")
            bad = _obstacle_problem(p, circles, owners, obstacles, rb + margin)
            if bad is not None:
                raise fail(f"balls[{i}].{key}", f"{bad} {sizes}")
    for key in ("start", "goal"):
        for i in range(len(spec.balls)):
            for j in range(i):
                dist = float(np.linalg.norm(getattr(spec.balls[i], key) - getattr(spec.balls[j], key)))
                if dist < need - SEPARATION_TOL_M:
                    got, want = _mm_pair(dist, need)
                    raise fail(f"balls[{i}].{key}", f"balls {i} and {j} {key} {got} mm apart, closer than "
                                                    f"{what} = {want} mm {sizes}")


_COORD = Check(lo=-10.0, hi=10.0, why="metres", length=2, shape=XY, required=True)
_VELOCITY = Check(lo=-SPEED_MAX_MPS, hi=SPEED_MAX_MPS, why="m/s", length=2, shape="[vx, vy] (two numbers in m/s)")
register(Ball, {"start": Check(length=2, shape=XY, required=True), "goal": Check(length=2, shape=XY, required=True),
                "start_velocity": _VELOCITY, "goal_velocity": _VELOCITY})
register(Circle, {"center": _COORD, "radius": _positive(1.0, "metres", required=True)})
register(Rectangle, {"min": _COORD, "max": _COORD}, _rectangle_cross)
register(ObstacleSpec, cross=_obstacle_cross)
register(PlanConfig, {
    "horizon": Check(null_word="min", note=f"in [{HORIZON_RANGE_S[0]:g}, {HORIZON_RANGE_S[1]:g}] s, and at least "
                                          f"{MIN_KNOT_INTERVALS} control periods and at most {MAX_KNOTS} knots"),
    "cost": Check(choices=PLAN_COSTS),
    "init": Check(choices=PLAN_INITS),
    "solver": Check(choices=PLAN_SOLVERS),
    "force_derivative_weight": Check(lo=0.0, hi=100.0),
    "safety_margin": Check(lo=0.0, hi=0.05, why="metres"),
    "seed": Check(lo=0, hi=SEED_MAX, why="OMPL's random seed is 32-bit"),
    "phase1_knots": Check(lo=3, hi=PHASE1_KNOTS_MAX),
    "rrt_time_limit_s": _positive(TIME_LIMIT_MAX_S, "seconds, the RRT* search's safety cap; at most a day"),
    "time_limit_s": _positive(TIME_LIMIT_MAX_S, "seconds, at most a day"),
    "coil_radius_m": _positive(1.0, "metres; null for all coils"),
    "activation_limit": _positive(1.0, "", high_msg="must be <= 1 (v = f(i)^2 is at most 1)"),
    "model_drag_n_s_per_m": Check(lo=0.0, hi=10.0, why="N s/m"),
    "rrt_iterations": Check(lo=1, hi=RRT_ITERATIONS_MAX),
}, _plan_cross)
register(ScenarioFile, {
    "balls": Check(required=True, min_length=1, max_length=MAX_BALLS, shape="a non-empty list of {start, goal}"),
    "obstacles": Check(max_length=MAX_OBSTACLES, shape="a list of {circle: ...} or {rectangle: ...}"),
    "duration": Check(lo=DURATION_RANGE_S[0], hi=DURATION_RANGE_S[1], why=DURATION_WHY),
}, _scenario_cross)


# Where ``KEY: null`` in a file with ``base:`` keeps its own meaning instead of removing the base's
# KEY.  The xylophone's sections (read by their own command) have none: their optional fields
# default to None, so removing the key and null are the same.
NULLS_KEPT = typed_config.nulls_kept(ScenarioFile)


def parse_scenario(raw: Any, path: str = "<scenario>", extra_keys: set[str] = frozenset(),
                   limits: bool = True, sources: typed_config.FieldSources | None = None) -> Scenario:
    """Validate a scenario given as a parsed YAML mapping.  Raises ScenarioError.

    ``extra_keys``: top-level sections of a particular command (``xylophone``), passed through
    unchecked in ``Scenario.extra``.  ``limits=False`` (scenarios made by the program, not read
    from a file) lets the horizon be shorter than HORIZON_RANGE_S (any > 0).  ``sources``: which
    file of a ``base:`` chain holds each field, the file an error names."""
    fail = typed_config.failer(ScenarioError, path, sources)
    if isinstance(raw, dict):
        for key, command in COMMAND_SECTIONS.items():
            if key in raw and key not in extra_keys:
                raise fail(key, f"this section is for `{command}`: run `{command} {path}`")
        extra = {k: raw[k] for k in extra_keys if k in raw}
        disturbances = raw.get("disturbances")
        raw = {k: v for k, v in raw.items() if k not in extra and k != "disturbances"}
    else:
        extra, disturbances = {}, None
    spec = typed_config.load_typed(ScenarioFile, raw, path, ScenarioError, {"limits": limits}, sources)
    try:
        pushes_and_holds = parse_disturbances(disturbances, len(spec.balls),
                                              sources("disturbances") if sources is not None else path)
    except DisturbanceError as e:
        raise ScenarioError(str(e)) from None
    magman = isinstance(spec.platform, PlatformParams)
    given = raw.get("platform") or {}
    return Scenario(name=spec.name if spec.name is not None else Path(path).stem, path=path,
                    description=spec.description, balls=spec.balls,
                    obstacles=[o.circle if o.circle is not None else o.rectangle for o in spec.obstacles],
                    plan=spec.plan, platform_overrides={k: getattr(spec.platform, k) for k in given},
                    duration=spec.duration, extra=extra, disturbances=pushes_and_holds, sources=sources,
                    platform_variant=None if magman else spec.platform)


def load_scenario(path: str | Path, extra_keys: set[str] = frozenset()) -> Scenario:
    """Read and validate a scenario YAML file (and its ``base:`` chain).  Raises ScenarioError (one
    line, naming the file of the chain that holds the field)."""
    path = str(path)
    bases: list = []
    files: list = []
    raw = typed_config.read_with_bases(path, ScenarioError, bases=bases, sources=files, keep_null=NULLS_KEPT)
    try:
        scenario = parse_scenario(raw, path, extra_keys, sources=typed_config.FieldSources(path, files))
    except RecursionError:
        raise ScenarioError(f"{path}: nested too deeply") from None
    scenario.bases = tuple(bases)
    return scenario


def check_scenario_period(scenario: Scenario, period_s: float, system_path: str) -> None:
    """Cross-field: the fixed horizon gives enough and not too many knots at the system's period [s]."""
    fail = typed_config.failer(ScenarioError, scenario.path, scenario.file_of)
    T = scenario.plan.horizon
    if T is not None:
        intervals = T / period_s
        if intervals < MIN_KNOT_INTERVALS - 1e-9:
            raise fail("plan.horizon", f"{T:g} s is {intervals:.2g} control periods of {period_s:g} s "
                                       f"({system_path}); need >= {MIN_KNOT_INTERVALS}")
        if intervals + 1 > MAX_KNOTS + 1e-9:
            raise fail("plan.horizon", f"{T:g} s is {intervals:.0f} control periods of {period_s:g} s "
                                       f"({system_path}); at most {MAX_KNOTS - 1} (knots of the plan)")
