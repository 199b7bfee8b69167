"""Tracking metrics on a hand-made log with known answers."""

import numpy as np
import pytest

from magman_drake.analysis.metrics import saturated_fraction, tracking_metrics
from magman_drake.model.platform import Platform
from magman_drake.scenario import Circle
from magman_drake.trajectory import Trajectory


def hand_log():
    t = np.arange(0, 1.01, 0.1)  # 11 samples
    s = len(t)
    x = np.zeros((s, 2, 4))
    x[:, 0, 0] = 0.05 + 0.01 * t  # ball 0 drifts along x
    x[:, 0, 2] = 0.05
    x[:, 1, 0] = 0.05
    x[:, 1, 2] = 0.08
    xr = x.copy()
    xr[:, 0, 0] = 0.05  # reference holds ball 0 still: error 0.01 t
    x[-1, 0, 1] = 0.003  # final speed 3 mm/s
    return {"t": t, "x": x, "x_ref": xr}, t


def test_hand_made_log():
    log, t = hand_log()
    traj = Trajectory(t=[0.0, 0.5], x=log["x_ref"][[0, 5]], u=np.zeros((1, 2, 2)))
    pf = Platform()
    m = tracking_metrics(log, traj, pf, [Circle(np.array([0.05, 0.12]), 0.01)])
    err = 0.01 * t
    assert m["rms_error_m"] == pytest.approx(np.sqrt(np.mean(np.concatenate([err, np.zeros_like(err)]) ** 2)))
    assert m["max_error_m"] == pytest.approx(0.01)
    assert m["final_error_m"] == pytest.approx(0.01)
    assert m["final_speed_mps"] == pytest.approx(0.003)
    # ball 0 leaves the 1 mm band at t = 0.1 (error 0.1 mm/0.1 s ... 1 mm at t = 0.1 s -> outside after)
    assert m["settling_time_s"] == float("inf")
    # ball 1 at (0.05, 0.08); ball 0 from (0.05, 0.05): separation 30 mm at t = 0
    assert m["min_separation_m"] == pytest.approx(0.03)
    # ball 1 centre 40 mm from the circle's centre: 30 mm to its edge, 20 mm from the ball's surface
    assert m["min_clearance_m"] == pytest.approx(0.02)
    assert not m["collision"]


def test_settling_time_after_the_plan():
    t = np.arange(0, 2.001, 0.01)
    x = np.zeros((len(t), 1, 4))
    x[:, 0, 0] = 0.1 + 0.005 * np.exp(-(t - 1.0).clip(0) / 0.2)  # 5 mm off, decaying after t = 1
    log = {"t": t, "x": x, "x_ref": x.copy()}
    goal = np.array([[0.1, 0.0, 0.0, 0.0]])
    traj = Trajectory(t=[0.0, 1.0], x=np.stack([goal, goal]), u=np.zeros((1, 1, 2)))
    m = tracking_metrics(log, traj, Platform())
    # 5 mm * exp(-s / 0.2) = 1 mm  ->  s = 0.2 ln 5
    assert m["settling_time_s"] == pytest.approx(0.2 * np.log(5), abs=0.011)


def test_saturated_fraction_counts_unachieved_forces():
    pf = Platform()
    pos = np.array([[[0.06, 0.07]]] * 3)
    cur = np.zeros((3, 64))
    cur[1:, 26] = 0.2  # coil (2, 3) at (50, 75) mm, about 30 mN on the ball
    achieved = pf.forces(pos[0], cur[1])[0]
    fd = np.array([[achieved], [achieved * 2.0], [achieved]])  # sample 1 asks for twice what it got
    log = {"forces_desired": fd, "currents": cur, "measured": pos}
    assert saturated_fraction(log, pf) == pytest.approx(0.5)


def test_first_order_log_on_a_force_set_platform():
    """DEPMan's states are [x, y]: positions read as they are, the final speed from the last two
    samples, the settling band a tenth of the particle's radius (2.5 um), the workspace its own."""
    from magman_drake.model.depman_platform import DepManPlatform

    p = DepManPlatform()
    t = np.arange(0.0, 2.001, 0.04)
    x = np.zeros((len(t), 1, 2))
    x[:, 0, 0] = 0.7e-3 + 4e-6 * np.exp(-(t - 1.0).clip(0) / 0.1)  # 4 um off, decaying after t = 1
    x[:, 0, 1] = 0.6e-3
    goal = np.array([[[0.7e-3, 0.6e-3]]])
    traj = Trajectory(t=[0.0, 1.0], x=np.concatenate([goal, goal]), u=np.zeros((1, 1, 2)))
    m = tracking_metrics({"t": t, "x": x, "x_ref": np.broadcast_to(goal, x.shape)}, traj, p)
    assert m["final_error_m"] == pytest.approx(4e-6 * np.exp(-1.0 / 0.1))
    assert m["max_error_m"] == pytest.approx(4e-6)
    # 4 um exp(-s / 0.1 s) = 2.5 um  ->  s = 0.1 ln 1.6, on the 40 ms grid
    assert m["settling_time_s"] == pytest.approx(0.1 * np.log(1.6), abs=0.041)
    assert m["final_speed_mps"] == pytest.approx((x[-2, 0, 0] - x[-1, 0, 0]) / 0.04)
    assert m["left_plate"] == []
    x[10:, 0, 1] = 0.1e-3  # below the workspace (0.2 mm inside the outer electrodes)
    out = tracking_metrics({"t": t, "x": x, "x_ref": x}, traj, p)["left_plate"]
    assert out == [{"ball": 0, "time_s": pytest.approx(0.4), "position_m": [pytest.approx(x[10, 0, 0]), 0.1e-3]}]


def test_saturated_fraction_of_a_force_set_log():
    from magman_drake.model.acouman_platform import AcouManPlatform

    p = AcouManPlatform()
    fd = np.array([[[5e-6, 0.0]], [[5e-6, 0.0]], [[0.0, 0.0]]])
    fa = np.array([[[0.0, 0.0]], [[5e-6, 0.0]], [[4.0e-6, 0.0]]])  # logged one sample after the request
    # sample 0 reached exactly; sample 1 got 4 uN of 5 (short by 1 uN > 5 % of 5 + 1 % of 13.7 uN)
    assert saturated_fraction({"forces_desired": fd, "forces_allocated": fa}, p) == pytest.approx(0.5)
