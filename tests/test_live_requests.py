"""The live page's requests (live_requests.RequestDesk): judged before any planning, a failure
given back (it does not poison the next request), the balls held when the plan they follow
crosses an obstacle no plan goes around.

The desk is driven as ReplanningTrajectorySource drives it (poll, consider, poll at every tick),
with a real Replanner whose planner is a stand-in (a straight minimum-jerk plan, or a failure the
test chooses) and perfect tracking (the estimate is the active plan's reference)."""

import dataclasses

import numpy as np
import pytest

from magman_drake.config import ReplanConfig, load_system_config
from magman_drake.control.replanning_source import ActivePlan
from magman_drake.live_requests import (FAILED, HOLDING, PLANNING, REFUSED, USED, RequestDesk, hold_plan,
                                        plan_clearance_m)
from magman_drake.model.obstacles import Circle
from magman_drake.model.platform import Platform
from magman_drake.planning.replan import Replanner
from magman_drake.scenario import Ball, load_scenario
from magman_drake.trajectory import minimum_jerk

PERIOD = 0.01


class StandInPlanner:
    """plan_fn for the Replanner: a straight minimum-jerk plan from the replan's starts to its goals
    over its horizon, or a failure where ``fails(scenario)`` says why; records every call."""

    def __init__(self, platform, fails=lambda scenario: None):
        self.platform, self.fails, self.calls = platform, fails, []

    def __call__(self, scenario, platform, period_s, start_s):
        self.calls.append(scenario)
        why = self.fails(scenario)
        if why:
            raise RuntimeError(why)
        traj = minimum_jerk(platform, scenario.start_states(), scenario.goal_states(), scenario.plan.horizon, period_s)
        return dataclasses.replace(traj, t=traj.t + start_s, report={"verified_safety_margin_m":
                                                                    scenario.plan.safety_margin})


def _setup(balls, fails=lambda scenario: None, horizon=1.0):
    scenario = load_scenario("scenarios/simple.yaml")
    scenario = dataclasses.replace(scenario, balls=balls)
    config = load_system_config("systems/simulation.yaml")
    platform = Platform(scenario.platform_params(config.platform))
    planner = StandInPlanner(platform, fails)
    settings = dataclasses.replace(ReplanConfig(), enabled=True, min_interval_s=0.1)
    replanner = Replanner(scenario, platform, PERIOD, settings, blocking=True, plan_fn=planner)
    said = []
    desk = RequestDesk(replanner, replanner, platform, PERIOD, say=said.append)
    first = minimum_jerk(platform, scenario.start_states(), scenario.goal_states(), horizon, PERIOD)
    return desk, planner, said, ActivePlan(first), platform


def _drive(desk, active, t0, t1, seen=None):
    """Ticks from t0 to t1 [s] as the source runs them, the balls exactly on the active plan; the
    active plan at the end (``seen``: every tick's (t, positions (M, 2)))."""
    for n in range(int(round((t1 - t0) / PERIOD))):
        t = t0 + n * PERIOD
        new = desk.poll(t)
        if new is not None:
            active = ActivePlan(new, t, [*active.switches, (t, new.report.get("replan_reason", ""))])
        x = np.array(active.trajectory.reference_at(t)[0])
        desk.consider(t, x, active)
        new = desk.poll(t)
        if new is not None:
            active = ActivePlan(new, t, [*active.switches, (t, new.report.get("replan_reason", ""))])
        if seen is not None:
            seen.append((t, x[:, [0, 2]].copy()))
    return active


def _two_balls():
    return [Ball(start=np.array([0.025, 0.0875]), goal=np.array([0.1125, 0.0875])),
            Ball(start=np.array([0.025, 0.1375]), goal=np.array([0.1125, 0.1375]))]


