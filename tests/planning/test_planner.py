"""The planner end to end on small problems (coarse knots so that each solve is fast)."""

import dataclasses
import json

import numpy as np
import pytest

from magman_drake.planning import geometry
from magman_drake.planning.planner import PlanningError, plan
from magman_drake.planning.report import PlanReport
from magman_drake.model.platform import Platform
from magman_drake.scenario import Circle, ScenarioError, parse_scenario

P = Platform()


def _scenario(**plan_kw):
    raw = {"balls": plan_kw.pop("balls", [{"start": [0.025, 0.0875], "goal": [0.1125, 0.0875]}]),
           "obstacles": plan_kw.pop("obstacles", []),
           "plan": {"horizon": 1.0, "cost": "force", "init": "straight", **plan_kw}}
    return parse_scenario(raw, "test.yaml")


def _check_trajectory(res, scen):
    tr = res.trajectory
    h = tr.t[1] - tr.t[0]
    Ad, Bd = P.discrete_double_integrator(h)
    coils = np.array(res.report.trajectory.coil_indices)
    assert tr.coils.shape == (len(coils), 2) and res.report.trajectory.num_coils == len(coils)
    for n in range(len(tr.t) - 1):
        for k in range(tr.num_balls):
            np.testing.assert_allclose(tr.x[n + 1, k], Ad @ tr.x[n, k] + Bd @ tr.u[n, k], atol=1e-10)
        np.testing.assert_allclose(tr.u[n], P.G(tr.positions()[n], coils) @ tr.v[n], atol=1e-5)
    assert tr.v.min() >= 0 and tr.v.max() <= 1
    np.testing.assert_allclose(tr.currents, P.activation_to_current(tr.v))
    np.testing.assert_allclose(tr.x[0], scen.start_states(), atol=1e-12)
    np.testing.assert_allclose(tr.x[-1], scen.goal_states(), atol=1e-12)
    json.dumps(res.trajectory.report)  # JSON-able


def _dense_positions(tr, per_step=20):
    """Exact arcs under the held force, sampled densely: (S, M, 2)."""
    s = np.linspace(0, 1, per_step, endpoint=False)
    h = np.diff(tr.t)[:, None, None, None]
    p = tr.positions()[:-1, None]
    v = tr.x[:-1, None][..., [1, 3]]
    a = tr.u[:, None] / P.m_eff
    tau = s[None, :, None, None] * h
    return (p + v * tau + 0.5 * a * tau ** 2).reshape(-1, tr.num_balls, 2)


def test_simple_plan_holds_every_constraint():
    scen = _scenario()
    res = plan(scen, P, period_s=0.04)
    _check_trajectory(res, scen)
    rep = res.report
    assert rep.outcome.success and rep.solve.solver.startswith("scp")
    # the plan file's report is the typed report's JSON form, and reads back into it
    assert PlanReport.from_dict(res.trajectory.report).to_dict() == res.trajectory.report
    for fam in ("dynamics", "force_model", "v_bounds", "plate", "separation", "clearance", "boundary"):
        assert fam in rep.solve.violations


def test_obstacle_and_separation_hold_in_continuous_time():
    obstacles = [{"circle": {"center": [0.07, 0.06], "radius": 0.008}}]
    balls = [{"start": [0.025, 0.075], "goal": [0.1125, 0.075]},
             {"start": [0.1125, 0.1], "goal": [0.025, 0.1]}]
    scen = _scenario(balls=balls, obstacles=obstacles, safety_margin=0.01)
    res = plan(scen, P, period_s=0.04)
    _check_trajectory(res, scen)
    pts = _dense_positions(res.trajectory)
    sep = np.linalg.norm(pts[:, 0] - pts[:, 1], axis=1).min()
    assert sep >= 2 * 0.01 + 0.01 - 1e-6
    circ = geometry.obstacle_circles(scen.obstacles)[0]
    assert circ.distance(pts).min() >= 0.01 + 0.01 - 1e-6
    assert res.report.trajectory.continuous["min_separation_m"] >= 0.03 - 1e-6


