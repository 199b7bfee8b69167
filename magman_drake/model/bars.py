"""Xylophone bars: ball-bar contact (a stiff spring-damper tuned to a restitution), strike
detection on every integrator step, and the bars in Meshcat (lit when struck).

The math is plain NumPy (:func:`bar_gaps`, :func:`contact_forces`,
:func:`damping_for_restitution`, :func:`restitution_of`); :class:`XylophoneBars`
wraps it as a LeafSystem for ``diagram.build_closed_loop(extra_forces=[...])``.

Contact model, per ball and bar (SI units): with the gap ``g`` between the
ball's surface and the bar rectangle (centre distance to the rectangle minus
r_ball), penetration ``delta = -g`` and the unit normal ``n`` from the bar to
the ball centre, the bar pushes with ``F = max(0, k delta + c d(delta)/dt) n``
while ``delta > 0``.  The force is clipped at zero (a bar never pulls), so the
ball leaves when ``k delta + c delta' = 0``; :func:`damping_for_restitution`
solves the damped oscillator in closed form for the ``c`` whose exit speed is
``e`` times the impact speed.
"""

from __future__ import annotations

from magman_drake.errors import MagmanError
import math
from dataclasses import dataclass

import numpy as np
from pydrake.systems.framework import EventStatus, LeafSystem

from magman_drake.model.platform import Platform

DEFAULT_STIFFNESS_N_PER_M = 5.0e4   # contact lasts ~ pi sqrt(m_eff / k) = 3 ms for the 32.9 g ball
LIGHT_DURATION_S = 0.15
BAR_HEIGHT_M = 0.012
BAR_RGB = (0.62, 0.40, 0.20)
LIT_RGB = (1.0, 0.92, 0.25)
SIDES = ("x_min", "x_max", "y_min", "y_max")


class BarsError(MagmanError):
    """Bad bar geometry or contact parameters (one line naming the thing)."""


@dataclass
class Bar:
    """One xylophone bar: an axis-aligned rectangle [m] and its pitch.

    pitch: MIDI note number (60 = C4); frequency_hz: its fundamental [Hz];
    name: e.g. ``"C5"``; side: the plate bound the bar lies beyond
    (``x_min``, ``x_max``, ``y_min``, ``y_max``), or None for a bar on the plate.
    """

    name: str
    pitch: int
    frequency_hz: float
    min: np.ndarray
    max: np.ndarray
    side: str | None = None

    @property
    def center(self) -> np.ndarray:
        return 0.5 * (np.asarray(self.min, float) + np.asarray(self.max, float))

    def normal(self) -> np.ndarray:
        """Unit vector (2,) from the plate into the bar (the direction of a strike)."""
        if self.side is None:
            raise BarsError(f"bar {self.name}: lies on the plate, it has no strike side")
        axis = 0 if self.side.startswith("x") else 1
        n = np.zeros(2)
        n[axis] = 1.0 if self.side.endswith("max") else -1.0
        return n

    def strike_point(self, platform: Platform) -> np.ndarray:
        """Ball centre [m] (2,) touching the bar face in the middle of the face."""
        n = self.normal()
        axis = int(np.flatnonzero(n)[0])
        p = self.center.copy()
        face = self.min[axis] if n[axis] > 0 else self.max[axis]
        p[axis] = face - n[axis] * platform.ball_radius
        return p


def side_of(bar_min, bar_max, platform: Platform, tol: float = 1e-9) -> str | None:
    """Which plate bound the rectangle lies wholly beyond (``x_max`` ...), or None if it overlaps the plate."""
    lo, hi = np.asarray(bar_min, float), np.asarray(bar_max, float)
    if lo[1] >= platform.plate_max[1] - tol:
        return "y_max"
    if hi[1] <= platform.plate_min[1] + tol:
        return "y_min"
    if lo[0] >= platform.plate_max[0] - tol:
        return "x_max"
    if hi[0] <= platform.plate_min[0] + tol:
        return "x_min"
    return None


# ---------------------------------------------------------------------------
# Contact math

