"""The allocation pass of a force-set plan: the planned forces turned into actuator inputs along
the motion those inputs really make (thesis 4.6: u = g(x, v), v in V).

The planner (:mod:`~magman_drake.planning.force_set`) plans forces u in the platform's disc; the
allocator (:meth:`~magman_drake.model.force_set_platform.ForceSetPlatform.make_allocator`) finds the
inputs that give them, warm-started from the last knot's.  :func:`allocate_rollout` rolls the plan
out knot by knot: at knot n, at the rolled-out positions r_n, it allocates the planned force u_n,
keeps the force the inputs really give there (the allocator's, within its tolerance of u_n) and
steps the exact zero-order-hold dynamics with it, x_{n+1} = Ad x_n + Bd u_n.  So the result is
dynamically exact and its forces are the model's force of its stored inputs at its stored
positions.  A knot whose warm-started allocation fails is retried from the allocator's own start
and the better of the two kept; the counts say how often.  SI units.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from magman_drake.model.force_set_platform import ForceSetPlatform
from magman_drake.trajectory import INPUT_DETAIL_KEYS

# An allocation's relative error is |realised - planned| / max(|planned|, this x the disc radius):
# near-zero planned forces are judged against 1 % of the disc, not against themselves.
RELATIVE_ERROR_FLOOR = 0.01


@dataclass
class AllocatedRollout:
    """The rolled-out plan.

    x: (N, M, w) states [SI] (x[0] the start), u: (N-1, M, 2) [N] the realised forces,
    inputs: (N-1, K) the actuator inputs, detail: {name: (N-1, ...)} the allocator's per-knot
    arrays a plan file keeps (:data:`~magman_drake.trajectory.INPUT_DETAIL_KEYS`: AcouMan's
    ``pressure_points``); failures: knots whose allocation did not reach its tolerance
    (after the retry), retries: knots retried from the allocator's own start;
    max_relative_error: the largest |realised - planned| / max(|planned|,
    RELATIVE_ERROR_FLOOR F_max) over knots and objects, max_error_n [N] the largest
    |realised - planned|; wall_time_s [s] of the pass, max_knot_time_s [s] of one knot.
    """

    x: np.ndarray
    u: np.ndarray
    inputs: np.ndarray
    detail: dict = field(default_factory=dict)
    failures: int = 0
    retries: int = 0
    max_relative_error: float = 0.0
    max_error_n: float = 0.0
    wall_time_s: float = 0.0
    max_knot_time_s: float = 0.0

    def summary(self) -> dict:
        """The report's entry (JSON-able)."""
        return {"failures": int(self.failures), "retries": int(self.retries),
                "max_relative_error": float(self.max_relative_error), "max_error_n": float(self.max_error_n),
                "wall_time_s": float(self.wall_time_s), "max_knot_time_s": float(self.max_knot_time_s),
                "mean_knot_time_s": float(self.wall_time_s / max(self.u.shape[0], 1))}


def allocate_rollout(platform: ForceSetPlatform, x_start: np.ndarray, u_plan: np.ndarray, step_s: float,
                     seed: int = 0) -> AllocatedRollout:
    """Roll the planned forces ``u_plan`` (N-1, M, 2) [N] out from ``x_start`` (M, w) with the
    platform's allocator (module docstring); ``step_s`` h [s] between knots, ``seed`` the
    allocator's random starts."""
    t_pass = time.perf_counter()
    dyn = platform.dynamics
    u_plan = np.asarray(u_plan, dtype=float)
    n_steps, m = u_plan.shape[0], u_plan.shape[1]
    Ad, Bd = dyn.discrete(step_s)
    allocator = platform.make_allocator(m, seed=seed)
    floor = RELATIVE_ERROR_FLOOR * float(platform.max_lateral_force_n)
    x = np.empty((n_steps + 1,) + np.shape(x_start))
    x[0] = np.asarray(x_start, dtype=float)
    u = np.empty_like(u_plan)
    inputs, details = [], {}
    out = AllocatedRollout(x=x, u=u, inputs=np.zeros((0, 0)))
    last = None
    for n in range(n_steps):
        t0 = time.perf_counter()
        r = dyn.positions(x[n])
        a = allocator.solve(r, u_plan[n], warm_start=last)
        if not a.success and last is not None:
            out.retries += 1
            b = allocator.solve(r, u_plan[n], warm_start=None)
            if b.success or _error(b.force, u_plan[n]) < _error(a.force, u_plan[n]):
                a = b
        out.failures += int(not a.success)
        out.max_knot_time_s = max(out.max_knot_time_s, time.perf_counter() - t0)
        err = np.linalg.norm(a.force - u_plan[n], axis=-1)
        out.max_error_n = max(out.max_error_n, float(err.max()))
        rel = err / np.maximum(np.linalg.norm(u_plan[n], axis=-1), floor)
        out.max_relative_error = max(out.max_relative_error, float(rel.max()))
        u[n] = a.force
        x[n + 1] = x[n] @ Ad.T + u[n] @ Bd.T
        inputs.append(np.asarray(a.inputs, dtype=float).copy())
        for k in INPUT_DETAIL_KEYS:
            if k in a.detail:
                details.setdefault(k, []).append(np.asarray(a.detail[k], dtype=float).copy())
        last = inputs[-1]
    out.inputs = np.array(inputs) if inputs else np.zeros((0, platform.actuator_positions.shape[0]))
    out.detail = {k: np.array(v) for k, v in details.items()}
    out.wall_time_s = time.perf_counter() - t_pass
    return out


def _error(force, planned) -> float:
    return float(np.max(np.linalg.norm(np.asarray(force) - planned, axis=-1)))
