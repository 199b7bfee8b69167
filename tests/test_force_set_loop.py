"""The closed loop of the force-set platforms (DEPMan, AcouMan): the LQR gain against an independent
Riccati solution, the plant against the closed form of its dynamics, the delay-compensating
estimator against the truth, both platforms tracking a straight move, the log's alignment and the
metrics on it."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, Sine, ZeroOrderHold
from scipy.linalg import expm, solve_discrete_are

from magman_drake.analysis.metrics import allocation_timing, saturated_fraction, tracking_metrics
from magman_drake.control.estimator import DelayedKalmanEstimator
from magman_drake.control.tracker import LqrTracker, dynamics_lqr_gain
from magman_drake.force_set_loop import (ForceSetLoopConfig, ForceSetLoopError, build_force_set_loop,
                                         run_force_set_loop)
from magman_drake.model.acouman_platform import AcouManPlatform
from magman_drake.model.depman_platform import DepManPlatform
from magman_drake.model.force_set_plant import ForceSetPlant
from magman_drake.model.force_set_platform import ObjectDynamics
from magman_drake.model.sensor import PositionSensor
from magman_drake.trajectory import minimum_jerk_rollout

MU = 5.4426e5                      # DEPMan's mobility [m/(N s)]
DRAG, GAIN = 1.9286, 4347.8        # AcouMan's x'' = -DRAG x' + GAIN F


class ForcePlatform:
    """A platform whose inputs are the forces themselves (K = 2M), plus an optional spring
    -k (r - centre) [N/m]: a force known in closed form."""

    name = "test"
    display_unit = (1e-3, "mm")

    def __init__(self, dynamics, num_objects, spring_n_per_m=0.0, centre=(0.0, 0.0)):
        self.dynamics = dynamics
        self.actuator_positions = np.zeros((2 * num_objects, 2))
        self.k, self.c = spring_n_per_m, np.asarray(centre, float)

    def input_force(self, r, inputs, detail=None):
        return np.asarray(inputs, float).reshape(-1, 2) - self.k * (np.asarray(r) - self.c)


def closed_form_second_order(x0, v0, F, t):
    """x(t), v(t) of x'' = -DRAG x' + GAIN F from rest-or-moving (x0, v0) under a constant F."""
    e = np.exp(-DRAG * t)
    x = x0 + v0 * (1 - e) / DRAG + GAIN * F * (t / DRAG - (1 - e) / DRAG ** 2)
    return x, e * v0 + GAIN * F * (1 - e) / DRAG


def plant_diagram(plant, inputs):
    builder = DiagramBuilder()
    builder.AddSystem(plant)
    src = builder.AddSystem(ConstantVectorSource(np.asarray(inputs, float)))
    builder.Connect(src.get_output_port(), plant.GetInputPort("inputs"))
    empty = builder.AddSystem(ConstantVectorSource(np.zeros(0)))
    builder.Connect(empty.get_output_port(), plant.GetInputPort("input_detail"))
    return builder.Build()


# ---- tracker -------------------------------------------------------------------------------------
@pytest.mark.parametrize("order", [1, 2])
def test_lqr_gain_is_the_riccati_solution_in_si_units(order):
    h = 0.04 if order == 1 else 0.02
    unit, fmax, qp, qv, r = (1e-6, 0.9e-9, 1.0, 1.0, 100.0) if order == 1 else (1e-3, 1.37e-5, 1.0, 1.0, 100.0)
    dyn = ObjectDynamics(order=1, gain=MU) if order == 1 else ObjectDynamics(order=2, gain=GAIN, drag_per_s=DRAG)
    K = dynamics_lqr_gain(dyn, h, unit, fmax, qp, qv, r)
    # one axis, written out independently of ObjectDynamics.discrete, solved by scipy in scaled units
    if order == 1:
        A, B, Q = np.eye(1), np.array([[MU * h]]), np.diag([qp])
        S = np.diag([1.0 / unit])
    else:
        e = np.exp(-DRAG * h)
        A = np.array([[1.0, (1 - e) / DRAG], [0.0, e]])
        B = np.array([[GAIN * (h / DRAG - (1 - e) / DRAG ** 2)], [GAIN * (1 - e) / DRAG]])
        Q, S = np.diag([qp, qv]), np.diag([1.0 / unit, 1.0 / unit])
    As, Bs, R = S @ A @ np.linalg.inv(S), S @ B * fmax, np.array([[r]])
    P = solve_discrete_are(As, Bs, Q, R)
    k_axis = fmax * np.linalg.solve(R + Bs.T @ P @ Bs, Bs.T @ P @ As) @ S  # SI: u = fmax u_s, x_s = S x
    xs = [0] if order == 1 else [0, 1]
    assert np.allclose(K[0, xs], k_axis[0], rtol=1e-8)
    assert np.allclose(K[1, [i + order for i in xs]], k_axis[0], rtol=1e-8)
    assert np.count_nonzero(np.abs(K) > 1e-12 * np.abs(K).max()) == 2 * order  # the axes are decoupled
    assert np.max(np.abs(np.linalg.eigvals(A - B @ k_axis))) < 1.0


