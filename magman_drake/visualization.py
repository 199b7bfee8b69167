"""Meshcat visualisation of the platform: plate, coils, balls, obstacles, reference paths.

Uses Drake's own :class:`pydrake.geometry.Meshcat`.  The scene lives under
``/magman`` (Drake's z-up world frame, metres; the plate's top surface is
z = 0 and the balls rest on it):

* ``/magman/plate``               thin translucent box over the plate bounds
* ``/magman/coils/<n>``           coil n (platform order) as a cylinder under the plate
* ``/magman/balls/<k>``           ball k as a sphere
* ``/magman/obstacles/<j>``       circles as cylinders, rectangles as boxes
* ``/magman/reference/<k>``       ball k's reference path (a ribbon :data:`PATH_WIDTH_M` wide)
* ``/magman/balls/<k>/label``     ball k's number, drawn on its top
* ``/magman/axes``                x and y scales along the plate's edges, in mm
* ``/magman/goals/<k>``           ball k's goal (a ring), :func:`draw_goals`
* ``/magman/preview/...``         what a live page's sliders point at, :func:`draw_preview_goal`,
  :func:`draw_preview_obstacle`

Text (numbers, axis names) is drawn with a small stroke font (:data:`STROKES`) as flat
triangle ribbons on the plate: WebGL draws lines 1 px wide whatever width is asked for.

:class:`MeshcatPlatformVisualizer` animates balls and coil colours from its
input ports and records them into the Meshcat animation; ``finish()``
publishes the recording and can save a self-contained HTML file.
"""

from __future__ import annotations

from magman_drake.atomic import write_text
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
PATH_WIDTH_M = 0.0015   # reference paths' ribbon width [m]
TEXT_HEIGHT_M = 0.006   # axis labels' height [m]
TICK_STEP_M = 0.025     # the scales' tick spacing (the coil pitch) [m]; a label every other tick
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
    meshcat = Meshcat(MeshcatParams(host="localhost", show_stats_plot=False))  # no empty realtime-rate panel
    logger.info("Meshcat listening at %s", meshcat.web_url())
    return meshcat


def ball_path(k: int) -> str:
    return f"{ROOT}/balls/{k}"


def coil_path(n: int) -> str:
    return f"{ROOT}/coils/{n}"


def ball_rgba(k: int, alpha: float = 1.0) -> Rgba:
    r, g, b = BALL_COLORS[k % len(BALL_COLORS)]
    return Rgba(r, g, b, alpha)


def srgb_to_linear(rgb) -> np.ndarray:
    """sRGB components in [0, 1] as linear ones: what a ``color`` property (Meshcat.SetProperty, and
    a recording's ``material.color`` track) takes to look as the same colour given to SetObject
    (three.js takes a material's colour as sRGB, a property's as linear: 0.30 grey set as a
    property showed as 0.73)."""
    c = np.asarray(rgb, dtype=float)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def coil_rgb(currents, current_limit: float) -> np.ndarray:
    """Colour of each coil for ``currents`` (K,) [A]: grey at 0 A, bright orange-red at the limit.

    Returns (K, 3) RGB in [0, 1], linear in ``|i| / current_limit`` (clipped).
    """
    frac = np.clip(np.abs(np.asarray(currents, dtype=float)) / float(current_limit), 0.0, 1.0)
    return COIL_IDLE_RGB[None, :] + frac[:, None] * (COIL_FULL_RGB - COIL_IDLE_RGB)[None, :]


def draw_reference(meshcat: Meshcat, trajectory) -> None:
    """Each ball's planned path of ``trajectory`` as a ribbon :data:`PATH_WIDTH_M` wide in its
    colour (replacing the last)."""
    pos = trajectory.positions()  # (N, M, 2)
    for k in range(pos.shape[1]):
        set_ribbons(meshcat, f"{ROOT}/reference/{k}", [pos[:, k]], PATH_WIDTH_M, 0.0005, ball_rgba(k))


