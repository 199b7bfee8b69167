"""The force-set platforms' replay: the saved HTML holds every actuator coloured by its phase, the
objects where the loop's log has them, AcouMan's pressure points, all at the platform's scale."""

import numpy as np
import pytest
from test_visualization import animation_tracks, html_commands

from magman_drake import force_set_visualization as fsv
from magman_drake import visualization as vis
from magman_drake.force_set_loop import ForceSetLoopConfig, build_force_set_loop, run_force_set_loop
from magman_drake.model.acouman_platform import AcouManPlatform
from magman_drake.model.depman_platform import DepManPlatform
from magman_drake.trajectory import minimum_jerk_rollout


@pytest.fixture(scope="module")
def meshcat():
    return vis.make_meshcat()


def test_phase_colours_go_round_the_hue_wheel():
    rgb = fsv.phase_rgb([0.0, 2 * np.pi / 3, 4 * np.pi / 3, 2 * np.pi, -2 * np.pi / 3])
    assert list(np.argmax(rgb[:3], axis=1)) == [0, 1, 2]       # red, green, blue
    assert np.allclose(rgb[3], rgb[0]) and np.allclose(rgb[4], rgb[2])  # periodic


def test_nice_steps():
    assert fsv.nice_step(1500.0) == 200.0 and fsv.nice_step(70.0) == 10.0 and fsv.nice_step(3.0) == 0.5


def _scale_of_root(html):
    """The matrix (16,) column-major of the scene root's transform in the page."""
    for c in html_commands(html):
        if isinstance(c, dict) and c.get("type") == "set_transform" and c.get("path") == fsv.ROOT:
            return np.asarray(c["matrix"], float)
    return None


@pytest.mark.parametrize("make, start, goal, n_actuators", [
    (DepManPlatform, [[0.5e-3, 0.6e-3]], [[0.6e-3, 0.6e-3]], 256),
    (AcouManPlatform, [[0.02, 0.03]], [[0.025, 0.03]], 64),
])
def test_replay_holds_the_platform(tmp_path, meshcat, make, start, goal, n_actuators):
    p = make()
    traj = minimum_jerk_rollout(p.dynamics, start, goal, 1.0, p.control_period_s)
    meshcat.DeleteRecording()
    loop = build_force_set_loop(p, traj, ForceSetLoopConfig(substeps=1), meshcat=meshcat)
    log = run_force_set_loop(loop, 0.4)
    html_path = loop.visualizer.finish(str(tmp_path / "replay.html"))
    with open(html_path) as f:
        html = f.read()
    assert f"<title>{p.name} replay (1 {p.display_unit[1]} = 1 mm)</title>" in html
    assert all(meshcat.HasPath(fsv.actuator_path(n)) for n in range(n_actuators))
    assert not meshcat.HasPath(fsv.actuator_path(n_actuators))
    assert meshcat.HasPath(fsv.object_path(0)) and meshcat.HasPath(f"{fsv.ROOT}/reference/0")
    assert meshcat.HasPath(fsv.point_path(0)) == ("pressure_points" in log)
    m = _scale_of_root(html)
    assert m is not None and np.allclose(m, np.diag([fsv.scene_scale(p)] * 3 + [1.0]).ravel())
    tracks = animation_tracks(html)
    # the object's last recorded position (platform metres under the scaled root) is the true one
    # at the last frame: 0.4 s at 25 frames/s is frame 10, the log's last sample
    pos = tracks[fsv.object_path(0)][".position"]
    assert pos[-1][0] == 10
    assert np.allclose(pos[-1][1][:2], p.dynamics.positions(log["x"][-1, 0]), rtol=0, atol=1e-9)
    # every actuator has a colour track: at frame 0 exactly the phase of the first inputs; at the end
    # within the 10 degrees of hue after which a colour is sent again
    colours = {n: tracks[fsv.actuator_path(n) + "/<object>"][".material.color"] for n in range(n_actuators)}
    first = vis.srgb_to_linear(fsv.phase_rgb(log["inputs"][0]))
    assert all(colours[n][0][0] == 0 and np.allclose(colours[n][0][1], first[n], atol=1e-12) for n in range(n_actuators))
    last = vis.srgb_to_linear(fsv.phase_rgb(log["inputs"][-1]))
    assert max(np.abs(np.asarray(colours[n][-1][1]) - last[n]).max() for n in range(n_actuators)) < 0.3
    turned = np.angle(np.exp(1j * (log["inputs"][-1] - log["inputs"][0])))  # wrapped [rad]
    moved = np.flatnonzero(np.abs(turned) > np.radians(20))
    assert moved.size and all(len(colours[n]) > 1 for n in moved)  # recoloured as their phases turned
    if "pressure_points" in log:
        pts = tracks[fsv.point_path(0)][".position"]
        assert np.allclose(pts[-1][1][:2], log["pressure_points"][-1, 0, :2], atol=1e-9)


def test_scene_draws_obstacles_and_refuses_what_it_cannot_draw(meshcat):
    from magman_drake.scenario import Circle, Rectangle

    p = DepManPlatform()
    obstacles = [Circle(np.array([0.7e-3, 0.7e-3]), 60e-6), Rectangle(np.array([0.3e-3, 0.3e-3]), np.array([0.4e-3, 0.5e-3]))]
    fsv.draw_force_set_scene(meshcat, p, None, obstacles, num_objects=2)
    for path in (f"{fsv.ROOT}/obstacles/0", f"{fsv.ROOT}/obstacles/1", fsv.object_path(1), f"{fsv.ROOT}/axes",
                 f"{fsv.ROOT}/label", f"{fsv.ROOT}/workspace"):
        assert meshcat.HasPath(path), path
    assert not meshcat.HasPath(fsv.object_path(2))
    with pytest.raises(vis.VisualizationError, match=r"^obstacles\[0\]"):
        fsv.draw_force_set_scene(meshcat, p, None, ["not an obstacle"])

    class Hexagons(DepManPlatform):
        actuator_shape = "hexagon"

    with pytest.raises(vis.VisualizationError, match="^actuator_shape: 'hexagon'"):
        fsv.draw_force_set_scene(meshcat, Hexagons())


def test_the_run_publishes_the_recording_for_write_replay_html(tmp_path, meshcat):
    """The command writes the page with write_replay_html after the run, without finish()."""
    p = AcouManPlatform()
    traj = minimum_jerk_rollout(p.dynamics, [[0.02, 0.03]], [[0.025, 0.03]], 1.0, p.control_period_s)
    meshcat.DeleteRecording()
    loop = build_force_set_loop(p, traj, ForceSetLoopConfig(substeps=1), meshcat=meshcat)
    log = run_force_set_loop(loop, 0.2)
    path = fsv.write_replay_html(meshcat, str(tmp_path / "r.html"), p)
    with open(path) as f:
        pos = animation_tracks(f.read())[fsv.object_path(0)][".position"]
    assert pos[-1][0] == 5 and np.allclose(pos[-1][1][:2], p.dynamics.positions(log["x"][-1, 0]), atol=1e-9)
