"""Braking: what the coils can do to stop a ball, and pairs braked at once.

:func:`braking_force` is a force the coils can give a ball in any direction over most of the
plate; :func:`braking_horizon` the time they need with it to take out a ball's deviation from
its plan (the replan's horizon is at least that).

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
:func:`~magman_drake.planning.replan.start.directed_force` counts on.
"""

from __future__ import annotations

import numpy as np

from magman_drake.planning.replan.held import held_at_rest
from magman_drake.planning.replan.margin import closing_balls, start_margin
from magman_drake.planning.replan.start import closed_loop_start, planned_start
from magman_drake.trajectory import Trajectory

BRAKED_SPEED_MPS = 0.03      # balls braked at once (braking_plan) are planned from once slower than this [m/s]
BRAKE_MAX_S = 0.3            # ... or this long [s] after they began to brake
BRAKING_FORCE_SHARE = 1.0    # share of the typical coil force counted on for braking
HORIZON_FACTOR = 1.2         # the braking horizon rule's factor over stop-and-go bang-bang times
_HORIZON_MAX_S = 3.0         # the longest horizon the braking rule asks for [s]


def braking_force(platform, v_max: float = 1.0, samples: int = 15) -> float:
    """A force [N] the coils can give a ball in any direction over most of the coil grid: per
    sampled point the smallest over 8 directions of the sum of each coil's positive
    component times ``v_max``; the median over the points (the grid's edges pull
    outwards weakly), times :data:`BRAKING_FORCE_SHARE`."""
    lo, hi = platform.coil_positions.min(axis=0), platform.coil_positions.max(axis=0)
    g = np.linspace(0.0, 1.0, samples)
    pts = lo + (hi - lo) * np.array(np.meshgrid(g, g)).reshape(2, -1).T
    G = platform.G(pts)  # (S, 2, K)
    ang = np.linspace(0.0, 2 * np.pi, 8, endpoint=False)
    e = np.stack([np.cos(ang), np.sin(ang)], 1)  # (8, 2)
    comp = np.einsum("da,sak->sdk", e, G)
    per_point = np.clip(comp, 0.0, None).sum(axis=2).min(axis=1)
    return BRAKING_FORCE_SHARE * v_max * float(np.median(per_point))


def braking_horizon(platform, starts: np.ndarray, planned: np.ndarray, force_n: float) -> float:
    """The time [s] the coils need to take out each ball's deviation from its plan: from
    ``starts`` (M, 4) against the planned states ``planned`` (M, 4) at the same time, stop
    the velocity error (m |dv| / F) and bang-bang back over the position error left after
    stopping (2 sqrt(|dp| m / F)), with the force ``force_n`` [N], times
    :data:`HORIZON_FACTOR`; the largest over the balls (at most 3 s)."""
    err = np.asarray(starts, float).reshape(-1, 4) - np.asarray(planned, float).reshape(-1, 4)
    m = platform.m_eff
    dv = err[:, [1, 3]]
    speed = np.linalg.norm(dv, axis=1)
    left = err[:, [0, 2]] + dv * (m * speed / (2 * force_n))[:, None]
    dist = np.linalg.norm(left, axis=1)
    need = HORIZON_FACTOR * (m * speed / force_n + 2.0 * np.sqrt(dist * m / force_n))
    return float(min(need.max(), _HORIZON_MAX_S))



def braking_plan(scenario, platform, t: float, start_s: float, states: np.ndarray, trajectory: Trajectory,
                 gain: np.ndarray, period_s: float, force_n: float, held=()) -> Trajectory | None:
    """What the loop follows from ``t`` [s] instead of the active plan ``trajectory`` when
    that plan would take two balls inside the safety margin over the lead: the balls measured in ``states`` (M,
    4) moved on to the start of a new plan, either by the tracker on it
    (:func:`~magman_drake.planning.replan.start.closed_loop_start`) or with their velocity error kept (the
    tracker not counted on, :func:`~magman_drake.planning.replan.start.planned_start`), leave a pair closer than
    the margin less its braking distance (:func:`~magman_drake.planning.replan.margin.closing_balls`), as when a
    ball is pushed towards another and the plan keeps driving the other into it.  Then: the plan with the balls
    of those pairs at rest where they are measured (:func:`~magman_drake.planning.replan.held.held_at_rest`: the
    tracker brakes them at once with what the coils give), if that leaves them a larger margin at the start
    (:func:`~magman_drake.planning.replan.margin.start_margin`); else None.  Its ``report["braking"]`` lists the
    balls, ``report["braking_since_s"]`` is ``t``; the plan to the goals is asked for once they are slower than
    :data:`BRAKED_SPEED_MPS` (or :data:`BRAKE_MAX_S` later), from where they are then
    (:meth:`~magman_drake.planning.replan.replanner.Replanner.consider`).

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
