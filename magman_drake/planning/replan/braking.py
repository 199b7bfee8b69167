"""The active plan with balls at rest: balls taken as held, and pairs braked at once.

Where the balls a new plan starts from leave a pair closer than the safety margin
(:func:`start_margin`, :func:`closing_balls`), and the plans the loop follows meanwhile
with some balls at rest where they are measured (:func:`held_at_rest`, :func:`with_held`,
:func:`without_held`), used by :class:`~magman_drake.planning.replan.Replanner`.

When a replan is due and the active plan would take a pair inside the safety margin
before the new plan could start (a ball pushed towards another: the plan keeps driving
the other one into it over the lead), the pair brakes first
(:func:`braking_plan`): from this tick the loop follows the active plan with
the two at rest where they are measured (the tracker brakes them at once with what the
coils give), and the plan to the goals is asked for once they are nearly at rest, from
where they are then.  A start predicted over a hard braking is not to be trusted: on the
realistic plant (push_three_balls, seed 2) the start predicted 0.1 s after the push was
12 mm too far apart, the estimate's velocity lagging the push (-95 mm/s against -151 mm/s)
and the coils giving 10-30 % less than
:func:`~magman_drake.planning.replan_start.directed_force` counts on.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from magman_drake.planning import geometry
from magman_drake.planning.replan_start import closed_loop_start, planned_start
from magman_drake.trajectory import Trajectory

BRAKED_SPEED_MPS = 0.03      # balls braked at once (braking_plan) are planned from once slower than this [m/s]
BRAKE_MAX_S = 0.3            # ... or this long [s] after they began to brake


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


def with_held(trajectory: Trajectory, starts: np.ndarray, held) -> Trajectory:
    """The plan ``trajectory`` of the balls not ``held`` with the held balls (indices) put back
    at rest at their start states ``starts`` (M, 4) with zero forces."""
    x, u = np.asarray(trajectory.x, float), np.asarray(trajectory.u, float)
    for i in sorted(held):
        at = np.array([starts[i][0], 0.0, starts[i][2], 0.0])
        x = np.insert(x, i, np.broadcast_to(at, (x.shape[0], 4)), axis=1)
        u = np.insert(u, i, 0.0, axis=1)
    return dataclasses.replace(trajectory, x=x, u=u)


def held_at_rest(trajectory: Trajectory, states: np.ndarray, held) -> Trajectory:
    """``trajectory`` with the balls ``held`` (indices) at rest where ``states`` (M, 4)
    measure them, zero forces, the others' plan unchanged: what the loop follows from the
    moment a ball is taken as held until the plan around it starts (the tracker no longer
    drives the coils against the hold, nor with them the balls nearby)."""
    s = np.asarray(states, float).reshape(-1, 4)
    rest = np.array([[s[i, 0], 0.0, s[i, 2], 0.0] for i in range(len(s))])
    out = with_held(without_held(trajectory, held), rest, held)
    report = dict(trajectory.report) if isinstance(trajectory.report, dict) else {}
    out.report = report
    return out


def without_held(trajectory: Trajectory, held) -> Trajectory:
    """``trajectory`` without the balls ``held`` (indices)."""
    keep = [i for i in range(trajectory.num_balls) if i not in held]
    return dataclasses.replace(trajectory, x=trajectory.x[:, keep], u=trajectory.u[:, keep])


def braking_plan(scenario, platform, t: float, start_s: float, states: np.ndarray, trajectory: Trajectory,
                 gain: np.ndarray, period_s: float, force_n: float, held=()) -> Trajectory | None:
    """What the loop follows from ``t`` [s] instead of the active plan ``trajectory`` when
    that plan would take two balls inside the safety margin over the lead: the balls
    measured in ``states`` (M, 4) moved on to the start of a new plan, either by the
    tracker on it (:func:`closed_loop_start`) or with their velocity error kept (the
    tracker not counted on, :func:`planned_start`), leave a pair closer than the margin
    less its braking distance (:func:`closing_balls`), as when a ball is pushed towards
    another and the plan keeps driving the other into it.  Then: the plan with the balls
    of those pairs at rest where they are measured (:func:`held_at_rest`: the tracker
    brakes them at once with what the coils give), if that leaves them a larger margin
    at the start (:func:`start_margin`); else None.  Its ``report["braking"]`` lists the
    balls, ``report["braking_since_s"]`` is ``t``; the plan to the goals is asked for
    once they are slower than :data:`BRAKED_SPEED_MPS` (or :data:`BRAKE_MAX_S` later),
    from where they are then (:meth:`~magman_drake.planning.replan.Replanner.consider`).

    ``start_s``: the new plan's start [s]; ``gain``: the tracker's LQR gain (2, 4) [N/m,
    N s/m] on the control period ``period_s`` [s]; ``force_n``: the braking force [N] the
    margins count on; ``held``: balls taken as held (never braked here)."""
    ahead = closed_loop_start(states, trajectory, t, start_s, platform, gain, period_s)
    coasting = planned_start(states, trajectory, t, start_s)  # the tracker not counted on
    margin = scenario.plan.safety_margin
    balls = [i for i in sorted(set(closing_balls(platform, ahead, force_n, margin))
                               | set(closing_balls(platform, coasting, force_n, margin)))
             if i not in held]
    if not balls:
        return None
    interim = held_at_rest(trajectory, states, balls)
    braked = closed_loop_start(states, interim, t, start_s, platform, gain, period_s)
    if (start_margin(scenario, platform, braked, force_n)
            <= start_margin(scenario, platform, ahead, force_n)):
        return None
    interim.report["braking"], interim.report["braking_since_s"] = tuple(balls), t
    return interim