# A stroke font: each character as polylines in a cell 0.6 wide and 1 high (baseline y = 0).
STROKES = {
    "0": [[(0.15, 0), (0.45, 0), (0.6, 0.2), (0.6, 0.8), (0.45, 1), (0.15, 1), (0, 0.8), (0, 0.2), (0.15, 0)]],
    "1": [[(0.3, 0), (0.3, 1), (0.12, 0.82)]],
    "2": [[(0, 1), (0.6, 1), (0.6, 0.5), (0, 0.5), (0, 0), (0.6, 0)]],
    "3": [[(0, 1), (0.6, 1), (0.6, 0), (0, 0)], [(0.1, 0.5), (0.6, 0.5)]],
    "4": [[(0, 1), (0, 0.5), (0.6, 0.5)], [(0.6, 1), (0.6, 0)]],
    "5": [[(0.6, 1), (0, 1), (0, 0.5), (0.6, 0.5), (0.6, 0), (0, 0)]],
    "6": [[(0.6, 1), (0, 1), (0, 0), (0.6, 0), (0.6, 0.5), (0, 0.5)]],
    "7": [[(0, 1), (0.6, 1), (0.25, 0)]],
    "8": [[(0, 0), (0.6, 0), (0.6, 1), (0, 1), (0, 0)], [(0, 0.5), (0.6, 0.5)]],
    "9": [[(0.6, 0.5), (0, 0.5), (0, 1), (0.6, 1), (0.6, 0), (0, 0)]],
    "-": [[(0.1, 0.5), (0.5, 0.5)]],
    "x": [[(0, 0), (0.6, 0.65)], [(0, 0.65), (0.6, 0)]],
    "y": [[(0, 0.65), (0.3, 0.15)], [(0.6, 0.65), (0.12, -0.35)]],
    "m": [[(0, 0), (0, 0.65), (0.6, 0.65), (0.6, 0)], [(0.3, 0.65), (0.3, 0)]],
    "u": [[(0, 0.65), (0, 0), (0.6, 0), (0.6, 0.65)]],
    "=": [[(0.05, 0.33), (0.55, 0.33)], [(0.05, 0.67), (0.55, 0.67)]],
    "[": [[(0.45, 1.1), (0.15, 1.1), (0.15, -0.2), (0.45, -0.2)]],
    "]": [[(0.15, 1.1), (0.45, 1.1), (0.45, -0.2), (0.15, -0.2)]],
    " ": [],
}
_ADVANCE = 0.9  # cell advance per character (cell widths 0.6 + gap)


def text_strokes(text: str, height_m: float, anchor_m=(0.0, 0.0), align: str = "left") -> list[np.ndarray]:
    """The polylines (each (P, 2) [m]) of ``text`` (characters of :data:`STROKES`) ``height_m`` [m]
    high on the plate, its baseline starting at (``align`` "left"), centred on ("centre") or
    ending at ("right") ``anchor_m`` (2,) [m]; centred also vertically with "centre"."""
    width = (len(text) * _ADVANCE - (_ADVANCE - 0.6)) * height_m if text else 0.0
    x0 = {"left": 0.0, "centre": -0.5 * width, "right": -width}[align]
    y0 = -0.5 * height_m if align == "centre" else 0.0
    out = []
    for n, ch in enumerate(text):
        if ch not in STROKES:
            raise VisualizationError(f"text_strokes: no stroke for {ch!r} (have {''.join(sorted(STROKES))!r})")
        for line in STROKES[ch]:
            p = np.asarray(line, float) * height_m
            out.append(np.asarray(anchor_m, float) + [x0 + n * _ADVANCE * height_m, y0] + p)
    return out


