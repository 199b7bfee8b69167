"""The replanning source and the replanner's decisions, with a stub planner.

The stub stands for the planner so that what is checked is the switching: the control
tick never waits for a plan (non-blocking), a blocking replanner switches exactly at the
planned start, a failed plan keeps the old one, and each trigger fires when its rule says.
"""

import dataclasses
import threading

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from magman_drake.control.replanning_source import ActivePlan, ReplanningTrajectorySource
from magman_drake.config import PlatformParams, ReplanConfig
from magman_drake.model.platform import Platform
from magman_drake.planning.replan import Replanner, closed_loop_start
from magman_drake.planning.replan.monitor import shifted_min_separation, tracking_error
from magman_drake.planning.replan.start import predicted_start
from magman_drake.trajectory import Trajectory

PERIOD = 0.01


def _line(x0, x1, t0=0.0, n=101, m=1):
    """Balls moving on straight lines from x0 to x1 [m] (per ball, along x) over 1 s."""
    t = t0 + np.arange(n) * PERIOD
    x = np.zeros((n, m, 4))
    for b in range(m):
        x[:, b, 0] = np.linspace(x0[b], x1[b], n)
        x[:, b, 1] = (x1[b] - x0[b]) / ((n - 1) * PERIOD)
        x[:, b, 2] = 0.05 * b
    return Trajectory(t, x, np.full((n - 1, m, 2), 0.001 * (1 + t0)))


@dataclasses.dataclass
class _Ball:
    start: object = None
    goal: object = None
    start_velocity: object = None
    goal_velocity: object = None


@dataclasses.dataclass
class _Plan:
    horizon: float = 1.0
    init: str = "rrt_star"
    safety_margin: float = 0.002
    activation_limit: float = 1.0
    headroom: bool = True
    time_limit_s: float = 600.0


@dataclasses.dataclass
class _Scenario:
    """The fields of a Scenario that the replanner reads and replaces."""

    balls: list
    obstacles: list
    plan: _Plan


def _scenario(m=1):
    return _Scenario([_Ball(goal=np.array([0.1, 0.05 * b])) for b in range(m)], [], _Plan())


PLATFORM = Platform(PlatformParams(ball_radius_m=0.005))
# The loops below hold the estimate still, off a moving plan: a ball that would be taken as
# held; what they check is the error trigger and the switching, so held balls are not looked for.
NO_HOLD = {"held_speed_mps": 0.0}


def _same(a, b) -> bool:
    """The context holds a copy of the plan: compare knots and values."""
    return np.array_equal(a.t, b.t) and np.array_equal(a.x, b.x) and np.array_equal(a.u, b.u)


def _loop(first, replanner, estimate):
    b = DiagramBuilder()
    src = b.AddSystem(ReplanningTrajectorySource(first, replanner, PERIOD))
    est = b.AddSystem(ConstantVectorSource(np.asarray(estimate, float).ravel()))
    b.Connect(est.get_output_port(), src.GetInputPort("estimated_states"))
    d = b.Build()
    sim = Simulator(d)
    return d, src, sim


def _outputs(d, src, sim):
    ctx = src.GetMyContextFromRoot(sim.get_context())
    return (src.GetOutputPort("reference_states").Eval(ctx).copy(),
            src.GetOutputPort("reference_forces").Eval(ctx).copy())


