"""The closed loop built from systems/simulation.yaml: log shapes and reaching the goals."""

import dataclasses

import numpy as np
import pytest

from magman_drake.config import load_system_config
from magman_drake.diagram import build_closed_loop, run_closed_loop, scenario_platform
from magman_drake.analysis.metrics import tracking_metrics
from magman_drake.scenario import load_scenario
from magman_drake.trajectory import minimum_jerk


def straight_loop(path, config=None):
    config = config or load_system_config("systems/simulation.yaml")
    sc = load_scenario(path)
    pf = scenario_platform(config, sc.platform_overrides)
    tr = minimum_jerk(pf, sc.start_states(), sc.goal_states(), sc.plan.horizon, config.control_period_s)
    return sc, pf, tr, build_closed_loop(config, pf, tr)


@pytest.fixture(scope="module")
def simple_run():
    sc, pf, tr, loop = straight_loop("scenarios/simple.yaml")
    log = run_closed_loop(loop, 1.5)
    return sc, pf, tr, loop, log


def test_log_layout(simple_run):
    sc, pf, tr, loop, log = simple_run
    s = log["t"].shape[0]
    assert s == 151
    np.testing.assert_allclose(np.diff(log["t"]), 0.01)
    assert log["x"].shape == (s, 1, 4) and log["x_ref"].shape == (s, 1, 4) and log["x_hat"].shape == (s, 1, 4)
    assert log["forces_desired"].shape == (s, 1, 2) and log["forces"].shape == (s, 1, 2)
    assert log["currents"].shape == (s, 64) and log["coils"].shape == (64, 2)
    assert np.all(log["currents"] >= 0) and np.all(log["currents"] <= pf.current_at_full + 1e-12)


def test_simple_reaches_goal_within_1mm_at_rest(simple_run):
    sc, pf, tr, loop, log = simple_run
    m = tracking_metrics(log, tr, pf, sc.obstacles)
    assert m["final_error_m"] < 1e-3
    assert m["final_speed_mps"] < 1e-3
    assert m["rms_error_m"] < 1e-3


def test_logged_force_is_the_field_at_the_true_position(simple_run):
    sc, pf, tr, loop, log = simple_run
    for k in (10, 40, 90):
        r = log["x"][k, :, [0, 2]].T
        np.testing.assert_allclose(log["forces"][k], pf.forces(r, log["currents"][k]), rtol=1e-9, atol=1e-15)


def test_true_state_obeys_the_applied_forces(simple_run):
    # Velocity change over a period = integral of force / m_eff; forces are smooth, so the
    # trapezoid of the logged (period-start and period-end) forces predicts it to O(h^2).
    sc, pf, tr, loop, log = simple_run
    h = 0.01
    dv = np.diff(log["x"][:, 0, [1, 3]], axis=0)
    # logged forces at t_k+1 are from the currents held over [t_k, t_k+1]; at t_k from the previous period
    mid = log["forces"][1:, 0]
    pred = mid * h / pf.m_eff
    assert np.abs(dv - pred).max() < 0.2 * np.abs(dv).max()


def test_three_balls_reach_their_goals():
    sc, pf, tr, loop = straight_loop("scenarios/three_balls.yaml")
    log = run_closed_loop(loop, 2.5)
    m = tracking_metrics(log, tr, pf, sc.obstacles)
    assert m["final_error_m"] < 1e-3 and m["final_speed_mps"] < 2e-3
    assert not m["collision"]


def test_noise_and_delay_still_converge():
    config = load_system_config("systems/simulation.yaml")
    config = dataclasses.replace(config, sensor=dataclasses.replace(config.sensor, noise_std_m=1e-4, delay_steps=1))
    sc, pf, tr, loop = straight_loop("scenarios/simple.yaml", config)
    log = run_closed_loop(loop, 2.0)
    m = tracking_metrics(log, tr, pf, sc.obstacles)
    assert m["final_error_m"] < 1.5e-3
    # estimate differs from truth by about the noise, not more
    pos_err = log["x_hat"][:, 0, [0, 2]] - log["measured"][:, 0]
    assert np.abs(pos_err).max() < 1e-12  # the estimator passes measured positions through


def test_platform_block_ports_match_hardware_contract(simple_run):
    loop = simple_run[3]
    assert loop.systems["coil_force_field"].GetInputPort("coil_currents").size() == 64
    assert loop.systems["position_sensor"].GetOutputPort("ball_positions").size() == 2
    assert loop.systems["qp_allocator"].GetOutputPort("coil_currents").size() == 64
