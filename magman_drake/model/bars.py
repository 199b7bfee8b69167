"""Xylophone bars: their geometry, strike detection on every integrator step, and the bars
in Meshcat (lit when struck).

The ball-bar contact law (a stiff spring-damper tuned to a restitution) lives in
:mod:`magman_drake.model.contacts` and acts through the station's contacts
(``Contacts(bars=...)``); :class:`XylophoneBars` also outputs those forces, but its
job in a station is the ``strikes`` it records from the ``ball_states`` it watches.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.systems.framework import EventStatus, LeafSystem

from magman_drake.model.contacts import (DEFAULT_BAR_STIFFNESS_N_PER_M, BarsError, Contacts, bar_forces, bar_gaps,
                                         damping_for_restitution, gaps_near, restitution_of)
from magman_drake.model.platform import Platform

contact_forces = bar_forces  # the bar law, by the name the demos use
DEFAULT_STIFFNESS_N_PER_M = DEFAULT_BAR_STIFFNESS_N_PER_M
LIGHT_DURATION_S = 0.15
BAR_HEIGHT_M = 0.012
BAR_RGB = (0.62, 0.40, 0.20)
LIT_RGB = (1.0, 0.92, 0.25)
SIDES = ("x_min", "x_max", "y_min", "y_max")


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
        output ``forces`` (2M) [N]: the bars' contact forces (contacts.bar_forces); a
        station applies its own ContactForces, so there this output stays unconnected.

    Strikes are detected on every integrator step (a per-step publish event):
    when a ball's gap to a bar goes from positive to non-positive between two
    steps, the contact instant is extrapolated from the earlier step along the
    approach velocity, ``t = t_a + g_a / v_n``, and recorded with the approach
    speed ``v_n`` (:attr:`strikes`; reset at initialisation, like a logger).
    With ``meshcat``, the struck bar is lit for ``light_s`` seconds, live and in
    the Meshcat recording (drawn by :func:`draw_bars`).
    :meth:`contacts` gives the station's Contacts for these bars.
    """

    def __init__(self, platform: Platform, bars: list[Bar], num_balls: int, restitution: float,
                 stiffness_n_per_m: float = DEFAULT_STIFFNESS_N_PER_M, meshcat=None,
                 light_s: float = LIGHT_DURATION_S):
        super().__init__()
        if not bars:
            raise BarsError("no bars")
        self._m = int(num_balls)
        self.bars = list(bars)
        self._r = platform.ball_radius
        self._min = np.array([b.min for b in bars], float)
        self._max = np.array([b.max for b in bars], float)
        self._rects = [tuple(lo) + tuple(hi) for lo, hi in zip(self._min.tolist(), self._max.tolist())]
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

    def contacts(self, walls: bool = False):
        """The station contacts of these bars (same rectangles, restitution and stiffness)."""
        return Contacts(walls=walls, bars=self.bars, bar_restitution=self.restitution,
                        bar_stiffness_n_per_m=self._k)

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
        f = bar_forces(self._x.Eval(context), self._min, self._max, self._r, self._k, self._c)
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
        # gaps only near a bar (+inf elsewhere: a strike needs a gap <= 0 now); the previous ones
        # computed when needed
        gap = gaps_near(p, self._rects, self._r)
        if not np.isfinite(gap).any():
            gap = None
        if gap is not None and self._prev is not None and t > self._prev[0]:
            t_a, s_a, gap_a = self._prev
            if gap_a is None:
                gap_a = bar_gaps(s_a[:, [0, 2]], self._min, self._max, self._r)[0]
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