def test_lqr_tracker_clips_the_force_radially_into_the_disc():
    K = np.array([[1.0, 0.0], [0.0, 1.0]])  # [N/m] on [x, y]
    tr = LqrTracker(K, 2, max_force_n=1.0)
    ctx = tr.CreateDefaultContext()
    tr.GetInputPort("estimated_states").FixValue(ctx, [0.0, 0.0, 0.1, 0.2])
    tr.GetInputPort("reference_states").FixValue(ctx, [3.0, 4.0, 0.1, 0.2])
    tr.GetInputPort("reference_forces").FixValue(ctx, [0.0, 0.0, 0.3, -0.4])
    u = tr.GetOutputPort("desired_forces").Eval(ctx).reshape(2, 2)
    assert np.allclose(u[0], [0.6, 0.8])      # K dx = (3, 4), |.| = 5 -> scaled onto the unit circle
    assert np.allclose(u[1], [0.3, -0.4])     # inside the disc: unchanged


# ---- plant -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("substeps", [1, 3])
def test_plant_follows_the_closed_form_under_a_constant_force(substeps):
    dyn = ObjectDynamics(order=2, gain=GAIN, drag_per_s=DRAG)
    F = np.array([2e-6, -5e-6])
    x0 = np.array([0.02, 0.004, 0.03, -0.001])  # moving at the start
    plant = ForceSetPlant(ForcePlatform(dyn, 1), 1, x0, period_s=0.02, substeps=substeps)
    diagram = plant_diagram(plant, F)
    sim = Simulator(diagram)
    sim.Initialize()
    for t in (0.02, 0.05, 0.13, 0.2):  # ticks and times inside a period
        sim.AdvanceTo(t)
        x = plant.GetOutputPort("ball_states").Eval(plant.GetMyContextFromRoot(sim.get_context()))
        for axis in (0, 1):
            px, vx = closed_form_second_order(x0[2 * axis], x0[2 * axis + 1], F[axis], t)
            assert x[2 * axis] == pytest.approx(px, abs=1e-12)
            assert x[2 * axis + 1] == pytest.approx(vx, abs=1e-12)


def test_plant_substeps_converge_on_a_position_dependent_force():
    # first order under a spring: r' = -mu k (r - c) + mu F, exactly an exponential
    dyn, k, c = ObjectDynamics(order=1, gain=MU), 2e-6, np.array([1e-3, 1e-3])
    F = np.array([1e-10, 0.0])
    r0 = np.array([0.6e-3, 0.8e-3])
    t_end = 0.4
    # the exact solution of the continuous system (independent of the plant's discretisation)
    A = np.block([[-MU * k * np.eye(2), (MU * k * c + MU * F)[:, None]], [np.zeros((1, 3))]])
    exact = (expm(A * t_end) @ np.append(r0, 1.0))[:2]
    errors = {}
    for substeps in (1, 4, 16):
        plant = ForceSetPlant(ForcePlatform(dyn, 1, spring_n_per_m=k, centre=c), 1, r0, period_s=0.04,
                              substeps=substeps)
        sim = Simulator(plant_diagram(plant, F))
        sim.AdvanceTo(t_end)
        r = plant.GetOutputPort("ball_positions").Eval(plant.GetMyContextFromRoot(sim.get_context()))
        errors[substeps] = np.linalg.norm(r - exact)
        assert plant.force_evaluations >= 10 * substeps
    assert np.linalg.norm(r0 - exact) > 50e-6                 # the spring moved it a lot
    assert errors[1] > 1e-6                                   # holding the period's start force is off
    assert errors[4] < errors[1] / 3 and errors[16] < errors[4] / 3   # first order in the substep


