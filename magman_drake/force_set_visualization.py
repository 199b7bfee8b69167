"""Meshcat replay of a :class:`~magman_drake.model.force_set_platform.ForceSetPlatform` (DEPMan,
AcouMan), drawn at the platform's own scale.

The scene lives under ``/force_set``, whose transform scales the platform's SI metres by
:func:`scene_scale` = 1e-3 / ``display_unit[0]``: one display unit (1 um on DEPMan, 1 mm on
AcouMan) shows as 1 mm in Meshcat, so micrometres are seen as such; the scale is written on the
scene (``/force_set/label``) and in the page's title (:func:`write_replay_html`).  Below it, in
the platform's metres:

* ``/force_set/actuators/<n>``   actuator n (platform order): a box (``actuator_shape``
  "square", electrodes) or a cylinder ("disc", transducers) of ``actuator_size_m``, coloured
  by its input on a hue wheel (phase 0 red, 2 pi / 3 green, 4 pi / 3 blue)
* ``/force_set/objects/<k>``     object k as a sphere of ``object_radius_m``
* ``/force_set/points/<k>``      object k's pressure point (the allocation's detail, its
  [x, y] columns; AcouMan), a small sphere in the object's colour
* ``/force_set/reference/<k>``   object k's planned path (a ribbon)
* ``/force_set/workspace``, ``/force_set/axes``, ``/force_set/obstacles/<j>``

:class:`ForceSetVisualizer` animates the objects, the points and the actuators' colours from
its input ports and records them into the Meshcat animation; ``finish()`` publishes the
recording and can save the replay as one HTML file.  Drawing helpers shared with MagMan's scene
come from :mod:`magman_drake.visualization`.
"""

from __future__ import annotations

import colorsys
import math

import numpy as np
from pydrake.geometry import Box, Cylinder, Meshcat, Rgba, Sphere
from pydrake.math import RigidTransform
from pydrake.systems.framework import EventStatus, LeafSystem

from magman_drake.atomic import write_text
from magman_drake.model.force_set_platform import DetailLayout
from magman_drake.model.obstacles import Circle, Rectangle
from magman_drake.visualization import (VisualizationError, ball_rgba, ring_polyline, set_ribbons, srgb_to_linear,
                                        text_strokes)

ROOT = "/force_set"
ACTUATOR_THICKNESS = 0.1  # of the actuator size
HUE_STEP = 1.0 / 36.0      # an actuator's colour is sent again once its hue moved by 10 degrees


def scene_scale(platform) -> float:
    """Meshcat metres per platform metre: one display unit shows as 1 mm."""
    return 1e-3 / float(platform.display_unit[0])


def scale_caption(platform) -> str:
    """E.g. "1 um = 1 mm": what the scene's scale is."""
    return f"1 {platform.display_unit[1]} = 1 mm"


def phase_rgb(inputs) -> np.ndarray:
    """(K, 3) sRGB in [0, 1]: each input (a phase [rad]) on the hue wheel, phase 0 red."""
    hue = np.mod(np.asarray(inputs, dtype=float), 2.0 * np.pi) / (2.0 * np.pi)
    return np.array([colorsys.hsv_to_rgb(h, 0.8, 0.9) for h in np.atleast_1d(hue)]).reshape(-1, 3)


def object_path(k: int) -> str:
    return f"{ROOT}/objects/{k}"


def actuator_path(n: int) -> str:
    return f"{ROOT}/actuators/{n}"


def point_path(k: int) -> str:
    return f"{ROOT}/points/{k}"


def nice_step(span: float, ticks: int = 6) -> float:
    """A 1, 2 or 5 times a power of ten step giving about ``ticks`` ticks over ``span``."""
    raw = span / ticks
    power = 10.0 ** math.floor(math.log10(raw))
    return min((f * power for f in (1.0, 2.0, 5.0, 10.0)), key=lambda s: abs(math.log(s / raw)))


