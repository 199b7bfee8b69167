"""Contact of the balls with the plate walls and with xylophone bars: one force law each.

The same laws act in the simulated station and in the emulated platform (both step
:func:`magman_drake.model.plant.make_physics`).  SI units: metres, seconds, newtons.

* Walls: where a ball centre lies outside the plate bounds by ``p`` (per axis), a
  spring-damper pushes it back: ``F = -k_w p - c_w v`` on that axis.
* Bars (axis-aligned rectangles): with the gap ``g`` between the ball's surface and
  the rectangle (centre distance to the rectangle minus r_ball), penetration
  ``delta = -g`` and the unit normal ``n`` from the bar to the ball centre, the bar
  pushes with ``F = max(0, k delta + c d(delta)/dt) n`` while ``delta > 0``.  The
  force is clipped at zero (a bar never pulls), so the ball leaves when
  ``k delta + c delta' = 0``; :func:`damping_for_restitution` solves the damped
  oscillator in closed form for the ``c`` whose exit speed is ``e`` times the
  impact speed.
* Where a ball touches a bar the bar is the rim: the walls do not act on the axes of
  that contact's normal (bars lie beyond the plate bounds, bars.side_of).

:class:`Contacts` is the station's contact configuration (plain data, so it can be
sent to the emulator's child process); :class:`ContactForces` is the LeafSystem.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from pydrake.systems.framework import LeafSystem

from magman_drake.errors import MagmanError
from magman_drake.model.platform import Platform

WALL_STIFFNESS_N_PER_M = 1000.0
WALL_DAMPING_N_S_PER_M = 2.0
DEFAULT_BAR_STIFFNESS_N_PER_M = 5.0e4  # contact lasts ~ pi sqrt(m_eff / k) = 3 ms for the 32.9 g ball


class BarsError(MagmanError):
    """Bad bar geometry or contact parameters (one line naming the thing)."""


# ---------------------------------------------------------------------------
# walls

def wall_forces(states, plate_min, plate_max, stiffness: float = WALL_STIFFNESS_N_PER_M,
                damping: float = WALL_DAMPING_N_S_PER_M) -> np.ndarray:
    """Wall forces [N] (M, 2) on balls with states (M, 4) or 4M [x, xd, y, yd] [m, m/s].

    Per axis where the centre is outside ``[plate_min, plate_max]`` [m] by ``p``:
    ``-stiffness p - damping v`` (stiffness [N/m], damping [N s/m]); zero inside.
    """
    s = np.asarray(states, float).reshape(-1, 4)
    p, v = s[:, 0::2], s[:, 1::2]  # [x, y] and [xd, yd] per ball
    if (p >= plate_min).all() and (p <= plate_max).all():  # the common case: every ball on the plate
        return np.zeros(p.shape)
    pen = np.minimum(p - plate_min, 0.0) + np.maximum(p - plate_max, 0.0)
    return -(stiffness * pen + damping * v * (pen != 0))


# ---------------------------------------------------------------------------
# bars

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


def bar_contact(x: float, y: float, x0: float, y0: float, x1: float, y1: float, ball_radius: float):
    """:func:`bar_gaps` of one ball centre (x, y) [m] and one rectangle [x0, x1] x [y0, y1] [m]
    in plain floats: ``(gap [m], normal x, normal y)``, the same definitions."""
    dx = x - min(max(x, x0), x1)
    dy = y - min(max(y, y0), y1)
    dist = math.hypot(dx, dy)
    if dist > 0.0:
        return dist - ball_radius, dx / dist, dy / dist
    # centre inside: the nearest face (the first of x_min, y_min, x_max, y_max on a tie)
    depth, nx, ny = x - x0, -1.0, 0.0
    for d, fx, fy in ((y - y0, 0.0, -1.0), (x1 - x, 1.0, 0.0), (y1 - y, 0.0, 1.0)):
        if d < depth:
            depth, nx, ny = d, fx, fy
    return -depth - ball_radius, nx, ny


def gaps_near(positions, rects, ball_radius: float) -> np.ndarray:
    """(M, B) gaps [m] of :func:`bar_gaps` where ball m is within ``ball_radius`` of rectangle b's
    box (``rects``: (x0, y0, x1, y1) per rectangle [m]), +inf elsewhere (a positive gap there)."""
    r = ball_radius
    out = np.full((len(positions), len(rects)), np.inf)
    for i, (x, y) in enumerate(np.asarray(positions, float).reshape(-1, 2).tolist()):
        for j, (x0, y0, x1, y1) in enumerate(rects):
            if x0 - r <= x <= x1 + r and y0 - r <= y <= y1 + r:
                out[i, j] = bar_contact(x, y, x0, y0, x1, y1, r)[0]
    return out


def near_bars(positions, bar_min, bar_max, ball_radius: float) -> bool:
    """Whether any ball centre (M, 2) [m] lies within ``ball_radius`` of a rectangle's box: the
    only way a ball can touch a bar (a gap below 0 needs the centre within r_ball of it).  A
    cheap test before :func:`bar_gaps`, which the integrator would otherwise evaluate at every
    stage for balls nowhere near the bars."""
    p = np.atleast_2d(np.asarray(positions, float))[:, None, :]
    lo = np.asarray(bar_min, float).reshape(1, -1, 2) - ball_radius
    hi = np.asarray(bar_max, float).reshape(1, -1, 2) + ball_radius
    return bool(np.any(np.all((p >= lo) & (p <= hi), axis=-1)))


def _bar_force_from(gap, n, v, stiffness: float, damping: float) -> np.ndarray:
    delta = -gap
    delta_dot = -np.einsum("mba,ma->mb", n, v)
    mag = np.where(delta > 0, np.maximum(0.0, stiffness * delta + damping * delta_dot), 0.0)
    return np.einsum("mb,mba->ma", mag, n)


def bar_forces(states, bar_min, bar_max, ball_radius: float, stiffness: float, damping: float) -> np.ndarray:
    """Bar contact forces [N] (M, 2) on balls with states (M, 4) or 4M [x, xd, y, yd].

    F = sum over bars in contact of max(0, k delta + c delta') n (module docstring);
    stiffness k [N/m], damping c [N s/m].
    """
    s = np.asarray(states, float).reshape(-1, 4)
    p, v = s[:, [0, 2]], s[:, [1, 3]]
    if np.asarray(bar_min).size == 0 or not near_bars(p, bar_min, bar_max, ball_radius):
        return np.zeros_like(p)
    gap, n = bar_gaps(p, bar_min, bar_max, ball_radius)
    return _bar_force_from(gap, n, v, stiffness, damping)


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
    theta = math.atan2(2.0 * z * s, 2.0 * z * z - 1.0)  # wd t* in (0, pi)
    # delta'(t*) / v0 = exp(-z theta / s) (cos(theta) - z / s sin(theta)), with w = 1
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
# configuration and the LeafSystem

def _rectangle(bar) -> tuple:
    """``((x0, y0), (x1, y1))`` [m] of a bar given as an object with ``min``/``max`` or a pair."""
    lo, hi = (bar.min, bar.max) if hasattr(bar, "min") and not isinstance(bar, np.ndarray) else (bar[0], bar[1])
    lo, hi = np.asarray(lo, float).reshape(2), np.asarray(hi, float).reshape(2)
    if np.any(hi <= lo):
        raise BarsError(f"bar rectangle {lo.tolist()} to {hi.tolist()} m: max must exceed min")
    return tuple(lo.tolist()), tuple(hi.tolist())


@dataclass
class Contacts:
    """What the balls touch besides the coil field: the plate walls and xylophone bars.

    Attributes:
        walls: a spring-damper wall at the plate bounds (:func:`wall_forces`).
        wall_stiffness_n_per_m, wall_damping_n_s_per_m: its constants [N/m], [N s/m].
        bars: rectangles ``((x0, y0), (x1, y1))`` [m]; given as bars.Bar objects or
            corner pairs, stored as plain tuples (picklable for the emulator's child).
        bar_restitution: coefficient of restitution e in (0, 1] of a ball-bar impact.
        bar_stiffness_n_per_m: the bar contact spring k [N/m].
    """

    walls: bool = False
    wall_stiffness_n_per_m: float = WALL_STIFFNESS_N_PER_M
    wall_damping_n_s_per_m: float = WALL_DAMPING_N_S_PER_M
    bars: tuple = field(default_factory=tuple)
    bar_restitution: float = 1.0
    bar_stiffness_n_per_m: float = DEFAULT_BAR_STIFFNESS_N_PER_M

    def __post_init__(self):
        self.bars = tuple(_rectangle(b) for b in (self.bars or ()))
        if not 0.0 < float(self.bar_restitution) <= 1.0:
            raise BarsError(f"bar restitution must be in (0, 1], got {self.bar_restitution!r}")
        if not self.bar_stiffness_n_per_m > 0 or not self.wall_stiffness_n_per_m > 0:
            raise BarsError("contact stiffnesses must be > 0")

    @classmethod
    def from_config(cls, config, **overrides) -> "Contacts":
        """The contacts a SystemConfig implies: walls from ``plant.walls``; ``overrides`` as fields."""
        return cls(**{"walls": bool(config.plant.walls), **overrides})

    @property
    def any(self) -> bool:
        """Whether any contact acts."""
        return bool(self.walls or self.bars)

    def bar_rectangles(self) -> tuple:
        """``(bar_min, bar_max)``: (B, 2) arrays [m]."""
        lo = np.array([b[0] for b in self.bars], float).reshape(-1, 2)
        hi = np.array([b[1] for b in self.bars], float).reshape(-1, 2)
        return lo, hi


class ContactForces(LeafSystem):
    """Wall and bar contact forces on M balls (module docstring).

    Ports:
        input ``ball_states`` (4M): per ball [x, xd, y, yd] [m, m/s];
        output ``forces`` (2M) [N].

    The bar damping is chosen for ``contacts.bar_restitution`` with the platform's
    nominal effective mass (:func:`damping_for_restitution`).
    """

    def __init__(self, platform: Platform, num_balls: int, contacts: Contacts):
        super().__init__()
        self._contacts = contacts
        self._plate = (platform.plate_min.copy(), platform.plate_max.copy())
        self._plate_box = tuple(self._plate[0].tolist()) + tuple(self._plate[1].tolist())
        self._radius = platform.ball_radius
        self._min, self._max = contacts.bar_rectangles()
        self._rects = [tuple(lo) + tuple(hi) for lo, hi in zip(self._min.tolist(), self._max.tolist())]
        self._k = float(contacts.bar_stiffness_n_per_m)
        self._c = damping_for_restitution(contacts.bar_restitution, self._k, platform.m_eff) if self.bars else 0.0
        self._x = self.DeclareVectorInputPort("ball_states", 4 * num_balls)
        self.DeclareVectorOutputPort("forces", 2 * num_balls, self._calc_forces,
                                     prerequisites_of_calc={self._x.ticket()})
        self.set_name("contact_forces")

    @property
    def bars(self) -> int:
        """Number of bars."""
        return self._min.shape[0]

    @property
    def bar_damping_n_s_per_m(self) -> float:
        return self._c

    def forces(self, states) -> np.ndarray:
        """Contact forces [N] (M, 2) for states (M, 4) or 4M.

        Where a ball touches a bar, the bar is the plate's rim: the wall does not act on
        the axes of that bar's contact normal.  The bars are visited ball by ball in plain
        Python (:func:`bar_contact`, only for the bars whose box a ball is within a radius
        of): the integrator evaluates this at every stage, and during a strike's ~3 ms
        contact that is ~100 evaluations per 10 ms, where NumPy's per-call cost on these
        few numbers dominated the emulator's physics.
        """
        c = self._contacts
        s = np.asarray(states, float).reshape(-1, 4)
        f = np.zeros((s.shape[0], 2))
        rows = s.tolist()
        if c.walls:
            x0, y0, x1, y1 = self._plate_box
            if not all(x0 <= x <= x1 and y0 <= y <= y1 for x, _, y, _ in rows):  # a ball off the plate
                f += wall_forces(s, *self._plate, c.wall_stiffness_n_per_m, c.wall_damping_n_s_per_m)
        if self.bars:
            r, k, damping = self._radius, self._k, self._c
            for i, (x, vx, y, vy) in enumerate(rows):
                fx = fy = 0.0
                rim = [False, False]  # axes on which a touched bar takes the wall's place
                for x0, y0, x1, y1 in self._rects:
                    if x < x0 - r or x > x1 + r or y < y0 - r or y > y1 + r:
                        continue
                    gap, nx, ny = bar_contact(x, y, x0, y0, x1, y1, r)
                    if gap >= 0.0:
                        continue
                    rim[0] |= abs(nx) > 1e-9
                    rim[1] |= abs(ny) > 1e-9
                    mag = max(0.0, k * -gap + damping * -(nx * vx + ny * vy))
                    fx += mag * nx
                    fy += mag * ny
                if c.walls:
                    if rim[0]:
                        f[i, 0] = 0.0
                    if rim[1]:
                        f[i, 1] = 0.0
                f[i, 0] += fx
                f[i, 1] += fy
        return f

    def _calc_forces(self, context, output):
        output.SetFromVector(self.forces(self._x.Eval(context)).ravel())
