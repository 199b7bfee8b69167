"""PositionSensor: sampling, delay and noise statistics."""

import numpy as np
import pytest

from magman_drake.model.sensor import PositionSensor


def step(sensor, ctx):
    state = sensor.AllocateDiscreteVariables()
    sensor.CalcForcedDiscreteVariableUpdate(ctx, state)
    ctx.SetDiscreteState(state)


def test_ports_and_noiseless_passthrough():
    s = PositionSensor(2)
    assert s.GetInputPort("true_positions").size() == 4
    assert s.GetOutputPort("ball_positions").size() == 4
    ctx = s.CreateDefaultContext()
    s.GetInputPort("true_positions").FixValue(ctx, [0.1, 0.2, 0.3, 0.4])
    np.testing.assert_allclose(s.GetOutputPort("ball_positions").Eval(ctx), [0.1, 0.2, 0.3, 0.4])


@pytest.mark.parametrize("delay", [1, 3])
def test_delay_in_samples(delay):
    s = PositionSensor(1, delay_steps=delay, initial_positions=[0.0, 0.0])
    ctx = s.CreateDefaultContext()
    seen = []
    for k in range(8):
        s.GetInputPort("true_positions").FixValue(ctx, [0.01 * k, -0.01 * k])
        seen.append(s.GetOutputPort("ball_positions").Eval(ctx).copy())
        step(s, ctx)
    seen = np.array(seen)
    for k in range(8):
        expected = 0.01 * max(k - delay, 0)
        np.testing.assert_allclose(seen[k], [expected, -expected], atol=1e-15)


def test_noise_is_white_gaussian_with_the_given_std_and_seeded():
    s = PositionSensor(1, noise_std_m=1e-3, seed=7)
    ctx = s.CreateDefaultContext()
    s.GetInputPort("true_positions").FixValue(ctx, [0.05, 0.05])
    samples = []
    for _ in range(2000):
        samples.append(s.GetOutputPort("ball_positions").Eval(ctx) - 0.05)
        step(s, ctx)
    e = np.array(samples)
    assert np.std(e) == pytest.approx(1e-3, rel=0.05)
    assert abs(np.mean(e)) < 1e-4
    lag1 = np.corrcoef(e[:-1, 0], e[1:, 0])[0, 1]
    assert abs(lag1) < 0.1
    s2 = PositionSensor(1, noise_std_m=1e-3, seed=7)
    ctx2 = s2.CreateDefaultContext()
    s2.GetInputPort("true_positions").FixValue(ctx2, [0.05, 0.05])
    np.testing.assert_allclose(s2.GetOutputPort("ball_positions").Eval(ctx2) - 0.05, e[0])


def test_dropped_frames_repeat_the_previous_measurement():
    s = PositionSensor(1, drop_probability=0.3, seed=3)
    ctx = s.CreateDefaultContext()
    seen = []
    for k in range(400):
        s.GetInputPort("true_positions").FixValue(ctx, [0.001 * k, 0.0])
        seen.append(s.GetOutputPort("ball_positions").Eval(ctx)[0])
        step(s, ctx)
    seen = np.array(seen)
    fresh = np.isclose(seen, 0.001 * np.arange(400))
    repeated = np.isclose(seen[1:], seen[:-1])
    assert np.all(fresh[1:] | repeated)  # every sample is either fresh or the previous one
    assert 1 - fresh.mean() == pytest.approx(0.3, abs=0.07)