def ribbon_mesh(polylines, width_m: float, z_m: float):
    """Flat quads ``width_m`` [m] wide along each segment of ``polylines`` (each (P, 2) [m]) at height
    ``z_m`` [m], square-capped: (vertices (3, V), faces (3, F) int32) for Meshcat.SetTriangleMesh."""
    verts, faces = [], []
    for line in polylines:
        line = np.asarray(line, float).reshape(-1, 2)
        for a, b in zip(line[:-1], line[1:]):
            d = b - a
            n = float(np.hypot(*d))
            if n < 1e-12:
                continue
            e = d / n * (0.5 * width_m)
            w = np.array([-e[1], e[0]])
            a2, b2 = a - e, b + e
            k = len(verts)
            verts += [a2 - w, a2 + w, b2 + w, b2 - w]
            faces += [(k, k + 1, k + 2), (k, k + 2, k + 3)]
    v = np.array(verts, float).reshape(-1, 2)
    V = np.asfortranarray(np.vstack([v.T, np.full(len(v), z_m)]))
    F = np.asfortranarray(np.array(faces, np.int32).reshape(-1, 3).T)
    return V, F


def set_ribbons(meshcat: Meshcat, path: str, polylines, width_m: float, z_m: float, rgba: Rgba) -> None:
    """``polylines`` (each (P, 2) [m]) as one flat ribbon mesh ``width_m`` wide at height ``z_m`` at
    ``path`` (deleted when there is nothing to draw)."""
    V, F = ribbon_mesh(polylines, width_m, z_m)
    if F.shape[1]:
        meshcat.SetTriangleMesh(path, V, F, rgba)
    else:
        meshcat.Delete(path)


def ring_polyline(centre_m, radius_m: float, n: int = 40) -> np.ndarray:
    """A closed circle (n + 1, 2) [m]."""
    a = np.linspace(0.0, 2 * np.pi, n + 1)
    return np.asarray(centre_m, float) + radius_m * np.column_stack([np.cos(a), np.sin(a)])


def draw_axes(meshcat: Meshcat, platform: Platform) -> None:
    """x and y scales in mm along the plate's front and left edges: a tick every
    :data:`TICK_STEP_M` (at the coils), a label every other tick, and the axis names."""
    lo, hi = platform.plate_min, platform.plate_max
    h = TEXT_HEIGHT_M
    first = np.ceil(lo / TICK_STEP_M - 1e-9) * TICK_STEP_M
    lines = [np.array([[lo[0], lo[1]], [hi[0], lo[1]]]), np.array([[lo[0], lo[1]], [lo[0], hi[1]]])]
    for axis in (0, 1):
        other = 1 - axis
        for n, v in enumerate(np.arange(first[axis], hi[axis] + 1e-9, TICK_STEP_M)):
            tick = np.zeros((2, 2))
            tick[:, axis] = v
            tick[:, other] = [lo[other], lo[other] - 0.004]
            lines.append(tick)
            if round(v / TICK_STEP_M) % 2 == 0:
                label = f"{1e3 * v:.0f}"
                at = np.zeros(2)
                at[axis], at[other] = v, lo[other] - 0.004 - 0.6 * h - 0.003
                if axis == 0:
                    lines += text_strokes(label, h, at, "centre")
                else:
                    lines += text_strokes(label, h, (lo[0] - 0.007, v - 0.5 * h), "right")
    lines += text_strokes("x [mm]", h, (hi[0] + 0.004, lo[1] - 0.5 * h))
    lines += text_strokes("y [mm]", h, (lo[0], hi[1] + 0.006 + 0.6 * h))
    set_ribbons(meshcat, f"{ROOT}/axes", lines, 0.0008, 0.0002, Rgba(0.1, 0.1, 0.12, 1.0))


def draw_ball_labels(meshcat: Meshcat, platform: Platform, num_balls: int) -> None:
    """Each ball's number drawn in white on its top (a child of the ball: it moves with it)."""
    rb = platform.ball_radius
    for k in range(num_balls):
        set_ribbons(meshcat, f"{ball_path(k)}/label", text_strokes(str(k), 1.1 * rb, (0.0, 0.0), "centre"),
                     0.16 * rb, rb + 0.0005, Rgba(1.0, 1.0, 1.0, 1.0))