def test_goal_inside_an_obstacle_is_a_clear_error():
    # goal (112.5, 87.5) mm, circle of 5 mm at (112.5, 70) mm: 12.5 mm from its edge, r + margin = 15 mm
    with pytest.raises(ScenarioError, match=r"balls\[0\]\.goal: \[0\.1125, 0\.0875\] is 12\.5 mm from "
                                            r"obstacles\[0\], closer than r \+ safety margin = 15\.0 mm"):
        _scenario(obstacles=[{"circle": {"center": [0.1125, 0.07], "radius": 0.005}}])
    # a scenario made by the program, not loaded from a file, meets the planner's own check
    scen = dataclasses.replace(_scenario(), obstacles=[Circle(np.array([0.1125, 0.07]), 0.005)])
    with pytest.raises(PlanningError, match="goal is 12.5 mm from obstacle circle 0"):
        plan(scen, P, period_s=0.04)


def test_too_short_a_horizon_names_the_violated_family():
    scen = _scenario(horizon=0.12, solver_options={"max_iterations": 15})
    with pytest.raises(PlanningError) as e:
        plan(scen, P, period_s=0.02)
    msg = str(e.value)
    assert "\n" not in msg
    assert any(f in msg for f in ("force_model", "dynamics", "clearance", "separation", "plate"))
    assert e.value.report["success"] is False


def test_minimum_time_is_shorter_and_phase_two_is_feasible():
    scen = _scenario(horizon="min", cost="current", phase1_knots=12)
    res = plan(scen, P, period_s=0.02)
    _check_trajectory(res, scen)
    T = res.trajectory.duration
    assert T < 1.0  # a 1 s horizon is feasible (test_simple_plan_holds_every_constraint)
    assert res.report.min_time.phase1_horizon_s <= T + 1e-9
    assert T - res.report.min_time.phase1_horizon_s < 0.02 + 1e-9


def test_activation_limit_holds_and_binds():
    free = plan(_scenario(cost="force", horizon=1.5), P, period_s=0.04)
    assert free.trajectory.v.max() > 0.3  # the limit below is active
    res = plan(_scenario(cost="force", horizon=1.5, activation_limit=0.3), P, period_s=0.04)
    assert res.trajectory.v.max() <= 0.3 + 1e-9
    assert res.report.task.activation_limit == 0.3
    tr = res.trajectory
    coils = np.array(res.report.trajectory.coil_indices)
    for n in range(len(tr.t) - 1):
        np.testing.assert_allclose(tr.u[n], P.G(tr.positions()[n], coils) @ tr.v[n], atol=1e-5)
    assert res.report.solve.cost >= free.report.solve.cost - 1e-12  # a restriction cannot lower the cost


def test_per_knot_coil_sets_are_reported_over_the_union():
    res = plan(_scenario(coil_radius_m=0.04), P, period_s=0.04)
    tr = res.trajectory
    K = len(res.report.trajectory.coil_indices)
    assert tr.coils.shape == (K, 2) and tr.v.shape == (len(tr.t) - 1, K)
    assert res.knot_coils.shape == tr.v.shape
    assert np.all(tr.v[~res.knot_coils] == 0)
    assert res.report.trajectory.coils_per_knot.max < K  # sets differ between knots