def test_goals_the_planner_would_refuse_are_refused_before_any_planning():
    desk, planner, _, active, _ = _setup(_two_balls())
    _drive(desk, active, 0.0, 0.2)
    goals = desk.replanner.goals.copy()
    # 10 mm from ball 0's goal (separation needed: 2 x 10 mm radius + 5 mm margin = 25 mm)
    r = desk.move_goal(1, [0.1125, 0.0975])
    assert r.state == REFUSED
    assert r.said[-1] == ("ball 1 goal [112.5, 97.5] mm: refused: the goal is 10.0 mm from ball 0's goal "
                          "(25.0 mm needed: two ball radii + safety margin 5.0 mm)")
    # off the plate (the centre must stay a radius inside it: -15 .. 190 mm)
    r = desk.move_goal(0, [0.195, 0.05])
    assert r.state == REFUSED and "would not be on the plate" in r.reason and "x -15.0 mm to 190.0 mm" in r.reason
    # on an obstacle: its edge 3 mm from the goal, 15 mm needed
    desk.replanner.set_obstacles([Circle(np.array([0.06, 0.03]), 0.01)])
    r = desk.move_goal(0, [0.073, 0.03])
    assert r.state == REFUSED and "(the ball's centre would be 3.0 mm from its edge; 15.0 mm needed" in r.reason
    r = desk.move_goal(0, [0.06, 0.03])
    assert r.state == REFUSED and "the ball's centre would be inside it" in r.reason
    r = desk.move_goal(5, [0.1, 0.1])
    assert r.state == REFUSED and r.reason == "there is no ball 5 (balls 0 to 1)"
    np.testing.assert_array_equal(desk.replanner.goals, goals)  # nothing changed
    assert desk.replanner.records == [] and planner.calls == []  # and nothing was planned
    # 25.5 mm from ball 0's goal: allowed, planned
    assert desk.move_goal(1, [0.1125, 0.113]).state == PLANNING


def test_a_failed_plan_gives_the_goal_back_and_the_next_request_is_judged_alone():
    bad = np.array([0.15, 0.15])

    def fails(scenario):  # the planner cannot take a ball to `bad` (as a time limit would say)
        goals = np.array([b.goal for b in scenario.balls])
        return "time limit of 10 s reached" if np.any(np.all(np.abs(goals - bad) < 1e-9, axis=1)) else None

    desk, planner, said, active, _ = _setup(_two_balls(), fails)
    active = _drive(desk, active, 0.0, 0.3)
    old = desk.replanner.goals[1].copy()
    r = desk.move_goal(1, bad)
    assert r.state == PLANNING and said[-1] == "ball 1 goal [150, 150] mm: planning..."
    active = _drive(desk, active, 0.3, 0.6)
    assert r.state == FAILED and said[-1] == ("ball 1 goal [150, 150] mm: failed: time limit of 10 s reached; "
                                              "ball 1 keeps its goal [112.5, 137.5] mm")
    np.testing.assert_array_equal(desk.replanner.goals[1], old)  # given back
    assert not active.switches  # the old plan is still followed
    # the next request: ball 0 to a new goal; planned with ball 1's old goal, not the failed one
    r2 = desk.move_goal(0, [0.1, 0.05])
    active = _drive(desk, active, 0.6, 2.5)
    assert r2.state == USED and said[-1].startswith("ball 0 goal [100, 50] mm: used: planned in")
    last = planner.calls[-1]
    np.testing.assert_allclose([b.goal for b in last.balls], [[0.1, 0.05], old])
    np.testing.assert_allclose(active.trajectory.x[-1][:, [0, 2]], [[0.1, 0.05], old], atol=1e-9)
    # and ball 1's goal moved again afterwards is planned too (nothing left over from the failure)
    r3 = desk.move_goal(1, [0.14, 0.16])
    active = _drive(desk, active, 2.5, 4.0)
    assert r3.state == USED
    np.testing.assert_allclose(active.trajectory.x[-1][:, [0, 2]], [[0.1, 0.05], [0.14, 0.16]], atol=1e-9)


