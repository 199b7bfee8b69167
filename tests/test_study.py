"""The tracking study: overshoot metric on hand-made logs, plan cache, a tiny study run."""

import numpy as np
import pytest

from magman_drake import study
from magman_drake.model.platform import Platform, PlatformParams
from magman_drake.trajectory import Trajectory, minimum_jerk


def _plan_positions():
    """A straight 1-ball plan along +x from 0 to 0.1 m (11 knots)."""
    q = np.zeros((11, 1, 2))
    q[:, 0, 0] = np.linspace(0.0, 0.1, 11)
    q[:, 0, 1] = 0.05
    return q


def test_overshoot_straight_move():
    q = _plan_positions()
    p = np.zeros((5, 1, 2))
    p[:, 0, 1] = 0.05
    p[:, 0, 0] = [0.0, 0.05, 0.103, 0.1015, 0.1]  # 3 mm past the goal, then back
    assert study.goal_overshoot(p, q) == pytest.approx(0.003)
    # sideways deviation and stopping short are not overshoot
    p[:, 0, 0] = [0.0, 0.05, 0.098, 0.099, 0.0995]
    p[2, 0, 1] = 0.06
    assert study.goal_overshoot(p, q) == 0.0


def test_overshoot_uses_final_approach_direction():
    # an L-shaped plan: +x from (0, 0) to (0.1, 0), then +y to (0.1, 0.1); the ball ends 2 mm beyond
    # the goal in y and 4 mm off in x (which is across the final approach, not overshoot)
    q = np.zeros((21, 1, 2))
    q[:11, 0, 0] = np.linspace(0, 0.1, 11)
    q[11:, 0, 0] = 0.1
    q[11:, 0, 1] = np.linspace(0.01, 0.1, 10)
    p = np.array([[[0.0, 0.0]], [[0.104, 0.102]], [[0.1, 0.1]]])
    assert study.goal_overshoot(p, q) == pytest.approx(0.002)


def test_overshoot_multi_ball_is_the_worst_ball_and_ignores_static_balls():
    q = np.concatenate([_plan_positions(), np.full((11, 1, 2), 0.15)], axis=1)  # ball 1 does not move
    p = np.zeros((3, 2, 2))
    p[:, 0] = [[0.0, 0.05], [0.1012, 0.05], [0.1, 0.05]]
    p[:, 1] = [[0.15, 0.15], [0.16, 0.15], [0.15, 0.15]]  # 10 mm off, but it never had a move to overshoot
    assert study.goal_overshoot(p, q) == pytest.approx(0.0012)


def test_success_definition():
    ok = {"collision": False, "final_error_m": 1e-3, "max_error_m": 4e-3}
    assert study.run_succeeded(ok)
    assert not study.run_succeeded({**ok, "collision": True})
    assert not study.run_succeeded({**ok, "final_error_m": 2.5e-3})
    assert not study.run_succeeded({**ok, "max_error_m": 6e-3})


def test_drag_detection_and_feedforward():
    pf = Platform(PlatformParams())
    traj = minimum_jerk(pf, np.array([[0.025, 0, 0.0875, 0]]), np.array([[0.1125, 0, 0.0875, 0]]), 1.0, 0.01)
    # minimum_jerk's feedforward reproduces the knot velocities on the drag-free double integrator
    assert not study.drag_honoured(traj, pf.m_eff, 0.02)
    b, mu = 0.02, 0.002
    ff = study.with_feedforward(traj, pf.ball_mass, b, mu)
    vel = 0.5 * (traj.x[:-1, 0, 1] + traj.x[1:, 0, 1])
    k = 50  # mid-move: |v| >> 1 mm/s, so the rolling term is fully on
    extra = ff.u[k, 0, 0] - traj.u[k, 0, 0]
    assert extra == pytest.approx(b * vel[k] + mu * pf.ball_mass * 9.81 * np.tanh(abs(vel[k]) / 1e-3), rel=1e-9)
    np.testing.assert_array_equal(ff.x, traj.x)
    # a trajectory that does obey m_eff xdd = u - b xd is recognised
    h = 0.01
    x = traj.x.copy()
    for n in range(len(traj.t) - 1):
        a = np.exp(-b * h / pf.m_eff)
        x[n + 1, 0, 1] = a * x[n, 0, 1] + (1 - a) * traj.u[n, 0, 0] / b
    damped = Trajectory(t=traj.t, x=x, u=traj.u)
    assert study.drag_honoured(damped, pf.m_eff, b)


