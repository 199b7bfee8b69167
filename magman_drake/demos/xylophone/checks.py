"""Verification of a song plan: the strikes (via points), ball separation in continuous time and no
bar contact except at the strikes."""

import math

import numpy as np

from magman_drake.demos.xylophone.errors import XylophoneError
from magman_drake.model.bars import bar_gaps
from magman_drake.planning.geometry import continuous_min_distances
from magman_drake.trajectory import Trajectory

VIA_TOLERANCE = 1e-5  # largest miss of a planned strike state [m, m/s]


def arc_samples(traj: Trajectory, m_eff: float, sub: int = 8):
    """Positions (N-1, sub, M, 2) [m] on each step's arc at s = h (1..sub)/(sub+1), under the held
    force on mass ``m_eff`` [kg]."""
    h = np.diff(traj.t)[:, None, None, None]
    s = (np.arange(1, sub + 1) / (sub + 1))[None, :, None, None] * h
    p = traj.x[:-1, None][..., [0, 2]]
    v = traj.x[:-1, None][..., [1, 3]]
    a = traj.u[:, None] / m_eff
    return p + v * s + 0.5 * a * s * s


def check_plan(plan, inst, platform) -> dict:
    """Verify a SongPlan.  Returns the measured margins (also ``plan.report["checks"]``): largest via
    point error, smallest ball separation [m], bar gap [m] outside the strikes and plate margin [m].
    Raises XylophoneError."""
    traj = plan.trajectory
    m_eff = platform.m_eff
    worst_via = _worst_via_error(plan, m_eff)
    cont = continuous_min_distances(traj, [], platform.ball_radius, m_eff=m_eff,
                                    plate_min=platform.plate_min, plate_max=platform.plate_max)
    need = 2 * platform.ball_radius + inst.lane_margin_m
    if traj.num_balls > 1 and cont["min_separation_m"] < need - 1e-6:
        raise XylophoneError(f"balls come within {cont['min_separation_m'] * 1e3:.2f} mm of each other "
                             f"(need {need * 1e3:.1f} mm) at t = {cont['min_separation_at'][3]:.2f} s")
    worst_bar = _worst_bar_gap(plan, inst, platform)
    out = {"max_via_point_error": worst_via, "min_separation_m": cont["min_separation_m"],
           "min_bar_gap_m": worst_bar, "min_plate_margin_m": cont["min_plate_margin_m"]}
    plan.report["checks"] = out
    return out


def _worst_via_error(plan, m_eff: float) -> float:
    """Largest deviation of the held-force arc ending at each strike knot from the planned strike state."""
    traj = plan.trajectory
    h = traj.t[1] - traj.t[0]
    worst = 0.0
    for pn in plan.notes:
        n = pn.knot
        x0, u0 = traj.x[n - 1, pn.ball], traj.u[n - 1, pn.ball]
        a = u0 / m_eff
        end = np.array([x0[0] + x0[1] * h + 0.5 * a[0] * h * h, x0[1] + a[0] * h,
                        x0[2] + x0[3] * h + 0.5 * a[1] * h * h, x0[3] + a[1] * h])
        err = float(np.max(np.abs(end - pn.strike_state)))
        worst = max(worst, err)
        if err > VIA_TOLERANCE:
            raise XylophoneError(f"{pn.label}: the planned arc misses the strike state by {err:.2e}")
    return worst


def _worst_bar_gap(plan, inst, platform) -> float:
    """Closest approach [m] of any ball to any bar on the arcs that do not end at a strike (the arc
    ending at a strike touches its bar at its end only); raises XylophoneError on contact."""
    traj = plan.trajectory
    bmin = np.array([b.min for b in inst.bars])
    bmax = np.array([b.max for b in inst.bars])
    arcs = arc_samples(traj, platform.m_eff)  # (N-1, sub, M, 2)
    gaps, _ = bar_gaps(arcs.reshape(-1, 2), bmin, bmax, platform.ball_radius)
    gaps = gaps.min(axis=1).reshape(arcs.shape[:3])
    arc_min = gaps.min(axis=1)  # (N-1, M): closest approach to any bar on each step's arc
    mask = np.ones(arc_min.shape, bool)
    for pn in plan.notes:
        mask[pn.knot - 1, pn.ball] = False
    worst = float(arc_min[mask].min()) if mask.any() else math.inf
    if worst < -1e-6:
        n, k = np.argwhere((arc_min < -1e-6) & mask)[0]
        raise XylophoneError(f"ball {k} would touch a bar at t = {traj.t[n]:.2f} s outside a planned strike")
    return worst
