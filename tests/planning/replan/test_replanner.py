"""Replanning with the real planner: a new plan starts at the state the balls will be in,
ends at the goals, and passes the same independent check as any plan."""

import functools

import numpy as np
import pytest

from magman_drake.config import ReplanConfig, TrackerConfig
from magman_drake.control.tracker import lqr_gain
from magman_drake.model.platform import Platform
from magman_drake.planning import planner
from magman_drake.planning.coarse_replan import COARSE_KNOT_FACTOR, coarse_factor_for, coarse_guess
from magman_drake.planning.nlp import Guess
from magman_drake.planning.replan import (Replanner, braking_force, braking_horizon, directed_force,
                                          plan_and_verify, planned_start, replan_scenario)
from magman_drake.planning.verify import verify_plan
from magman_drake.scenario import load_scenario

PERIOD = 0.01


@pytest.fixture(scope="module")
def simple():
    scen = load_scenario("scenarios/simple.yaml")
    platform = Platform(scen.platform_params())
    return scen, platform, planner.plan(scen, platform, period_s=PERIOD)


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


def test_coarse_grid_and_guess():
    assert coarse_factor_for(61, 3) == 3          # 60 intervals: 20 coarse ones
    assert coarse_factor_for(62, 3) is None       # 61 intervals do not divide
    assert coarse_factor_for(16, 3) is None       # 5 coarse intervals: too few
    assert coarse_factor_for(61, 1) is None
    x = np.arange(7 * 1 * 4, dtype=float).reshape(7, 1, 4)
    u = np.arange(6 * 2, dtype=float).reshape(6, 1, 2)
    v = np.arange(6 * 3, dtype=float).reshape(6, 3)
    g = coarse_guess(Guess(x=x, u=u, v=v, T=0.06), 3)
    np.testing.assert_array_equal(g.x, x[[0, 3, 6]])
    np.testing.assert_allclose(g.u, [u[:3].mean(axis=0), u[3:].mean(axis=0)])
    np.testing.assert_allclose(g.v, [v[:3].mean(axis=0), v[3:].mean(axis=0)])
    assert g.T == 0.06


def test_the_coarse_replan_is_exact_on_the_control_grid_and_costs_near_the_ordinary_one(simple):
    """The default (coarse) warm replan against the ordinary one (coarse_factor=1) on the same
    request and horizon: both verified, the same start and goal; the coarse one holds the
    dynamics and the force model exactly on every 10 ms knot, and costs at most 15 % more."""
    scen, platform, first = simple
    t = 0.3
    state = first.trajectory.reference_at(t)[0].copy()
    state[0, 2] += 0.006
    state[0, 3] += 0.04
    out = {}
    for factor in (COARSE_KNOT_FACTOR, 1):
        fn = functools.partial(plan_and_verify, coarse_factor=factor)
        rp = Replanner(scen, platform, PERIOD, ReplanConfig(enabled=True), blocking=True, plan_fn=fn)
        record = rp.request(t, state, first.trajectory, "pushed")
        out[factor] = rp.poll(record.start_s), record
        rp.close()
        assert record.outcome == "used", record.outcome
    (fast, rec), (ordinary, rec1) = out[COARSE_KNOT_FACTOR], out[1]
    assert "coarse x3" in fast.report["init"]
    assert fast.report["verified_safety_margin_m"] == pytest.approx(rec.safety_margin_m)
    assert rec.horizon_s == pytest.approx(rec1.horizon_s)
    assert fast.t.shape == ordinary.t.shape and np.all(np.diff(fast.t) == pytest.approx(PERIOD))
    np.testing.assert_allclose(fast.x[0], ordinary.x[0], atol=1e-12)   # the predicted start
    np.testing.assert_allclose(fast.x[-1], ordinary.x[-1], atol=1e-7)  # at rest at the goal
    Ad, Bd = platform.discrete_double_integrator(PERIOD)
    np.testing.assert_allclose(fast.x[1:, 0], fast.x[:-1, 0] @ Ad.T + fast.u[:, 0] @ Bd.T, atol=1e-9)
    G = platform.G(fast.x[:-1, 0][:, [0, 2]], np.asarray(fast.report["coil_indices"]))  # (N-1, 2, K')
    np.testing.assert_allclose(np.einsum("nak,nk->na", G, fast.v), fast.u[:, 0], atol=1e-5)
    assert np.all(fast.v >= -1e-9) and np.all(fast.v <= 1 + 1e-9)
    assert ordinary.report["cost"] <= fast.report["cost"] <= 1.15 * ordinary.report["cost"]


def test_reallocation_of_a_single_bad_knot():
    """polish.reallocate with one knot short of its force (the coarse replan's window repair
    met it: it built a 2-knot problem and raised)."""
    from magman_drake.planning.nlp import NlpProblem
    from magman_drake.planning.polish import reallocate
    from magman_drake.trajectory import minimum_jerk
    P = Platform()
    start, goal = np.array([[0.025, 0.0, 0.0875, 0.0]]), np.array([[0.1125, 0.0, 0.0875, 0.0]])
    x = minimum_jerk(P, start, goal, 1.0, 0.1).x
    pb = NlpProblem(P, start, goal, 11, 1.0, cost="current", coil_radius_m=0.04, coil_margin_m=0.01).with_coil_sets(x)
    u = np.zeros((10, 1, 2))
    u[4] = 5e-3                     # only knot 4 asks for a force the zero activations do not give
    v = reallocate(pb, x, u, np.zeros((10, pb.K)))
    G = P.G(x[4][:, [0, 2]], pb.coils)
    np.testing.assert_allclose(np.einsum("mak,k->ma", G, v[4]), u[4], atol=1e-8)
    assert not np.any(v[np.arange(10) != 4])