def draw_force_set_scene(meshcat: Meshcat, platform, trajectory=None, obstacles=(), num_objects: int | None = None,
                         set_camera: bool = True, inputs=None) -> None:
    """Draw the static scene (module docstring) of ``platform``: actuators coloured by the phases
    ``inputs`` (K,) [rad] (None: phase 0; a plan's first knot, for a plan's page), the workspace,
    the axes in display units, the scale caption, the obstacles, the planned paths of
    ``trajectory`` and the objects at its first knot (or ``num_objects`` at the workspace's centre)."""
    s = scene_scale(platform)
    unit, name = float(platform.display_unit[0]), platform.display_unit[1]
    R, a = float(platform.object_radius_m), float(platform.actuator_size_m)
    lo, hi = np.asarray(platform.workspace_min, float), np.asarray(platform.workspace_max, float)
    act = np.asarray(platform.actuator_positions, float)
    meshcat.Delete(ROOT)
    scale = np.diag([s, s, s, 1.0])
    meshcat.SetTransform(ROOT, np.asfortranarray(scale))
    thick = ACTUATOR_THICKNESS * a
    if platform.actuator_shape == "square":
        shape = Box(a, a, thick)
    elif platform.actuator_shape == "disc":
        shape = Cylinder(0.5 * a, thick)
    else:
        raise VisualizationError(f"actuator_shape: {platform.actuator_shape!r} is not 'square' or 'disc'")
    colours = phase_rgb(np.zeros(len(act)) if inputs is None else np.asarray(inputs, float))
    if colours.shape[0] != len(act):
        raise VisualizationError(f"inputs: {colours.shape[0]} phases for {len(act)} actuators")
    for n, (x, y) in enumerate(act):
        meshcat.SetObject(actuator_path(n), shape, Rgba(*colours[n], 1.0))
        meshcat.SetProperty(actuator_path(n), "color", srgb_to_linear(colours[n]).tolist() + [1.0])
        meshcat.SetTransform(actuator_path(n), RigidTransform([x, y, -0.5 * thick]))
    z_line = 0.02 * R
    corners = np.array([lo, [hi[0], lo[1]], hi, [lo[0], hi[1]], lo])
    set_ribbons(meshcat, f"{ROOT}/workspace", [corners], 0.08 * R, z_line, Rgba(0.2, 0.2, 0.25, 0.8))
    _draw_axes(meshcat, act, unit, name, R)
    for j, obs in enumerate(obstacles or ()):
        path, colour = f"{ROOT}/obstacles/{j}", Rgba(0.35, 0.35, 0.40, 0.9)
        if isinstance(obs, Circle):
            meshcat.SetObject(path, Cylinder(float(obs.radius), 2.0 * R), colour)
            c = np.asarray(obs.center, float)
        elif isinstance(obs, Rectangle):
            d = np.asarray(obs.max, float) - np.asarray(obs.min, float)
            meshcat.SetObject(path, Box(d[0], d[1], 2.0 * R), colour)
            c = 0.5 * (np.asarray(obs.min, float) + np.asarray(obs.max, float))
        else:
            raise VisualizationError(f"obstacles[{j}]: expected a Circle or Rectangle, got {type(obs).__name__}")
        meshcat.SetTransform(path, RigidTransform([c[0], c[1], R]))
    starts = None
    if trajectory is not None:
        pos = trajectory.positions()
        starts = pos[0]
        for k in range(pos.shape[1]):
            set_ribbons(meshcat, f"{ROOT}/reference/{k}", [pos[:, k]], 0.3 * R, 2 * z_line, ball_rgba(k))
            set_ribbons(meshcat, f"{ROOT}/reference/{k}/goal", [ring_polyline(pos[-1, k], 1.3 * R)], 0.2 * R,
                        2 * z_line, ball_rgba(k))
    m = starts.shape[0] if starts is not None else int(num_objects or 0)
    for k in range(m):
        p = starts[k] if starts is not None else 0.5 * (lo + hi)
        meshcat.SetObject(object_path(k), Sphere(R), ball_rgba(k))
        meshcat.SetTransform(object_path(k), RigidTransform([p[0], p[1], R]))
    if set_camera:
        span = float(max(act.max(axis=0) - act.min(axis=0))) + a
        centre = s * 0.5 * (act.min(axis=0) + act.max(axis=0))
        meshcat.SetProperty("/Grid", "visible", False)
        meshcat.SetProperty("/Axes", "visible", False)
        meshcat.SetCameraPose(np.array([centre[0], centre[1] - 0.6 * s * span, 0.85 * s * span]),
                              np.array([centre[0], centre[1] - 0.03 * s * span, 0.0]))


