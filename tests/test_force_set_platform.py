"""The force-set platform seam: object dynamics against closed forms, the disc polygon, both
platforms' allocators against their models, and first-order plan files."""

import numpy as np
import pytest

from magman_drake.model.acouman_platform import AcouManPlatform
from magman_drake.model.depman_platform import DepManPlatform
from magman_drake.model.force_set_platform import ForceSetPlatform, ObjectDynamics, disc_polygon
from magman_drake.trajectory import Trajectory


def test_first_order_discretisation_is_the_mobility_times_the_step():
    Ad, Bd = ObjectDynamics(order=1, gain=5.4426e5).discrete(0.04)
    assert np.allclose(Ad, np.eye(2))
    assert np.allclose(Bd, 5.4426e5 * 0.04 * np.eye(2))


def test_damped_second_order_discretisation_matches_the_closed_form():
    d, g, h = 1.9286, 4347.8, 0.02
    Ad, Bd = ObjectDynamics(order=2, gain=g, drag_per_s=d).discrete(h)
    e = np.exp(-d * h)
    # x(h) = x0 + v0 (1 - e)/d + g F (h/d - (1 - e)/d^2), v(h) = e v0 + g F (1 - e)/d
    assert Ad[0, 1] == pytest.approx((1 - e) / d, rel=1e-12)
    assert Ad[1, 1] == pytest.approx(e, rel=1e-12)
    assert Bd[0, 0] == pytest.approx(g * (h / d - (1 - e) / d ** 2), rel=1e-9)
    assert Bd[1, 0] == pytest.approx(g * (1 - e) / d, rel=1e-12)
    assert np.allclose(Ad[2:, 2:], Ad[:2, :2]) and np.allclose(Bd[2:, 1], Bd[:2, 0])


def test_disc_polygon_is_inscribed():
    A, b = disc_polygon(2.0, 16)
    angles = np.linspace(0, 2 * np.pi, 721)
    on_circle = 2.0 * np.column_stack([np.cos(angles), np.sin(angles)])
    worst = (A @ on_circle.T - b[:, None]).max(axis=0)
    assert worst.min() >= -1e-12      # no point of the circle strictly inside: the polygon is within the disc
    vertices = 2.0 * np.column_stack([np.cos(2 * np.pi * np.arange(16) / 16), np.sin(2 * np.pi * np.arange(16) / 16)])
    assert np.all(A @ vertices.T <= b[:, None] + 1e-12)   # its vertices on the circle


@pytest.mark.parametrize("make, r, F", [
    (DepManPlatform, [[0.7e-3, 0.6e-3]], [[0.5e-9, -0.3e-9]]),
    (AcouManPlatform, [[0.02, 0.03], [0.05, 0.035]], [[6e-6, 2e-6], [-1e-6, -8e-6]]),
])
def test_allocators_reach_the_force_their_platform_recomputes(make, r, F):
    platform = make()
    assert isinstance(platform, ForceSetPlatform)
    r, F = np.array(r), np.array(F)
    a = platform.make_allocator(len(r)).solve(r, F)
    assert a.success
    assert np.allclose(a.force, F, rtol=0, atol=1e-3 * np.abs(F).max())
    assert np.allclose(platform.input_force(r, a.inputs, a.detail), a.force, rtol=1e-9, atol=1e-18)
    assert a.inputs.shape == (platform.actuator_positions.shape[0],)


def test_acouman_separation_keeps_the_pressure_points_apart():
    p = AcouManPlatform()
    # two balls at the minimum distance pushed apart: their points, between them, still 35 mm apart
    r = np.array([[0.02, 0.03], [0.02 + p.min_separation_m, 0.03]])
    pts = p.make_allocator(2).push.inputs_for(r, np.array([[-1e-6, 0.0], [1e-6, 0.0]])).reshape(2, 3)
    assert np.linalg.norm(pts[0, :2] - pts[1, :2]) == pytest.approx(p.params.min_point_separation_m)


def test_first_order_trajectory_round_trips_with_its_inputs(tmp_path):
    t = np.linspace(0, 1, 5)
    x = np.zeros((5, 2, 2))
    x[:, 0, 0] = np.linspace(0, 1e-4, 5)
    traj = Trajectory(t=t, x=x, u=np.ones((4, 2, 2)) * 1e-10, inputs=np.full((4, 3), 0.5),
                      actuators=np.zeros((3, 2)), input_detail={"pressure_points": np.ones((4, 2, 3))})
    assert traj.positions().shape == (5, 2, 2) and traj.positions()[-1, 0, 0] == 1e-4
    traj.save(str(tmp_path / "p.npz"))
    back = Trajectory.load(str(tmp_path / "p.npz"))
    assert back.state_width == 2
    assert np.array_equal(back.inputs, traj.inputs) and np.array_equal(back.actuators, traj.actuators)
    assert np.array_equal(back.input_detail["pressure_points"], traj.input_detail["pressure_points"])
