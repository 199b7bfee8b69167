"""Balls already at rest at their goals plan at once (magman_drake.planning.rest): the plan is the
start states at every knot with zero force and zero activations, exactly, and it passes the
independent check; before, the SCP ran to its iteration limit (120) at a cost of 1e-24."""

import numpy as np
import pytest

from magman_drake.model.platform import Platform
from magman_drake.planning.planner import plan
from magman_drake.planning.rest import at_rest
from magman_drake.planning.verify import verify_plan
from magman_drake.scenario import MIN_KNOT_INTERVALS, parse_scenario

PERIOD = 0.01


def _at_rest(cost: str, horizon, obstacles=()):
    balls = [{"start": [0.04, 0.06], "goal": [0.04, 0.06]}, {"start": [0.1, 0.13], "goal": [0.1, 0.13]}]
    return parse_scenario({"name": "rest", "balls": balls, "obstacles": list(obstacles),
                           "plan": {"horizon": horizon, "cost": cost, "init": "rrt_star"}}, "rest.yaml")


@pytest.mark.parametrize("cost", ["force", "current"])
def test_balls_at_rest_get_the_rest_plan_without_an_iteration(cost):
    scen = _at_rest(cost, 1.0, [{"circle": {"center": [0.07, 0.1], "radius": 0.01}}])
    platform = Platform(scen.platform_params())
    res = plan(scen, platform, period_s=PERIOD)
    tr, rep = res.trajectory, res.report
    starts = scen.start_states()
    assert tr.x.shape == (101, 2, 4) and np.array_equal(tr.t, np.linspace(0.0, 1.0, 101))
    assert all(np.array_equal(tr.x[n], starts) for n in range(101))      # exactly the start states
    assert not np.any(tr.u) and not np.any(tr.v) and not np.any(tr.currents)   # zero force, zero input
    assert rep.solve.status == "at rest" and rep.solve.iterations == 0 and rep.solve.cost == 0.0 and rep.outcome.success
    assert rep.optimality.predicted_decrease == 0.0
    if cost == "current":
        assert rep.optimality.per_knot_min_cost == 0.0 and rep.optimality.allocation_gap == 0.0
    assert tr.report.get("rrt") is None  # no initial path searched for either
    check = verify_plan(scen, res, platform)
    assert check["ok"], check["worst"]
    assert max(check["violations"].values()) == 0.0
    # continuous time: the balls stay (0.06^2 + 0.07^2)^0.5 m apart, ball 1 (0.03^2 + 0.03^2)^0.5 m from
    # the circle's centre (ball 0: 0.05 m)
    assert check["continuous"]["min_separation_m"] == pytest.approx(np.hypot(0.06, 0.07), abs=1e-12)
    assert check["continuous"]["min_clearance_m"] == pytest.approx(np.hypot(0.03, 0.03) - 0.01, abs=1e-12)


def test_minimum_time_at_rest_is_the_shortest_horizon_a_file_may_ask_for():
    res = plan(_at_rest("force", "min"), period_s=PERIOD)
    T = MIN_KNOT_INTERVALS * PERIOD
    assert res.trajectory.x.shape[0] == MIN_KNOT_INTERVALS + 1 and res.trajectory.t[-1] == pytest.approx(T)
    assert res.report.solve.cost == pytest.approx(T) and res.report.solve.status == "at rest"
    assert not np.any(res.trajectory.u)


def test_at_rest_needs_every_ball_exactly_at_its_goal_and_still():
    s = np.array([[0.04, 0.0, 0.06, 0.0], [0.1, 0.0, 0.13, 0.0]])
    assert at_rest(s, s.copy())
    moved = s.copy()
    moved[1, 2] += 1e-12          # one ball 1e-12 m off its goal: planned as usual
    assert not at_rest(s, moved)
    moving = s.copy()
    moving[0, 1] = 0.01           # at its goal but moving through it
    assert not at_rest(moving, moving)
    assert not at_rest(s, s[:1])