def draw_goals(meshcat: Meshcat, platform: Platform, goals_m) -> None:
    """Each ball's goal ``goals_m`` (M, 2) [m] as a ring of the ball's size in its colour."""
    meshcat.Delete(f"{ROOT}/goals")
    for k, g in enumerate(np.asarray(goals_m, float).reshape(-1, 2)):
        set_ribbons(meshcat, f"{ROOT}/goals/{k}", [ring_polyline(g, platform.ball_radius)], 0.0012, 0.0004,
                     ball_rgba(k))


PREVIEW_REFUSED = Rgba(0.85, 0.1, 0.1, 0.9)
PIN_HEIGHT_M = 0.03  # the goal preview's pin [m] (taller than an obstacle)


def draw_preview_goal(meshcat: Meshcat, platform: Platform, ball: int, goal_m, refused: bool = False) -> None:
    """Where the goal sliders point: a crossed ring on the plate and a pin standing above the
    obstacles (seen also where the goal is on one) for ball ``ball``, red if the goal would be refused."""
    rb, g = platform.ball_radius, np.asarray(goal_m, float)
    colour = PREVIEW_REFUSED if refused else ball_rgba(ball, 0.8)
    lines = [ring_polyline(g, rb), np.array([g - [rb, 0], g + [rb, 0]]), np.array([g - [0, rb], g + [0, rb]])]
    set_ribbons(meshcat, f"{ROOT}/preview/goal", lines, 0.0008, 0.0006, colour)
    pin = f"{ROOT}/preview/goal_pin"
    meshcat.SetObject(pin, Cylinder(0.0008, PIN_HEIGHT_M), colour)
    meshcat.SetTransform(pin, RigidTransform([g[0], g[1], 0.5 * PIN_HEIGHT_M]))
    meshcat.SetObject(f"{pin}/head", Sphere(0.0025), colour)
    meshcat.SetTransform(f"{pin}/head", RigidTransform([0.0, 0.0, 0.5 * PIN_HEIGHT_M]))


def draw_preview_obstacle(meshcat: Meshcat, centre_m, radius_m: float, refused: bool = False) -> None:
    """Where an added obstacle would go: a translucent cylinder (red if it would be refused)."""
    path = f"{ROOT}/preview/obstacle"
    colour = Rgba(0.85, 0.1, 0.1, 0.35) if refused else Rgba(0.95, 0.6, 0.1, 0.35)
    meshcat.SetObject(path, Cylinder(float(radius_m), OBSTACLE_HEIGHT_M), colour)
    c = np.asarray(centre_m, float)
    meshcat.SetTransform(path, RigidTransform([c[0], c[1], 0.5 * OBSTACLE_HEIGHT_M]))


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
        # the colour also as the visualizer sets it (a property, linear): the same path for every coil
        meshcat.SetProperty(coil_path(n), "color", srgb_to_linear(COIL_IDLE_RGB).tolist() + [1.0])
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
    draw_ball_labels(meshcat, platform, m)
    draw_axes(meshcat, platform)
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
        # NaN -> changed; a coil back at 0 A is always set to the idle colour exactly
        changed = np.flatnonzero(~(np.abs(frac - self._sent_frac) <= self._step)
                                 | ((frac == 0.0) & (self._sent_frac != 0.0)))
        if changed.size:
            rgb = coil_rgb(currents[changed], self._platform.current_limit)
            for n, c in zip(changed, rgb):
                c = srgb_to_linear(c).tolist()  # a colour property is linear (srgb_to_linear)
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
    return write_text(path, meshcat.StaticHtml())


__all__ = ["make_meshcat", "draw_scene", "srgb_to_linear", "set_ribbons", "ring_polyline", "draw_axes", "draw_goals", "draw_preview_goal", "draw_preview_obstacle",
           "text_strokes", "ribbon_mesh", "MeshcatPlatformVisualizer", "coil_rgb", "ball_path", "coil_path",
           "VisualizationError", "write_html"]
