"""Plots: the data helpers' values, and that every figure is written from a synthetic log."""

import os

import numpy as np
import pytest

from magman_drake.analysis import maps
from magman_drake.analysis import plots
from magman_drake.model.platform import Platform
from magman_drake.scenario import Circle, Rectangle
from magman_drake.trajectory import Trajectory, minimum_jerk

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def platform():
    return Platform()


@pytest.fixture(scope="module")
def coarse_maps(platform):
    return maps.force_maps(platform, resolution_m=0.025)


def synthetic_log(platform, active=(1, 9, 18)):
    ref = minimum_jerk(platform, [[0.025, 0, 0.0875, 0], [0.15, 0, 0.15, 0]],
                       [[0.1125, 0, 0.0875, 0], [0.05, 0, 0.05, 0]], 0.5)
    s = len(ref.t)
    offset = np.zeros((s, 2, 4))
    offset[:, 0, 0] = 0.003 * ref.t  # ball 0 lags 3 mm/s in x
    offset[:, 1, 2] = -0.004  # ball 1 is 4 mm low in y throughout
    currents = np.zeros((s, platform.num_coils))
    currents[:, list(active)] = 0.2 * np.sin(np.linspace(0, np.pi, s))[:, None]
    currents[:, 40] = 5e-4  # below the 1 mA threshold: not 'active'
    f_des = np.concatenate([ref.u, ref.u[-1:]])
    return {"t": ref.t, "x": ref.x + offset, "x_ref": ref.x, "x_hat": ref.x + offset + 1e-4,
            "forces_desired": f_des, "forces": 0.9 * f_des, "currents": currents,
            "coils": platform.coil_positions}


def assert_png(path):
    assert os.path.exists(path)
    with open(path, "rb") as fh:
        assert fh.read(8) == PNG
    assert os.path.getsize(path) > 10_000


