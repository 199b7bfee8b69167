"""The planner's report: one typed record per concern, with the JSON form written into a plan's .npz.

:class:`PlanReport` is filled step by step by :func:`~magman_drake.planning.planner.plan`
and composes a record per concern: the task as planned (:class:`TaskReport`), the initial
path (:class:`RrtReport`), what ``plan.headroom`` did (:class:`HeadroomReport`), minimum
time's phase 1 (:class:`MinTimeReport`), one row per solve (``phases``), the final solve
(:class:`SolveReport`), what the plan is known to be optimal to (:class:`OptimalityReport`),
the returned trajectory (:class:`TrajectoryReport`) and how the call ended
(:class:`OutcomeReport`).

``to_dict()`` gives the JSON-able mapping stored as ``Trajectory.report`` (and so in the
saved .npz), printed by ``magman plan`` and read by the benchmarks and the study's plan
cache; :meth:`PlanReport.from_dict` reads it back.  In it the initial path, headroom and
optimality are nested (``rrt``, ``headroom``, ``optimality``) and the other concerns'
fields are top-level keys (``cost``, ``iterations``, ``time_limit_reached``, ...): every
key belongs to exactly one record.  A plan that fails stops part-way: the fields it did not
reach are :data:`NOT_SET` and left out of ``to_dict()``, so a failure's report
(``PlanningError.report``) holds what was known when it stopped.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, NoReturn

from magman_drake.errors import MagmanError
from magman_drake.trajectory import jsonable


class _NotSet:
    """The value of a report field that planning has not reached (left out of ``to_dict``)."""

    _instance = None

    def __new__(cls):
        if cls._instance is None:
            cls._instance = super().__new__(cls)
        return cls._instance

    def __repr__(self) -> str:
        return "NOT_SET"

    def __bool__(self) -> bool:
        return False

    def __reduce__(self):
        return "NOT_SET"  # unpickles as this module's NOT_SET


NOT_SET: Any = _NotSet()


def _plain(value):
    if isinstance(value, _Record):
        return value.to_dict()
    if isinstance(value, list):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


def _nested(record_type):
    """A field holding a record of ``record_type``, nested under its name in the JSON form."""
    return field(default=NOT_SET, metadata={"record": record_type})


def _inline(record_type):
    """A field holding a record of ``record_type`` whose fields are keys of the parent's JSON form."""
    return field(default_factory=record_type, metadata={"inline": True})


class _Record:
    """A dataclass whose ``to_dict()`` lists the set fields in declaration order (the fields of
    inline records in their place, nested records as mappings) and whose ``from_dict()`` reads
    that back."""

    def to_dict(self) -> dict:
        out = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.metadata.get("inline"):
                out.update(value.to_dict())
            elif value is not NOT_SET:
                out[f.name] = _plain(value)
        return out

    @classmethod
    def keys(cls) -> dict:
        """{JSON key: (the field holding it, or None for an own field)}: an inline record's
        keys name that record's field."""
        out = {}
        for f in dataclasses.fields(cls):
            own = {k: f.name for k in f.default_factory.keys()} if f.metadata.get("inline") else {f.name: None}
            twice = set(own) & set(out)
            if twice:
                raise TypeError(f"{cls.__name__}: keys {sorted(twice)} belong to two records")
            out.update(own)
        return out

    def _route(self, values: dict) -> tuple[dict, dict]:
        """``values`` split into (own fields, {inline field: its values}); KeyError for a key
        that no field holds."""
        keys = self.keys()
        own, inner = {}, {}
        for k, v in values.items():
            if k not in keys:
                raise KeyError(f"{type(self).__name__} has no field {k!r}")
            if keys[k] is None:
                own[k] = v
            else:
                inner.setdefault(keys[k], {})[k] = v
        return own, inner

    def update(self, values: dict) -> None:
        """Set the fields named in ``values`` (every key must be a field here or of an inline record)."""
        own, inner = self._route(values)
        for k, v in own.items():
            setattr(self, k, v)
        for name, vals in inner.items():
            getattr(self, name).update(vals)

    @classmethod
    def from_dict(cls, values: dict):
        """The record ``to_dict()`` gave ``values`` (nested records rebuilt, None kept; a key
        that no field holds is a KeyError)."""
        out = cls()
        own, inner = out._route(values)
        by_name = {f.name: f for f in dataclasses.fields(cls)}
        for k, v in own.items():
            record = by_name[k].metadata.get("record")
            setattr(out, k, record.from_dict(v) if record is not None and v is not None else v)
        for name, vals in inner.items():
            setattr(out, name, by_name[name].default_factory.from_dict(vals))
        return out


