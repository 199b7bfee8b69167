"""The approach's braking part: a constant force along -normal over the last ``brake_depth_m`` before a strike.

The bars stand beyond the plate edge, past the last coil row: there no coil can push a ball
towards the bar, so a ball that coasts to its strike (zero planned force) cannot be sped up by
the tracker, and every velocity deficit at the last coil row (the planner's held force fades as
the ball crosses the row) and every backward pull of another ball's coils makes it late and
slow.  With a planned braking force the tracker can brake less or more, both ways.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from magman_drake.model.platform import Platform

BRAKE_SHARE = 0.6  # the braking force uses at most this share of what the coils can brake


class BrakeSettings(Protocol):
    """What :func:`brake_force` reads of an instrument (instrument.Instrument has these)."""

    brake_depth_m: float  # the approach brakes over its last this many metres
    brake_force_n: float  # with at most this force [N]

    @property
    def normal(self) -> np.ndarray:
        """(2,) unit vector from the plate into the bars."""


def brake_time(speed: float, depth_m: float, force_n: float, m_eff: float) -> float:
    """Time [s] to cover ``depth_m`` [m] ending at ``speed`` [m/s] under the constant braking
    force ``force_n`` [N] on mass ``m_eff`` [kg]: the root of v T + a T^2 / 2 = depth, a = F / m
    (``depth / speed`` for F = 0; 0 for depth = 0)."""
    if depth_m <= 0:
        return 0.0
    v = float(speed)
    a = float(force_n) / float(m_eff)
    if a <= 0:
        return depth_m / v
    return 2.0 * depth_m / (v + math.sqrt(v * v + 2.0 * a * depth_m))


def brake_segment(strike_state, normal, depth_m: float, force_n: float, m_eff: float, period: float):
    """The approach's last part: from the brake point ``depth_m`` before the strike point to
    ``strike_state`` under a constant force along ``-normal`` (exact on the held-force grid).

    Args:
        strike_state: (4,) [x, xd, y, yd] [m, m/s] at the strike (velocity along ``normal``, speed > 0).
        normal: (2,) unit vector into the bar.  depth_m [m]: nominal braking distance (the
        segment spans the whole number n of periods nearest :func:`brake_time`, so the brake
        point is within about speed * period / 2 of it).  force_n [N] >= 0: the braking force.
        m_eff [kg]: the ball's effective mass; period [s]: the knot spacing.
    Returns:
        (x (n+1, 4), u (n, 2)): x[0] is the brake point state, x[-1] = strike_state; u [N] is
        the constant force -force_n normal.
    """
    xs = np.asarray(strike_state, float)
    n_vec = np.asarray(normal, float)
    p_s, v_s = xs[[0, 2]], xs[[1, 3]]
    speed = float(v_s @ n_vec)
    if speed <= 0:
        raise ValueError("brake_segment: the strike velocity must point into the bar")
    h = float(period)
    steps = max(1, int(round(brake_time(speed, depth_m, force_n, m_eff) / h)))
    T = steps * h
    a = max(0.0, float(force_n)) / m_eff
    # backwards from the strike: the distance still to go and the speed at tau = time left
    tau = T - np.arange(steps + 1) * h
    dist = speed * tau + 0.5 * a * tau * tau
    vel = speed + a * tau
    p = p_s[None] - dist[:, None] * n_vec[None]
    v = vel[:, None] * n_vec[None] + (v_s - speed * n_vec)[None]
    x = np.column_stack([p[:, 0], v[:, 0], p[:, 1], v[:, 1]])
    x[-1] = xs
    u = np.repeat((-m_eff * a * n_vec)[None], steps, 0)
    return x, u


def max_pure_force(platform: Platform, position, direction) -> float:
    """Largest force [N] the coils can exert on a ball at ``position`` (2,) [m] exactly along the
    unit vector ``direction`` (2,) (no perpendicular component), activations in [0, 1]; 0 if none."""
    from scipy.optimize import linprog

    G = platform.G(np.asarray(position, float)).reshape(2, -1)
    d = np.asarray(direction, float)
    perp = np.array([-d[1], d[0]])
    res = linprog(-(d @ G), A_eq=(perp @ G)[None], b_eq=[0.0], bounds=[(0.0, 1.0)] * G.shape[1],
                  method="highs")
    return max(0.0, float(-res.fun)) if res.status == 0 else 0.0


def brake_force(inst: BrakeSettings, platform: Platform, strike_point) -> float:
    """The approach's braking force [N] for a strike at ``strike_point`` (2,) [m]: ``inst.brake_force_n``,
    but at most BRAKE_SHARE of the smallest pure braking force available on the braking path
    (so the tracker can brake both less and more)."""
    if inst.brake_force_n <= 0 or inst.brake_depth_m <= 0:
        return 0.0
    n = inst.normal
    p = np.asarray(strike_point, float)
    avail = min(max_pure_force(platform, p - s * n, -n) for s in np.linspace(0.0, inst.brake_depth_m, 7))
    return min(inst.brake_force_n, BRAKE_SHARE * avail)