def test_the_tick_never_waits_for_the_planner():
    release, calls = threading.Event(), []
    new = _line([0.03], [0.1], t0=0.1)

    def slow_plan(scen, platform, period, start_s):
        calls.append(start_s)
        assert release.wait(60)
        return new

    rp = Replanner(_scenario(), PLATFORM, PERIOD, blocking=False, settings=ReplanConfig(lead_s=0.1, **NO_HOLD),
                   plan_fn=slow_plan)
    first = _line([0.0], [0.1])
    d, src, sim = _loop(first, rp, [0.02, 0.0, 0.0, 0.0])  # 20 mm off the plan at t = 0
    sim.AdvanceTo(0.5)  # would never return if a tick waited for the stalled planner
    assert calls == [pytest.approx(0.1)] and not release.is_set()
    ctx = src.GetMyContextFromRoot(sim.get_context())
    assert _same(src.active(ctx).trajectory, first) and src.active(ctx).switches == []
    x, u = _outputs(d, src, sim)
    np.testing.assert_allclose(x, first.reference_at(0.5)[0].ravel())
    release.set()
    rp._pending.future.result(timeout=60)
    sim.AdvanceTo(0.6)
    act = src.active(ctx)
    assert _same(act.trajectory, new) and act.switches[0][1].startswith("ball 0 is 20.0 mm off")
    assert act.switches[0][0] == pytest.approx(0.5)  # the first tick after the plan arrived (the tick at 0.5 s runs in the next AdvanceTo)
    x, u = _outputs(d, src, sim)
    np.testing.assert_allclose(x, new.reference_at(0.6)[0].ravel())
    np.testing.assert_allclose(u, new.reference_at(0.6)[1].ravel())
    rp.close()


def test_a_blocking_replanner_switches_at_the_planned_start():
    new = _line([0.03], [0.1], t0=0.1)
    rp = Replanner(_scenario(), PLATFORM, PERIOD, blocking=True, settings=ReplanConfig(lead_s=0.1, **NO_HOLD),
                   plan_fn=lambda s, p, per, start_s: new)
    d, src, sim = _loop(_line([0.0], [0.1]), rp, [0.02, 0.0, 0.0, 0.0])
    sim.AdvanceTo(0.3)
    act = src.active(src.GetMyContextFromRoot(sim.get_context()))
    assert _same(act.trajectory, new)
    assert act.switches[0][0] == pytest.approx(0.1)  # requested at 0, due at 0 + lead
    assert rp.records[0].outcome == "used" and rp.records[0].start_s == pytest.approx(0.1)
    rp.close()


def test_a_failed_plan_keeps_the_old_one():
    def fail(*_):
        raise ValueError("the new plan fails the independent check: separation")

    rp = Replanner(_scenario(), PLATFORM, PERIOD, blocking=True, settings=ReplanConfig(lead_s=0.05, min_interval_s=10,
                                                                                **NO_HOLD), plan_fn=fail)
    first = _line([0.0], [0.1])
    d, src, sim = _loop(first, rp, [0.02, 0.0, 0.0, 0.0])
    sim.AdvanceTo(0.3)
    assert _same(src.active(src.GetMyContextFromRoot(sim.get_context())).trajectory, first)
    assert len(rp.records) == 1 and rp.records[0].outcome.startswith("failed: the new plan fails")
    rp.close()


def test_the_request_starts_from_the_predicted_state_on_the_period_grid():
    seen = {}

    def capture(scen, platform, period, start_s):
        seen.update(scen=scen, start_s=start_s)
        return _line([0.0], [0.1], t0=start_s)

    scen = _scenario()
    rp = Replanner(scen, PLATFORM, PERIOD, blocking=True, settings=ReplanConfig(lead_s=0.045), plan_fn=capture)
    state = np.array([[0.02, 0.1, 0.01, -0.2]])
    rp.request(0.33, state, _line([0.0], [0.1]), "test")
    rp.poll(1.0)
    assert seen["start_s"] == pytest.approx(0.38)  # 0.33 + 5 periods (>= 45 ms)
    b = seen["scen"].balls[0]
    line = _line([0.0], [0.1])
    # the tracker's law rolled over the 5 periods: the 0.2 m/s off the plan along -y braked ...
    want = closed_loop_start(state, line, 0.33, 0.38, PLATFORM, rp.tracker_gain, PERIOD)[0]
    np.testing.assert_allclose(b.start, want[[0, 2]])
    np.testing.assert_allclose(b.start_velocity, want[[1, 3]])
    assert -0.2 < b.start_velocity[1] < 0.0 and b.start[1] < 0.01 - 0.0  # ... not stopped, still moving off
    # ... where with no feedback (zero gain) the plan's 1 mN feedforward alone would act
    coast = Replanner(scen, PLATFORM, PERIOD, blocking=True, settings=ReplanConfig(lead_s=0.045), plan_fn=capture,
                      tracker_gain=np.zeros((2, 4)))
    coast.request(0.33, state, line, "test")
    coast.poll(1.0)
    push = 0.5 * 0.001 / PLATFORM.m_eff * 0.05 ** 2
    np.testing.assert_allclose(seen["scen"].balls[0].start, [0.02 + 0.1 * 0.05 + push, 0.01 - 0.2 * 0.05 + push],
                               atol=1e-12)
    coast.close()
    np.testing.assert_allclose(b.goal, [0.1, 0.0])
    assert seen["scen"].plan.horizon == pytest.approx(max(0.6, 1.0 - 0.38))
    assert seen["scen"].plan.init == "straight"  # one ball and no obstacle
    rp.close()