def test_cache_returns_identical_plan(tmp_path, monkeypatch):
    scen = study.scenario_named("thesis_simple_force")
    params = scen.platform_params()
    t1, info1 = study.cached_plan(scen, {}, params, 0.01, tmp_path)
    assert info1["error"] is None and not info1["cached"]

    def boom(*a, **k):
        raise AssertionError("planner called although the plan is cached")

    monkeypatch.setattr("magman_drake.study.plan_cache.plan", boom)
    t2, info2 = study.cached_plan(scen, {}, params, 0.01, tmp_path)
    assert info2["cached"] and info2["key"] == info1["key"]
    for k in ("t", "x", "u", "v"):
        np.testing.assert_array_equal(getattr(t1, k), getattr(t2, k))
    # other settings are another key
    other = study.plan_key(scen, {"activation_limit": 0.7}, params, 0.01)
    assert other != info1["key"] and other.startswith("thesis_simple_force__")


def test_tiny_study(tmp_path):
    res = study.run_study(["thesis_simple_force"], ["baseline", "kalman"], 1, tmp_path)
    assert len(res.summary) == 4  # 2 fixes x (nominal, realistic)
    assert len(res.runs) == 4
    nom = study.summary_entry(res.summary, "thesis_simple_force", "baseline", "nominal")
    real = study.summary_entry(res.summary, "thesis_simple_force", "baseline", "realistic")
    assert nom["plan_error"] is None and nom["horizon_s"] == pytest.approx(1.0)
    # the realistic plant (weaker force model, drag, noise, latency) tracks worse than the nominal one
    assert 0 < nom["rms_mean_m"] < real["rms_mean_m"] < 0.02
    assert nom["max_error_m"] >= nom["rms_mean_m"]
    assert nom["collisions"] == 0 and real["collisions"] == 0
    # the nominal plant tracks the 87.5 mm move closely and ends at the goal
    assert nom["rms_mean_m"] < 2e-3 and nom["final_error_m"] < 1e-3 and nom["success_rate"] == 1.0
    text = study.write_outputs(res, tmp_path, tmp_path / "rows.json", plots=False)
    assert "thesis_simple_force" in text and "| baseline | realistic |" in text
    assert (tmp_path / "study.json").exists() and (tmp_path / "rows.json").exists()


def test_failed_plan_is_a_row(tmp_path, monkeypatch):
    from magman_drake.planning.planner import PlanningError

    def fail(*a, **k):
        raise PlanningError("thesis_simple_force: no feasible trajectory (test)")

    monkeypatch.setattr("magman_drake.study.plan_cache.plan", fail)
    res = study.run_study(["thesis_simple_force"], ["baseline"], 1, tmp_path, plants=("realistic",))
    (row,) = res.summary
    assert row["plan_error"].endswith("(test)") and row["runs"] == 0 and row["success_rate"] == 0.0
    assert "plan failed" in study.markdown_table(res.summary)


def test_crashed_run_is_a_failed_run_not_the_end_of_the_study(tmp_path, monkeypatch):
    real_simulate = study.simulate
    calls = []

    def sometimes(traj, cfg, *a, **k):
        calls.append(cfg)
        if len(calls) == 2:
            raise RuntimeError("solver blew up (test)\nsecond line")
        return real_simulate(traj, cfg, *a, **k)

    monkeypatch.setattr(study.runs, "simulate", sometimes)
    res = study.run_study(["thesis_simple_force"], ["baseline"], 2, tmp_path, plants=("realistic",))
    (row,) = res.summary
    assert row["runs"] == 2 and len(res.runs) == 1
    assert row["crashed"] == [{"seed": 1, "error": "RuntimeError: solver blew up (test)"}]
    assert row["success_rate"] == pytest.approx(0.5 * res.runs[0]["success"])
    assert "1 run(s) crashed" in study.format_row(row)


