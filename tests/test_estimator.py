"""Filtered-derivative estimator (eq. 5.7-5.8) against its transfer function."""

import numpy as np
import pytest
from scipy import signal

from magman_drake.estimator import FilteredDerivativeEstimator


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
