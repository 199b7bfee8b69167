"""The force-set planner (DEPMan, AcouMan): the SCP against closed forms, plans checked by
recomputations independent of the planner, the force disc's refusal and reproducibility."""

import re

import numpy as np
import pytest

from magman_drake.model.acouman import AcouMan, AcouManParams
from magman_drake.model.acouman_platform import AcouManPlatform
from magman_drake.model.depman import DepMan, DepManParams
from magman_drake.model.depman_platform import DepManPlatform
from magman_drake.planning.force_set import ForceSetTask, plan_force_set, solve_force_set
from magman_drake.planning.force_set_task import ForceSetTaskError
from magman_drake.planning.force_set_verify import verify_force_set_plan
from magman_drake.planning.report import ForceSetInfeasible
from magman_drake.trajectory import Trajectory

MU = 5.4426e5            # DEPMan's mobility [m/(N s)] (platforms.md 2.4)
DRAG, GAIN = 1.9286, 4347.8   # AcouMan's x'' = -DRAG x' + GAIN F (platforms.md 3.5)


@pytest.fixture(scope="module")
def dep():
    return DepManPlatform()


@pytest.fixture(scope="module")
def acou():
    return AcouManPlatform()


def dep_swap_task(dep, init="straight", margin=50e-6):
    """Three particles swapping round an obstacle circle: 0 and 1 trade places across it, 2
    crosses it from below to above."""
    starts = [[0.35e-3, 0.75e-3], [1.15e-3, 0.75e-3], [0.75e-3, 0.35e-3]]
    goals = [[1.15e-3, 0.75e-3], [0.35e-3, 0.75e-3], [0.75e-3, 1.15e-3]]
    return ForceSetTask.from_positions(dep, starts, goals, 4.0, circles=[[0.75e-3, 0.75e-3, 0.15e-3]],
                                       safety_margin_m=margin, init=init, rrt_iterations=2000)


def dense_positions_first_order(r, per_step=50):
    """Positions along the straight steps of a first-order plan (N, M, 2) -> (S, M, 2)."""
    s = np.linspace(0.0, 1.0, per_step, endpoint=False)[:, None, None]
    return np.concatenate([r[n] + s * (r[n + 1] - r[n]) for n in range(len(r) - 1)] + [r[-1:]])


def dense_positions_damped(traj, per_step=40):
    """Positions of a second-order plan between its knots from the closed-form solution of
    x'' = -d x' + g F under the held force (S, M, 2)."""
    out = []
    x, u, t = traj.x, traj.u, traj.t
    for n in range(len(t) - 1):
        s = np.linspace(0.0, t[n + 1] - t[n], per_step, endpoint=False)[:, None, None]
        p, v = x[n][:, [0, 2]], x[n][:, [1, 3]]
        e = np.exp(-DRAG * s)
        out.append(p + v * (1 - e) / DRAG + GAIN * u[n] * (s / DRAG - (1 - e) / DRAG ** 2))
    return np.concatenate(out + [x[-1:, :, [0, 2]]])


def test_one_particle_force_is_the_closed_form_constant(dep):
    # first order, fixed ends, min sum |u|^2: u = (goal - start) / (mu T) at every knot
    start, goal, T = np.array([0.4e-3, 0.5e-3]), np.array([0.95e-3, 0.8e-3]), 2.0
    task = ForceSetTask.from_positions(dep, [start], [goal], T, safety_margin_m=10e-6, init="straight")
    sol = solve_force_set(task)
    expected = (goal - start) / (MU * T)          # 0.576 nN: inside the 0.9 nN disc
    assert np.linalg.norm(expected) < 0.9e-9
    assert sol.u.shape == (task.num_knots - 1, 1, 2)
    assert np.allclose(sol.u, expected, rtol=0, atol=1e-6 * np.linalg.norm(expected))
    assert sol.cost == pytest.approx((task.num_knots - 1) * expected @ expected, rel=1e-6)
    assert sol.stop.value == "converged" and sol.iterations <= 3


def test_one_ball_damped_is_the_least_norm_solution(acou):
    start, goal, T = np.array([0.015, 0.02]), np.array([0.05, 0.045]), 5.0
    task = ForceSetTask.from_positions(acou, [start], [goal], T, safety_margin_m=2e-3, init="straight")
    sol = solve_force_set(task)
    N, h = task.num_knots, task.step_s
    # the least-norm forces of the stacked ZOH equalities x_N-1 = Ad^(N-1) x_0 + sum Ad^(N-2-n) Bd u_n,
    # per axis from the closed form of the discretisation (not the planner's matrix exponential)
    e = np.exp(-DRAG * h)
    Ad = np.array([[1.0, (1 - e) / DRAG], [0.0, e]])
    Bd = np.array([GAIN * (h / DRAG - (1 - e) / DRAG ** 2), GAIN * (1 - e) / DRAG])
    cols = np.column_stack([np.linalg.matrix_power(Ad, N - 2 - n) @ Bd for n in range(N - 1)])
    for axis in range(2):
        target = np.array([goal[axis], 0.0]) - np.linalg.matrix_power(Ad, N - 1) @ np.array([start[axis], 0.0])
        f = np.linalg.lstsq(cols, target, rcond=None)[0]
        assert np.abs(f).max() < 0.5 * acou.max_lateral_force_n        # the disc does not bind
        assert np.allclose(sol.u[:, 0, axis], f, rtol=0, atol=1e-6 * np.abs(f).max())