def _draw_axes(meshcat: Meshcat, act: np.ndarray, unit: float, name: str, R: float) -> None:
    """x and y scales in display units along the actuator array's front and left edges, their
    names, and the scale caption above the array."""
    lo, hi = act.min(axis=0), act.max(axis=0)
    span = float(max(hi - lo))
    step = nice_step(span / unit) * unit
    digits = max(len(f"{v / unit:.0f}") for v in (lo.min(), hi.max()))
    h = min(0.035 * span, 0.7 * step / (0.9 * digits))  # text height [m]: the labels do not touch
    pad = 0.06 * span
    y0, x0 = lo[1] - pad, lo[0] - pad
    lines = [np.array([[lo[0], y0], [hi[0], y0]]), np.array([[x0, lo[1]], [x0, hi[1]]])]
    for axis in (0, 1):
        first = math.ceil(lo[axis] / step - 1e-9) * step
        for v in np.arange(first, hi[axis] + 1e-9 * step, step):
            label = f"{v / unit:.0f}"
            if axis == 0:
                lines.append(np.array([[v, y0], [v, y0 - 0.3 * h]]))
                lines += text_strokes(label, h, (v, y0 - 1.2 * h), "centre")
            else:
                lines.append(np.array([[x0, v], [x0 - 0.3 * h, v]]))
                lines += text_strokes(label, h, (x0 - 0.6 * h, v - 0.5 * h), "right")
    lines += text_strokes(f"x [{name}]", h, (hi[0] + 0.5 * pad, y0 - 0.5 * h))
    lines += text_strokes(f"y [{name}]", h, (x0 - 0.6 * h, hi[1] + 0.9 * pad), "right")
    set_ribbons(meshcat, f"{ROOT}/axes", lines, 0.12 * h, 0.02 * R, Rgba(0.1, 0.1, 0.12, 1.0))
    caption = text_strokes(f"1 {name} = 1 mm", 1.3 * h, (0.5 * (lo[0] + hi[0]), hi[1] + 2.2 * pad), "centre")
    set_ribbons(meshcat, f"{ROOT}/label", caption, 0.15 * h, 0.02 * R, Rgba(0.6, 0.1, 0.1, 1.0))


