"""plan.headroom: minimum time keeps half the force, a tight fixed horizon is stretched so the
same path needs at most half of it, and a horizon with room is planned exactly as asked."""

import dataclasses
import math

import numpy as np
import pytest

from magman_drake.model.platform import Platform
from magman_drake.planning import headroom
from magman_drake.planning.planner import plan
from magman_drake.planning.verify import verify_plan
from magman_drake.scenario import parse_scenario
from magman_drake.trajectory import Trajectory

P = Platform()
PERIOD = 0.02


def _scenario(**plan_kw):
    raw = {"balls": [{"start": [0.025, 0.0875], "goal": [0.1125, 0.0875]}],
           "plan": {"horizon": 1.0, "cost": "force", "init": "straight", **plan_kw}}
    return parse_scenario(raw, "test.yaml")


def _lp_free_utilisation(r, u, radius=headroom.ALLOCATOR_RADIUS_M):
    """|u| over the largest force along u/|u| with 0 <= v <= 1, without a solver: the
    extreme point of the zonotope {G v} along a direction d is v_k = 1 where g_k . d > 0; the
    largest force exactly along u is found by bisection on the support in the directions
    rotated towards u's perpendicular until the perpendicular component vanishes."""
    G = P.G(r[None], P.coils_near(r[None], radius)).reshape(2, -1)
    uh = u / np.linalg.norm(u)
    perp = np.array([-uh[1], uh[0]])

    def extreme(theta):
        d = math.cos(theta) * uh + math.sin(theta) * perp
        return G @ (G.T @ d > 0).astype(float)

    lo, hi = -math.pi / 2 + 1e-9, math.pi / 2 - 1e-9
    for _ in range(200):  # the extreme point's perpendicular part grows with theta
        mid = 0.5 * (lo + hi)
        if extreme(mid) @ perp > 0:
            hi = mid
        else:
            lo = mid
    a, b = extreme(lo), extreme(hi)
    pa, pb = a @ perp, b @ perp
    w = 0.0 if abs(pb - pa) < 1e-15 else pa / (pa - pb)  # the boundary point between them on the ray
    s = (a + w * (b - a)) @ uh
    return np.linalg.norm(u) / s


def test_utilisation_is_the_share_of_the_largest_force_in_that_direction():
    rng = np.random.default_rng(3)
    r = np.array([[0.05, 0.08], [0.0875, 0.0875], [0.031, 0.12]])
    x = np.zeros((4, 3, 4))
    x[:, :, 0], x[:, :, 2] = r[:, 0], r[:, 1]
    u = rng.normal(size=(3, 3, 2)) * 0.01
    tr = Trajectory(t=np.arange(4) * 0.01, x=x, u=u)
    got = headroom.force_utilisation(P, tr)  # knots 0 and 2
    assert got.shape == (2, 3)
    for i, k in enumerate((0, 2)):
        for b in range(3):
            assert got[i, b] == pytest.approx(_lp_free_utilisation(r[b], u[k, b]), rel=1e-6)


def test_stretched_horizon_brings_the_peak_to_the_limit():
    util = np.array([[0.3], [0.9], [1.0], [0.95]])  # one ball, four samples
    T2 = headroom.stretched_horizon(1.5, util, 0.01)
    assert T2 == pytest.approx(math.ceil(100 * 1.5 * math.sqrt(1 / headroom.LIMIT)) / 100)
    assert 1.0 * (1.5 / T2) ** 2 <= headroom.LIMIT  # forces along a path scale with 1/T^2
    assert headroom.is_tight(util) and not headroom.is_tight(np.array([[0.9], [0.3], [0.2]]))


def test_one_ball_at_the_limit_makes_the_task_tight():
    nan = np.nan
    util = np.array([[0.9, 0.1, 0.2], [0.95, 0.2, nan], [0.8, 0.1, nan], [0.3, 0.2, 0.1]])  # (S, M)
    assert headroom.share_above_tight(util) == pytest.approx(0.75)  # ball 0: 3 of its 4 samples
    assert float(np.nanmean(util > 0.7)) < 0.5  # pooled over the balls it would not count
    assert headroom.is_tight(util)
    assert headroom.share_above_tight(np.full((3, 2), nan)) == 0.0  # no force at all


@pytest.fixture(scope="module")
def tight():
    """The 87.5 mm move in 0.76 s (its minimum time is 0.69 s): tight for the coils."""
    return _scenario(horizon=0.76)


def test_a_tight_horizon_is_stretched_and_verified(tight):
    res = plan(tight, P, period_s=PERIOD)
    rep = res.report.headroom.to_dict()
    assert rep["mode"].startswith("stretched") and rep["share_above_tight"] > headroom.TIGHT_SHARE
    T = res.trajectory.duration
    assert T == pytest.approx(rep["planned_horizon_s"]) and T > 0.76 * 1.1
    assert res.trajectory.v.max() <= headroom.LIMIT + 1e-9
    assert res.report.task.activation_limit == headroom.LIMIT
    check = verify_plan(tight, res, P)
    assert check["ok"], check["worst"]
    # the stretched plan itself has room: its forces use at most about LIMIT of the coils' force
    assert np.max(headroom.force_utilisation(P, res.trajectory)) <= headroom.LIMIT + 1e-3


