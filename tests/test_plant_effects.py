"""Each realistic-plant effect changes the dynamics as its formula says (systems/realistic.yaml)."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from magman_drake.config import PlantEffectsConfig, load_system_config
from magman_drake.model.contacts import Contacts
from magman_drake.model.plant import GRAVITY_MPS2, BallPlant, CoilDriver, CoilForceField, coil_gains, make_physics
from magman_drake.model.platform import Platform


@pytest.fixture(scope="module")
def platform():
    return Platform()


def coast(platform, effects, x0, force=(0.0, 0.0), t=0.3):
    b = DiagramBuilder()
    src = b.AddSystem(ConstantVectorSource(np.asarray(force, float)))
    plant = b.AddSystem(BallPlant(platform, 1, initial_states=x0, effects=effects))
    b.Connect(src.get_output_port(), plant.GetInputPort("forces"))
    sim = Simulator(b.Build())
    sim.get_mutable_integrator().set_target_accuracy(1e-9)
    sim.AdvanceTo(t)
    return sim.get_context().get_continuous_state_vector().CopyToVector()


def test_viscous_drag_decays_exponentially(platform):
    b = 0.02
    x = coast(platform, PlantEffectsConfig(viscous_drag_n_s_per_m=b), [0.05, 0.1, 0.05, 0.0])
    m_eff = platform.m_eff
    v_exp = 0.1 * np.exp(-b * 0.3 / m_eff)
    x_exp = 0.05 + 0.1 * m_eff / b * (1 - np.exp(-b * 0.3 / m_eff))
    assert x[1] == pytest.approx(v_exp, rel=1e-5)
    assert x[0] == pytest.approx(x_exp, rel=1e-6)


def test_rolling_resistance_decelerates_at_mu_m_g_over_m_eff(platform):
    mu = 0.002
    x = coast(platform, PlantEffectsConfig(rolling_resistance=mu), [0.05, 0.06, 0.05, 0.08])
    decel = mu * platform.ball_mass * GRAVITY_MPS2 / platform.m_eff
    v0 = np.hypot(0.06, 0.08)
    speed = np.hypot(x[1], x[3])
    assert speed == pytest.approx(v0 - decel * 0.3, rel=1e-4)
    assert x[3] / x[1] == pytest.approx(0.08 / 0.06)  # opposite to the velocity


def test_mass_error_scales_acceleration(platform):
    x = coast(platform, PlantEffectsConfig(mass_error=0.1), [0.05, 0.0, 0.05, 0.0], force=(0.01, 0.0), t=0.2)
    a = 0.01 / (1.4 * platform.ball_mass * 1.1)
    assert x[1] == pytest.approx(a * 0.2, rel=1e-9)


def test_wall_keeps_the_ball_on_the_plate(platform):
    # the walls are a contact of the physics (model.contacts), not of the BallPlant
    x = coast(platform, PlantEffectsConfig(walls=True), [0.19, 0.0, 0.05, 0.0], force=(0.05, 0.0), t=1.0)
    assert x[0] > 0.5  # the plant alone: no wall
    b = DiagramBuilder()
    physics = b.AddSystem(make_physics(platform, 1, [0.19, 0.0, 0.05, 0.0], contacts=Contacts(walls=True)).diagram)
    b.ExportInput(physics.GetInputPort("coil_currents"))
    d = b.Build()
    sim = Simulator(d)
    d.get_input_port(0).FixValue(sim.get_mutable_context(), np.zeros(platform.num_coils))
    touch = physics.GetSubsystemByName("contact_forces")
    s = np.array([0.2 + 0.05 / 1000.0, 0.0, 0.05, 0.0])
    np.testing.assert_allclose(touch.forces(s), [[-0.05, 0.0]], rtol=1e-12)  # at rest 50 um out: -k p
    s_in = np.array([0.2 - 1e-6, 0.3, 0.05, 0.0])
    np.testing.assert_array_equal(touch.forces(s_in), [[0.0, 0.0]])  # inside the plate: no force
    sim.AdvanceTo(1.0)  # from 10 mm inside at rest, no current: stays put
    y = physics.GetOutputPort("ball_states").Eval(physics.GetMyContextFromRoot(sim.get_context()))
    np.testing.assert_allclose(y, [0.19, 0.0, 0.05, 0.0], atol=1e-12)


def test_wall_bounces_a_ball_back_with_the_spring_damper_restitution(platform):
    # at 0.1 m/s into the wall x = 0.2 m: out after about half a period pi sqrt(m_eff / k), slower
    x0 = [0.195, 0.1, 0.05, 0.0]
    b = DiagramBuilder()
    physics = b.AddSystem(make_physics(platform, 1, x0, contacts=Contacts(walls=True)).diagram)
    b.ExportInput(physics.GetInputPort("coil_currents"))
    d = b.Build()
    sim = Simulator(d)
    d.get_input_port(0).FixValue(sim.get_mutable_context(), np.zeros(platform.num_coils))
    sim.get_mutable_integrator().set_target_accuracy(1e-9)
    sim.AdvanceTo(0.2)
    y = physics.GetOutputPort("ball_states").Eval(physics.GetMyContextFromRoot(sim.get_context()))
    m, k, c = platform.m_eff, 1000.0, 2.0
    zeta = c / (2 * np.sqrt(k * m))
    e = np.exp(-zeta * np.pi / np.sqrt(1 - zeta ** 2))  # unclipped linear spring-damper, half a period
    assert y[0] < 0.2 and y[1] == pytest.approx(-e * 0.1, rel=1e-3)


def test_gain_errors_and_bias_in_the_field(platform):
    fx = PlantEffectsConfig(coil_gain_std=0.05, force_model_bias=-0.1, seed=4)
    g = coil_gains(64, fx)
    assert g.shape == (64,) and 0.02 < np.std(g) < 0.08
    np.testing.assert_array_equal(g, coil_gains(64, fx))  # seeded
    ff = CoilForceField(platform, 1, gains=g, bias=-0.1)
    ctx = ff.CreateDefaultContext()
    i = np.linspace(0, 0.3, 64)
    r = np.array([0.06, 0.07])
    ff.GetInputPort("coil_currents").FixValue(ctx, i)
    ff.GetInputPort("ball_positions").FixValue(ctx, r)
    expected = 0.9 * platform.G(r) @ (g * platform.f(i) ** 2)
    np.testing.assert_allclose(ff.GetOutputPort("forces").Eval(ctx), expected, rtol=1e-12)


def test_current_lag_is_first_order_and_quantised():
    tau, q = 0.005, 0.001
    b = DiagramBuilder()
    cmd = np.full(4, 0.2004)
    src = b.AddSystem(ConstantVectorSource(cmd))
    drv = b.AddSystem(CoilDriver(4, lag_s=tau, quantum_a=q))
    b.Connect(src.get_output_port(), drv.GetInputPort("commanded_currents"))
    d = b.Build()
    sim = Simulator(d)
    out = drv.GetOutputPort("coil_currents")
    for t in (0.002, 0.01):
        sim.AdvanceTo(t)
        i = out.Eval(drv.GetMyContextFromRoot(sim.get_context()))
        np.testing.assert_allclose(i, 0.200 * (1 - np.exp(-t / tau)), rtol=1e-12)  # the exact lag
    assert CoilDriver(2, quantum_a=0.01).quantize([0.123, 0.127]).tolist() == pytest.approx([0.12, 0.13])


def test_current_lag_follows_command_changes_between_advances_and_at_discrete_updates():
    # a command step at t1: from i(t1) towards the new command with the same time constant
    tau = 0.005
    drv = CoilDriver(1, lag_s=tau)
    b = DiagramBuilder()
    b.AddSystem(drv)
    b.ExportInput(drv.GetInputPort("commanded_currents"))
    d = b.Build()
    sim = Simulator(d)
    ctx = sim.get_mutable_context()
    d.get_input_port(0).FixValue(ctx, [0.3])
    sim.AdvanceTo(0.004)
    i1 = 0.3 * (1 - np.exp(-0.004 / tau))
    drv.hold(drv.GetMyMutableContextFromRoot(ctx))  # the emulator does this before a new packet acts
    d.get_input_port(0).FixValue(ctx, [0.1])
    sim.AdvanceTo(0.011)
    i = drv.GetOutputPort("coil_currents").Eval(drv.GetMyContextFromRoot(sim.get_context()))
    np.testing.assert_allclose(i, [0.1 + (i1 - 0.1) * np.exp(-0.007 / tau)], rtol=1e-12)
    # in a diagram the command changes at a discrete update (a zero-order hold of a ramp):
    # the same exact lag as integrating the ODE finely
    from pydrake.systems.primitives import Integrator, ZeroOrderHold

    b = DiagramBuilder()
    src = b.AddSystem(ConstantVectorSource([10.0]))
    ramp = b.AddSystem(Integrator(1))  # 10 A/s
    zoh = b.AddSystem(ZeroOrderHold(0.01, 1))
    drv = b.AddSystem(CoilDriver(1, lag_s=tau))
    ode = b.AddSystem(Integrator(1))  # di/dt = (cmd - i) / tau integrated by the simulator
    from pydrake.systems.primitives import Adder, Gain

    err = b.AddSystem(Adder(2, 1))
    neg = b.AddSystem(Gain(-1.0, 1))
    scale = b.AddSystem(Gain(1.0 / tau, 1))
    b.Connect(src.get_output_port(), ramp.get_input_port())
    b.Connect(ramp.get_output_port(), zoh.get_input_port())
    b.Connect(zoh.get_output_port(), drv.GetInputPort("commanded_currents"))
    b.Connect(zoh.get_output_port(), err.get_input_port(0))
    b.Connect(ode.get_output_port(), neg.get_input_port())
    b.Connect(neg.get_output_port(), err.get_input_port(1))
    b.Connect(err.get_output_port(), scale.get_input_port())
    b.Connect(scale.get_output_port(), ode.get_input_port())
    d = b.Build()
    sim = Simulator(d)
    sim.get_mutable_integrator().set_target_accuracy(1e-10)
    sim.AdvanceTo(0.055)
    c = sim.get_context()
    exact = drv.GetOutputPort("coil_currents").Eval(drv.GetMyContextFromRoot(c))
    fine = ode.get_output_port().Eval(ode.GetMyContextFromRoot(c))
    assert 0.3 < exact[0] < 0.5
    np.testing.assert_allclose(exact, fine, rtol=1e-6)


def test_realistic_config_loads_with_every_effect_on():
    cfg = load_system_config("systems/realistic.yaml")
    p = cfg.plant
    assert all([p.rolling_resistance, p.viscous_drag_n_s_per_m, p.coil_gain_std, p.force_model_bias,
                p.current_lag_s, p.current_quantum_a, p.mass_error, p.walls])
    assert cfg.sensor.noise_std_m > 0 and cfg.sensor.delay_steps > 0 and cfg.sensor.drop_probability > 0


def test_quantisation_without_lag_passes_rounded_currents():
    b = DiagramBuilder()
    src = b.AddSystem(ConstantVectorSource(np.array([0.1234, 0.0])))
    drv = b.AddSystem(CoilDriver(2, lag_s=0.0, quantum_a=0.01))
    b.Connect(src.get_output_port(), drv.GetInputPort("commanded_currents"))
    from pydrake.systems.primitives import Integrator

    integ = b.AddSystem(Integrator(2))  # continuous state elsewhere: derivatives of every system are asked
    b.Connect(drv.GetOutputPort("coil_currents"), integ.get_input_port())
    sim = Simulator(b.Build())
    sim.AdvanceTo(0.05)
    np.testing.assert_allclose(integ.get_output_port().Eval(integ.GetMyContextFromRoot(sim.get_context())),
                               [0.12 * 0.05, 0.0], rtol=1e-9)
    np.testing.assert_allclose(drv.GetOutputPort("coil_currents").Eval(
        drv.GetMyContextFromRoot(sim.get_context())), [0.12, 0.0])