def test_model_drag_plan_is_exact_and_checked_conservatively():
    from scipy.integrate import solve_ivp
    b = 0.05
    res = plan(_scenario(model_drag_n_s_per_m=b, obstacles=[{"circle": {"center": [0.07, 0.06], "radius": 0.008}}]),
               P, period_s=0.04)
    tr = res.trajectory
    h = tr.t[1] - tr.t[0]
    dense_min = np.inf
    c = np.array([0.07, 0.06])
    for n in range(len(tr.t) - 1):
        u = tr.u[n, 0]

        def f(t, x):
            return [x[1], (u[0] - b * x[1]) / P.m_eff, x[3], (u[1] - b * x[3]) / P.m_eff]

        sol = solve_ivp(f, (0, h), tr.x[n, 0], rtol=1e-11, atol=1e-14, dense_output=True)
        np.testing.assert_allclose(sol.y[:, -1], tr.x[n + 1, 0], atol=1e-9)
        s = sol.sol(np.linspace(0, h, 30))
        dense_min = min(dense_min, float(np.min(np.hypot(s[0] - c[0], s[2] - c[1])) - 0.008))
    cont = res.report.trajectory.continuous
    assert cont["min_clearance_m"] <= dense_min + 1e-12  # conservative
    assert cont["min_clearance_m"] >= 0.015 - 1e-6       # and still feasible
    assert cont["max_knot_defect_m"] < 1e-9


def test_four_balls_swap_with_continuous_separation():
    balls = [{"start": [0.025, 0.0875], "goal": [0.15, 0.0875]},
             {"start": [0.15, 0.0875], "goal": [0.025, 0.0875]},
             {"start": [0.0875, 0.025], "goal": [0.0875, 0.15]},
             {"start": [0.0875, 0.15], "goal": [0.0875, 0.025]}]
    scen = _scenario(balls=balls, safety_margin=0.01, horizon=1.6, init="rrt_star", rrt_iterations=3000)
    res = plan(scen, P, period_s=0.08)
    _check_trajectory(res, scen)
    pts = _dense_positions(res.trajectory, per_step=40)
    for i in range(4):
        for j in range(i):
            assert np.linalg.norm(pts[:, i] - pts[:, j], axis=1).min() >= 0.03 - 1e-6
    assert res.report.trajectory.continuous["min_separation_m"] >= 0.03 - 1e-6


def test_coarse_to_fine_matches_direct_fine_solve():
    from magman_drake.planning.planner import coarse_factor
    scen = _scenario()
    assert coarse_factor(51) == 5
    multi = plan(scen, P, period_s=0.02)
    assert multi.report.phases[0]["phase"] == "coarse"
    scen_direct = _scenario(solver_options={"multires": False})
    direct = plan(scen_direct, P, period_s=0.02)
    assert all(p["phase"] != "coarse" for p in direct.report.phases)
    _check_trajectory(multi, scen)
    assert multi.report.solve.cost == pytest.approx(direct.report.solve.cost, rel=0.01)


def test_refined_and_retimed_solutions_keep_exact_dynamics():
    from magman_drake.planning.nlp import NlpSolution
    from magman_drake.planning.planner import refine_solution
    from magman_drake.planning.scp import time_scale
    tr = plan(_scenario(), P, period_s=0.1).trajectory
    coils = np.array(tr.report["coil_indices"])
    sol = NlpSolution(x=tr.x, u=tr.u, v=tr.v, T=tr.t[-1], solver="", status="", success=True, iterations=0,
                      wall_time_s=0.0, cost=0.0, violations={})
    fine = refine_solution(P, sol, 4)
    Ad, Bd = P.discrete_double_integrator(tr.t[-1] / (fine.x.shape[0] - 1))
    np.testing.assert_allclose(fine.x[1:], fine.x[:-1] @ Ad.T + fine.u @ Bd.T, atol=1e-12)
    np.testing.assert_allclose(fine.x[::4], tr.x, atol=1e-12)
    # Re-timing T -> T/1.2: exact dynamics with u scaled by 1.44, and u = G(x) v still holds.
    x2, u2, v2 = time_scale(tr.x, tr.u, tr.v, tr.t[-1], tr.t[-1] / 1.2, v_max=10.0)
    Ad, Bd = P.discrete_double_integrator(tr.t[-1] / 1.2 / (len(tr.t) - 1))
    np.testing.assert_allclose(x2[1:], x2[:-1] @ Ad.T + u2 @ Bd.T, atol=1e-12)
    G = np.stack([P.G(x2[n][:, [0, 2]], coils) for n in range(len(tr.t) - 1)])
    np.testing.assert_allclose(u2, np.einsum("nmak,nk->nma", G, v2), atol=1e-5 * 1.44)