def test_headroom_off_plans_the_horizon_as_written(tight):
    raw = dataclasses.replace(tight, plan=dataclasses.replace(tight.plan, headroom=False))
    res = plan(raw, P, period_s=PERIOD)
    assert res.trajectory.duration == pytest.approx(0.76)
    assert res.report.headroom.mode == "off"
    assert res.trajectory.v.max() > headroom.LIMIT  # what the stretch avoided


def test_a_horizon_with_room_is_planned_as_asked():
    scen = _scenario(horizon=1.2)
    res = plan(scen, P, period_s=PERIOD)
    assert res.report.headroom.mode == "as asked"
    assert res.trajectory.duration == pytest.approx(1.2)
    same = plan(dataclasses.replace(scen, plan=dataclasses.replace(scen.plan, headroom=False)), P, period_s=PERIOD)
    np.testing.assert_array_equal(res.trajectory.u, same.trajectory.u)


def test_minimum_time_keeps_half_the_force_and_off_gives_the_raw_time():
    scen = _scenario(horizon="min", cost="current", phase1_knots=12)
    kept = plan(scen, P, period_s=PERIOD)
    raw = plan(dataclasses.replace(scen, plan=dataclasses.replace(scen.plan, headroom=False)), P, period_s=PERIOD)
    assert kept.report.headroom.to_dict() == {"mode": "minimum time", "activation_limit": headroom.LIMIT}
    assert kept.trajectory.v.max() <= headroom.LIMIT + 1e-9
    assert raw.trajectory.v.max() > 0.9
    # half the force on the same path: at least sqrt(2) times longer, by the 1/T^2 scaling
    ratio = kept.trajectory.duration / raw.trajectory.duration
    assert math.sqrt(1 / 0.5) * 0.9 < ratio < math.sqrt(1 / 0.5) * 1.15, ratio
    assert verify_plan(scen, kept, P)["ok"]


def test_a_lower_activation_limit_is_the_users_own_reserve(tight):
    scen = _scenario(horizon="min", cost="current", phase1_knots=12, activation_limit=0.8)
    assert not headroom.applies(scen.plan)
    assert headroom.for_minimum_time(scen) is scen


def test_a_failed_stretched_plan_is_solved_again_from_the_first_plan_re_timed(tight, monkeypatch):
    from magman_drake.planning import planner
    from magman_drake.planning.report import PlanningError

    real = planner._plan_once
    calls = []

    def once(scenario, platform, period_s, rrt_path_out, initial, t_start):
        calls.append((scenario.plan.horizon, initial is not None))
        if scenario.plan.horizon != tight.plan.horizon and initial is None:
            raise PlanningError("stretched: no feasible trajectory (test)", {"success": False})
        return real(scenario, platform, period_s, rrt_path_out, initial, t_start)

    monkeypatch.setattr(planner, "_plan_once", once)
    res = plan(tight, P, period_s=PERIOD)
    assert [c[1] for c in calls] == [False, False, True]
    assert res.report.headroom.mode == "stretched, from the first plan re-timed"
    assert res.trajectory.v.max() <= headroom.LIMIT + 1e-9
    assert verify_plan(tight, res, P)["ok"]


def test_the_re_timed_guess_keeps_the_path_and_scales_the_forces(tight):
    first = plan(dataclasses.replace(tight, plan=dataclasses.replace(tight.plan, headroom=False)), P,
                 period_s=PERIOD).trajectory
    T2 = 1.0
    g = headroom.stretched_guess(first, T2, PERIOD)
    assert g.t[-1] == pytest.approx(T2) and g.x.shape[0] == round(T2 / PERIOD) + 1
    np.testing.assert_allclose(g.x[0], first.x[0], atol=1e-12)
    np.testing.assert_allclose(g.x[-1], first.x[-1], atol=1e-12)
    c = first.duration / T2
    np.testing.assert_allclose(np.abs(g.u).max(), c * c * np.abs(first.u).max(), rtol=0.05)
    assert g.v.max() <= headroom.LIMIT


def test_minimum_time_phase_two_that_fails_is_tried_again_on_a_longer_horizon(monkeypatch):
    from magman_drake.planning import planner
    from magman_drake.planning.report import PlanningError

    real = planner.solve_fixed_horizon
    horizons = []

    def rounds(task, N, T, guess, from_coarse):
        horizons.append(T)
        if len(horizons) == 1:
            task.report.outcome.error = "phase 2 (test)"
            raise PlanningError("phase 2: no feasible trajectory (test)", {"success": False})
        return real(task, N, T, guess, from_coarse)

    monkeypatch.setattr(planner, "solve_fixed_horizon", rounds)
    scen = _scenario(horizon="min", cost="current", phase1_knots=12)
    res = plan(scen, P, period_s=PERIOD)
    T1 = res.report.min_time.phase1_horizon_s
    assert len(horizons) == 2 and horizons[1] > horizons[0]
    assert horizons[1] == pytest.approx(max(horizons[0] + PERIOD, math.ceil(T1 * 1.02 / PERIOD - 1e-9) * PERIOD))
    assert res.trajectory.duration == pytest.approx(horizons[1])
    assert "error" not in res.report.to_dict() and res.report.outcome.success
    assert verify_plan(scen, res, P)["ok"]
