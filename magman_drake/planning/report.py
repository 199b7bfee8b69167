"""The planner's report: typed records with the JSON form written into a plan's .npz.

:class:`PlanReport` is filled step by step by :func:`~magman_drake.planning.planner.plan`;
``to_dict()`` gives the JSON-able mapping stored as ``Trajectory.report`` (and so in the
saved .npz), printed by ``magman plan`` and read by the benchmarks and the study's plan
cache.  A plan that fails stops part-way: the fields it did not reach are :data:`NOT_SET`
and left out of ``to_dict()``, so a failure's report (``PlanningError.report``) holds what
was known when it stopped.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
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


class _Record:
    """A dataclass whose ``to_dict()`` lists the set fields in declaration order."""

    def to_dict(self) -> dict:
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)
                if getattr(self, f.name) is not NOT_SET}

    def update(self, values: dict) -> None:
        """Set the fields named in ``values`` (every key must be a field)."""
        names = {f.name for f in dataclasses.fields(self)}
        for k, v in values.items():
            if k not in names:
                raise KeyError(f"{type(self).__name__} has no field {k!r}")
            setattr(self, k, v)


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

    min: int
    mean: float
    max: int


@dataclass
class PlanReport(_Record):
    """The planner's report (SI units).

    Task: ``scenario`` name, ``balls`` M, ``cost_kind`` (force, current or time), ``eta``
    (force-derivative weight [(N/m)^-2]), ``safety_margin_m`` [m], ``init`` (rrt_star or
    straight), ``solver`` (the configured solver, then the final solution's, e.g.
    ``scp/clarabel``), ``num_circles`` in the obstacle cover, ``required_separation_m`` and
    ``required_clearance_m`` [m]; ``rrt`` the initial path (None for a straight start);
    ``coil_radius_m`` [m] (None: every coil at every knot), ``activation_limit`` (the one
    planned with), ``headroom`` (what ``plan.headroom`` did, :func:`~magman_drake.planning.headroom.summary`),
    ``model_drag_n_s_per_m`` [N s/m].

    Steps: ``min_time_starts`` the multi-start rows of minimum-time phase 1, ``phases`` one
    row per solve (the solution's summary and its knots, trials, round, windows),
    ``phase1_horizon_s`` [s], ``time_limit_reached`` (plan.time_limit_s ended the plan: the best
    verified plan was returned, or on failure none existed),
    ``optimality``.

    Final solution (:meth:`~magman_drake.planning.nlp.NlpSolution.report`): ``status``,
    ``stop`` (the final solve's :class:`~magman_drake.planning.nlp.StopReason`; ``time limit``
    when plan.time_limit_s ended the plan and its best verified plan was returned), ``success``, ``iterations`` and ``wall_time_s`` [s] (summed over ``phases`` on success),
    ``cost`` (SI: N^2, activation^2 or s), ``horizon_s`` [s], ``violations`` (worst per
    family, SI), ``worst_violation``, ``kkt_residual``, ``dual_infeasibility``,
    ``complementarity``.

    Trajectory: ``continuous`` (continuous-time minimum separation and clearance [m]),
    ``knots`` N, ``period_s`` [s], ``num_coils`` and ``coil_indices`` (platform indices of the
    trajectory's coil columns), ``coils_per_knot``, ``num_variables`` and
    ``num_activation_variables`` of the last SCP problem, ``coil_set_rebuilds``,
    ``max_activation``, ``total_wall_time_s`` [s] of the whole call; ``error`` on failure.
    """

    scenario: str = NOT_SET
    balls: int = NOT_SET
    cost_kind: str = NOT_SET
    eta: float = NOT_SET
    safety_margin_m: float = NOT_SET
    init: str = NOT_SET
    solver: str = NOT_SET
    num_circles: int = NOT_SET
    required_separation_m: float = NOT_SET
    required_clearance_m: float = NOT_SET
    rrt: RrtReport | None = NOT_SET
    coil_radius_m: float | None = NOT_SET
    activation_limit: float = NOT_SET
    headroom: dict = NOT_SET
    model_drag_n_s_per_m: float = NOT_SET
    min_time_starts: list = NOT_SET
    phases: list = NOT_SET
    phase1_horizon_s: float = NOT_SET
    time_limit_reached: bool = NOT_SET
    optimality: OptimalityReport = NOT_SET
    status: str = NOT_SET
    stop: str = NOT_SET
    success: bool = NOT_SET
    iterations: int = NOT_SET
    wall_time_s: float = NOT_SET
    cost: float = NOT_SET
    horizon_s: float = NOT_SET
    violations: dict = NOT_SET
    worst_violation: str | None = NOT_SET
    kkt_residual: float | None = NOT_SET
    dual_infeasibility: float | None = NOT_SET
    complementarity: float | None = NOT_SET
    continuous: dict | None = NOT_SET
    knots: int = NOT_SET
    period_s: float = NOT_SET
    num_coils: int = NOT_SET
    coil_indices: list = NOT_SET
    coils_per_knot: CoilsPerKnot = NOT_SET
    num_variables: int | None = NOT_SET
    num_activation_variables: int = NOT_SET
    coil_set_rebuilds: int = NOT_SET
    max_activation: float = NOT_SET
    total_wall_time_s: float = NOT_SET
    error: str = NOT_SET

    def set_solution(self, sol) -> None:
        """Copy a solution's summary (:meth:`NlpSolution.report`) into the report."""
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
    report.success = False
    report.error = message
    if time_limit:
        report.time_limit_reached = True
    raise (PlanningTimeLimit if time_limit else PlanningError)(message, jsonable(report.to_dict()))
