"""The planning task: what one plan of a scenario shares from its start to its result.

:class:`PlanTask` is built from a :class:`~magman_drake.scenario.Scenario`
(:meth:`PlanTask.from_scenario`: boundary states, the obstacle cover, the required separation
and clearance, the report header, refusing infeasible boundary states at once), configured with
the solver options and the deadline of ``plan.time_limit_s`` (:meth:`PlanTask.configure`), and
makes every fixed-horizon problem of the plan (:meth:`PlanTask.problem`) and its result
(:meth:`PlanTask.result`, a :class:`PlanResult`).  The planner
(:func:`~magman_drake.planning.planner.plan`) and the coarse replan
(:func:`~magman_drake.planning.replan.coarse.plan_coarse`) drive the same task through these
public steps.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from magman_drake.model.platform import Platform
from magman_drake.planning import geometry
from magman_drake.planning.nlp import Guess, NlpProblem, NlpSolution, boundary_problems
from magman_drake.planning.options import FineSolveError, PlanOptions
from magman_drake.planning.report import (CoilsPerKnot, PlanningError, PlanReport, SolveReport, TaskReport,
                                          TrajectoryReport, fail)
from magman_drake.scenario import PlanConfig, Scenario
from magman_drake.trajectory import Trajectory, jsonable, knot_count

COIL_MARGIN_M = 0.01       # per-knot coil sets: made at radius + margin [m], remade past the margin
# The densest task the planner takes on: the balls' keep-out discs (diameter 2 r + safety margin)
# cover at most this share of the plate's free area (thesis_eight_balls, 31 %, plans in seconds).
MAX_OCCUPANCY = 0.35


def occupancy(platform: Platform, num_balls: int, separation_m: float, obstacles) -> tuple[float, float]:
    """(share, free area [m^2]): the area of ``num_balls`` discs of diameter ``separation_m`` [m]
    over the plate's area less the obstacles' (circles and rectangles as drawn)."""
    lo, hi = platform.plate_min, platform.plate_max
    area = float(np.prod(hi - lo))
    for ob in obstacles:
        area -= float(np.pi * ob.radius ** 2) if hasattr(ob, "radius") else float(np.prod(np.subtract(ob.max, ob.min)))
    area = max(area, 1e-12)
    return num_balls * np.pi * (separation_m / 2) ** 2 / area, area


@dataclass
class PlanResult:
    """trajectory (v, currents (N-1, K'), coils (K', 2) filled; K' = the union of the
    per-knot coil sets, activations zero outside knot n's set; ``trajectory.report`` is
    ``report.to_dict()``, JSON-able), report (:class:`~magman_drake.planning.report.PlanReport`),
    rrt_path (P, M, 2) [m] or None, circles (obstacle cover used by the NLP),
    knot_coils (N-1, K') bool: the coils that were variables at each knot (columns as
    ``trajectory.coils``; ``report.trajectory.coil_indices`` are their platform indices)."""

    trajectory: Trajectory
    report: PlanReport
    rrt_path: np.ndarray | None = None
    circles: list = field(default_factory=list)
    knot_coils: np.ndarray | None = None

    def with_report(self) -> "PlanResult":
        """This result with ``trajectory.report`` made anew from ``report`` (after a late change)."""
        self.trajectory.report = jsonable(self.report.to_dict())
        return self


@dataclass
class PlanTask:
    """One plan's task, options, report being filled and phase rows (module docstring).

    Attributes: ``name`` (the scenario's), ``cfg`` (its ``plan:``), ``platform``, ``starts4``
    and ``goals4`` (M, 4) [m, m/s], ``circles`` (the obstacle cover), ``sep_req`` and
    ``clr_req`` [m] (required separation and clearance), ``report``
    (:class:`~magman_drake.planning.report.PlanReport`), ``options``
    (:class:`~magman_drake.planning.options.PlanOptions`, set by :meth:`configure`),
    ``phases`` (one report row per solve), ``common`` (the NlpProblem arguments of every
    problem), ``moving`` (``moving(N, T)`` -> (N, C, 3) keep-out circles moving with the knots,
    or None)."""

    name: str
    cfg: PlanConfig
    platform: Platform
    starts4: np.ndarray
    goals4: np.ndarray
    circles: list
    sep_req: float
    clr_req: float
    report: PlanReport
    options: PlanOptions = field(default_factory=PlanOptions)
    phases: list = field(default_factory=list)
    common: dict = field(default_factory=dict)
    moving: object = None

    @classmethod
    def from_scenario(cls, scenario: Scenario, platform: Platform | None = None, period_s: float = 0.01,
                      moving=None) -> "PlanTask":
        """The task of one plan of ``scenario``: report header, boundary check (PlanningError
        naming the ball, pair or obstacle and the distance), the obstacle cover."""
        if platform is None:
            platform = Platform(scenario.platform_params())
        cfg, name = scenario.plan, scenario.name
        if not period_s > 0:
            raise PlanningError(f"{name}: period_s must be > 0, got {period_s!r}")
        starts4, goals4 = scenario.start_states(), scenario.goal_states()
        circles = geometry.obstacle_circles(scenario.obstacles)
        rb, reps = platform.ball_radius, cfg.safety_margin
        sep_req, clr_req = 2 * rb + reps, rb + reps
        report = PlanReport(task=TaskReport(scenario=name, balls=starts4.shape[0],
                                            cost_kind="time" if cfg.horizon is None else cfg.cost,
                                            eta=cfg.force_derivative_weight, safety_margin_m=reps, init=cfg.init,
                                            num_circles=len(circles), required_separation_m=sep_req,
                                            required_clearance_m=clr_req),
                            solve=SolveReport(solver=cfg.solver))
        base = NlpProblem(platform, starts4, goals4, 3, 1.0, cost=cfg.cost, circles=geometry.circle_array(circles),
                          separation_m=sep_req, clearance_m=clr_req)
        bad = boundary_problems(base)
        if bad:
            fail(f"{name}: infeasible boundary states: {bad[0]}", report)
        share, free = occupancy(platform, starts4.shape[0], sep_req, scenario.obstacles)
        if share > MAX_OCCUPANCY:
            fail(f"{name}: balls: {starts4.shape[0]} balls need {100 * share:.0f} % of the plate's free area "
                 f"({free * 1e4:.0f} cm^2; each keeps a {sep_req * 1e3:.0f} mm disc free of the others), more than "
                 f"the {100 * MAX_OCCUPANCY:.0f} % the planner takes on: use fewer balls, a larger platform "
                 f"(platform: coil_rows, coil_cols) or a smaller plan.safety_margin", report)
        task = cls(name=name, cfg=cfg, platform=platform, starts4=starts4, goals4=goals4, circles=circles,
                   sep_req=sep_req, clr_req=clr_req, report=report, moving=moving)
        task.report.phases = task.phases
        return task

    def configure(self, t_start: float) -> None:
        """Coil sets per knot: the coils within plan.coil_radius_m of each ball (made at the
        projected seed, remade by the SCP when the path moves past the margin); the solver
        options, with the deadline of plan.time_limit_s from ``t_start`` (perf_counter [s]) and
        eta's tolerance."""
        cfg = self.cfg
        self.common = dict(cost=cfg.cost, circles=geometry.circle_array(self.circles),
                           coils=np.arange(self.platform.num_coils), v_max=cfg.activation_limit,
                           drag=cfg.model_drag_n_s_per_m, coil_radius_m=cfg.coil_radius_m,
                           coil_margin_m=COIL_MARGIN_M)
        self.report.task.update({"coil_radius_m": cfg.coil_radius_m, "activation_limit": cfg.activation_limit,
                                 "model_drag_n_s_per_m": cfg.model_drag_n_s_per_m})
        try:
            self.options = PlanOptions.parse(cfg.solver, cfg.solver_options, t_start + cfg.time_limit_s,
                                             cfg.force_derivative_weight)
        except FineSolveError as e:
            fail(f"{self.name}: {e}", self.report)

    @property
    def nlp_solver(self) -> str | None:
        """IPOPT or SNOPT after the SCP, or None for ``solver: scp``."""
        return None if self.cfg.solver == "scp" else self.cfg.solver

    @property
    def fine_phase(self):
        """The phase label of the fixed-horizon solves: 2 (minimum time) or 0."""
        return 2 if self.cfg.horizon is None else 0

    def problem(self, N: int, T: float, x, extra_sep: float, extra_clr: float) -> NlpProblem:
        """The fixed-horizon problem on N knots over T [s], its coil sets made at states x,
        with these margins [m] added to the required separation and clearance."""
        return NlpProblem(self.platform, self.starts4, self.goals4, N, T, eta=self.cfg.force_derivative_weight,
                          separation_m=self.sep_req + extra_sep, clearance_m=self.clr_req + extra_clr,
                          moving_circles=None if self.moving is None else self.moving(N, T),
                          **self.common).with_coil_sets(x)

    def deadline_passed(self) -> bool:
        """Whether ``plan.time_limit_s`` has passed."""
        return self.options.deadline_s is not None and time.perf_counter() > self.options.deadline_s

    def check_deadline(self, what: str, instead: str = "simplify the task") -> None:
        """Fail cleanly (PlanningTimeLimit) once ``plan.time_limit_s`` has passed: there is no
        plan to return from here."""
        if self.deadline_passed():
            fail(f"{self.name}: plan.time_limit_s: no verified plan within the time limit of "
                 f"{self.cfg.time_limit_s:g} s (stopped in the {what}); raise plan.time_limit_s or {instead}",
                 self.report, time_limit=True)

    def continuous(self, sol: NlpSolution) -> dict:
        """Continuous-time minimum separation and clearance [m] of a solution
        (:func:`~magman_drake.planning.geometry.continuous_min_distances`)."""
        p = self.platform
        traj = Trajectory(t=np.linspace(0.0, sol.T, sol.x.shape[0]), x=sol.x, u=sol.u)
        return geometry.continuous_min_distances(traj, self.circles, p.ball_radius, m_eff=p.m_eff,
                                                 plate_min=p.plate_min, plate_max=p.plate_max,
                                                 drag=self.cfg.model_drag_n_s_per_m)

    def shortfalls(self, cont: dict) -> tuple[float, float]:
        """(separation, clearance) [m] by which the continuous-time distances ``cont`` fall
        short of the task's requirements (negative where there is nothing to keep apart)."""
        sep_def = self.sep_req - cont["min_separation_m"] if self.starts4.shape[0] > 1 else -1.0
        clr_def = self.clr_req - cont["min_clearance_m"] if self.circles else -1.0
        return sep_def, clr_def

    def initial_guess(self, initial: Trajectory, period_s: float):
        """The fine grid's start from a given trajectory (a warm start, e.g. the rest of the
        plan being followed): its states, forces and activations, the activations mapped from
        its coils (``report["coil_indices"]``) onto the problem's.  Needs a fixed horizon and
        ``initial`` on its N knots.  Returns (T [s], N, guess)."""
        T = self.cfg.horizon
        if T is None:
            fail(f"{self.name}: an initial trajectory needs a fixed horizon", self.report)
        N = knot_count(T, period_s)
        if initial.x.shape != (N, self.starts4.shape[0], 4):
            fail(f"{self.name}: the initial trajectory has states {initial.x.shape}, the problem "
                 f"{(N, self.starts4.shape[0], 4)}", self.report)
        v = None
        report = initial.report if isinstance(initial.report, dict) else {}
        if initial.v is not None and "coil_indices" in report:
            v = np.zeros((N - 1, self.common["coils"].size))
            col = {int(c): k for k, c in enumerate(self.common["coils"])}
            for j, c in enumerate(report["coil_indices"]):
                if int(c) in col:
                    v[:, col[int(c)]] = initial.v[:, j]
        return T, N, Guess(x=np.array(initial.x, float), u=np.array(initial.u, float), v=v, T=T)

    def result(self, sol: NlpSolution, cont: dict, N: int, T: float, path, t_start: float) -> PlanResult:
        """The trajectory over the union of the per-knot coil sets, and the completed report."""
        report, platform = self.report, self.platform
        coils = self.common["coils"]
        knot_mask = np.ones((N - 1, coils.size), bool) if sol.ball_coils is None else sol.ball_coils.any(axis=1)
        used = np.flatnonzero(knot_mask.any(axis=0))
        counts = knot_mask.sum(axis=1)
        v = sol.v[:, used]
        report.set_solution(sol)
        report.solve.update({
            "num_variables": sol.num_variables,
            "num_activation_variables": (sol.num_activation_variables if sol.num_activation_variables is not None
                                         else int(knot_mask.sum())),
            "coil_set_rebuilds": sol.coil_set_rebuilds if sol.coil_set_rebuilds is not None else 0,
            "wall_time_s": sum(p["wall_time_s"] for p in self.phases),
            "iterations": sum(p["iterations"] for p in self.phases)})
        report.trajectory = TrajectoryReport(
            knots=N, period_s=T / (N - 1), continuous=cont, num_coils=int(used.size), coil_indices=coils[used].tolist(),
            coils_per_knot=CoilsPerKnot(min=int(counts.min()), mean=float(counts.mean()), max=int(counts.max())),
            max_activation=float(v.max()) if v.size else 0.0)
        report.outcome.total_wall_time_s = time.perf_counter() - t_start
        report.outcome.success = True
        traj = Trajectory(t=np.linspace(0.0, T, N), x=sol.x, u=sol.u, v=v,
                          currents=platform.activation_to_current(v),
                          coils=platform.coil_positions[coils[used]], report=jsonable(report.to_dict()))
        return PlanResult(trajectory=traj, report=report, rrt_path=path, circles=self.circles,
                          knot_coils=knot_mask[:, used])
