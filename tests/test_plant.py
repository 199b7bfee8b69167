"""BallPlant and CoilForceField: ports, sizes and outputs against closed forms."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from magman_drake.model.plant import BallPlant, CoilForceField
from magman_drake.model.platform import Platform


@pytest.fixture(scope="module")
def platform():
    return Platform()


def test_ball_plant_ports_and_derivatives(platform):
    plant = BallPlant(platform, 3)
    assert plant.num_input_ports() == 1 and plant.num_output_ports() == 2
    assert plant.GetInputPort("forces").size() == 6
    assert plant.GetOutputPort("ball_states").size() == 12
    assert plant.GetOutputPort("ball_positions").size() == 6
    ctx = plant.CreateDefaultContext()
    rng = np.random.default_rng(1)
    for _ in range(5):
        x = rng.normal(size=12)
        f = rng.normal(size=6) * 0.01
        plant.set_initial_states(ctx, x)
        plant.GetInputPort("forces").FixValue(ctx, f)
        d = plant.EvalTimeDerivatives(ctx).CopyToVector().reshape(3, 4)
        xs, fs = x.reshape(3, 4), f.reshape(3, 2)
        np.testing.assert_allclose(d[:, 0], xs[:, 1])
        np.testing.assert_allclose(d[:, 2], xs[:, 3])
        np.testing.assert_allclose(d[:, [1, 3]], fs / platform.m_eff)
        np.testing.assert_allclose(plant.GetOutputPort("ball_positions").Eval(ctx), xs[:, [0, 2]].ravel())


def test_ball_plant_constant_force_is_a_parabola(platform):
    b = DiagramBuilder()
    f = np.array([0.01, -0.004])
    src = b.AddSystem(ConstantVectorSource(f))
    x0 = np.array([0.02, 0.1, 0.05, -0.05])
    plant = b.AddSystem(BallPlant(platform, 1, initial_states=x0))
    b.Connect(src.get_output_port(), plant.GetInputPort("forces"))
    sim = Simulator(b.Build())
    sim.AdvanceTo(0.5)
    x = sim.get_context().get_continuous_state_vector().CopyToVector()
    a = f / platform.m_eff
    t = 0.5
    np.testing.assert_allclose(x, [x0[0] + x0[1] * t + a[0] * t * t / 2, x0[1] + a[0] * t,
                                   x0[2] + x0[3] * t + a[1] * t * t / 2, x0[3] + a[1] * t], rtol=1e-6)


def test_coil_force_field_ports_and_values(platform):
    ff = CoilForceField(platform, 2)
    assert ff.GetInputPort("coil_currents").size() == 64
    assert ff.GetInputPort("ball_positions").size() == 4
    assert ff.GetOutputPort("forces").size() == 4
    ctx = ff.CreateDefaultContext()
    currents = np.zeros(64)
    currents[9] = 0.3  # coil (1, 1) at (25, 25) mm
    r = np.array([[0.035, 0.025], [0.1, 0.1]])
    ff.GetInputPort("coil_currents").FixValue(ctx, currents)
    ff.GetInputPort("ball_positions").FixValue(ctx, r.ravel())
    F = ff.GetOutputPort("forces").Eval(ctx).reshape(2, 2)
    v = platform.f(0.3) ** 2
    s = 0.01 ** 2 + 0.0133 ** 2
    np.testing.assert_allclose(F[0], [v * -2.041e-10 * 0.01 / s ** 3, 0.0], atol=1e-15)
    delta = r[1] - [0.025, 0.025]
    s1 = delta @ delta + 0.0133 ** 2
    np.testing.assert_allclose(F[1], v * -2.041e-10 * delta / s1 ** 3, rtol=1e-12)