def test_triggers():
    rp = Replanner(_scenario(2), PLATFORM, PERIOD, ReplanConfig(error_threshold_m=0.004))
    tr = _line([0.0, 0.1], [0.1, 0.0], m=2)  # ball 1 at y = 0.05: never close
    on_plan = np.concatenate([tr.reference_at(0.2)[0]])
    assert rp.trigger(0.2, on_plan, tr) is None
    off = on_plan.copy()
    off[1, 0] += 0.005
    assert rp.trigger(0.2, off, tr) == "ball 1 is 5.0 mm off its plan"
    # ball 1 measured 3.9 mm below its plan line, below the threshold, but shifted the rest of
    # the plan brings it within 2 r + margin = 12 mm of ball 0 (their lines cross at x = 0.05)
    close = on_plan.copy()
    close[1, 2] -= 0.0039
    tr2 = _line([0.0, 0.1], [0.1, 0.0], m=2)
    tr2.x[:, 1, 2] = 0.0145
    close = tr2.reference_at(0.2)[0].copy()
    close[1, 2] -= 0.0039
    d, pair = shifted_min_separation(close, tr2, 0.2)
    assert pair == (0, 1) and d == pytest.approx(0.0145 - 0.0039, abs=1e-9)
    assert rp.trigger(0.2, close, tr2) == "balls 0 and 1 would come 10.6 mm apart"
    rp.set_goal(0, [0.05, 0.05])
    assert rp.trigger(0.2, on_plan, tr).startswith("goal of ball 0 moved to [0.05, 0.05]")
    with pytest.raises(ValueError, match="ball 2 is not one of the 2 balls"):
        rp.set_goal(2, [0, 0])
    rp.close()


def test_helpers_closed_forms():
    s = np.array([[0.01, 0.2, 0.02, -0.1]])
    np.testing.assert_allclose(predicted_start(s, 0.05), [[0.02, 0.2, 0.015, -0.1]])
    tr = _line([0.0], [0.1])
    st = tr.reference_at(0.5)[0].copy()
    st[0, 0] += 0.003
    st[0, 2] += 0.004
    np.testing.assert_allclose(tracking_error(st, tr, 0.5), [0.005])
    assert ActivePlan(tr).switches == []


