"""Trajectories: the minimum-jerk reference, held references, npz round trip, the source system."""

import numpy as np
import pytest

from magman_drake.model.platform import Platform
from magman_drake.trajectory import Trajectory, TrajectorySource, knot_count, minimum_jerk


@pytest.fixture(scope="module")
def platform():
    return Platform()


def test_knot_count():
    assert knot_count(1.0, 0.01) == 101
    assert knot_count(0.44, 0.01) == 45
    assert knot_count(0.445, 0.01) == 46


def test_minimum_jerk_boundaries_and_dynamics(platform):
    starts = np.array([[0.0, 0.0, 0.05, 0.0], [0.1, 0.05, 0.1, 0.0]])
    goals = np.array([[0.0875, 0.0, 0.05, 0.0], [0.05, 0.0, 0.15, -0.02]])
    tr = minimum_jerk(platform, starts, goals, 1.0, 0.01)
    assert tr.x.shape == (101, 2, 4) and tr.u.shape == (100, 2, 2)
    np.testing.assert_allclose(tr.x[0], starts, atol=1e-15)
    np.testing.assert_allclose(tr.x[-1], goals, atol=1e-12)
    # the minimum-jerk profile: midpoint is half way, peak speed 1.875 d / T
    np.testing.assert_allclose(tr.x[50, 0, 0], 0.04375)
    np.testing.assert_allclose(tr.x[50, 0, 1], 1.875 * 0.0875)
    # held forces reproduce the knot velocities exactly
    h = 0.01
    np.testing.assert_allclose(tr.x[1:, :, [1, 3]], tr.x[:-1, :, [1, 3]] + tr.u * h / platform.m_eff, atol=1e-12)
    # and positions to O(h^3 jerk)
    Ad, Bd = platform.discrete_double_integrator(h)
    pred = np.einsum("ij,nmj->nmi", Ad, tr.x[:-1]) + np.einsum("ij,nmj->nmi", Bd, tr.u)
    assert np.abs(pred - tr.x[1:])[:, :, [0, 2]].max() < 1e-5


def test_reference_held_then_final_state_with_zero_force(platform):
    tr = minimum_jerk(platform, [[0, 0, 0, 0]], [[0.05, 0, 0, 0]], 0.5, 0.01)
    x, u = tr.reference_at(0.0149)
    np.testing.assert_allclose(x, tr.x[1])
    np.testing.assert_allclose(u, tr.u[1])
    x, u = tr.reference_at(0.7)
    np.testing.assert_allclose(x, tr.x[-1])
    assert np.all(u == 0)
    src = TrajectorySource(tr)
    ctx = src.CreateDefaultContext()
    ctx.SetTime(0.2)
    np.testing.assert_allclose(src.GetOutputPort("reference_states").Eval(ctx), tr.x[20].ravel())
    np.testing.assert_allclose(src.GetOutputPort("reference_forces").Eval(ctx), tr.u[20].ravel())


def test_npz_round_trip(tmp_path, platform):
    tr = minimum_jerk(platform, [[0, 0, 0, 0]], [[0.05, 0, 0, 0]], 0.3, 0.01)
    tr.v = np.full((tr.u.shape[0], 3), 0.5)
    tr.coils = platform.coil_positions[:3]
    tr.report["status"] = "ok"
    tr.save(tmp_path / "t.npz")
    back = Trajectory.load(tmp_path / "t.npz")
    np.testing.assert_array_equal(back.x, tr.x)
    np.testing.assert_array_equal(back.v, tr.v)
    assert back.report["status"] == "ok"


def test_shape_validation():
    with pytest.raises(ValueError, match="u must be"):
        Trajectory(t=np.arange(3), x=np.zeros((3, 1, 4)), u=np.zeros((3, 1, 2)))


def test_concatenate_joins_in_time_and_refuses_gaps(platform):
    from magman_drake.trajectory import concatenate

    a = minimum_jerk(platform, [[0, 0, 0, 0]], [[0.05, 0, 0, 0]], 0.3)
    b = minimum_jerk(platform, [[0.05, 0, 0, 0]], [[0.05, 0, 0.04, 0]], 0.2)
    c = concatenate(a, b)
    assert c.t.shape == (31 + 20,) and c.u.shape == (50, 1, 2)
    np.testing.assert_allclose(c.t[-1], 0.5)
    np.testing.assert_allclose(c.reference_at(0.35)[0], b.x[5])
    np.testing.assert_allclose(c.reference_at(0.25)[1], a.u[25])
    with pytest.raises(ValueError, match="do not meet"):
        concatenate(b, a)


def test_coil_reach_is_the_farthest_active_coil_from_its_nearest_ball(platform):
    tr = minimum_jerk(platform, [[0.0, 0, 0.0, 0], [0.1, 0, 0.1, 0]], [[0.0, 0, 0.0, 0], [0.1, 0, 0.1, 0]], 0.05)
    tr.coils = np.array([[0.0, 0.03], [0.1, 0.05], [0.175, 0.175]])
    tr.v = np.zeros((tr.u.shape[0], 3))
    assert np.isnan(tr.coil_reach())
    tr.v[:, 0] = 0.5  # 30 mm from ball 0
    tr.v[2, 1] = 0.9  # 50 mm from ball 1
    assert tr.coil_reach() == pytest.approx(0.05)