def _phase1_problem(scen, N1):
    from magman_drake.planning.nlp import NlpProblem
    cfg = scen.plan
    rb = P.ball_radius
    return NlpProblem(P, scen.start_states(), scen.goal_states(), N1, None, coils=np.arange(P.num_coils),
                      v_max=cfg.activation_limit, coil_radius_m=cfg.coil_radius_m, coil_margin_m=0.01,
                      separation_m=2 * rb + cfg.safety_margin, clearance_m=rb + cfg.safety_margin)


def test_multistart_never_longer_than_straight_and_each_start_feasible():
    import dataclasses
    from magman_drake.planning.nlp import Guess, evaluate, feasible
    from magman_drake.planning.initial_path import seed_states
    from magman_drake.planning.planner import detour_paths, min_time_multistart
    from magman_drake.planning.scp import minimum_time_scp
    scen = _scenario(horizon="min", cost="current", phase1_knots=12)
    s4, g4 = scen.start_states(), scen.goal_states()
    p1 = _phase1_problem(scen, 12)
    paths = detour_paths(s4[:, [0, 2]], g4[:, [0, 2]], detours=(("bump", 0.015), ("plateau", 0.0125)))
    assert [p[0] for p in paths][0] == "straight" and len(paths) == 5
    # Detours are perpendicular to the chord (x here): x unchanged, y off by up to the offset.
    np.testing.assert_allclose(paths[1][1][:, 0, 0], paths[2][1][:, 0, 0])
    assert abs(np.max(np.abs(paths[1][1][:, 0, 1] - 0.0875)) - 0.015) < 1e-4
    best, _, rows, sols = min_time_multistart(p1, paths, s4, g4, {}, 1.0)
    x0 = seed_states(None, s4, g4, P, 12, 1.0)
    alone, _ = minimum_time_scp(p1.with_coil_sets(x0), Guess(x=x0, T=1.0), {})
    assert alone.success and best.success
    assert best.T <= alone.T + 1e-12
    assert best.T == min(r["T_s"] for r in rows if r["success"])
    for row, sol in zip(rows, sols):
        assert row["success"] and row["T_s"] == sol.T
        viol = evaluate(dataclasses.replace(p1, ball_coils=sol.ball_coils), sol.x, sol.u, sol.v, sol.T)
        assert feasible(viol), (row["path"], viol)


def test_multistart_minimum_time_phase_two_is_feasible():
    scen = _scenario(horizon="min", cost="current", phase1_knots=12)
    res = plan(scen, P, period_s=0.02)
    _check_trajectory(res, scen)
    rows = res.report.min_time.min_time_starts
    assert rows[0]["path"] == "straight" and len(rows) > 1
    T1 = min(r["T_s"] for r in rows if r["T_s"] is not None)
    assert res.report.min_time.phase1_horizon_s == pytest.approx(T1)
    T = res.trajectory.duration
    assert T1 <= T + 1e-9 and T - T1 < 0.02 + 1e-9
    assert res.report.solve.violations["force_model"] <= 1e-5


def test_many_balls_among_obstacles_fall_back_to_the_straight_lines_when_rrt_finds_no_path(monkeypatch):
    from magman_drake.planning import geometry
    from magman_drake.planning import rrt
    from magman_drake.planning.initial_path import initial_path
    from magman_drake.scenario import PlanConfig

    def no_path(*a, **k):
        raise rrt.RrtError("no collision-free path within the budget")

    monkeypatch.setattr(rrt, "rrt_star_path", no_path)
    from magman_drake.scenario import Circle
    circles = geometry.obstacle_circles([Circle(np.array([0.09, 0.09]), 0.01)])
    starts = np.array([[0.0, 0.0], [0.175, 0.175]])
    goals = starts[::-1].copy()
    res, info = initial_path("t", Platform(), circles, starts, goals, PlanConfig(), PlanReport())
    assert info.planner == "straight" and res.path is None