def bar_gaps(positions, bar_min, bar_max, ball_radius: float):
    """Surface gaps and contact normals of balls against rectangles.

    Args:
        positions: (M, 2) ball centres [m].
        bar_min, bar_max: (B, 2) rectangle corners [m].
        ball_radius: r_ball [m].
    Returns:
        gap (M, B) [m]: centre-to-rectangle signed distance minus r_ball (< 0 in contact);
        normal (M, B, 2): unit vector from the rectangle towards the ball centre
        (for a centre inside a rectangle: the normal of the nearest face).
    """
    p = np.atleast_2d(np.asarray(positions, float))[:, None, :]  # (M, 1, 2)
    lo = np.asarray(bar_min, float).reshape(1, -1, 2)
    hi = np.asarray(bar_max, float).reshape(1, -1, 2)
    q = np.clip(p, lo, hi)
    d = p - q
    dist = np.linalg.norm(d, axis=-1)  # (M, B)
    outside = dist > 0
    normal = np.divide(d, dist[..., None], out=np.zeros_like(d), where=outside[..., None])
    # centre inside: distance to the nearest face, its outward normal
    depth = np.concatenate([p - lo, hi - p], axis=-1)  # (M, B, 4): to x_min, y_min, x_max, y_max faces
    face = np.argmin(depth, axis=-1)
    inside_d = np.take_along_axis(depth, face[..., None], axis=-1)[..., 0]
    face_normals = np.array([[-1.0, 0.0], [0.0, -1.0], [1.0, 0.0], [0.0, 1.0]])
    normal = np.where(outside[..., None], normal, face_normals[face])
    signed = np.where(outside, dist, -inside_d)
    return signed - ball_radius, normal


def contact_forces(states, bar_min, bar_max, ball_radius: float, stiffness: float, damping: float):
    """Bar contact forces [N] (M, 2) on balls with states (M, 4) or 4M [x, xd, y, yd].

    F = sum over bars in contact of max(0, k delta + c delta') n (see the module docstring).
    """
    s = np.asarray(states, float).reshape(-1, 4)
    p, v = s[:, [0, 2]], s[:, [1, 3]]
    if np.asarray(bar_min).size == 0:
        return np.zeros_like(p)
    gap, n = bar_gaps(p, bar_min, bar_max, ball_radius)
    delta = -gap
    delta_dot = -np.einsum("mba,ma->mb", n, v)
    mag = np.where(delta > 0, np.maximum(0.0, stiffness * delta + damping * delta_dot), 0.0)
    return np.einsum("mb,mba->ma", mag, n)


def restitution_of(zeta: float) -> float:
    """Exit / impact speed of the clipped linear spring-damper with damping ratio ``zeta`` in (0, 1).

    With delta(t) = A exp(-zeta w t) sin(wd t) the force k delta + c delta' is zero
    where cot(wd t) = (2 zeta^2 - 1) / (2 zeta sqrt(1 - zeta^2)); the exit speed is -delta' there.
    """
    z = float(zeta)
    if z <= 0:
        return 1.0
    if z >= 1:
        raise BarsError(f"damping ratio must be < 1, got {z}")
    s = math.sqrt(1.0 - z * z)
    # wd t* in (0, pi): cot(theta) = (2 z^2 - 1) / (2 z s)
    theta = math.atan2(2.0 * z * s, 2.0 * z * z - 1.0)
    # delta'(t) / v0 = exp(-z theta / s) (cos(theta) - z / s sin(theta)), with w = 1
    dd = math.exp(-z * theta / s) * (math.cos(theta) - z / s * math.sin(theta))
    return -dd