# ---- estimator -------------------------------------------------------------------------------------
def test_delayed_kalman_estimator_compensates_the_delay():
    """Open loop on AcouMan's dynamics with known forces (a held sine): the estimate carried
    forward over the 80 ms delay is far closer to the true position than the delayed measurement."""
    dyn = ObjectDynamics(order=2, gain=GAIN, drag_per_s=DRAG)
    h, delay, noise = 0.02, 4, 2e-4
    x0 = np.array([0.03, 0.0, 0.03, 0.0])
    builder = DiagramBuilder()
    sine = builder.AddSystem(Sine(np.full(2, 1e-5), np.array([2.0, 3.0]), np.array([0.0, 1.0])))
    hold = builder.AddSystem(ZeroOrderHold(h, 2))
    plant = builder.AddSystem(ForceSetPlant(ForcePlatform(dyn, 1), 1, x0, h, substeps=2))
    sensor = builder.AddSystem(PositionSensor(1, period_s=h, noise_std_m=noise, delay_steps=delay, seed=3,
                                              initial_positions=x0[[0, 2]]))
    est = builder.AddSystem(DelayedKalmanEstimator(dyn, 1, h, measurement_std_m=noise, force_std_n=1e-7,
                                                   disturbance_std_n=1e-8, delay_steps=delay, initial_states=x0))
    empty = builder.AddSystem(ConstantVectorSource(np.zeros(0)))
    builder.Connect(sine.get_output_port(0), hold.get_input_port())
    builder.Connect(hold.get_output_port(), plant.GetInputPort("inputs"))
    builder.Connect(empty.get_output_port(), plant.GetInputPort("input_detail"))
    builder.Connect(plant.GetOutputPort("ball_positions"), sensor.GetInputPort("true_positions"))
    builder.Connect(sensor.GetOutputPort("ball_positions"), est.GetInputPort("ball_positions"))
    builder.Connect(hold.get_output_port(), est.GetInputPort("applied_forces"))
    diagram = builder.Build()
    sim = Simulator(diagram)
    sim.Initialize()
    est_err, meas_err = [], []
    for k in range(1, 201):
        sim.AdvanceTo(k * h)
        if k < 50:
            continue  # the filter settles
        ctx = sim.get_context()
        true = plant.GetOutputPort("ball_positions").Eval(plant.GetMyContextFromRoot(ctx))
        est_err.append(np.linalg.norm(est.GetOutputPort("estimated_states").Eval(est.GetMyContextFromRoot(ctx))[[0, 2]] - true))
        meas_err.append(np.linalg.norm(sensor.GetOutputPort("ball_positions").Eval(sensor.GetMyContextFromRoot(ctx)) - true))
    est_rms, meas_rms = np.sqrt(np.mean(np.square(est_err))), np.sqrt(np.mean(np.square(meas_err)))
    assert meas_rms > 1e-3                 # the ball moves ~ 1.5 mm in 80 ms: the delay dominates
    assert est_rms < 0.15 * meas_rms       # compensated
    assert est_rms < noise                 # and filtered below the camera's noise


# ---- closed loops ----------------------------------------------------------------------------------
def position_error(log, platform, traj):
    return np.linalg.norm(platform.dynamics.positions(log["x"][-1]) - traj.positions()[-1], axis=-1)


def test_depman_tracks_half_a_millimetre_in_three_seconds():
    p = DepManPlatform()
    traj = minimum_jerk_rollout(p.dynamics, [[0.5e-3, 0.6e-3]], [[1.0e-3, 0.6e-3]], 3.0, p.control_period_s)
    assert np.abs(traj.u).max() < p.max_lateral_force_n
    cfg = ForceSetLoopConfig(noise_std_m=1e-6, seed=1, substeps=1)  # a camera of 1 um
    loop = build_force_set_loop(p, traj, cfg)
    log = run_force_set_loop(loop, 3.6)
    s = log["t"].shape[0]
    assert s == 91 and log["x"].shape == (s, 1, 2) and log["inputs"].shape == (s, 256)
    assert position_error(log, p, traj).max() < 10e-6
    m = tracking_metrics(log, traj, p)
    assert m["final_error_m"] == pytest.approx(position_error(log, p, traj).max())
    assert m["max_error_m"] < 10e-6 and not m["collision"] and m["left_plate"] == []
    assert allocation_timing(log, p.control_period_s)["allocation_failure_fraction"] <= 0.1
    assert saturated_fraction(log, p) <= 0.1
    # the log's alignment: the inputs logged at t_k were held over [t_k-1, t_k) and with one substep
    # the true force logged at t_k is theirs at the true position of t_k-1
    for k in (5, 40, 80):
        f = p.input_force(log["x"][k - 1], log["inputs"][k])
        assert np.allclose(log["forces"][k], f, rtol=1e-9, atol=1e-22)
        ok = log["allocation_success"][k]
        assert not ok or np.linalg.norm(log["forces_allocated"][k] - log["forces_desired"][k - 1]) \
            <= 1e-3 * np.linalg.norm(log["forces_desired"][k - 1])


