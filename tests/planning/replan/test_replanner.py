"""Replanning with the real planner: a new plan starts at the state the balls will be in,
ends at the goals, and passes the same independent check as any plan."""

import numpy as np
import pytest

from magman_drake.config import ReplanConfig, TrackerConfig
from magman_drake.control.tracker import lqr_gain
from magman_drake.planning import planner
from magman_drake.planning.replan import Replanner, plan_and_verify, replan_scenario
from magman_drake.planning.replan.braking import braking_force, braking_horizon
from magman_drake.planning.replan.coarse import COARSE_KNOT_FACTOR
from magman_drake.planning.replan.start import directed_force, planned_start
from magman_drake.planning.verify import verify_plan

PERIOD = 0.01


def test_a_pushed_ball_gets_a_verified_plan_from_where_it_will_be(simple):
    scen, platform, first = simple
    t = 0.4
    state = first.trajectory.reference_at(t)[0].copy()
    state[0, 2] += 0.008   # pushed 8 mm sideways ...
    state[0, 3] += 0.05    # ... and moving away at 50 mm/s
    rp = Replanner(scen, platform, PERIOD, ReplanConfig(enabled=True, lead_s=0.05), blocking=True)
    record = rp.request(t, state, first.trajectory, "pushed")
    new = rp.poll(t + 0.05)
    rp.close()
    assert record.outcome == "used", record.outcome
    assert new.t[0] == pytest.approx(0.45)
    # it starts where the tracker's law on the old plan takes it over the lead (5 steps of
    # 10 ms on the double integrator, each force clipped to what the coils can give there)
    K = lqr_gain(platform, PERIOD, TrackerConfig())
    x = state[0].copy()
    Ad, Bd = platform.discrete_double_integrator(PERIOD)
    for k in range(5):
        ref_x, ref_u = first.trajectory.reference_at(t + k * PERIOD)
        u = ref_u[0] - K @ (x - ref_x[0])
        most = directed_force(platform, x[[0, 2]][None], (u / np.linalg.norm(u))[None])[0]
        u = u * min(1.0, most / np.linalg.norm(u))
        x = Ad @ x + Bd @ u
    np.testing.assert_allclose(new.x[0, 0], x, atol=1e-9)
    braked = planned_start(state, first.trajectory, t, 0.45, platform)[0]
    # not the braked-error guess: the clipped force also cuts the plan's own push along x
    assert braked[1] - x[1] > 0.01
    assert x[2] < planned_start(state, first.trajectory, t, 0.45)[0, 2]  # less than unbraked
    gx, gy = scen.balls[0].goal
    np.testing.assert_allclose(new.x[-1, 0], [gx, 0.0, gy, 0.0], atol=1e-6)  # at rest at the goal
    # horizon: what was left of the old plan (0.55 s), at least min_horizon_s (0.6 s) and
    # what braking at the platform's force needs, on the period grid
    brake = braking_horizon(platform, new.x[0], first.trajectory.reference_at(0.45)[0], braking_force(platform))
    assert brake > 0.0
    # (a warm-started replan's horizon is on the coarse grid of COARSE_KNOT_FACTOR periods)
    step = COARSE_KNOT_FACTOR * PERIOD
    want = np.ceil(max(0.6, brake) / step - 1e-9) * step
    assert new.t[-1] - new.t[0] == pytest.approx(want) == pytest.approx(record.horizon_s)
    assert new.report["replan_reason"] == "pushed"


def test_the_replan_is_the_planner_on_the_replan_scenario_and_verifies(simple):
    scen, platform, first = simple
    starts = np.array([[0.05, 0.1, 0.095, 0.05]])
    sub = replan_scenario(scen, starts, np.array([scen.balls[0].goal]), 0.6)
    res = planner.plan(sub, platform, period_s=PERIOD)
    check = verify_plan(sub, res, platform)
    assert check["ok"], check["worst"]
    np.testing.assert_allclose(res.trajectory.x[0, 0], starts[0], atol=1e-9)
    shifted = plan_and_verify(sub, platform, PERIOD, 1.23)
    np.testing.assert_allclose(shifted.t - 1.23, res.trajectory.t, atol=1e-12)
    np.testing.assert_allclose(shifted.x, res.trajectory.x)  # the SCP is deterministic


def test_an_impossible_replan_keeps_the_old_plan(simple):
    scen, platform, first = simple
    state = first.trajectory.reference_at(0.2)[0].copy()
    state[0, 1] = 3.0  # 3 m/s towards the wall: no admissible plan stops it in time on the plate
    rp = Replanner(scen, platform, PERIOD, ReplanConfig(enabled=True, lead_s=0.05, min_horizon_s=0.05),
                   blocking=True)
    rp.request(0.2, state, first.trajectory, "too fast")
    assert rp.poll(0.25) is None
    rp.close()
    assert rp.records[0].outcome.startswith("failed: ")


def test_a_replan_past_its_time_limit_fails_and_the_old_plan_stays(simple):
    scen, platform, first = simple
    sub = replan_scenario(scen, np.array([[0.05, 0.0, 0.09, 0.0]]), np.array([scen.balls[0].goal]), 0.6,
                          time_limit_s=0.25)
    assert sub.plan.time_limit_s == 0.25   # the shorter of the replan's and the scenario's (600 s)
    assert replan_scenario(scen, np.zeros((1, 4)), np.zeros((1, 2)), 0.6, time_limit_s=1e4).plan.time_limit_s \
        == scen.plan.time_limit_s
    state = first.trajectory.reference_at(0.3)[0].copy()
    state[0, 2] += 0.006
    for warm in (True, False):   # the coarse path and the ordinary plan both stop
        rp = Replanner(scen, platform, PERIOD, ReplanConfig(enabled=True, lead_s=0.05, time_limit_s=1e-4),
                       blocking=True, warm=warm)
        rp.request(0.3, state, first.trajectory, "pushed")
        assert rp.poll(0.35) is None
        rp.close()
        assert rp.records[0].outcome.startswith("failed: replan.time_limit_s: no plan within 0.0001 s"), \
            rp.records[0].outcome
