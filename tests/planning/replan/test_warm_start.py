"""The warm start (magman_drake.planning.replan.warm): the rest of the active plan moved to the
new start is dynamically exact, ends on the old plan, and is verified in fewer SCP iterations
than a cold start."""

import numpy as np
import pytest

from magman_drake.config import ReplanConfig
from magman_drake.planning import planner
from magman_drake.planning.nlp import discrete_dynamics
from magman_drake.planning.replan import Replanner, replan_scenario, warm_start
from magman_drake.planning.replan.warm import WARM_SETTLE_S
from magman_drake.planning.verify import verify_plan

PERIOD = 0.01


def test_the_warm_start_is_verified_in_fewer_iterations_than_a_cold_start(three):
    scen, platform, first = three
    t, start_s = 0.5, 0.6
    state = first.reference_at(t)[0].copy()
    state[1, 2] -= 0.004                      # ball 1 pushed 4 mm towards ball 0 ...
    state[1, 3] -= 0.03                       # ... at 30 mm/s
    rp = Replanner(scen, platform, PERIOD, ReplanConfig(enabled=True))
    rec = rp.request(t, state, first, "pushed")
    rp.close()
    assert rec.start_s == pytest.approx(start_s)
    starts = state.copy()
    starts[:, 0] += starts[:, 1] * 0.1
    starts[:, 2] += starts[:, 3] * 0.1
    sub = replan_scenario(scen, starts, np.array([b.goal for b in scen.balls]), rec.horizon_s,
                          rec.safety_margin_m)
    n = int(round(rec.horizon_s / PERIOD)) + 1
    init = warm_start(first, start_s, starts, n, PERIOD, platform)
    np.testing.assert_allclose(init.x[0], starts)
    cold = planner.plan(sub, platform, period_s=PERIOD)
    warm = planner.plan(sub, platform, period_s=PERIOD, initial=init)
    for res in (cold, warm):
        assert verify_plan(sub, res, platform)["ok"]
        np.testing.assert_allclose(res.trajectory.x[0], starts, atol=1e-9)
    assert warm.report.task.init == "initial trajectory"
    warm_it, cold_it = warm.report.solve.iterations, cold.report.solve.iterations
    assert warm_it < cold_it, (warm_it, cold_it)


def test_the_exact_warm_start_follows_the_dynamics_and_ends_on_the_old_plan(three):
    """The warm start's states follow from its forces exactly (as the old plan's do), start
    at the measured states and end where the old plan ends, so that a large replan only
    repairs the knots that miss a constraint."""
    scen, platform, first = three
    start_s = 0.6
    starts = first.reference_at(start_s)[0].copy()
    starts[1, 2] -= 0.004
    starts[1, 3] -= 0.03
    n = int(round((first.duration - start_s + 0.3) / PERIOD)) + 1    # past the old plan's end
    init = warm_start(first, start_s, starts, n, PERIOD, platform)
    Ad, Bd = discrete_dynamics(platform, PERIOD)
    old_defect = np.max(np.abs(first.x[1:] - (first.x[:-1] @ Ad.T + first.u @ Bd.T)))
    defect = np.max(np.abs(init.x[1:] - (init.x[:-1] @ Ad.T + init.u @ Bd.T)))
    assert old_defect < 1e-9 and defect < 1e-9
    np.testing.assert_allclose(init.x[0], starts)
    np.testing.assert_allclose(init.x[-1], first.x[-1], atol=1e-12)
    assert init.report["repair"]
    k = min(int(np.ceil(WARM_SETTLE_S / PERIOD)) + 2, n - 1)             # the offset is gone by then
    np.testing.assert_allclose(init.x[k], first.reference_at(start_s + k * PERIOD)[0], atol=1e-9)