def test_an_obstacle_no_plan_goes_around_holds_the_balls_where_they_are():
    """One ball, moving 87.5 mm along y = 87.5 mm in 3 s; an obstacle put ahead on its path (out of
    the 1 s look-ahead: planned while it keeps its plan) and the planner fails around obstacles:
    the ball holds where it was measured (it never reaches the obstacle), is planned once more from
    rest, and stays held until the obstacle is removed."""
    balls = [Ball(start=np.array([0.025, 0.0875]), goal=np.array([0.1125, 0.0875]))]
    desk, _, said, active, platform = _setup(balls, lambda s: "force_model constraint violated by 0.27"
                                                   if s.obstacles else None, horizon=3.0)
    seen = []
    active = _drive(desk, active, 0.0, 0.3, seen)
    obstacle = Circle(np.array([0.085, 0.0875]), 0.004)
    r = desk.add_obstacle(obstacle.center, obstacle.radius)
    assert r.state == PLANNING  # the plan reaches it after more than 1 s
    active = _drive(desk, active, 0.3, 3.0, seen)
    assert r.state == HOLDING and desk.holding
    assert any("failed" not in s and "the plan being followed would cross it" in s for s in said), said
    assert said[-2].startswith("obstacle 0 at [85, 87.5] mm, radius 4.0 mm: holding: the balls are at rest: "
                               "planning from rest...")
    assert said[-1].startswith("obstacle 0 at [85, 87.5] mm, radius 4.0 mm: holding: no verified plan from rest "
                               "either (force_model constraint violated by 0.27)")
    held = active.trajectory
    assert held.report["holding"] and np.all(held.x[:, :, [1, 3]] == 0.0)
    # where it holds is where the ball was when the plan failed: behind the obstacle, clear of it
    t_fail = next(t for t, reason in active.switches if reason.startswith("holding"))
    at_fail = next(p for t, p in seen if abs(t - t_fail) < 1e-9)
    np.testing.assert_allclose(held.x[0][:, [0, 2]], at_fail, atol=1e-12)
    clearance = min(float(obstacle.distance(p[0])) for _, p in seen) - platform.ball_radius
    assert clearance > 0.0  # never touched it
    assert plan_clearance_m(held, 3.0, [obstacle], platform.ball_radius) == pytest.approx(
        float(obstacle.distance(at_fail[0])) - platform.ball_radius)
    # removed: planned to the goal again, no longer held
    r2 = desk.remove_obstacle(obstacle.center)
    active = _drive(desk, active, 3.0, 6.0, seen)
    assert r2.state == USED and r.state == USED and not desk.holding
    np.testing.assert_allclose(seen[-1][1][0], [0.1125, 0.0875], atol=1e-6)


def test_an_obstacle_right_ahead_holds_the_balls_at_once():
    balls = [Ball(start=np.array([0.025, 0.0875]), goal=np.array([0.1125, 0.0875]))]
    desk, _, _, active, _ = _setup(balls, lambda s: "no RRT* path" if s.obstacles else None,
                                                   horizon=2.0)
    active = _drive(desk, active, 0.0, 0.5)
    r = desk.add_obstacle([0.085, 0.0875], 0.005)
    assert r.state == HOLDING and "would cross it within 1 s" in r.reason
    x_then = desk.replanner.last_estimate
    active = _drive(desk, active, 0.5, 0.52)
    assert active.trajectory.report["holding"]
    np.testing.assert_allclose(active.trajectory.x[0][:, [0, 2]], x_then[:, [0, 2]])


def test_remove_obstacle_takes_the_one_under_the_point_only():
    balls = [Ball(start=np.array([0.025, 0.0875]), goal=np.array([0.1125, 0.0875]))]
    desk, _, _, _, _ = _setup(balls)
    far = Circle(np.array([0.15, 0.02]), 0.01)
    desk.replanner.set_obstacles([far])
    r = desk.remove_obstacle([0.05, 0.02])  # 90 mm from its edge
    assert r.state == REFUSED and r.reason.startswith("there is no obstacle under [50, 20] mm (the nearest, "
                                                      "obstacle 0, is 90.0 mm from it")
    assert desk.replanner.obstacles == [far]
    assert desk.remove_obstacle([0.164, 0.02]).state == PLANNING  # 4 mm outside its edge: under the point
    assert desk.replanner.obstacles == []
    assert desk.remove_obstacle([0.1, 0.1]).reason == "there is no obstacle"


