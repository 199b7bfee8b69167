"""`magman live`: a goal moved on the page replans from the measured state and the ball gets there.

The session is driven as the page drives it: the sliders set through Meshcat's own API, then the
button's action (LiveSession.move_goal with the sliders' values, what poll_page does on a click).
"""

import numpy as np

from magman_drake.config import load_system_config
from magman_drake.live import BALL, GOAL_X, GOAL_Y, MOVE, STOP, LiveSession
from magman_drake.model.platform import Platform
from magman_drake.planning import planner
from magman_drake.scenario import load_scenario
from magman_drake.visualization import make_meshcat


def test_a_goal_moved_on_the_page_is_reached():
    scenario = load_scenario("scenarios/simple.yaml")
    config = load_system_config("systems/simulation_replan.yaml")
    platform = Platform(scenario.platform_params(config.platform))
    traj = planner.plan(scenario, platform, period_s=config.control_period_s).trajectory
    meshcat = make_meshcat()
    session = LiveSession(scenario, config, platform, traj, meshcat=meshcat, realtime_rate=0.0)
    assert set(meshcat.GetSliderNames()) >= {BALL, GOAL_X, GOAL_Y}
    assert set(meshcat.GetButtonNames()) >= {MOVE, STOP}
    session.step(0.5)
    assert session.replanner.records == []  # on its plan: nothing to replan
    meshcat.SetSliderValue(GOAL_X, 0.075)
    meshcat.SetSliderValue(GOAL_Y, 0.125)
    session.move_goal(round(meshcat.GetSliderValue(BALL)), [meshcat.GetSliderValue(GOAL_X),
                                                           meshcat.GetSliderValue(GOAL_Y)])
    for _ in range(40):
        session.step(0.05)
    rec = session.replanner.records
    assert rec and rec[0].reason.startswith("goal of ball 0 moved to [0.075, 0.125]") and rec[0].outcome == "used"
    assert session.poll_page()  # Stop was not pressed
    session.replanner.close()
    np.testing.assert_array_less(session.final_errors_m(), 2e-3)
