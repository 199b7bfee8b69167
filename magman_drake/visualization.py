"""Meshcat visualisation of the platform: plate, coils, balls, obstacles, reference paths.

Uses Drake's own :class:`pydrake.geometry.Meshcat`.  The scene lives under
``/magman`` (Drake's z-up world frame, metres; the plate's top surface is
z = 0 and the balls rest on it):

* ``/magman/plate``               thin translucent box over the plate bounds
* ``/magman/coils/<n>``           coil n (platform order) as a cylinder under the plate
* ``/magman/balls/<k>``           ball k as a sphere
* ``/magman/obstacles/<j>``       circles as cylinders, rectangles as boxes
* ``/magman/reference/<k>``       ball k's reference path (a line)

:class:`MeshcatPlatformVisualizer` animates balls and coil colours from its
input ports and records them into the Meshcat animation; ``finish()``
publishes the recording and can save a self-contained HTML file.
"""

from __future__ import annotations

from magman_drake.errors import MagmanError
import logging

import numpy as np
from pydrake.geometry import Box, Cylinder, Meshcat, MeshcatParams, Rgba, Sphere
from pydrake.math import RigidTransform
from pydrake.systems.framework import EventStatus, LeafSystem

from magman_drake.model.platform import Platform
from magman_drake.model.obstacles import Circle, Rectangle

logger = logging.getLogger(__name__)

ROOT = "/magman"
PLATE_THICKNESS_M = 0.004
COIL_RADIUS_M = 0.009
COIL_LENGTH_M = 0.020
COIL_GAP_M = 0.002  # between the plate's bottom and the coil tops
OBSTACLE_HEIGHT_M = 0.02
COIL_IDLE_RGB = np.array([0.30, 0.30, 0.33])
COIL_FULL_RGB = np.array([1.0, 0.15, 0.0])
BALL_COLORS = [(0.12, 0.47, 0.71), (0.17, 0.63, 0.17), (0.58, 0.40, 0.74), (0.09, 0.75, 0.81),
               (0.89, 0.47, 0.76), (0.74, 0.74, 0.13), (0.55, 0.34, 0.29), (0.20, 0.20, 0.20)]


class VisualizationError(MagmanError):
    """Bad input to the visualisation (one line naming the argument)."""


def make_meshcat() -> Meshcat:
    """A Meshcat server bound to localhost only (works headless; no browser needed).

    The URL is reported through this module's logger (INFO), not printed.
    """
    meshcat = Meshcat(MeshcatParams(host="localhost"))
    logger.info("Meshcat listening at %s", meshcat.web_url())
    return meshcat


def ball_path(k: int) -> str:
    return f"{ROOT}/balls/{k}"


def coil_path(n: int) -> str:
    return f"{ROOT}/coils/{n}"


def ball_rgba(k: int, alpha: float = 1.0) -> Rgba:
    r, g, b = BALL_COLORS[k % len(BALL_COLORS)]
    return Rgba(r, g, b, alpha)


def coil_rgb(currents, current_limit: float) -> np.ndarray:
    """Colour of each coil for ``currents`` (K,) [A]: grey at 0 A, bright orange-red at the limit.

    Returns (K, 3) RGB in [0, 1], linear in ``|i| / current_limit`` (clipped).
    """
    frac = np.clip(np.abs(np.asarray(currents, dtype=float)) / float(current_limit), 0.0, 1.0)
    return COIL_IDLE_RGB[None, :] + frac[:, None] * (COIL_FULL_RGB - COIL_IDLE_RGB)[None, :]


def _positions_xyz(xy, z: float) -> np.ndarray:
    """(N, 2) [m] -> (3, N) Fortran-ordered vertices at height z, as SetLine wants."""
    xy = np.asarray(xy, dtype=float)
    return np.asfortranarray(np.vstack([xy[:, 0], xy[:, 1], np.full(len(xy), z)]))


def draw_reference(meshcat: Meshcat, trajectory) -> None:
    """Each ball's planned path of ``trajectory`` as a line in its colour (replacing the last)."""
    pos = trajectory.positions()  # (N, M, 2)
    for k in range(pos.shape[1]):
        meshcat.SetLine(f"{ROOT}/reference/{k}", _positions_xyz(pos[:, k], 0.0005), 2.0, ball_rgba(k))


