"""LQR tracker: gain optimality, closed-loop stability and damping, the control law."""

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from magman_drake.config import TrackerConfig
from magman_drake.platform import Platform
from magman_drake.tracker import LqrTracker, lqr_gain


@pytest.fixture(scope="module")
def platform():
    return Platform()


def test_gain_matches_scipy_riccati_in_scaled_units(platform):
    cfg = TrackerConfig()
    K = lqr_gain(platform, 0.01, cfg)
    Ad, Bd = platform.discrete_double_integrator(0.01)
    sx = np.diag(1 / np.array([1e-3, 1e-2, 1e-3, 1e-2]))
    su = np.diag([100.0, 100.0])
    A = sx @ Ad @ np.linalg.inv(sx)
    B = sx @ Bd @ np.linalg.inv(su)
    Q, R = np.diag(cfg.q), np.diag(cfg.r)
    P = solve_discrete_are(A, B, Q, R)
    Ks = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    np.testing.assert_allclose(K, np.linalg.inv(su) @ Ks @ sx, rtol=1e-8, atol=1e-9)
    assert K[0, 2] == 0 and K[1, 0] == 0  # axes decoupled


def test_closed_loop_eigenvalues_inside_unit_circle_and_well_damped(platform):
    K = lqr_gain(platform, 0.01, TrackerConfig())
    Ad, Bd = platform.discrete_double_integrator(0.01)
    eig = np.linalg.eigvals(Ad - Bd @ K)
    assert np.all(np.abs(eig) < 1)
    s = np.log(eig[:2].astype(complex)) / 0.01  # continuous equivalent of the x-axis poles
    wn = np.sqrt(np.prod(np.abs(s)))
    zeta = -np.sum(s.real) / (2 * wn)
    assert 8 < wn < 30  # rad/s
    assert 0.7 < zeta < 1.5


def test_control_law(platform):
    K = lqr_gain(platform, 0.01, TrackerConfig())
    tr = LqrTracker(K, 2)
    assert tr.GetOutputPort("desired_forces").size() == 4
    ctx = tr.CreateDefaultContext()
    rng = np.random.default_rng(3)
    xh, xr, ur = rng.normal(size=8) * 1e-3, rng.normal(size=8) * 1e-3, rng.normal(size=4) * 1e-2
    tr.GetInputPort("estimated_states").FixValue(ctx, xh)
    tr.GetInputPort("reference_states").FixValue(ctx, xr)
    tr.GetInputPort("reference_forces").FixValue(ctx, ur)
    out = tr.GetOutputPort("desired_forces").Eval(ctx)
    expected = np.concatenate([ur[2 * k:2 * k + 2] - K @ (xh - xr)[4 * k:4 * k + 4] for k in range(2)])
    np.testing.assert_allclose(out, expected)