@dataclass
class TaskReport(_Record):
    """The task as planned (SI units): ``scenario`` name, ``balls`` M, ``cost_kind`` (force,
    current or time), ``eta`` (force-derivative weight [(N/m)^-2]), ``safety_margin_m`` [m],
    ``init`` (how the plan was started: rrt_star, straight, an initial trajectory, ...),
    ``num_circles`` in the obstacle cover, ``required_separation_m`` and
    ``required_clearance_m`` [m], ``coil_radius_m`` [m] (None: every coil at every knot),
    ``activation_limit`` (the one planned with), ``model_drag_n_s_per_m`` [N s/m]."""

    scenario: str = NOT_SET
    balls: int = NOT_SET
    cost_kind: str = NOT_SET
    eta: float = NOT_SET
    safety_margin_m: float = NOT_SET
    init: str = NOT_SET
    num_circles: int = NOT_SET
    required_separation_m: float = NOT_SET
    required_clearance_m: float = NOT_SET
    coil_radius_m: float | None = NOT_SET
    activation_limit: float = NOT_SET
    model_drag_n_s_per_m: float = NOT_SET


@dataclass
class RrtReport(_Record):
    """The initial path.  ``planner``: rrtstar, rrtconnect, detour or straight;
    ``margin_m`` [m] the safety margin it was planned at (0 for detour and straight);
    ``solve_time_s`` [s]; ``length_m`` [m] joint path length; ``waypoints``; ``iterations``
    of the sampling planner; ``straight``: the straight lines were collision-free (or are
    the seed); ``reduced_margin``: planned below the full margin; ``rrt_star_failed``: the
    full-margin RRT*'s error when a fallback was used; ``time_limit_reached``: its safety
    time cap (plan.rrt_time_limit_s) stopped it before plan.rrt_iterations (the path then
    depends on the machine's speed)."""

    planner: str = NOT_SET
    margin_m: float = NOT_SET
    solve_time_s: float = NOT_SET
    length_m: float = NOT_SET
    waypoints: int = NOT_SET
    iterations: int = NOT_SET
    straight: bool = NOT_SET
    reduced_margin: bool = NOT_SET
    rrt_star_failed: str | None = NOT_SET
    time_limit_reached: bool = NOT_SET


@dataclass
class HeadroomReport(_Record):
    """What ``plan.headroom`` did (:mod:`~magman_drake.planning.headroom`): ``mode`` (off, as
    asked, minimum time, stretched ..., tight, kept, ...), the first plan's force utilisation it
    was decided on (``share_above_tight``: the largest share of a ball's samples above the
    tight utilisation; ``peak_utilisation``), ``requested_horizon_s`` and
    ``planned_horizon_s`` [s], the ``activation_limit`` of the headroom plan, and a ``note``
    (why a stretched plan was not used)."""

    mode: str = NOT_SET
    share_above_tight: float = NOT_SET
    peak_utilisation: float = NOT_SET
    requested_horizon_s: float = NOT_SET
    planned_horizon_s: float = NOT_SET
    activation_limit: float = NOT_SET
    note: str = NOT_SET


@dataclass
class MinTimeReport(_Record):
    """Minimum time's phase 1 (``horizon: min``): ``min_time_starts`` the multi-start rows,
    ``phase1_horizon_s`` [s] the horizon it found."""

    min_time_starts: list = NOT_SET
    phase1_horizon_s: float = NOT_SET


@dataclass
class SolveReport(_Record):
    """The final solve (:meth:`~magman_drake.planning.nlp.NlpSolution.report`): ``solver``
    (the configured one until a solve reports, e.g. ``scp/clarabel``), ``status``, ``stop``
    (its :class:`~magman_drake.planning.nlp.StopReason`; ``time limit`` when plan.time_limit_s
    ended the plan and its best verified plan was returned), ``iterations`` and
    ``wall_time_s`` [s] (summed over the report's ``phases`` on success), ``cost`` (SI: N^2,
    activation^2 or s), ``horizon_s`` [s], ``violations`` (worst per family, SI),
    ``worst_violation``, ``kkt_residual``, ``dual_infeasibility``, ``complementarity``; the
    size of its problem: ``num_variables``, ``num_activation_variables``, and
    ``coil_set_rebuilds`` (the SCP's remakes of the per-knot coil sets)."""

    solver: str = NOT_SET
    status: str = NOT_SET
    stop: str = NOT_SET
    iterations: int = NOT_SET
    wall_time_s: float = NOT_SET
    cost: float = NOT_SET
    horizon_s: float = NOT_SET
    violations: dict = NOT_SET
    worst_violation: str | None = NOT_SET
    kkt_residual: float | None = NOT_SET
    dual_infeasibility: float | None = NOT_SET
    complementarity: float | None = NOT_SET
    num_variables: int | None = NOT_SET
    num_activation_variables: int = NOT_SET
    coil_set_rebuilds: int = NOT_SET


