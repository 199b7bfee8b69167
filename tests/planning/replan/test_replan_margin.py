"""The margin a replan's start allows (magman_drake.planning.replan.margin): a start inside the
scenario's safety margin is planned and verified with the margin it allows; balls that touch are
not planned from."""

import dataclasses

import numpy as np
import pytest

from magman_drake.config import ReplanConfig
from magman_drake.planning import planner
from magman_drake.planning.replan import Replanner, plan_and_verify, replan_scenario
from magman_drake.planning.replan.margin import MARGIN_SLACK_M, ReplanInfeasible, replan_margin
from magman_drake.planning.verify import verify_plan

PERIOD = 0.01


def _pushed(first, t, dy):
    """The plan's state at t with ball 1 moved dy [m] towards ball 0 (at the plan's velocity)."""
    state = first.reference_at(t)[0].copy()
    state[1, 2] -= dy
    return state


def test_a_start_inside_the_margin_is_planned_and_verified_with_the_margin_it_allows(three):
    scen, platform, first = three
    starts = _pushed(first, 0.6, 0.027)      # 23 mm between centres: 3 mm of the 5 mm margin left
    gap = np.linalg.norm(starts[1, [0, 2]] - starts[0, [0, 2]]) - 2 * platform.ball_radius
    margin = replan_margin(scen, platform, starts)
    assert margin == pytest.approx(gap - MARGIN_SLACK_M)
    assert margin < scen.plan.safety_margin
    goals = np.array([b.goal for b in scen.balls])
    sub = replan_scenario(scen, starts, goals, 0.9, margin)
    with pytest.raises(planner.PlanningError, match="infeasible boundary states"):
        planner.plan(replan_scenario(scen, starts, goals, 0.9), platform, period_s=PERIOD)
    res = planner.plan(sub, platform, period_s=PERIOD)
    check = verify_plan(sub, res, platform)
    assert check["ok"], check["worst"]
    assert check["continuous"]["min_separation_m"] >= 2 * platform.ball_radius + margin - 1e-6
    # the same plan does not pass at the scenario's margin: the relaxation is real
    assert not verify_plan(scen_with_start(scen, sub), res, platform)["ok"]
    tr = plan_and_verify(sub, platform, PERIOD, 0.6)
    assert tr.report["verified_safety_margin_m"] == pytest.approx(margin)


def scen_with_start(scen, sub):
    """``sub`` at the original scenario's safety margin."""
    return dataclasses.replace(sub, plan=dataclasses.replace(sub.plan, safety_margin=scen.plan.safety_margin))


def test_balls_already_touching_fail_fast(three):
    scen, platform, first = three
    starts = _pushed(first, 0.6, 0.032)      # 18 mm between centres
    with pytest.raises(ReplanInfeasible):
        replan_margin(scen, platform, starts)
    rp = Replanner(scen, platform, PERIOD, ReplanConfig(enabled=True))
    closing = _pushed(first, 0.6, 0.028)
    closing[1, 3] -= 0.3                      # 22 mm apart and closing at 0.3 m/s: ~2 mm apart at 0.7 s
    rec = rp.request(0.6, closing, first, "touching")
    rp.close()
    assert rec.outcome.startswith("failed: ") and rp.poll(0.7) is None
