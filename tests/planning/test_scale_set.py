"""The scale set: what it covers, and its quick part planned, verified and converged."""

import pytest

from magman_drake.planning import planner
from magman_drake.planning.scenario_family import QUICK_SCALE_SET, SCALE_SET
from magman_drake.planning.verify import verify_plan
from magman_drake.scenario import parse_scenario


def test_the_scale_set_covers_sizes_costs_obstacles_platforms_and_dense_scenes():
    assert len(SCALE_SET) >= 16 and len({c.name for c in SCALE_SET}) == len(SCALE_SET)
    assert {c.cost for c in SCALE_SET} == {"force", "current"}
    assert {c.coils for c in SCALE_SET} == {8, 12, 16}
    assert any(c.obstacles for c in SCALE_SET) and any(not c.obstacles for c in SCALE_SET)
    assert min(c.balls for c in SCALE_SET) == 1 and max(c.balls for c in SCALE_SET) == 16
    assert sum(c.dense for c in SCALE_SET) >= 2
    assert max(c.balls for c in SCALE_SET if c.cost == "current") >= 12
    assert set(QUICK_SCALE_SET) <= set(SCALE_SET)
    for c in SCALE_SET:
        raw = c.scenario_dict()
        assert raw["plan"]["cost"] == c.cost and len(raw["balls"]) == c.balls
        assert raw["plan"]["time_limit_s"] == c.time_limit_s and raw["plan"]["rrt_iterations"] > 0


@pytest.mark.parametrize("case", QUICK_SCALE_SET, ids=lambda c: c.name)
def test_quick_scale_set_plans_verified_and_converged(case):
    scen = parse_scenario(case.scenario_dict(), f"<{case.name}>")
    res = planner.plan(scen)
    assert verify_plan(scen, res)["ok"]
    assert not res.report.outcome.time_limit_reached and res.report.solve.stop == "converged"
    opt = res.report.optimality
    assert abs(opt.predicted_decrease) < 0.01
    if case.cost == "current":   # at its own trajectory's minimum-current allocation (within 1 %)
        assert 0.0 <= opt.allocation_gap < 0.01
