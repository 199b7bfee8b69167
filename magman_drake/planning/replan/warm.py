"""The warm start of a replan: the rest of the active plan moved to the new start.

:func:`warm_start` is the new plan's initial guess: the old plan from the new start time on,
each ball's offset from it brought to zero exactly over :data:`WARM_SETTLE_S`, so that the
guess is dynamically exact and ends at the goals.
"""

from __future__ import annotations

import math

import numpy as np

from magman_drake.planning.nlp import discrete_dynamics
from magman_drake.trajectory import Trajectory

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