def test_a_ball_that_does_not_follow_is_planned_at_rest_as_an_obstacle_then_tried_again():
    seen = {}  # start time -> the scenario planned

    def capture(scen, platform, period, start_s):
        seen[round(start_s, 6)] = scen
        tr = _line([0.0] * len(scen.balls), [0.1] * len(scen.balls), t0=start_s, m=len(scen.balls))
        tr.x[:, :, 2] = [b.start[1] for b in scen.balls]  # each in its own lane
        return tr

    rp = Replanner(_scenario(2), PLATFORM, PERIOD, blocking=True, plan_fn=capture,
                   settings=ReplanConfig(lead_s=0.1, min_interval_s=10.0, held_speed_mps=0.02, held_retry_s=0.3))
    tr = _line([0.0, 0.0], [0.1, 0.1], m=2)            # both planned along x at 0.1 m/s
    est = tr.reference_at(0.2)[0].copy()
    est[0, 0] -= 0.005                                   # ball 0 5 mm behind its plan ...
    est[0, 1] = 0.015                                    # ... at 15 mm/s (< 20 mm/s): held
    assert rp.trigger(0.2, est, tr) == "ball 0 is 5.0 mm off its plan"
    moving = est.copy()
    moving[0, 1] = 0.05                                  # 5 mm behind at 50 mm/s: pushed, not held
    assert rp.held_event(0.2, moving, tr) is None and rp.held == {}
    rp.request(0.2, moving, tr, "ball 0 is 5.0 mm off its plan")   # a plan for the old picture ...
    rp.consider(0.21, est, ActivePlan(tr))               # ... is dropped at once (min_interval 10 s),
    # ball 0 still measured where it was: 6 mm behind the plan by then
    first, held = rp.records
    assert first.outcome == "superseded: ball 0 does not follow its plan (6.0 mm off, 15 mm/s): held"
    assert held.held == (0,) and rp.held == {0: pytest.approx(0.21)}
    stop = rp.poll(0.22)                                  # at once: ball 0 at rest where measured,
    np.testing.assert_allclose(stop.x[:, 0], np.broadcast_to([est[0, 0], 0.0, est[0, 2], 0.0], (len(stop.t), 4)))
    assert np.allclose(stop.u[:, 0], 0.0)
    np.testing.assert_allclose(stop.x[:, 1], tr.x[:, 1])  # ball 1 kept to its plan until the new one
    assert stop.report["replan_reason"].endswith("(at rest until the plan around it)")
    assert rp.poll(0.23) is None                          # the plan around it starts at its start time
    new = rp.poll(held.start_s)
    scen = seen[round(held.start_s, 6)]
    assert len(scen.balls) == 1 and np.allclose(scen.balls[0].goal, [0.1, 0.05])   # ball 1 only ...
    (obstacle,) = scen.obstacles                          # ... around ball 0 where it was measured
    np.testing.assert_allclose(obstacle.center, [est[0, 0], est[0, 2]])
    assert obstacle.radius == pytest.approx(PLATFORM.ball_radius)
    assert new.num_balls == 2 and np.allclose(new.u[:, 0], 0.0)
    np.testing.assert_allclose(new.x[:, 0], np.broadcast_to([est[0, 0], 0.0, est[0, 2], 0.0], (len(new.t), 4)))
    at_rest = new.reference_at(0.4)[0].copy()
    assert rp.held_event(0.4, at_rest, new) is None      # not due yet: 0.19 s held
    reason = rp.held_event(0.51, at_rest, new)           # 0.3 s after: planned to its goal again
    assert reason == "ball 0 held for a while: planned to its goal again" and rp.held == {}
    retry = rp.request(0.51, at_rest, new, reason)
    assert retry.held == () and retry.resumed == (0,)
    assert rp.poll(retry.start_s).num_balls == 2
    assert len(seen[round(retry.start_s, 6)].balls) == 2 and not seen[round(retry.start_s, 6)].obstacles
    rp.close()


def test_a_failed_retry_keeps_the_ball_held():
    def fail(*_):
        raise ValueError("the new plan fails the independent check: separation")

    rp = Replanner(_scenario(1), PLATFORM, PERIOD, blocking=True, plan_fn=fail,
                   settings=ReplanConfig(lead_s=0.1, held_retry_s=0.3))
    rp.held = {0: 0.0}
    rest = np.array([[0.02, 0.0, 0.0, 0.0]])
    plan = _line([0.02], [0.02])                          # at rest
    assert rp.held_event(0.3, rest, plan) == "ball 0 held for a while: planned to its goal again"
    rec = rp.request(0.3, rest, plan, "retry")
    assert rp.poll(rec.start_s) is None and rec.outcome.startswith("failed: ")
    assert rp.held == {0: pytest.approx(0.4)}            # tried again 0.3 s after the failure
    rp.close()
