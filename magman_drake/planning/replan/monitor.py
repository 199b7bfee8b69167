"""How the balls follow the active plan: what the replanner watches.

:class:`~magman_drake.planning.replan.replanner.Replanner` asks for a new plan when a ball is
off its plan (:func:`tracking_error`), when the rest of the plan, moved to where the balls are
measured, brings two balls too close (:func:`shifted_min_separation`), or when a ball does not
follow its plan at all (:func:`unresponsive`: taken as held).
"""

from __future__ import annotations

import math

import numpy as np

from magman_drake.trajectory import Trajectory


def tracking_error(states: np.ndarray, trajectory: Trajectory, t: float) -> np.ndarray:
    """Per-ball position error [m] (M,) of the estimate against the plan at time ``t``."""
    ref = trajectory.reference_at(t)[0]
    s = np.asarray(states, float).reshape(-1, 4)
    return np.hypot(s[:, 0] - ref[:, 0], s[:, 2] - ref[:, 2])


def unresponsive(states: np.ndarray, trajectory: Trajectory, t: float, error_m: float,
                 speed_mps: float) -> list[int]:
    """The balls (indices) that do not follow their plan at time ``t``: more than ``error_m``
    [m] off it and measured slower than ``speed_mps`` [m/s] while the plan moves them at more
    than twice that (a ball held, stuck or blocked); none when ``speed_mps`` is 0."""
    if speed_mps <= 0:
        return []
    s = np.asarray(states, float).reshape(-1, 4)
    ref = trajectory.reference_at(t)[0]
    speed = np.hypot(s[:, 1], s[:, 3])
    planned = np.hypot(ref[:, 1], ref[:, 3])
    err = tracking_error(s, trajectory, t)
    return [int(i) for i in np.flatnonzero((err > error_m) & (speed < speed_mps) & (planned > 2 * speed_mps))]


def shifted_min_separation(states: np.ndarray, trajectory: Trajectory, t: float):
    """Smallest centre distance [m] between two balls over the rest of the plan moved by each
    ball's current error (the plan as it will be followed from where the balls are), and the
    pair (i, j); (inf, None) for one ball."""
    s = np.asarray(states, float).reshape(-1, 4)
    m = s.shape[0]
    if m < 2:
        return math.inf, None
    ref = trajectory.reference_at(t)[0]
    offset = s[:, [0, 2]] - ref[:, [0, 2]]
    n = trajectory.index_at(t)
    rest = trajectory.x[n:, :, :][:, :, [0, 2]] + offset[None]  # (K, M, 2)
    d = np.linalg.norm(rest[:, :, None, :] - rest[:, None, :, :], axis=-1)
    iu = np.triu_indices(m, 1)
    pair = d[:, iu[0], iu[1]].min(axis=0)
    k = int(np.argmin(pair))
    return float(pair[k]), (int(iu[0][k]), int(iu[1][k]))
