"""Where the balls will be when a new plan starts: the closed loop rolled forward.

Between a replanning request at ``t`` and the new plan's start ``start_s`` the loop still
tracks the active plan.  :func:`closed_loop_start` predicts the state at ``start_s`` by
running the tracker's LQR law on the active plan (u = u* - K (x - x*)), each force clipped
to the largest the coils can give the ball in its direction
(:func:`directed_force`, activations up to ``v_max``), on the
nominal double-integrator model, one control period at a time: what the loop will do until
the new plan starts, as far as its own model knows.  :func:`planned_start` is the
simpler prediction it replaced: the plan's state plus the error, each velocity error braked
at the largest force the coils give.  (The new plan's initial guess, the rest of the active
plan moved to that start, is :func:`~magman_drake.planning.replan.warm.warm_start`.)
"""

from __future__ import annotations

import numpy as np

from magman_drake.trajectory import Trajectory


def predicted_start(states: np.ndarray, lead_s: float) -> np.ndarray:
    """Ball states (M, 4) [x, xd, y, yd] ``lead_s`` [s] ahead at constant velocity."""
    s = np.array(states, dtype=float).reshape(-1, 4)
    s[:, 0] += s[:, 1] * lead_s
    s[:, 2] += s[:, 3] * lead_s
    return s


def directed_force(platform, positions: np.ndarray, directions: np.ndarray, v_max: float = 1.0) -> np.ndarray:
    """The largest force [N] (M,) the coils can give each ball at ``positions`` (M, 2) [m]
    along ``directions`` (M, 2) (unit vectors): the sum of each coil's positive component
    along it, times ``v_max`` (the ball alone on the plate)."""
    G = platform.G(np.asarray(positions, float).reshape(-1, 2))  # (M, 2, K)
    comp = np.einsum("ma,mak->mk", np.asarray(directions, float).reshape(-1, 2), G)
    return v_max * np.clip(comp, 0.0, None).sum(axis=1)


def planned_start(states: np.ndarray, trajectory: Trajectory, t: float, start_s: float,
                  platform=None, v_max: float = 1.0) -> np.ndarray:
    """Ball states (M, 4) at ``start_s`` [s] of balls measured in ``states`` at ``t`` [s] that
    follow ``trajectory`` until then: its state at ``start_s`` plus the error at ``t``, the
    position error moved on at the velocity error (:func:`predicted_start` relative to the
    plan: a ball the plan accelerates is predicted accelerated).  With ``platform``, the
    tracker is counted on to brake each velocity error over that time with the largest force
    the coils can give the ball there against it (:func:`directed_force`, activations up to
    ``v_max``), down to zero error at most."""
    s = np.asarray(states, float).reshape(-1, 4)
    err = s - trajectory.reference_at(t)[0]
    lead = start_s - t
    if platform is None:
        err = predicted_start(err, lead)
    else:
        dv = err[:, [1, 3]]
        speed = np.linalg.norm(dv, axis=1)
        unit = dv / np.maximum(speed, 1e-12)[:, None]
        acc = directed_force(platform, s[:, [0, 2]], -unit, v_max) / platform.m_eff
        tau = np.minimum(lead, speed / np.maximum(acc, 1e-12))
        moved = speed * tau - 0.5 * acc * tau ** 2
        err[:, [0, 2]] += unit * moved[:, None]
        err[:, [1, 3]] = unit * (speed - acc * tau)[:, None]
    return np.array(trajectory.reference_at(start_s)[0], float) + err


def saturated(platform, positions: np.ndarray, forces: np.ndarray, v_max: float = 1.0) -> np.ndarray:
    """``forces`` (M, 2) [N] each scaled down to the largest force the coils can give the ball
    at ``positions`` (M, 2) [m] in its direction (alone on the plate, activations up to
    ``v_max``)."""
    f = np.asarray(forces, float).reshape(-1, 2)
    size = np.linalg.norm(f, axis=1)
    unit = f / np.maximum(size, 1e-12)[:, None]
    limit = directed_force(platform, positions, unit, v_max)
    return f * np.minimum(1.0, limit / np.maximum(size, 1e-12))[:, None]


def closed_loop_start(states: np.ndarray, trajectory: Trajectory, t: float, start_s: float, platform,
                      gain: np.ndarray, period_s: float, v_max: float = 1.0) -> np.ndarray:
    """Ball states (M, 4) [x, xd, y, yd] at ``start_s`` [s] of balls measured in ``states`` at
    ``t`` [s] while the tracker with the SI gain ``gain`` (2, 4) [N/m, N s/m] follows
    ``trajectory``, forces saturated (:func:`saturated`), on the double integrator of
    ``platform`` in steps of ``period_s`` [s] (the last one shorter if need be)."""
    x = np.array(states, float).reshape(-1, 4)
    K = np.asarray(gain, float)
    now = float(t)
    while now < start_s - 1e-9:
        h = min(period_s, start_s - now)
        Ad, Bd = platform.discrete_double_integrator(h)
        ref_x, ref_u = trajectory.reference_at(now)
        u = np.asarray(ref_u, float).reshape(-1, 2) - (x - np.asarray(ref_x, float)) @ K.T
        u = saturated(platform, x[:, [0, 2]], u, v_max)
        x = x @ Ad.T + u @ Bd.T
        now += h
    return x

