"""The safety margin a replan's start allows.

A ball pushed towards another (or an obstacle) leaves the new plan's start inside the
scenario's safety margin.  :func:`start_margin` is the largest margin the start states allow
(less the distance a closing pair needs to brake), :func:`closing_balls` the balls of the pairs
under a margin, and :func:`replan_margin` the margin a replan is planned and verified with
(held over the whole new plan); balls that already touch are not planned from
(:class:`ReplanInfeasible`).
"""

from __future__ import annotations

import math

import numpy as np

from magman_drake.planning import geometry

MARGIN_SLACK_M = 5e-4        # a replan's margin is this much below what its start allows [m]
MIN_REPLAN_MARGIN_M = 0.0    # a start closer than this margin (balls touching) is not planned from [m]


class ReplanInfeasible(ValueError):
    """No replan can be asked for from this state (the reason is the message)."""



def start_margin(scenario, platform, starts: np.ndarray, force_n: float = math.inf) -> float:
    """The largest safety margin [m] the start states (M, 4) allow: the smallest surface gap
    between two balls (less the closing distance m c^2 / (4 F) of a pair approaching at c
    [m/s] that both brake with ``force_n`` [N]), and between a ball and an obstacle circle
    (less m c^2 / (2 F) of a ball approaching it); inf when nothing constrains."""
    s = np.asarray(starts, float).reshape(-1, 4)
    r, vel = s[:, [0, 2]], s[:, [1, 3]]
    rb, m = platform.ball_radius, platform.m_eff
    gaps = [math.inf]
    for i in range(len(r)):
        for j in range(i):
            d = r[i] - r[j]
            dist = float(np.linalg.norm(d))
            closing = max(0.0, -float(np.dot(d, vel[i] - vel[j])) / max(dist, 1e-9))
            gaps.append(dist - 2 * rb - m * closing ** 2 / (4 * force_n))
    for c in geometry.obstacle_circles(scenario.obstacles):
        d = r - np.asarray(c.center, float)
        dist = np.linalg.norm(d, axis=1)
        closing = np.clip(-np.sum(d * vel, axis=1) / np.maximum(dist, 1e-9), 0.0, None)
        gaps += list(dist - c.radius - rb - m * closing ** 2 / (2 * force_n))
    return float(min(gaps))


def closing_balls(platform, starts: np.ndarray, force_n: float, margin_m: float) -> list[int]:
    """The balls (indices) of the pairs whose surface gap at the states ``starts`` (M, 4), less
    the closing distance m c^2 / (4 F) of the pair approaching at c [m/s] when both brake with
    ``force_n`` [N] (as in :func:`start_margin`), is under ``margin_m`` [m]."""
    s = np.asarray(starts, float).reshape(-1, 4)
    r, vel = s[:, [0, 2]], s[:, [1, 3]]
    rb, m = platform.ball_radius, platform.m_eff
    out = set()
    for i in range(len(r)):
        for j in range(i):
            d = r[i] - r[j]
            dist = float(np.linalg.norm(d))
            closing = max(0.0, -float(np.dot(d, vel[i] - vel[j])) / max(dist, 1e-9))
            if dist - 2 * rb - m * closing ** 2 / (4 * force_n) < margin_m:
                out |= {i, j}
    return sorted(out)



def replan_margin(scenario, platform, starts: np.ndarray, force_n: float = math.inf) -> float:
    """The safety margin [m] a replan from ``starts`` (M, 4) is planned and verified with
    (held over the whole new plan): the scenario's, or, where the start (and the balls'
    approach at the braking force ``force_n`` [N], :func:`start_margin`) is already inside
    it, what the start allows less :data:`MARGIN_SLACK_M`, at least 0 (no contact).
    Raises :class:`ReplanInfeasible` when the balls (or a ball and an obstacle) already
    touch."""
    touching = start_margin(scenario, platform, starts)
    if touching - MARGIN_SLACK_M < MIN_REPLAN_MARGIN_M:
        raise ReplanInfeasible(f"the start allows a margin of {touching * 1e3:.1f} mm only "
                               f"(balls or obstacles touching): no replan from it")
    allowed = start_margin(scenario, platform, starts, force_n) - MARGIN_SLACK_M
    return max(MIN_REPLAN_MARGIN_M, min(float(scenario.plan.safety_margin), allowed))