def draw_obstacles(meshcat: Meshcat, obstacles=()) -> None:
    """(Re)draw the obstacles (scenario Circle / Rectangle [m]) as grey blocks on the plate,
    replacing those drawn before."""
    meshcat.Delete(f"{ROOT}/obstacles")
    for j, obs in enumerate(obstacles or ()):
        path = f"{ROOT}/obstacles/{j}"
        colour = Rgba(0.35, 0.35, 0.40, 0.9)
        if isinstance(obs, Circle):
            meshcat.SetObject(path, Cylinder(float(obs.radius), OBSTACLE_HEIGHT_M), colour)
            c = np.asarray(obs.center, dtype=float)
        elif isinstance(obs, Rectangle):
            d = np.asarray(obs.max, dtype=float) - np.asarray(obs.min, dtype=float)
            meshcat.SetObject(path, Box(d[0], d[1], OBSTACLE_HEIGHT_M), colour)
            c = 0.5 * (np.asarray(obs.min, dtype=float) + np.asarray(obs.max, dtype=float))
        else:
            raise VisualizationError(f"obstacles[{j}]: expected a Circle or Rectangle, got {type(obs).__name__}")
        meshcat.SetTransform(path, RigidTransform([c[0], c[1], 0.5 * OBSTACLE_HEIGHT_M]))


def draw_scene(meshcat: Meshcat, platform: Platform, obstacles=(), trajectory=None,
               num_balls: int | None = None, set_camera: bool = True) -> None:
    """Draw the static scene (plate, coils, obstacles, reference paths, balls at their start).

    Args:
        meshcat: the Meshcat instance.
        platform: plate bounds, coil positions and ball radius.
        obstacles: sequence of scenario Circle / Rectangle obstacles [m].
        trajectory: optional magman_drake.trajectory.Trajectory; its ball paths are drawn
            as lines and the balls are placed at its first knot.
        num_balls: balls to draw when no trajectory is given (placed at the plate centre).
        set_camera: aim the camera at the plate.
    """
    rb = platform.ball_radius
    lo, hi = platform.plate_min, platform.plate_max
    centre = 0.5 * (lo + hi)
    size = hi - lo
    meshcat.Delete(ROOT)
    meshcat.SetObject(f"{ROOT}/plate", Box(size[0], size[1], PLATE_THICKNESS_M), Rgba(0.55, 0.60, 0.68, 0.18))
    meshcat.SetTransform(f"{ROOT}/plate", RigidTransform([centre[0], centre[1], -0.5 * PLATE_THICKNESS_M]))
    z_coil = -PLATE_THICKNESS_M - COIL_GAP_M - 0.5 * COIL_LENGTH_M
    idle = Rgba(*COIL_IDLE_RGB, 1.0)
    for n, (cx, cy) in enumerate(platform.coil_positions):
        meshcat.SetObject(coil_path(n), Cylinder(COIL_RADIUS_M, COIL_LENGTH_M), idle)
        meshcat.SetTransform(coil_path(n), RigidTransform([cx, cy, z_coil]))
    draw_obstacles(meshcat, obstacles)
    starts = None
    if trajectory is not None:
        starts = trajectory.positions()[0]
        draw_reference(meshcat, trajectory)
    m = starts.shape[0] if starts is not None else int(num_balls or 0)
    for k in range(m):
        meshcat.SetObject(ball_path(k), Sphere(rb), ball_rgba(k))
        p = starts[k] if starts is not None else centre
        meshcat.SetTransform(ball_path(k), RigidTransform([p[0], p[1], rb]))
    if set_camera:
        span = float(max(size))
        meshcat.SetProperty("/Grid", "visible", False)
        meshcat.SetProperty("/Axes", "visible", False)
        meshcat.SetCameraPose(np.array([centre[0], centre[1] - 0.75 * span, 0.95 * span]),
                              np.array([centre[0], centre[1], 0.0]))