def test_helpers(platform):
    log = synthetic_log(platform)
    np.testing.assert_array_equal(plots.active_coils(log["currents"]), [1, 9, 18])
    np.testing.assert_array_equal(plots.active_coils(log["currents"], threshold_a=1e-4), [1, 9, 18, 40])
    np.testing.assert_array_equal(plots.active_coils(-log["currents"]), [1, 9, 18])  # |i|
    grid = plots.coil_grid_indices(platform.coil_positions)
    n = np.arange(platform.num_coils)
    np.testing.assert_array_equal(grid, np.column_stack([n % 8, n // 8]))  # row-major platform order
    assert plots.coil_labels([9, 63], platform.coil_positions) == ["coil 9 (1,1)", "coil 63 (7,7)"]
    err = plots.tracking_error(log["x"], log["x_ref"])
    np.testing.assert_allclose(err[:, 0], 0.003 * log["t"], atol=1e-15)
    np.testing.assert_allclose(err[:, 1], 0.004, rtol=1e-12)
    f = plots.force_magnitudes([[[3.0, 4.0]]])
    assert f.shape == (1, 1) and f[0, 0] == 5.0


def test_check_log_names_the_field(platform):
    log = synthetic_log(platform)
    bad = dict(log)
    del bad["x_ref"]
    with pytest.raises(plots.PlotError, match="'x_ref'"):
        plots.check_log(bad)
    bad = dict(log, forces=log["forces"][:, :1])
    with pytest.raises(plots.PlotError, match="'forces'"):
        plots.check_log(bad)
    bad = dict(log, currents=log["currents"][:-1])
    with pytest.raises(plots.PlotError, match="'currents'"):
        plots.check_log(bad)


def test_plot_tracking_and_currents_from_npz(tmp_path, platform):
    np.savez(tmp_path / "log.npz", **synthetic_log(platform))
    with np.load(tmp_path / "log.npz") as log:
        out = plots.plot_tracking(log, str(tmp_path / "fig"))
        cur = plots.plot_currents(log, str(tmp_path / "fig"))
    assert [os.path.basename(p) for p in out] == ["tracking_ball0.png", "tracking_ball1.png", "tracking_paths.png"]
    for p in out + [cur]:
        assert_png(p)
    # A log without forces or estimates still plots.
    log = synthetic_log(platform)
    for k in ("forces", "forces_desired", "x_hat", "coils"):
        del log[k]
    assert_png(plots.plot_currents(log, str(tmp_path / "fig2")))
    assert len(plots.plot_tracking(log, str(tmp_path / "fig2"))) == 3


def test_plot_plan(tmp_path, platform, coarse_maps):
    ref = minimum_jerk(platform, [[0.0, 0, 0.0, 0]], [[0.175, 0, 0.175, 0]], 0.3)
    near = platform.coils_near([[0.0875, 0.0875]], 0.03)  # a subset of the coils as v's columns
    v = np.zeros((len(ref.t) - 1, len(near)))
    v[:, 2] = np.linspace(0, 1, len(ref.t) - 1)
    traj = Trajectory(ref.t, ref.x, ref.u, v=v, coils=platform.coil_positions[near])
    obstacles = [Circle(np.array([0.05, 0.1]), 0.015), Rectangle(np.array([0.12, 0.02]), np.array([0.16, 0.05]))]
    cover = [((0.13, 0.035), 0.015), ((0.15, 0.035), 0.015)]
    rrt = ref.positions()[::5] + 0.002
    out = plots.plot_plan(traj, platform, obstacles, str(tmp_path), rrt_path=rrt, cover=cover, maps=coarse_maps)
    assert [os.path.basename(p) for p in out] == ["plan_paths.png", "plan_forces.png"]
    for p in out:
        assert_png(p)
    # The v columns are labelled with the platform's coil index and grid position.
    labels = plots._plan_coil_labels([2], traj, platform)
    n = near[2]
    assert labels == [f"coil {n} ({n % 8},{n // 8})"]
    with pytest.raises(plots.PlotError, match="rrt_path"):
        plots.plot_plan(traj, platform, obstacles, str(tmp_path), rrt_path=np.zeros((4, 3, 2)), maps=coarse_maps)
    with pytest.raises(plots.PlotError, match=r"cover\[0\]"):
        plots.plot_plan(traj, platform, obstacles, str(tmp_path), cover=[(1.0,)], maps=coarse_maps)


def test_plan_activations_from_currents(platform):
    ref = minimum_jerk(platform, [[0.0, 0, 0.0, 0]], [[0.025, 0, 0.0, 0]], 0.05)
    i = np.full((len(ref.t) - 1, platform.num_coils), platform.current_at_full)
    traj = Trajectory(ref.t, ref.x, ref.u, currents=i)
    np.testing.assert_allclose(plots.plan_activations(traj, platform), 1.0, rtol=1e-9)


def test_a_ball_on_a_line_is_drawn_flat_not_as_float_noise(tmp_path, platform, monkeypatch):
    """y stays at 87.5 mm up to 1e-14 m of noise: its axis spans at least 1 mm, and the
    error axis at least 0.01 mm (it used to zoom onto the noise)."""
    import matplotlib.pyplot as plt
    log = synthetic_log(platform)
    log["x"] = log["x_ref"].copy()
    log["x"][:, 0, 2] += 1e-14 * np.sin(np.arange(len(log["t"])))
    log["x_hat"] = log["x"].copy()
    spans = []
    real_save = plots.save_plot

    def spy(fig, path):
        if "tracking_ball0" in path:
            spans.extend(ax.get_ylim() for ax in fig.axes)
        return real_save(fig, path)

    monkeypatch.setattr(plots, "save_plot", spy)
    plots.plot_tracking(log, str(tmp_path / "flat"))
    (x_lo, x_hi), (y_lo, y_hi), (e_lo, e_hi) = spans
    assert y_hi - y_lo >= 1.0 - 1e-9 and y_lo < 87.5 < y_hi
    assert e_lo == 0.0 and e_hi >= 0.01
    assert x_hi - x_lo > 80.0          # the moving coordinate keeps its own scale
    plt.close("all")