def damping_for_restitution(restitution: float, stiffness: float, mass: float) -> float:
    """Damping c [N s/m] of the clipped spring-damper giving the coefficient of restitution ``e``.

    Args:
        restitution: e in (0, 1]; stiffness: k [N/m]; mass: the ball's effective mass [kg].
    """
    e = float(restitution)
    if not 0.0 < e <= 1.0:
        raise BarsError(f"restitution must be in (0, 1], got {restitution!r}")
    if not stiffness > 0 or not mass > 0:
        raise BarsError("stiffness and mass must be > 0")
    if e == 1.0:
        return 0.0
    lo, hi = 0.0, 1.0 - 1e-12
    for _ in range(200):  # restitution_of decreases monotonically in zeta
        mid = 0.5 * (lo + hi)
        if restitution_of(mid) > e:
            lo = mid
        else:
            hi = mid
    zeta = 0.5 * (lo + hi)
    return 2.0 * zeta * math.sqrt(stiffness * mass)


# ---------------------------------------------------------------------------
# The LeafSystem

@dataclass
class Strike:
    """A detected contact onset: time [s], ball, bar index, approach speed [m/s] along
    the contact normal and the ball centre [m] (2,) at that instant."""

    time_s: float
    ball: int
    bar: int
    speed_mps: float
    position: np.ndarray


class XylophoneBars(LeafSystem):
    """Contact of M balls with the xylophone bars, strike detection and the lit bars in Meshcat.

    Ports:
        input ``ball_states`` (4M): per ball [x, xd, y, yd] [m, m/s];
        output ``forces`` (2M) [N]: the bars' contact forces (see module docstring).

    Strikes are detected on every integrator step (a per-step publish event):
    when a ball's gap to a bar goes from positive to non-positive between two
    steps, the contact instant is extrapolated from the earlier step along the
    approach velocity, ``t = t_a + g_a / v_n``, and recorded with the approach
    speed ``v_n`` (:attr:`strikes`; reset at initialisation, like a logger).
    With ``meshcat``, the struck bar is lit for ``light_s`` seconds, live and in
    the Meshcat recording (drawn by :func:`draw_bars`).
    """

    def __init__(self, platform: Platform, bars: list[Bar], num_balls: int, restitution: float,
                 stiffness_n_per_m: float = DEFAULT_STIFFNESS_N_PER_M, meshcat=None,
                 light_s: float = LIGHT_DURATION_S):
        super().__init__()
        if not bars:
            raise BarsError("no bars")
        self._m = int(num_balls)
        self._r = platform.ball_radius
        self._min = np.array([b.min for b in bars], float)
        self._max = np.array([b.max for b in bars], float)
        self._k = float(stiffness_n_per_m)
        self._c = damping_for_restitution(restitution, self._k, platform.m_eff)
        self.restitution = float(restitution)
        self._meshcat = meshcat
        self._light_s = float(light_s)
        self._x = self.DeclareVectorInputPort("ball_states", 4 * self._m)
        self._f = self.DeclareVectorOutputPort("forces", 2 * self._m, self._calc_forces,
                                               prerequisites_of_calc={self._x.ticket()})
        self.DeclareInitializationPublishEvent(self._reset)
        self.DeclarePerStepPublishEvent(self._on_step)
        self.set_name("xylophone_bars")
        self._reset(None)

    @property
    def damping_n_s_per_m(self) -> float:
        return self._c

    @property
    def stiffness_n_per_m(self) -> float:
        return self._k

    @property
    def strikes(self) -> list[Strike]:
        """Contact onsets recorded in the last simulation, in time order."""
        return list(self._strikes)

    def _calc_forces(self, context, output):
        f = contact_forces(self._x.Eval(context), self._min, self._max, self._r, self._k, self._c)
        output.SetFromVector(f.ravel())

    # recorder state (like a logger's), not simulation state
    def _reset(self, context):
        self._strikes = []
        self._prev = None  # (t, states (M, 4), gaps (M, B))
        self._lit_until = np.full(self._min.shape[0], -np.inf)
        self._lit = np.zeros(self._min.shape[0], bool)
        if context is not None and self._meshcat is not None:
            for j in range(self._min.shape[0]):
                self._set_colour(j, BAR_RGB, context.get_time())
        return EventStatus.Succeeded()

    def _on_step(self, context):
        t = context.get_time()
        s = self._x.Eval(context).reshape(self._m, 4)
        p = s[:, [0, 2]]
        gap, _ = bar_gaps(p, self._min, self._max, self._r)
        if self._prev is not None and t > self._prev[0]:
            t_a, s_a, gap_a = self._prev
            hit = (gap_a > 0) & (gap <= 0)
            if np.any(hit):
                p_a, v_a = s_a[:, [0, 2]], s_a[:, [1, 3]]
                _, n_a = bar_gaps(p_a, self._min, self._max, self._r)
                for k, j in zip(*np.nonzero(hit)):
                    vn = -float(n_a[k, j] @ v_a[k])  # approach speed towards the bar
                    span = t - t_a
                    if vn > 0:
                        tau = min(max(gap_a[k, j] / vn, 0.0), span)
                    else:  # linear interpolation of the gap
                        tau = span * gap_a[k, j] / (gap_a[k, j] - gap[k, j])
                    pos = p_a[k] + v_a[k] * tau
                    self._strikes.append(Strike(t_a + tau, int(k), int(j), max(vn, 0.0), pos))
                    self._light(int(j), t_a + tau)
        self._prev = (t, s.copy(), gap)
        if self._meshcat is not None:
            for j in np.flatnonzero(self._lit & (t >= self._lit_until)):
                self._lit[j] = False
                self._set_colour(int(j), BAR_RGB, float(self._lit_until[j]))
        return EventStatus.Succeeded()

    def _light(self, j: int, t: float) -> None:
        if self._meshcat is None:
            return
        self._lit[j] = True
        self._lit_until[j] = t + self._light_s
        self._set_colour(j, LIT_RGB, t)

    def _set_colour(self, j: int, rgb, t: float) -> None:
        set_bar_colour(self._meshcat, j, rgb, t)