def test_bad_arguments():
    with pytest.raises(study.StudyError, match="unknown fix"):
        study.run_study(["thesis_simple_force"], ["nope"], 1, "/tmp/unused")
    with pytest.raises(study.StudyError, match="no such scenario"):
        study.run_study(["no_such_scenario"], ["baseline"], 1, "/tmp/unused")
    with pytest.raises(study.StudyError, match="seeds"):
        study.run_study(["thesis_simple_force"], ["baseline"], 0, "/tmp/unused")


def test_along_track_lead():
    # reference moving along +x at 0.1 m/s; the ball is 1 mm behind, then 2 mm ahead and 3 mm to the side
    xr = np.zeros((3, 1, 4))
    xr[:, 0, 0] = [0.0, 0.001, 0.002]
    xr[:, 0, 1] = 0.1
    x = xr.copy()
    x[0, 0, 0] -= 0.001
    x[1, 0, 0] += 0.002
    x[1, 0, 2] += 0.003
    assert study.along_track_lead(x, xr) == pytest.approx(0.002)
    x[1, 0, 0] -= 0.004  # now always behind
    assert study.along_track_lead(x, xr) == 0.0
    xr[:, 0, 1] = 0.0  # a resting reference has no direction: no lead
    assert study.along_track_lead(x, xr) == 0.0


def test_mpc_replay_matches_the_closed_loop_force(tmp_path):
    """The replayed MPC solve from the logged estimate gives the force the closed loop asked for."""
    import dataclasses

    from magman_drake.config import SystemConfig
    from magman_drake.diagram import build_closed_loop, run_closed_loop
    from magman_drake.control.tracker import MpcProblem

    pf = Platform(PlatformParams())
    cfg = SystemConfig()
    cfg = dataclasses.replace(cfg, tracker=dataclasses.replace(cfg.tracker, kind="mpc", mpc_horizon_steps=5))
    traj = minimum_jerk(pf, np.array([[0.025, 0, 0.0875, 0]]), np.array([[0.0625, 0, 0.0875, 0]]), 0.3, 0.01)
    log = run_closed_loop(build_closed_loop(cfg, pf, traj), 0.2)
    rep = study.mpc_replay_times(traj, log, pf, cfg)
    assert len(rep["cpu_s"]) == len(log["t"]) and min(rep["cpu_s"]) >= 0
    prob = MpcProblem(pf, 0.01, cfg.tracker, 5, neighbourhood_radius_m=cfg.allocator.neighbourhood_radius_m,
                      regularization=cfg.allocator.regularization)
    k = 10
    refs = [traj.reference_at(log["t"][k] + j * 0.01) for j in range(6)]
    f, _, _ = prob.solve(0, log["x_hat"][k, 0], np.array([r[0][0] for r in refs]),
                         np.array([r[1][0] for r in refs[:5]]))
    np.testing.assert_allclose(f, log["forces_desired"][k, 0], atol=1e-6)


def test_the_thesis_fix_plans_as_written_and_a_task_with_room_is_not_changed_by_the_defaults(tmp_path):
    res = study.run_study(["thesis_simple_force"], ["thesis", "baseline"], 1, tmp_path, plants=("realistic",))
    thesis, baseline = res.summary
    assert (thesis["fix"], baseline["fix"]) == ("thesis", "baseline")
    plans = sorted((tmp_path / "plans").glob("*.npz"))
    assert len(plans) == 2  # two cache keys (plan.headroom differs) ...
    from magman_drake.trajectory import Trajectory
    a, b = (Trajectory.load(str(p)) for p in plans)
    assert {a.report["headroom"]["mode"], b.report["headroom"]["mode"]} == {"off", "as asked"}
    np.testing.assert_array_equal(a.u, b.u)  # ... and the same plan: the 1 s horizon has room
    assert thesis["rms_mean_m"] == baseline["rms_mean_m"]
