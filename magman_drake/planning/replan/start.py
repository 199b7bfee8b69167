"""Where the balls will be when a new plan starts: the closed loop rolled forward.

Between a replanning request at ``t`` and the new plan's start ``start_s`` the loop still
tracks the active plan.  :func:`closed_loop_start` predicts the state at ``start_s`` by
running the tracker's LQR law on the active plan (u = u* - K (x - x*)), each force clipped
to the largest the coils can give the ball in its direction
(:func:`directed_force`, activations up to ``v_max``), on the
nominal double-integrator model, one control period at a time: what the loop will do until
the new plan starts, as far as its own model knows.  :func:`planned_start` is the
simpler prediction it replaced: the plan's state plus the error, each velocity error braked
at the largest force the coils give.  :func:`warm_start` is the rest of the active plan
moved to the new start, the new plan's initial guess.
"""

from __future__ import annotations

import math

import numpy as np

from magman_drake.planning.nlp import discrete_dynamics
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


WARM_SETTLE_S = 1.2          # the warm start brings a ball's offset from its old plan to zero in this time [s]


def warm_start(old: Trajectory, start_s: float, starts: np.ndarray, num_knots: int, period_s: float,
               platform, drag: float = 0.0) -> Trajectory:
    """The rest of the plan ``old`` from ``start_s`` [s] on ``num_knots`` knots (period
    ``period_s`` [s], knot times from 0), moved to the start states ``starts`` (M, 4): each
    ball's offset (position, velocity) from the plan at ``start_s`` is brought to zero in
    :data:`WARM_SETTLE_S` by the least-norm forces added to the old plan's (per ball and
    axis, on the exact discretisation with the plan's model ``drag`` [N s/m]); activations are
    the old plan's at the same times, the goal at rest with zero forces past its end.  The
    guess is dynamically exact on its knots (as the old plan is) and ends at the goals, so a
    large replan repairs only the knots that miss a constraint (window by window; its report
    says ``repair``) instead of re-solving the horizon."""

    t = start_s + period_s * np.arange(num_knots)
    n_old = len(old.t)
    idx = np.array([old.index_at(tk) for tk in t])
    past = t > float(old.t[-1]) + 1e-9
    x = np.array(old.x[idx], float)
    x[past] = old.x[-1]
    x[past, :, 1] = 0.0
    x[past, :, 3] = 0.0
    ku = idx[:-1]
    live = (ku < n_old - 1) & ~past[:-1]
    u = np.where(live[:, None, None], old.u[np.minimum(ku, n_old - 2)], 0.0)
    Ad4, Bd4 = discrete_dynamics(platform, period_s, drag)
    A, B = Ad4[:2, :2], Bd4[:2, 0]                                       # one axis: [pos, vel]
    k = min(num_knots - 1, max(2, int(math.ceil(WARM_SETTLE_S / period_s - 1e-9))))
    powers = [np.eye(2)]
    for _ in range(k):
        powers.append(A @ powers[-1])
    C = np.stack([powers[k - 1 - j] @ B for j in range(k)], axis=1)      # (2, k): e_k = A^k e_0 + C du
    gain = C.T @ np.linalg.inv(C @ C.T)                                   # least-norm forces to e_k = 0
    e = (np.asarray(starts, float).reshape(-1, 4) - x[0]).reshape(-1, 2, 2)   # (M, axis, [pos, vel])
    du = -np.einsum("ja,mxa->jmx", gain, np.einsum("ab,mxb->mxa", powers[k], e))   # (k, M, axis)
    for n in range(k):
        x[n] += e.reshape(-1, 4)
        u[n] += du[n]
        e = np.einsum("ab,mxb->mxa", A, e) + du[n][:, :, None] * B
    # e is now zero (to rounding): from knot k on the guess is the old plan
    v = None
    if old.v is not None:
        v = np.where(live[:, None], old.v[np.minimum(ku, n_old - 2)], 0.0)
    report = {"coil_indices": list(old.report.get("coil_indices", []))} if isinstance(old.report, dict) else {}
    report["repair"] = True
    return Trajectory(t=t - start_s, x=x, u=u, v=v, report=report)