def test_three_particles_swap_round_an_obstacle_and_their_forces_are_the_phases_dep_force(dep, tmp_path):
    task = dep_swap_task(dep)
    traj = plan_force_set(task)
    rep = traj.report
    assert rep["success"] and rep["check"]["ok"] and rep["allocation"]["failures"] == 0
    r = traj.positions()
    # separation and clearance recomputed densely along the straight first-order steps
    d = dense_positions_first_order(r)
    sep = min(np.linalg.norm(d[:, i] - d[:, j], axis=-1).min() for i, j in ((0, 1), (0, 2), (1, 2)))
    clr = np.linalg.norm(d - np.array([0.75e-3, 0.75e-3]), axis=-1).min() - 0.15e-3
    assert sep >= 50e-6 + 50e-6 - 1e-9
    assert clr >= 25e-6 + 50e-6 - 1e-9
    assert clr <= 25e-6 + 50e-6 + 2e-6          # the obstacle shapes the plan: the clearance binds
    assert np.all(r >= dep.workspace_min - 1e-12) and np.all(r <= dep.workspace_max + 1e-12)
    assert np.array_equal(r[0], task.start_positions)
    assert np.abs(r[-1] - task.goal_positions).max() < 1e-6
    # dynamically exact: x' = mu u held over each step
    h = np.diff(traj.t)[:, None, None]
    assert np.abs(r[1:] - r[:-1] - MU * h * traj.u).max() < 1e-15
    # the stored forces are the DEP force of the stored phases at the stored positions, recomputed
    # by an independent DepMan (the model's force3) from the saved plan file
    traj.save(str(tmp_path / "dep.npz"))
    back = Trajectory.load(str(tmp_path / "dep.npz"))
    model = DepMan(DepManParams())
    assert back.inputs.shape == (len(back.t) - 1, 256) and np.array_equal(back.actuators, model.actuator_positions)
    worst = 0.0
    for n in range(len(back.t) - 1):
        f = model.force3(back.positions()[n], back.inputs[n])[:, :2]
        worst = max(worst, float(np.max(np.linalg.norm(back.u[n] - f, axis=-1) / np.linalg.norm(f, axis=-1))))
    assert worst < 1e-3
    assert np.linalg.norm(back.u, axis=-1).max() <= dep.max_lateral_force_n
    assert back.report["check"]["ok"] and back.report["knots"] == len(back.t)


def test_two_balls_crossing_keep_their_separation(acou):
    # diagonal swap: the balls (46 mm + 2 mm apart at least) turn round each other
    starts, goals = [[0.015, 0.015], [0.055, 0.055]], [[0.055, 0.055], [0.015, 0.015]]
    task = ForceSetTask.from_positions(acou, starts, goals, 6.0, safety_margin_m=2e-3, init="straight")
    assert task.separation_m == pytest.approx(0.035 + 2 * (0.004 + 0.0015) + 0.002)
    traj = plan_force_set(task)
    assert traj.report["check"]["ok"]
    d = dense_positions_damped(traj)
    sep = np.linalg.norm(d[:, 0] - d[:, 1], axis=-1).min()
    assert sep >= task.separation_m - 1e-7
    assert sep <= task.separation_m + 0.5e-3       # the separation binds while they turn
    assert np.abs(traj.positions()[-1] - task.goal_positions).max() < 1e-4
    # model A recomputed from the stored phases and pressure points (the pressure of the piston
    # model at each point, its offset and gain, pushing away from the point)
    p = AcouManParams()
    array = AcouMan(p)
    pts = traj.input_detail["pressure_points"]
    worst = 0.0
    for n in range(len(traj.t) - 1):
        reached = np.abs(array.pressure(pts[n][:, :2], traj.inputs[n]))
        away = traj.positions()[n] - pts[n][:, :2]
        f = ((reached - p.pressure_offset_pa) / p.pressure_per_force_pa_per_n)[:, None] * away \
            / np.linalg.norm(away, axis=-1, keepdims=True)
        worst = max(worst, float(np.max(np.linalg.norm(traj.u[n] - f, axis=-1)) / acou.max_lateral_force_n))
    assert worst < 1e-6


