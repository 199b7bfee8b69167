"""Plans with balls at rest where they are measured: balls taken as held, and braked.

A ball taken as held (:func:`~magman_drake.planning.replan.monitor.unresponsive`) is left out of
the replan (:func:`without_held`; an obstacle there instead,
:func:`~magman_drake.planning.replan.scenario.replan_scenario`) and put back at rest into the
plan the loop follows (:func:`with_held`); from the moment it is taken as held until the plan
around it starts, the loop follows the active plan with it at rest (:func:`held_at_rest`),
as it does with a pair that brakes at once
(:func:`~magman_drake.planning.replan.braking.braking_plan`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from magman_drake.trajectory import Trajectory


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
