"""LQR tracker: gain optimality, closed-loop stability and damping, the control law."""

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from magman_drake.config import TrackerConfig
from magman_drake.model.platform import Platform
from magman_drake.control.tracker import LqrTracker, lqr_gain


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


def mpc_case(platform, H=6):
    from magman_drake.control.tracker import MpcProblem
    from magman_drake.trajectory import minimum_jerk

    tr = minimum_jerk(platform, [[0.04, 0, 0.06, 0]], [[0.09, 0, 0.08, 0]], 1.0)
    prob = MpcProblem(platform, 0.01, TrackerConfig(), H)
    k = 30
    x0 = tr.x[k, 0] + np.array([5e-4, -2e-3, -3e-4, 1e-3])
    return prob, x0, tr.x[k:k + H + 1, 0], tr.u[k:k + H, 0]


def test_mpc_condensed_prediction_matches_a_rollout(platform):
    prob, x0, xr, ur = mpc_case(platform)
    A, b, G, coils = prob.condensed(x0, xr, ur)
    rng = np.random.default_rng(2)
    v = rng.uniform(0, 1, A.shape[1])
    # roll the dynamics with u_j = G_j v_j and compare the weighted state errors A v - b
    x = x0.copy()
    Ad, Bd = platform.discrete_double_integrator(0.01)
    vv = v.reshape(prob.H, -1)
    for j in range(prob.H):
        x = Ad @ x + Bd @ (G[j] @ vv[j])
        if j < prob.H - 1:
            expected = prob.sqQ * prob.sx * (x - xr[j + 1])
            np.testing.assert_allclose((A @ v - b)[4 * j:4 * j + 4], expected, rtol=1e-9, atol=1e-9)
    # force rows: sqrt(R) (u - u*) in cN
    f = (A @ v - b)[4 * prob.H:].reshape(prob.H, 2)
    np.testing.assert_allclose(f, prob.sqR * prob.su * (np.einsum("hak,hk->ha", G, vv) - ur), atol=1e-9)


def test_mpc_meets_its_constraints_and_is_optimal(platform):
    from scipy.optimize import lsq_linear

    prob, x0, xr, ur = mpc_case(platform)
    force, vv, coils = prob.solve(0, x0, xr, ur)
    assert np.all(vv >= 0) and np.all(vv <= 1)
    np.testing.assert_allclose(force, platform.G(x0[[0, 2]], coils) @ vv[0])
    A, b, G, _ = prob.condensed(x0, xr, ur)
    n = A.shape[1]
    ref = lsq_linear(np.vstack([A, np.sqrt(prob.mu) * np.eye(n)]), np.concatenate([b, np.zeros(n)]),
                     bounds=(0, 1), method="bvls", tol=1e-14)

    def cost(v):
        return 0.5 * np.sum((A @ v - b) ** 2) + 0.5 * prob.mu * v @ v

    assert cost(vv.ravel()) <= cost(ref.x) * (1 + 1e-9) + 1e-12