class MeshcatPlatformVisualizer(LeafSystem):
    """Animates the balls and colours the coils in Meshcat, and records the animation.

    Input ports:
        ``ball_states`` (4M): per ball [x, xd, y, yd] [m, m/s], concatenated.
        ``coil_currents`` (K): coil currents [A] in platform coil order.

    A periodic publish event at ``frames_per_second`` (plus one at
    initialisation) moves each ball's sphere to (x, y, r_ball) and sets coil
    colours (grey at 0 A to orange-red at ``platform.current_limit``).  Only
    coils whose colour fraction moved by more than ``colour_step`` since
    last sent are updated, so an idle platform costs M transforms per frame.
    With ``record``, the same frames go into the Meshcat recording (ball
    transforms; coil colours as the ``material.color`` track of the coil's
    ``<object>``, stepped rather than blended).  Call :meth:`finish` at the
    end.  The scene itself is drawn by :func:`draw_scene` (the balls are
    created here if missing).
    """

    def __init__(self, meshcat: Meshcat, platform: Platform, num_balls: int,
                 frames_per_second: float = 50.0, record: bool = True, colour_step: float = 0.02):
        super().__init__()
        if isinstance(num_balls, bool) or not isinstance(num_balls, (int, np.integer)) or num_balls < 1:
            raise VisualizationError(f"num_balls must be an integer >= 1, got {num_balls!r}")
        if not (isinstance(frames_per_second, (int, float)) and np.isfinite(frames_per_second)
                and frames_per_second > 0):
            raise VisualizationError(f"frames_per_second must be a positive number, got {frames_per_second!r}")
        self._meshcat = meshcat
        self._platform = platform
        self._m = int(num_balls)
        self._k = platform.num_coils
        self._fps = float(frames_per_second)
        self._record = bool(record)
        self._step = float(colour_step)
        self._x = self.DeclareVectorInputPort("ball_states", 4 * self._m)
        self._i = self.DeclareVectorInputPort("coil_currents", self._k)
        self.DeclarePeriodicPublishEvent(1.0 / self._fps, 0.0, self._publish)
        self.DeclareInitializationPublishEvent(self._publish)
        self.DeclareForcedPublishEvent(self._publish)
        # Display cache (what the viewer shows), not simulation state.
        self._sent_frac = np.full(self._k, np.nan)
        self._rec_rgb = [None] * self._k  # last recorded colour per coil
        self._rec_frame = np.full(self._k, -1)  # frame of that key
        self._num_sent = 0  # coil colour messages sent (for tests / diagnostics)
        for k in range(self._m):
            if not meshcat.HasPath(ball_path(k)):
                meshcat.SetObject(ball_path(k), Sphere(platform.ball_radius), ball_rgba(k))
        if self._record:
            meshcat.StartRecording(self._fps, True)

    def get_ball_states_input_port(self):
        return self._x

    def get_coil_currents_input_port(self):
        return self._i

    @property
    def num_colour_messages(self) -> int:
        """How many coil colour updates have been sent so far."""
        return self._num_sent

    def _frame(self, t: float) -> int:
        return int(round(t * self._fps))

    def _publish(self, context) -> EventStatus:
        t = context.get_time()
        x = self._x.Eval(context).reshape(self._m, 4)
        currents = self._i.Eval(context)
        meshcat = self._meshcat
        anim = meshcat.get_mutable_recording() if self._record else None
        frame = self._frame(t)
        rb = self._platform.ball_radius
        for k in range(self._m):
            X = RigidTransform([x[k, 0], x[k, 2], rb])
            meshcat.SetTransform(ball_path(k), X)
            if anim is not None:
                anim.SetTransform(frame, ball_path(k), X)
        frac = np.clip(np.abs(currents) / self._platform.current_limit, 0.0, 1.0)
        changed = np.flatnonzero(~(np.abs(frac - self._sent_frac) <= self._step))  # NaN -> changed
        if changed.size:
            rgb = coil_rgb(currents[changed], self._platform.current_limit)
            for n, c in zip(changed, rgb):
                c = c.tolist()
                meshcat.SetProperty(coil_path(n), "color", c + [1.0])
                if anim is not None:
                    obj = coil_path(n) + "/<object>"
                    last = self._rec_frame[n]
                    if self._rec_rgb[n] is not None and frame - 1 > last:
                        anim.SetProperty(frame - 1, obj, "material.color", self._rec_rgb[n])  # hold, then step
                    anim.SetProperty(frame, obj, "material.color", c)
                    self._rec_rgb[n] = c
                    self._rec_frame[n] = frame
            self._sent_frac[changed] = frac[changed]
            self._num_sent += int(changed.size)
        return EventStatus.Succeeded()

    def finish(self, html_path: str | None = None) -> str | None:
        """Publish the recording to the viewer; with ``html_path`` also save a static HTML file.

        Returns ``html_path`` (or None).
        """
        if self._record:
            self._meshcat.StopRecording()
            self._meshcat.PublishRecording()
        if html_path:
            write_html(self._meshcat, html_path)
            logger.info("Meshcat animation saved to %s", html_path)
        return html_path


def write_html(meshcat: Meshcat, path: str) -> str:
    """The Meshcat scene as it stands (with any published recording) as one self-contained HTML file."""
    from magman_drake.atomic import write_text

    return write_text(path, meshcat.StaticHtml())


__all__ = ["make_meshcat", "draw_scene", "MeshcatPlatformVisualizer", "coil_rgb", "ball_path", "coil_path",
           "VisualizationError", "write_html"]
