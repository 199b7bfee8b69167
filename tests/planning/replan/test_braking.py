"""Braking (magman_drake.planning.replan.braking): a pair the active plan would drive together
brakes at once, at rest where it is measured, the other balls keeping their plan."""

import numpy as np

from magman_drake.config import ReplanConfig
from magman_drake.model.platform import Platform
from magman_drake.planning import planner
from magman_drake.planning.replan import Replanner
from magman_drake.planning.replan.braking import braking_plan
from magman_drake.scenario import load_scenario

PERIOD = 0.01
PUSH = "scenarios/push_three_balls.yaml"


def test_a_pair_the_plan_would_drive_together_brakes_at_once_the_others_keep_their_plan():
    scen = load_scenario(PUSH)
    platform = Platform(scen.platform_params())
    first = planner.plan(scen, platform, period_s=PERIOD).trajectory
    rp = Replanner(scen, platform, PERIOD, ReplanConfig(enabled=True))
    rp.close()
    t = 0.53

    def brake(states):
        return braking_plan(scen, platform, t, t + 0.1, states, first, rp.tracker_gain, PERIOD, rp._brake_n)

    state = first.reference_at(t)[0].copy()
    assert brake(state) is None                                  # on its plan: nothing to brake
    pushed = state.copy()
    pushed[1, 0] -= 0.005                                        # ball 1 pushed back 5 mm ...
    pushed[1, 1] = -0.15                                         # ... and moving back at 150 mm/s
    interim = brake(pushed)
    assert interim.report["braking"] == (0, 1) and interim.report["braking_since_s"] == t
    for i in (0, 1):                                             # at rest where they are measured
        np.testing.assert_allclose(interim.reference_at(0.8)[0][i], [pushed[i, 0], 0.0, pushed[i, 2], 0.0])
        np.testing.assert_allclose(interim.reference_at(0.8)[1][i], 0.0)
    np.testing.assert_allclose(interim.reference_at(0.8)[0][2], first.reference_at(0.8)[0][2])