class ForceSetVisualizer(LeafSystem):
    """Animates a force-set platform's objects, pressure points and actuator colours in Meshcat and
    records the animation (the scene drawn by :func:`draw_force_set_scene` at construction).

    Input ports:
        ``ball_states`` (w M): the objects' states (positions taken by the platform's dynamics);
        ``inputs`` (K): the actuator inputs (phases [rad]), coloured on the hue wheel;
        ``input_detail`` (D): the allocation's detail (``detail_layout``); each of its arrays with
        one row per object and at least two columns is drawn as a point per object at [x, y]
        (AcouMan's pressure points).

    A periodic publish at ``frames_per_second`` (and one at initialisation) moves the objects and
    points and recolours the actuators whose hue moved by more than :data:`HUE_STEP`; with
    ``record`` the frames go into the Meshcat recording (the colours as the ``material.color``
    track of each actuator, stepped).  Call :meth:`finish` at the end.
    """

    def __init__(self, meshcat: Meshcat, platform, trajectory, detail_layout: DetailLayout | None = None,
                 frames_per_second: float = 25.0, record: bool = True, obstacles=()):
        super().__init__()
        if not (isinstance(frames_per_second, (int, float)) and np.isfinite(frames_per_second)
                and frames_per_second > 0):
            raise VisualizationError(f"frames_per_second must be a positive number, got {frames_per_second!r}")
        self._meshcat = meshcat
        self._platform = platform
        self._dyn = platform.dynamics
        self._m = trajectory.num_balls
        self._k = np.asarray(platform.actuator_positions).shape[0]
        self._fps = float(frames_per_second)
        self._record = bool(record)
        self._layout = detail_layout = detail_layout if detail_layout is not None else DetailLayout()
        self._points = [k for k, shape in detail_layout.fields if len(shape) == 2 and shape[0] == self._m
                        and shape[1] >= 2]
        self._R = float(platform.object_radius_m)
        draw_force_set_scene(meshcat, platform, trajectory, obstacles)
        for k in range(self._m) if self._points else ():
            meshcat.SetObject(point_path(k), Sphere(0.3 * self._R), ball_rgba(k, 0.8))
        self._x = self.DeclareVectorInputPort("ball_states", self._dyn.state_width * self._m)
        self._u = self.DeclareVectorInputPort("inputs", self._k)
        self._detail = self.DeclareVectorInputPort("input_detail", detail_layout.size)
        self.DeclarePeriodicPublishEvent(1.0 / self._fps, 0.0, self._publish)
        self.DeclareInitializationPublishEvent(self._publish)
        self.DeclareForcedPublishEvent(self._publish)
        self._sent_hue = np.full(self._k, np.nan)  # display cache, not simulation state
        self._rec = [None] * self._k
        self._rec_frame = np.full(self._k, -1)
        self.num_colour_messages = 0
        if self._record:
            meshcat.StartRecording(self._fps, True)

    def _publish(self, context) -> EventStatus:
        frame = int(round(context.get_time() * self._fps))
        meshcat = self._meshcat
        anim = meshcat.get_mutable_recording() if self._record else None
        r = self._dyn.positions(self._x.Eval(context).reshape(self._m, -1))
        poses = [(object_path(k), RigidTransform([r[k, 0], r[k, 1], self._R])) for k in range(self._m)]
        if self._points and self._layout.size:
            pts = self._layout.unflatten(self._detail.Eval(context))[self._points[0]]
            poses += [(point_path(k), RigidTransform([pts[k, 0], pts[k, 1], 0.3 * self._R])) for k in range(self._m)]
        for path, X in poses:
            meshcat.SetTransform(path, X)
            if anim is not None:
                anim.SetTransform(frame, path, X)
        hue = np.mod(self._u.Eval(context), 2.0 * np.pi) / (2.0 * np.pi)
        moved = np.abs(hue - self._sent_hue)
        changed = np.flatnonzero(~(np.minimum(moved, 1.0 - moved) <= HUE_STEP))  # NaN: never sent
        if changed.size:
            for n, c in zip(changed, phase_rgb(2.0 * np.pi * hue[changed])):
                c = srgb_to_linear(c).tolist()
                meshcat.SetProperty(actuator_path(n), "color", c + [1.0])
                if anim is not None:
                    obj = actuator_path(n) + "/<object>"
                    if self._rec[n] is not None and frame - 1 > self._rec_frame[n]:
                        anim.SetProperty(frame - 1, obj, "material.color", self._rec[n])  # hold, then step
                    anim.SetProperty(frame, obj, "material.color", c)
                    self._rec[n], self._rec_frame[n] = c, frame
            self._sent_hue[changed] = hue[changed]
            self.num_colour_messages += int(changed.size)
        return EventStatus.Succeeded()

    def finish(self, html_path: str | None = None) -> str | None:
        """Publish the recording (once); with ``html_path`` also save the replay (write_replay_html)."""
        if self._record:
            self._meshcat.StopRecording()
            self._meshcat.PublishRecording()
            self._record = False
        if html_path:
            write_replay_html(self._meshcat, html_path, self._platform)
        return html_path


def write_replay_html(meshcat: Meshcat, path: str, platform) -> str:
    """The Meshcat scene (with its published recording) as one self-contained HTML file, titled
    with the platform's name and the scene's scale (atomically written)."""
    html = meshcat.StaticHtml().replace("<title>Drake MeshCat</title>",
                                        f"<title>{platform.name} replay ({scale_caption(platform)})</title>", 1)
    return write_text(path, html)