def set_bar_colour(meshcat, j: int, rgb, t: float, live: bool = True) -> None:
    """Bar ``j`` in ``rgb`` from time ``t`` [s] in the Meshcat recording (and now, with ``live``)."""
    if live:
        meshcat.SetProperty(bar_path(j), "color", list(rgb) + [1.0])
    anim = meshcat.get_mutable_recording()
    frame = int(round(t * anim.frames_per_second()))
    obj = bar_path(j) + "/<object>"
    prev = BAR_RGB if tuple(rgb) == tuple(LIT_RGB) else LIT_RGB
    if frame > 0:
        anim.SetProperty(frame - 1, obj, "material.color", list(prev))  # hold, then step
    anim.SetProperty(frame, obj, "material.color", list(rgb))


def light_strikes(meshcat, strikes: list[Strike], light_s: float = LIGHT_DURATION_S) -> None:
    """Light the struck bars in the Meshcat recording after a run (strikes detected from a log,
    e.g. on hardware where no XylophoneBars system runs): bar ``s.bar`` from ``s.time_s`` for ``light_s``."""
    for s in sorted(strikes, key=lambda s: s.time_s):
        set_bar_colour(meshcat, s.bar, LIT_RGB, s.time_s, live=False)
        set_bar_colour(meshcat, s.bar, BAR_RGB, s.time_s + light_s, live=False)


# ---------------------------------------------------------------------------
# Meshcat

def bar_path(j: int) -> str:
    return f"/magman/xylophone/bars/{j}"


def draw_bars(meshcat, bars: list[Bar], height_m: float = BAR_HEIGHT_M) -> None:
    """Draw the bars as boxes standing on the plate's plane (after visualization.draw_scene)."""
    from pydrake.geometry import Box, Rgba
    from pydrake.math import RigidTransform

    for j, bar in enumerate(bars):
        size = np.asarray(bar.max, float) - np.asarray(bar.min, float)
        c = bar.center
        meshcat.SetObject(bar_path(j), Box(size[0], size[1], height_m), Rgba(*BAR_RGB, 1.0))
        meshcat.SetTransform(bar_path(j), RigidTransform([c[0], c[1], 0.5 * height_m]))


__all__ = ["Bar", "BarsError", "Strike", "XylophoneBars", "bar_gaps", "contact_forces", "damping_for_restitution",
           "restitution_of", "draw_bars", "bar_path", "side_of", "SIDES", "set_bar_colour", "light_strikes"]
