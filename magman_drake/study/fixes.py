"""The study's fixes, scenarios and success criteria, and the feed-forward the fixes add."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from magman_drake.errors import MagmanError
from magman_drake.model.plant import GRAVITY_MPS2, ROLLING_SMOOTHING_MPS
from magman_drake.trajectory import Trajectory

ROOT = Path(__file__).resolve().parents[2]


SCENARIOS_DIR = ROOT / "scenarios"


SYSTEMS_DIR = ROOT / "systems"


HEADROOM_LIMIT = 0.7           # the default headroom fix (Fix.headroom_limit)


SUCCESS_FINAL_M = 2e-3


SUCCESS_MAX_M = 5e-3


TARGET_RMS_M = 2e-3


APPROACH_M = 5e-3          # the approach direction is taken from the last plan knot this far from the goal


IDENT_SCENARIO = "thesis_simple_current"


class StudyError(MagmanError):
    """A study that cannot run (bad arguments, unknown scenario or fix); one line."""


@dataclass(frozen=True)
class Fix:
    """One combination of switches (see the module docstring)."""

    name: str
    as_written: bool = False      # plan.headroom off: the task exactly as the file states it
    headroom: bool = False
    headroom_limit: float = HEADROOM_LIMIT   # plan.activation_limit of the headroom fixes
    min_time_only: bool = False   # only for ``horizon: min`` scenarios (T adapts to the limit)
    identified: bool = False
    estimator: str = "filtered_derivative"
    tracker: str = "lqr"


FIXES = {f.name: f for f in (
    Fix("thesis", as_written=True),
    Fix("baseline"),
    Fix("headroom", headroom=True),
    Fix("headroom_0.5", headroom=True, headroom_limit=0.5, min_time_only=True),
    Fix("identified", identified=True),
    Fix("kalman", estimator="kalman"),
    Fix("mpc", tracker="mpc"),
    Fix("headroom+kalman", headroom=True, estimator="kalman"),
    Fix("headroom+mpc", headroom=True, tracker="mpc"),
    Fix("headroom+identified", headroom=True, identified=True),
    Fix("all", headroom=True, identified=True, estimator="kalman", tracker="mpc"),
)}


FULL_SCENARIOS = (
    "thesis_simple_current", "thesis_simple_force",
    "thesis_min_time", "study_min_time_force",
    "thesis_complex", "study_complex_force",
    "thesis_eta_straight_0", "thesis_eta_straight_0005", "thesis_eta_straight_01",
    "thesis_eta_s_0", "thesis_eta_s_0005", "thesis_eta_s_01",
    "thesis_eight_balls",
)


QUICK_SCENARIOS = ("thesis_simple_current", "thesis_simple_force", "thesis_min_time")


FULL_FIXES = tuple(FIXES)


QUICK_FIXES = ("thesis", "baseline", "headroom", "identified", "kalman", "mpc", "all")


# the eight-ball swap: the fixes that reuse the baseline plan, and headroom (each plan ~20 s)
FIXES_BY_SCENARIO = {"thesis_eight_balls": ("thesis", "baseline", "kalman", "mpc", "headroom", "headroom+mpc")}


def goal_overshoot(positions, plan_positions, approach_m: float = APPROACH_M) -> float:
    """Largest overshoot [m] of any ball past its goal along its final approach direction.

    For ball k the approach direction d_k is the unit vector from the last plan
    knot farther than ``approach_m`` from the goal to the goal (the start-goal
    direction for a straight move).  The overshoot is
    max(0, max_t (p_k(t) - g_k) . d_k), the largest distance the ball got past
    the goal in the direction it arrived from; 0 for a ball whose plan never
    leaves ``approach_m`` of its goal.

    Args:
        positions: (S, M, 2) measured or true positions [m].
        plan_positions: (N, M, 2) planned positions [m]; the goal is the last knot.
    """
    p = np.asarray(positions, float)
    q = np.asarray(plan_positions, float)
    worst = 0.0
    for k in range(q.shape[1]):
        goal = q[-1, k]
        far = np.flatnonzero(np.linalg.norm(q[:, k] - goal, axis=-1) > approach_m)
        if far.size == 0:
            continue
        d = goal - q[far[-1], k]
        d /= np.linalg.norm(d)
        worst = max(worst, float(np.max((p[:, k] - goal) @ d)))
    return max(worst, 0.0)


def along_track_lead(x, x_ref, min_speed_mps: float = 0.01) -> float:
    """Largest distance [m] a ball got ahead of its reference along the reference's direction of motion.

    max(0, max_t (p(t) - p*(t)) . v*(t) / |v*(t)|) over the samples where the reference
    moves faster than ``min_speed_mps``: "overshooting the trajectory" while it moves
    (a lagging ball gives 0).  x, x_ref: (S, M, 4) logged true and reference states.
    """
    x, xr = np.asarray(x, float), np.asarray(x_ref, float)
    v = xr[:, :, [1, 3]]
    speed = np.linalg.norm(v, axis=-1)
    moving = speed > min_speed_mps
    if not moving.any():
        return 0.0
    lead = np.sum((x[:, :, [0, 2]] - xr[:, :, [0, 2]]) * v, axis=-1)[moving] / speed[moving]
    return max(float(lead.max()), 0.0)


def run_succeeded(metrics: dict) -> bool:
    """No collision, final error < 2 mm and maximal error < 5 mm."""
    return bool(not metrics["collision"] and metrics["final_error_m"] < SUCCESS_FINAL_M
                and metrics["max_error_m"] < SUCCESS_MAX_M)


def drag_honoured(traj, m_eff: float, drag: float) -> bool:
    """Whether the plan's knots follow m_eff xdd = u - b xd better than the drag-free model.

    Compares the exact one-step velocity update of both models under the held force.
    """
    if drag <= 0:
        return True
    h = np.diff(traj.t)[:, None, None]
    v0, v1, u = traj.x[:-1][:, :, [1, 3]], traj.x[1:][:, :, [1, 3]], traj.u
    free = v0 + h * u / m_eff
    a = np.exp(-drag * h / m_eff)
    damped = a * v0 + (1 - a) * u / drag
    return float(np.abs(v1 - damped).sum()) < float(np.abs(v1 - free).sum())


def with_feedforward(traj, mass_kg: float, drag: float, rolling: float):
    """A copy of ``traj`` whose u* also overcomes drag b xd* and rolling resistance mu_r m g xd*/|xd*|
    (smoothed as in plant.resistive_forces) at the knot velocity."""
    if drag == 0 and rolling == 0:
        return traj
    vel = 0.5 * (traj.x[:-1] + traj.x[1:])[:, :, [1, 3]]
    speed = np.linalg.norm(vel, axis=-1, keepdims=True)
    unit = np.divide(vel, speed, out=np.zeros_like(vel), where=speed > 0)
    ff = drag * vel + rolling * mass_kg * GRAVITY_MPS2 * np.tanh(speed / ROLLING_SMOOTHING_MPS) * unit
    return Trajectory(t=traj.t, x=traj.x, u=traj.u + ff, v=traj.v, currents=traj.currents, coils=traj.coils,
                      report=dict(traj.report))