def test_hold_plan_keeps_every_ball_at_rest():
    s = np.array([[0.05, 0.1, 0.06, -0.2], [0.1, 0.0, 0.12, 0.0]])
    h = hold_plan(s, 1.0, PERIOD, "why")
    for t in (0.99, 1.0, 1.5, 10.0):
        x, u = h.reference_at(t)
        np.testing.assert_array_equal(x[:, [0, 2]], s[:, [0, 2]])
        assert np.all(x[:, [1, 3]] == 0.0) and np.all(u == 0.0)


def test_a_moved_goal_gets_the_time_to_go_there():
    """A goal moved 88 mm from a ball at rest on its old goal: the replan's horizon is what the
    coils need for that move (replan.braking_horizon to the new goal at rest), not what is left of
    the old plan (none) or min_horizon_s (0.6 s; an 88 mm move in it timed out in the planner)."""
    from magman_drake.planning.replan.braking import HORIZON_FACTOR, braking_force

    balls = [Ball(start=np.array([0.025, 0.0875]), goal=np.array([0.1125, 0.0875]))]
    desk, _, _, active, platform = _setup(balls)
    active = _drive(desk, active, 0.0, 1.5)   # at rest on its goal
    desk.move_goal(0, [0.1125, 0.0875 - 0.088])
    active = _drive(desk, active, 1.5, 1.7)
    rec = desk.replanner.records[-1]
    f = braking_force(platform, desk.replanner.scenario.plan.activation_limit)
    need = HORIZON_FACTOR * 2.0 * np.sqrt(0.088 * platform.m_eff / f)  # from rest to rest, bang-bang
    assert rec.horizon_s == pytest.approx(np.ceil(need / PERIOD - 1e-9) * PERIOD, abs=PERIOD + 1e-9)
    assert rec.horizon_s > 0.6 + PERIOD


def test_two_goals_asked_before_a_plan_ends_are_given_back_in_turn():
    """Ball 1's goal moved twice before the first plan came back, the planner failing for both:
    the ball gets its original goal back, not the first failed one; and when only the first
    fails, the second (asked after the first was being planned) is planned and kept."""
    bad = [np.array([0.15, 0.15]), np.array([0.16, 0.16])]

    def fails(scenario):
        goals = np.array([b.goal for b in scenario.balls])
        return "time limit" if any(np.all(np.abs(goals[1] - b) < 1e-9) for b in bad) else None

    desk, _, said, active, _ = _setup(_two_balls(), fails)
    active = _drive(desk, active, 0.0, 0.3)
    old = desk.replanner.goals[1].copy()
    r1, r2 = desk.move_goal(1, bad[0]), desk.move_goal(1, bad[1])  # one record carries both
    active = _drive(desk, active, 0.3, 0.6)
    assert r1.state == r2.state == FAILED
    np.testing.assert_array_equal(desk.replanner.goals[1], old)
    # the first fails while the second waits for its own record: the second is planned and kept
    r3 = desk.move_goal(1, bad[0])
    active = _drive(desk, active, 0.6, 0.62)  # r3's record is being made (blocking: at its start time)
    r4 = desk.move_goal(1, [0.14, 0.16])
    active = _drive(desk, active, 0.62, 2.5)
    assert r3.state == FAILED and r3.reason == "time limit; a later goal of ball 1 is being planned"
    assert r4.state == USED
    np.testing.assert_allclose(desk.replanner.goals[1], [0.14, 0.16])
    np.testing.assert_allclose(active.trajectory.x[-1][1, [0, 2]], [0.14, 0.16], atol=1e-9)
