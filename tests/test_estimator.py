"""Filtered-derivative estimator (eq. 5.7-5.8) against its transfer function."""

import numpy as np
import pytest
from scipy import signal

from magman_drake.control.estimator import FilteredDerivativeEstimator


def run(est, ys):
    ctx = est.CreateDefaultContext()
    est.set_initial_positions(ctx, ys[0])
    out = []
    for y in ys:
        est.GetInputPort("ball_positions").FixValue(ctx, y)
        out.append(est.GetOutputPort("estimated_states").Eval(ctx).copy())
        # one periodic update, as the simulator does at each sample
        state = est.AllocateDiscreteVariables()
        est.CalcForcedDiscreteVariableUpdate(ctx, state)
        ctx.SetDiscreteState(state)
    return np.array(out)


def test_ports():
    est = FilteredDerivativeEstimator(3)
    assert est.GetInputPort("ball_positions").size() == 6
    assert est.GetOutputPort("estimated_states").size() == 12


@pytest.mark.parametrize("T", [0.01, 0.02, 0.05])
def test_matches_transfer_function(T):
    Ts = 0.01
    rng = np.random.default_rng(0)
    n = 200
    y = np.cumsum(rng.normal(size=n)) * 1e-3
    y[0] = 0.0
    est = FilteredDerivativeEstimator(1, period_s=Ts, time_constant_s=T)
    out = run(est, np.column_stack([y, 2 * y]))
    # D(z) = (z - 1) / (T z + Ts - T) = (1 - z^-1) / (T + (Ts - T) z^-1)
    expected = signal.lfilter([1.0, -1.0], [T, Ts - T], y)
    np.testing.assert_allclose(out[:, 1], expected, atol=1e-12)
    np.testing.assert_allclose(out[:, 3], 2 * expected, atol=1e-12)
    np.testing.assert_allclose(out[:, 0], y)
    np.testing.assert_allclose(out[:, 2], 2 * y)


def test_ramp_converges_to_slope_and_step_decays():
    Ts, T = 0.01, 0.02
    est = FilteredDerivativeEstimator(1, period_s=Ts, time_constant_s=T)
    t = np.arange(100) * Ts
    out = run(est, np.column_stack([0.1 * t, np.zeros_like(t)]))
    assert out[-1, 1] == pytest.approx(0.1, rel=1e-9)
    # step of 1 mm: first estimate 1e-3 / T, then decays by (T - Ts) / T per sample
    y = np.where(t > 0, 1e-3, 0.0)
    out = run(est, np.column_stack([y, y]))
    assert out[1, 1] == pytest.approx(1e-3 / T)
    assert out[5, 1] == pytest.approx(1e-3 / T * 0.5 ** 4)


def test_rejects_unstable_time_constant():
    with pytest.raises(ValueError, match="time_constant_s"):
        FilteredDerivativeEstimator(1, period_s=0.01, time_constant_s=0.004)


def test_kalman_gain_is_the_riccati_filter_gain():
    from scipy.linalg import solve_discrete_are

    from magman_drake.control.estimator import kalman_gain, kalman_model

    m, h = 0.046, 0.01
    A, B, C = kalman_model(m, h)
    W = 2e-3 ** 2 * B @ B.T + np.diag([0, 0, 2e-4 ** 2]) + 1e-18 * np.eye(3)
    V = np.array([[1e-8]])
    P = solve_discrete_are(A.T, C.T, W, V)  # prior covariance
    L = P @ C.T @ np.linalg.inv(C @ P @ C.T + V)
    np.testing.assert_allclose(kalman_gain(m, h, 1e-4, 2e-3, 2e-4), L, rtol=1e-6)


def test_kalman_recovers_velocity_and_a_constant_disturbance_force():
    from magman_drake.control.estimator import KalmanEstimator

    m, h = 0.046, 0.01
    est = KalmanEstimator(1, m, period_s=h, measurement_std_m=1e-4, force_std_n=1e-3, disturbance_std_n=2e-4)
    ctx = est.CreateDefaultContext()
    rng = np.random.default_rng(0)
    x = np.zeros(4)  # true [x, xd, y, yd]
    d = np.array([-0.003, 0.002])  # unknown force, e.g. rolling resistance and model bias
    u_cmd = np.array([0.01, -0.005])
    err_v = []
    for k in range(300):
        y = x[[0, 2]] + rng.normal(0, 1e-4, 2)
        est.GetInputPort("ball_positions").FixValue(ctx, y)
        est.GetInputPort("applied_forces").FixValue(ctx, u_cmd)
        xh = est.GetOutputPort("estimated_states").Eval(ctx)
        err_v.append(xh[[1, 3]] - x[[1, 3]])
        dh = est.GetOutputPort("estimated_disturbances").Eval(ctx)
        state = est.AllocateDiscreteVariables()
        est.CalcForcedDiscreteVariableUpdate(ctx, state)
        ctx.SetDiscreteState(state)
        a = (u_cmd + d) / m
        x = x + np.array([x[1] * h + a[0] * h * h / 2, a[0] * h, x[3] * h + a[1] * h * h / 2, a[1] * h])
    np.testing.assert_allclose(dh, d, atol=5e-4)
    assert np.sqrt(np.mean(np.square(err_v[150:]))) < 2e-3  # m/s; 0.1 mm noise through D(z) alone gives ~7e-3


@pytest.mark.parametrize("delay", [1, 2, 3])
def test_kalman_with_delay_steps_outputs_the_present_state_from_delayed_measurements(delay):
    """Noise-free positions ``delay`` periods old, a double integrator driven by the forces the
    estimator is told: the compensated output converges to the present state exactly; the
    uncompensated filter on the same data lags by about delay x velocity."""
    from magman_drake.control.estimator import KalmanEstimator, kalman_model

    m, h = 0.0329, 0.01
    A, B, _ = kalman_model(m, h)
    errors = {}
    for d in (0, delay):
        est = KalmanEstimator(1, m, period_s=h, delay_steps=d, initial_positions=[0.0, 0.0])
        assert est.delay_steps == d
        ctx = est.CreateDefaultContext()
        z = [np.zeros((2, 3))]  # true (p, v, disturbance 0) per axis, at every sample
        err = []
        for k in range(400):
            u = 0.002 * np.sin(0.05 * k + np.array([0.0, 1.0]))
            est.GetInputPort("ball_positions").FixValue(ctx, z[max(k - delay, 0)][:, 0])
            xh = est.GetOutputPort("estimated_states").Eval(ctx)
            err.append(np.abs(xh[[0, 2]] - z[k][:, 0]).max())
            est.GetInputPort("applied_forces").FixValue(ctx, u)
            state = est.AllocateDiscreteVariables()
            est.CalcForcedDiscreteVariableUpdate(ctx, state)
            ctx.SetDiscreteState(state)
            z.append(z[k] @ A.T + u[:, None] * B[:, 0][None, :])
        errors[d] = max(err[-100:])
    assert errors[delay] < 1e-12
    assert errors[0] > 1e-4 * delay  # [m]: ~ delay x 10 ms x the ~6 cm/s speeds of this motion


def test_kalman_rejects_a_negative_delay():
    from magman_drake.control.estimator import KalmanEstimator

    with pytest.raises(ValueError, match="delay_steps"):
        KalmanEstimator(1, 0.03, delay_steps=-1)
