"""The plans the replanning tests start from, each planned once for the package's tests."""

import pytest

from magman_drake.model.platform import Platform
from magman_drake.planning import planner
from magman_drake.scenario import load_scenario

PERIOD = 0.01


@pytest.fixture(scope="package")
def simple():
    """simple.yaml: (scenario, platform, PlanResult)."""
    scen = load_scenario("scenarios/simple.yaml")
    platform = Platform(scen.platform_params())
    return scen, platform, planner.plan(scen, platform, period_s=PERIOD)


@pytest.fixture(scope="package")
def three():
    """three_balls.yaml: (scenario, platform, the plan's Trajectory)."""
    scen = load_scenario("scenarios/three_balls.yaml")
    platform = Platform(scen.platform_params())
    return scen, platform, planner.plan(scen, platform, period_s=PERIOD).trajectory