@dataclass
class OptimalityReport(_Record):
    """What the returned plan is known to be optimal to.

    ``cost_before_allocation``: the solver's cost (SI) before the per-knot minimum-current
    re-allocation; ``kkt_residual``: the NLP solver's relative KKT residual (IPOPT/SNOPT);
    ``per_knot_min_cost``: the cost of the per-knot minimum-current activations for the plan's
    trajectory (current cost); ``allocation_gap_before`` / ``allocation_gap``: how far the
    solver's / the returned activations are above it, relative (0 = optimal);
    ``predicted_decrease``: the last accepted SCP step's predicted merit decrease relative to
    the merit, within the trust radius ``trust_radius_mm`` [mm] of that step."""

    cost_before_allocation: float = NOT_SET
    kkt_residual: float = NOT_SET
    per_knot_min_cost: float = NOT_SET
    allocation_gap_before: float = NOT_SET
    allocation_gap: float = NOT_SET
    predicted_decrease: float = NOT_SET
    trust_radius_mm: float = NOT_SET


@dataclass
class CoilsPerKnot(_Record):
    """Size of the per-knot coil sets (the coils that are variables at a knot)."""

    min: int = NOT_SET
    mean: float = NOT_SET
    max: int = NOT_SET


@dataclass
class TrajectoryReport(_Record):
    """The returned trajectory: ``knots`` N, ``period_s`` [s], ``continuous`` (its
    continuous-time minimum separation and clearance [m]), ``num_coils`` and ``coil_indices``
    (platform indices of its coil columns), ``coils_per_knot``, ``max_activation``."""

    knots: int = NOT_SET
    period_s: float = NOT_SET
    continuous: dict | None = NOT_SET
    num_coils: int = NOT_SET
    coil_indices: list = NOT_SET
    coils_per_knot: CoilsPerKnot = _nested(CoilsPerKnot)
    max_activation: float = NOT_SET


@dataclass
class OutcomeReport(_Record):
    """How the call ended: ``success``, ``error`` (the message, on failure),
    ``time_limit_reached`` (plan.time_limit_s ended the plan: the best verified plan was
    returned, or on failure none existed), ``total_wall_time_s`` [s] of the whole call."""

    success: bool = NOT_SET
    error: str = NOT_SET
    time_limit_reached: bool = NOT_SET
    total_wall_time_s: float = NOT_SET


@dataclass
class PlanReport(_Record):
    """The planner's report (SI units), a record per concern (module docstring): ``task``,
    ``rrt`` (None for a straight start), ``headroom``, ``min_time``, ``phases`` (one row per
    solve: the solution's summary and its knots, trials, round, windows), ``solve``,
    ``optimality``, ``trajectory``, ``outcome``."""

    task: TaskReport = _inline(TaskReport)
    rrt: RrtReport | None = _nested(RrtReport)
    headroom: HeadroomReport = _nested(HeadroomReport)
    min_time: MinTimeReport = _inline(MinTimeReport)
    phases: list = NOT_SET
    solve: SolveReport = _inline(SolveReport)
    optimality: OptimalityReport = _nested(OptimalityReport)
    trajectory: TrajectoryReport = _inline(TrajectoryReport)
    outcome: OutcomeReport = _inline(OutcomeReport)

    def set_solution(self, sol) -> None:
        """Copy a solution's summary (:meth:`NlpSolution.report`: the final solve, and its
        ``success`` into the outcome) into the report."""
        self.update(sol.report())


class PlanningError(MagmanError):
    """Planning failed; ``str()`` is one line, ``.report`` the JSON-able report so far
    (:meth:`PlanReport.to_dict` of what was reached)."""

    def __init__(self, message: str, report: dict | None = None):
        super().__init__(message)
        self.report = report if report is not None else {}


class PlanningTimeLimit(PlanningError):
    """Planning stopped at ``plan.time_limit_s`` before any plan passed the check (a plan that
    did is returned instead, its report saying ``time_limit_reached``)."""


class ForceSetInfeasible(PlanningError):
    """A force-set platform's task (DEPMan, AcouMan) that its force disc cannot do in the horizon:
    ``str()`` says the force an object needs against the disc's [N]."""


def fail(message: str, report: PlanReport, time_limit: bool = False) -> NoReturn:
    """Raise PlanningError(message) (PlanningTimeLimit if ``time_limit``) with the report so far
    (``success`` False, ``error``)."""
    report.outcome.success = False
    report.outcome.error = message
    if time_limit:
        report.outcome.time_limit_reached = True
    raise (PlanningTimeLimit if time_limit else PlanningError)(message, jsonable(report.to_dict()))