def test_acouman_tracks_thirty_millimetres_with_the_delay_and_noise():
    p = AcouManPlatform()
    traj = minimum_jerk_rollout(p.dynamics, [[0.02, 0.03]], [[0.05, 0.035]], 5.0, p.control_period_s)
    cfg = ForceSetLoopConfig(noise_std_m=2e-4, seed=2)  # a camera of 0.2 mm, 80 ms late (the platform's)
    loop = build_force_set_loop(p, traj, cfg)
    assert loop.systems["position_sensor"] is not None and loop.systems["estimator"].delay_steps == 4
    log = run_force_set_loop(loop, 6.0)
    assert log["pressure_points"].shape == (log["t"].shape[0], 1, 3)
    assert position_error(log, p, traj).max() < 2e-3
    pos = p.dynamics.positions(log["x"])
    est = np.sqrt(np.mean(np.sum((p.dynamics.positions(log["x_hat"]) - pos) ** 2, -1)))
    meas = np.sqrt(np.mean(np.sum((log["measured"] - pos) ** 2, -1)))
    assert est < 0.5 * meas  # the delay compensated in the loop too
    timing = allocation_timing(log, p.control_period_s)
    assert timing["allocation_failure_fraction"] <= 0.1 and timing["allocation_time_over_period"] <= 0.05
    # each pressure point sits R + gap behind the ball's estimated position, on the side away from the force
    k = 100
    pt, r_hat = log["pressure_points"][k, 0, :2], p.dynamics.positions(log["x_hat"][k - 1, 0])
    f = log["forces_desired"][k - 1, 0]
    gap = p.params.ball_radius_m + p.params.push_gap_m
    assert np.allclose(pt, r_hat - gap * f / np.linalg.norm(f), atol=1e-9)


def test_the_loop_refuses_what_it_cannot_build():
    p = AcouManPlatform()
    traj = minimum_jerk_rollout(p.dynamics, [[0.02, 0.03]], [[0.03, 0.03]], 1.0, p.control_period_s)
    with pytest.raises(ForceSetLoopError, match="^measurement_delay_s: 0.05 s is not a whole number"):
        build_force_set_loop(p, traj, ForceSetLoopConfig(measurement_delay_s=0.05))
    with pytest.raises(ForceSetLoopError, match="^substeps: must be an integer >= 1"):
        build_force_set_loop(p, traj, ForceSetLoopConfig(substeps=0))
    first_order = minimum_jerk_rollout(ObjectDynamics(order=1, gain=MU), [[0.02, 0.03]], [[0.03, 0.03]], 1.0, 0.02)
    with pytest.raises(ForceSetLoopError, match=r"^trajectory: x: AcouMan's states are \[x, xd, y, yd\]"):
        build_force_set_loop(p, first_order, ForceSetLoopConfig())


def test_first_order_reference_is_an_exact_trajectory_of_its_model():
    dyn = ObjectDynamics(order=1, gain=MU)
    traj = minimum_jerk_rollout(dyn, [[0.5e-3, 0.6e-3], [0.2e-3, 0.2e-3]], [[1.0e-3, 0.6e-3], [0.2e-3, 0.7e-3]],
                                3.0, 0.04)
    assert traj.x.shape == (76, 2, 2)
    assert np.allclose(traj.x[1:], traj.x[:-1] + MU * 0.04 * traj.u, rtol=0, atol=1e-15)
    assert np.allclose(traj.x[-1], [[1.0e-3, 0.6e-3], [0.2e-3, 0.7e-3]], atol=1e-15)
    # the minimum-jerk peak speed 15/8 d/T, as the force: 15/8 * 0.5 mm / 3 s / mu
    assert np.abs(traj.u[:, 0, 0]).max() == pytest.approx(15 / 8 * 0.5e-3 / 3.0 / MU, rel=0.01)
