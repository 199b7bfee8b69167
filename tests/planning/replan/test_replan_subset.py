"""A replan of only the pushed ball: the others keep their plans exactly, and the joined plan
passes the independent check of the whole task."""

import numpy as np

from magman_drake.config import ReplanConfig
from magman_drake.model.platform import Platform
from magman_drake.planning import planner
from magman_drake.planning.replan import Replanner, plan_and_verify, replan_scenario, warm_start
from magman_drake.planning.report import PlanReport
from magman_drake.planning.replan.subset import SUBSET_ERROR_M, balls_off_plan, moving_circles
from magman_drake.planning.verify import verify_plan
from magman_drake.scenario import load_scenario

PERIOD = 0.01


def test_balls_off_plan_by_position_or_velocity():
    planned = np.zeros((3, 4))
    starts = planned.copy()
    starts[1, 0] = 1.5 * SUBSET_ERROR_M       # 1.5 mm off
    starts[2, 3] = 0.005                      # 5 mm/s off: below the velocity rule
    assert balls_off_plan(starts, planned) == (1,)
    starts[2, 3] = 0.02
    assert balls_off_plan(starts, planned) == (1, 2)


def test_moving_circles_follow_the_kept_balls_on_any_knot_grid():
    x = np.zeros((11, 2, 4))
    x[:, 0, 0] = np.linspace(0.0, 0.1, 11)    # ball 0 moves along x at constant speed
    x[:, 1, 2] = 0.05                         # ball 1 rests at y = 50 mm
    c = moving_circles(x, 0.01)(5, 1.0)
    np.testing.assert_allclose(c[:, 0, 0], np.linspace(0.0, 0.1, 5))
    np.testing.assert_allclose(c[:, 1, :2], np.tile([0.0, 0.05], (5, 1)))
    np.testing.assert_allclose(c[:, :, 2], 0.01)


def test_only_the_pushed_ball_is_replanned_and_the_joined_plan_verifies(three):
    scen, platform, first = three
    t = 0.45
    state = first.reference_at(t)[0].copy()
    state[1, 2] += 0.005   # the middle ball pushed 5 mm towards the third
    state[1, 3] += 0.03
    rp = Replanner(scen, platform, PERIOD, ReplanConfig(enabled=True, lead_s=0.05), blocking=True)
    rec = rp.request(t, state, first, "pushed")
    new = rp.poll(t + 0.05)
    rp.close()
    assert rec.replanned == (1,) and rec.outcome == "used", rec
    assert new.report["init"] == "balls [1] replanned, the others kept"
    # the kept balls follow the warm start (the old plan, its start offset taken out exactly)
    starts = new.x[0]
    n = new.x.shape[0]
    warm = warm_start(first, t + 0.05, starts, n, PERIOD, platform)
    np.testing.assert_allclose(new.x[:, [0, 2]], warm.x[:, [0, 2]], atol=1e-12)
    np.testing.assert_allclose(new.u[:, [0, 2]], warm.u[:, [0, 2]], atol=1e-12)
    # the whole task from these starts, checked independently (every ball, every coil's force)
    goals = np.array([b.goal for b in scen.balls])
    sub = replan_scenario(scen, starts, goals, new.duration, rec.safety_margin_m)
    res = planner.PlanResult(trajectory=new.__class__(t=new.t - new.t[0], x=new.x, u=new.u, v=new.v,
                                                      currents=new.currents, coils=new.coils, report=new.report),
                             report=PlanReport.from_dict({k: new.report[k] for k in ("coil_indices", "activation_limit")}))
    assert verify_plan(sub, res, platform)["ok"]
    np.testing.assert_allclose(new.x[-1][:, [0, 2]], goals, atol=1e-6)


def test_pushed_alone_off_replans_every_ball(three):
    scen, platform, first = three
    state = first.reference_at(0.45)[0].copy()
    state[1, 2] += 0.005
    rp = Replanner(scen, platform, PERIOD, ReplanConfig(enabled=True, lead_s=0.05, pushed_alone=False),
                   blocking=True)
    rec = rp.request(0.45, state, first, "pushed")
    new = rp.poll(0.5)
    rp.close()
    assert rec.replanned == () and rec.outcome == "used" and new.report["init"] == "initial trajectory"


def test_without_the_subset_every_ball_is_replanned(three):
    scen, platform, first = three
    state = first.reference_at(0.45)[0].copy()
    state[1, 2] += 0.005
    starts = state.copy()
    goals = np.array([b.goal for b in scen.balls])
    sub = replan_scenario(scen, starts, goals, 1.2)
    warm = warm_start(first, 0.45, starts, 121, PERIOD, platform)
    every = plan_and_verify(sub, platform, PERIOD, 0.45, initial=warm)
    alone = plan_and_verify(sub, platform, PERIOD, 0.45, initial=warm, replanned=(1,))
    assert every.report["init"] != alone.report["init"] == "balls [1] replanned, the others kept"
    assert not np.allclose(every.x[:, 0], warm.x[:, 0])       # the whole-task plan moves the others too
    np.testing.assert_allclose(alone.x[:, 0], warm.x[:, 0])   # the subset plan does not


def test_eight_balls_the_knots_the_coils_cannot_serve_together_are_repaired():
    scen = load_scenario("scenarios/thesis_eight_balls.yaml")
    platform = Platform(scen.platform_params())
    first = planner.plan(scen, platform, period_s=PERIOD).trajectory
    t = 0.2
    state = first.reference_at(t)[0].copy()
    state[7, 0] += 0.006 * np.cos(1.0)
    state[7, 2] += 0.006 * np.sin(1.0)
    rp = Replanner(scen, platform, PERIOD, ReplanConfig(enabled=True), blocking=True)
    rec = rp.request(t, state, first, "pushed")
    new = rp.poll(rec.start_s)
    rp.close()
    assert rec.replanned == (7,) and rec.outcome == "used", rec
    joined = new.report["phases"][-1]
    # the pushed ball's new path asks coils near its neighbours for more than they can give
    # everyone at some knots: those were repaired window by window, and the result verified
    assert joined["phase"] == "joined" and joined["knots_repaired"] > 0 and joined["windows"]
    others = [i for i in range(8) if i != 7]
    n = new.x.shape[0]
    outside = np.ones(n, bool)
    for lo, hi in joined["windows"]:
        outside[lo + 1:hi] = False   # a window's end states are held fixed
    warm = warm_start(first, rec.start_s, new.x[0], n, PERIOD, platform)
    # outside the repaired windows the kept balls follow their warm start exactly
    np.testing.assert_allclose(new.x[outside][:, others], warm.x[outside][:, others], atol=1e-12)
    assert outside.sum() > n // 2