def test_a_task_too_fast_for_the_disc_is_refused_with_the_force_it_needs(dep, acou):
    # 0.6 mm in 1 s needs 0.6e-3 / (mu 1 s) = 1.10 nN; the disc gives 0.9 nN along x
    task = ForceSetTask.from_positions(dep, [[0.4e-3, 0.6e-3]], [[1.0e-3, 0.6e-3]], 1.0, init="straight")
    with pytest.raises(ForceSetInfeasible) as err:
        solve_force_set(task)
    msg = str(err.value)
    assert "1.102 nN" in msg and "0.9 nN" in msg
    hint = float(re.search(r"at least ([0-9.]+) s", msg).group(1))
    assert hint == pytest.approx(0.6e-3 / (MU * 0.9e-9), rel=2e-3)      # 1.225 s
    # second order: 40 mm in 1.5 s is beyond 13.7 uN (terminal speed 3.1 cm/s)
    fast = ForceSetTask.from_positions(acou, [[0.015, 0.03]], [[0.055, 0.03]], 1.5, init="straight")
    with pytest.raises(ForceSetInfeasible, match=r"needs at least .* uN .* at most 13.7\d* uN"):
        solve_force_set(fast)


def test_the_same_seed_gives_the_same_plan_bit_for_bit(dep):
    # one particle round an obstacle from an RRT* path (the straight line is blocked)
    def plan():
        task = ForceSetTask.from_positions(dep, [[0.35e-3, 0.7e-3]], [[1.15e-3, 0.75e-3]], 3.0,
                                           circles=[[0.75e-3, 0.72e-3, 0.15e-3]], safety_margin_m=10e-6,
                                           init="rrt_star", seed=3, rrt_iterations=1500)
        return plan_force_set(task)

    a, b = plan(), plan()
    assert a.report["initial_path"]["planner"] == "rrtstar" and not a.report["initial_path"]["straight"]
    for k in ("x", "u", "inputs"):
        assert np.array_equal(getattr(a, k), getattr(b, k)), k
    assert verify_force_set_plan(ForceSetTask.from_positions(
        dep, [[0.35e-3, 0.7e-3]], [[1.15e-3, 0.75e-3]], 3.0, circles=[[0.75e-3, 0.72e-3, 0.15e-3]],
        safety_margin_m=10e-6), a).ok


def test_the_task_refuses_what_it_cannot_plan(dep, acou):
    with pytest.raises(ValueError, match="cost: unknown cost 'current' for DEPMan: one of force"):
        ForceSetTask.from_positions(dep, [[0.4e-3, 0.5e-3]], [[1.0e-3, 0.5e-3]], 2.0, cost="current")
    with pytest.raises(ForceSetTaskError, match=r"x_goal: object 0 at \[1400, 500\] um is outside"):
        ForceSetTask.from_positions(dep, [[0.4e-3, 0.5e-3]], [[1.4e-3, 0.5e-3]], 2.0)
    with pytest.raises(ForceSetTaskError, match=r"x_start: objects 0 and 1 are 40 mm apart, need >= 48 mm"):
        ForceSetTask.from_positions(acou, [[0.015, 0.03], [0.055, 0.03]], [[0.015, 0.03], [0.055, 0.03]], 2.0,
                                    safety_margin_m=2e-3)


def test_the_check_finds_what_is_wrong_with_a_plan(acou):
    task = ForceSetTask.from_positions(acou, [[0.015, 0.03]], [[0.055, 0.03]], 5.0, safety_margin_m=2e-3,
                                       init="straight")
    traj = plan_force_set(task)
    good = verify_force_set_plan(task, traj)
    assert good.ok and good.failure is None
    assert good.dynamics_residual_m < 1e-12 and good.force_model_relative_error < 1e-9
    assert good.final_position_error_m[0] < 1e-5 and good.goal_tolerance_m == pytest.approx(0.8e-3)

    def tampered(**change):
        kw = {k: getattr(traj, k) for k in ("t", "x", "u", "inputs", "actuators", "input_detail")}
        kw.update(change)
        return verify_force_set_plan(task, Trajectory(**kw))

    u = traj.u.copy()
    u[100] *= 1.01          # 1 % more force than the stored phases give: the model check and the dynamics fail
    bad = tampered(u=u)
    assert not bad.ok and bad.force_model_relative_error == pytest.approx(0.01, rel=1e-3)
    assert "off its dynamics" in bad.failure
    x = traj.x.copy()
    x[-1, 0, 0] += 1e-3     # the last knot 1 mm beyond the goal: the dynamics and the goal fail
    bad = tampered(x=x)
    assert not bad.ok and bad.final_position_error_m[0] == pytest.approx(1e-3, rel=1e-2)
    x = traj.x.copy() + np.array([0.0, 0.0, -0.0251, 0.0])   # every knot 25.1 mm down: off the workspace
    bad = tampered(x=x)
    assert not bad.ok and bad.min_workspace_margin_m == pytest.approx(0.03 - 0.0251 - 0.01, abs=1e-6)
