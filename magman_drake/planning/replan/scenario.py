"""The scenario of one replan: the same task from the predicted start states to the goals.

:func:`~magman_drake.planning.replan.scenario.replan_scenario` is what the replanner's worker plans
(:func:`~magman_drake.planning.replan.verified_plan.plan_and_verify`): the scenario's
obstacles, costs and solver, the balls from their start states at the new plan's start to
their goals at rest over the replanner's horizon, at the margin the start allows
(:func:`~magman_drake.planning.replan.margin.replan_margin`), the balls taken as held
obstacles where they are.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from magman_drake.model.obstacles import Circle


def replan_scenario(scenario, starts: np.ndarray, goals: np.ndarray, horizon_s: float,
                    margin_m: float | None = None, held=(), ball_radius_m: float = 0.0,
                    time_limit_s: float | None = None):
    """The scenario of a replan: the same task (obstacles, costs, solver) from the states
    ``starts`` (M, 4) to the positions ``goals`` (M, 2) [m] at rest, over ``horizon_s`` [s],
    with the safety margin ``margin_m`` [m] (None: the scenario's) and the planner's time
    limit ``time_limit_s`` [s] (None: the scenario's ``plan.time_limit_s``; the shorter of
    the two).  The balls ``held``
    (indices) are left out of it and are obstacles instead: circles of radius
    ``ball_radius_m`` [m] at their start positions (their plan is to stay there,
    :func:`~magman_drake.planning.replan.held.with_held`)."""
    balls = [dataclasses.replace(b, start=np.array([s[0], s[2]]), start_velocity=np.array([s[1], s[3]]),
                                 goal=np.asarray(g, float), goal_velocity=np.zeros(2))
             for i, (b, s, g) in enumerate(zip(scenario.balls, starts, goals)) if i not in held]
    obstacles = list(scenario.obstacles) + [Circle(np.array([starts[i][0], starts[i][2]], float), ball_radius_m)
                                            for i in sorted(held)]
    init = "straight" if not obstacles and len(balls) == 1 else scenario.plan.init
    margin = scenario.plan.safety_margin if margin_m is None else float(margin_m)
    # the horizon is the replanner's choice (braking_horizon): plan.headroom does not stretch it
    limit = scenario.plan.time_limit_s if time_limit_s is None else min(scenario.plan.time_limit_s, time_limit_s)
    plan = dataclasses.replace(scenario.plan, horizon=float(horizon_s), init=init, safety_margin=margin,
                               headroom=False, time_limit_s=float(limit))
    return dataclasses.replace(scenario, balls=balls, obstacles=obstacles, plan=plan)
