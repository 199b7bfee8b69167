"""Force headroom for the tracker: plans that the realistic plant can follow.

A plan that asks the coils for all the force they have leaves the tracker nothing to
correct with, and on a plant with unmodelled drag, friction and a 10 % force-model
error the ball falls behind and stays behind (the study: the thesis's minimum-time
plan tracks with 19-21 mm RMS on ``systems/realistic.yaml``; the 1.5 s obstacle
tasks with 6-46 mm, and two balls of env2 hit the obstacle).  ``plan.headroom: true``
(the default) keeps force in reserve where a plan would use it all:

* minimum time (``horizon: min``): every activation at most :data:`LIMIT` (0.5; the
  study: 1.28-1.38 mm RMS at 0.5, 1.94-2.18 mm at 0.7; T 0.98 s instead of 0.69 s);
* a fixed horizon that is tight for its task: if, for some ball, more than
  :data:`TIGHT_SHARE` of its plan's forces use more than :data:`TIGHT_UTILISATION` of
  what the coils can give in that direction (:func:`force_utilisation`; the 1.5 s
  obstacle tasks: 80-96 %; one ball of a random six-ball task: 75 %), the task
  is planned again on the horizon stretched so the same path needs at most :data:`LIMIT`
  of it (:func:`stretched_horizon`), with activations at most :data:`LIMIT` (at 0.7
  environment 2 still tracked with up to 23 mm RMS).  Fixed horizons with room (every
  other bundled task: at most 42 % of a ball's samples above 0.7) are planned exactly as asked.

``plan.headroom: off`` (false), or an ``activation_limit`` below 1 (the user's own reserve),
plans the task as written: the thesis's raw times.  The plan's report says what was
done (``headroom``).
"""

from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np

from magman_drake.config import AllocatorConfig
from magman_drake.planning.min_time import resample
from magman_drake.planning.report import HeadroomReport
from magman_drake.trajectory import Trajectory, knot_count

log = logging.getLogger(__name__)

LIMIT = 0.5             # activation limit (share of the coils' force) of the plans that keep headroom
TIGHT_UTILISATION = 0.7  # a fixed horizon is tight when more than TIGHT_SHARE of its forces
TIGHT_SHARE = 0.5        # use more than TIGHT_UTILISATION of what the coils can give
ALLOCATOR_RADIUS_M = AllocatorConfig().neighbourhood_radius_m  # the coils the tracker's allocator uses [m]
SAMPLE_EVERY = 2        # utilisation measured at every SAMPLE_EVERY-th knot


def applies(cfg) -> bool:
    """Whether ``plan.headroom`` acts on this ``plan:`` section (on, and no reserve of the user's own)."""
    return bool(cfg.headroom) and cfg.activation_limit >= 1.0


def for_minimum_time(scenario):
    """The scenario to plan for ``horizon: min``: its activation limit lowered to
    :data:`LIMIT` when ``plan.headroom`` is on, else unchanged."""
    cfg = scenario.plan
    if cfg.horizon is not None or not applies(cfg):
        return scenario
    return dataclasses.replace(scenario, plan=dataclasses.replace(cfg, activation_limit=LIMIT))


def force_utilisation(platform, trajectory, radius_m: float = ALLOCATOR_RADIUS_M) -> np.ndarray:
    """Per sampled knot and ball, |u| over the largest force [N] the coils within ``radius_m``
    can give at that position in u's direction with 0 <= v <= 1 (a linear programme:
    max s s.t. G v = s u/|u|).  1 means the plan asks for everything in that direction.
    Returns (S, M), S the knots sampled (every :data:`SAMPLE_EVERY`-th); NaN where the
    force is below 1 uN.

    The programmes are independent, so they are solved as one block-diagonal LP (HiGHS):
    maximising the sum of the s maximises each (one call instead of one per knot and ball,
    which cost about 2 ms each in SciPy's overhead)."""
    import scipy.sparse as sp
    from scipy.optimize import linprog

    x, u = trajectory.x, trajectory.u
    knots = list(range(0, u.shape[0], SAMPLE_EVERY))
    out = np.full((len(knots), u.shape[1]), np.nan)
    r = x[knots][:, :, [0, 2]]                                          # (S, M, 2)
    G_all = platform.G(r.reshape(-1, 2)).reshape(len(knots), u.shape[1], 2, -1)
    near = np.sum((r[:, :, None, :] - platform.coil_positions[None, None]) ** 2, -1) <= radius_m ** 2
    norms = np.linalg.norm(u[knots], axis=-1)                           # (S, M)
    blocks, where, upper = [], [], []
    for i, b in zip(*np.nonzero(norms >= 1e-6)):
        G = G_all[i, b][:, near[i, b]]
        blocks.append(np.hstack([G, -(u[knots[i], b] / norms[i, b])[:, None]]))
        where.append((i, b, float(norms[i, b])))
        upper.append(np.append(np.ones(G.shape[1]), np.inf))
    if not blocks:
        return out
    a_eq = sp.block_diag([sp.coo_array(b) for b in blocks], format="csr")
    ends = np.cumsum([blk.shape[1] for blk in blocks]) - 1        # each block's s
    c = np.zeros(a_eq.shape[1])
    c[ends] = -1.0
    ub = np.concatenate(upper)
    res = linprog(c, A_eq=a_eq, b_eq=np.zeros(a_eq.shape[0]), bounds=np.column_stack([np.zeros(ub.size), ub]),
                  method="highs")
    if res.status != 0:
        raise RuntimeError(f"force headroom LP failed: {res.message}")
    for (i, b, norm), e in zip(where, ends):
        out[i, b] = norm / res.x[e] if res.x[e] > 1e-12 else math.inf
    return out


def share_above_tight(utilisation: np.ndarray) -> float:
    """The largest over the balls of the share of a ball's samples above :data:`TIGHT_UTILISATION`
    (one ball at the limit for most of its move is enough: the others do not lend it force)."""
    u = np.atleast_2d(np.asarray(utilisation, float))
    counted = np.isfinite(u) | np.isinf(u)
    n = counted.sum(axis=0)
    above = (np.nan_to_num(u, nan=0.0) > TIGHT_UTILISATION).sum(axis=0)
    return float(np.max(np.where(n > 0, above / np.maximum(n, 1), 0.0), initial=0.0))


def is_tight(utilisation: np.ndarray) -> bool:
    """Some ball has more than :data:`TIGHT_SHARE` of its samples above :data:`TIGHT_UTILISATION`."""
    return share_above_tight(utilisation) > TIGHT_SHARE


def stretched_horizon(horizon_s: float, utilisation: np.ndarray, period_s: float) -> float:
    """The horizon [s] on which the same path needs at most :data:`LIMIT` of the force:
    forces along a path scale with 1/T^2, so T' = T sqrt(peak / LIMIT), rounded up to
    the control period."""
    u = np.asarray(utilisation, float)
    finite = u[np.isfinite(u)]
    peak = float(np.max(finite, initial=1.0))
    t = horizon_s * math.sqrt(max(peak, LIMIT) / LIMIT)
    return math.ceil(t / period_s - 1e-9) * period_s


def stretched_scenario(scenario, horizon_s: float):
    """The scenario re-planned on ``horizon_s`` [s] with activations at most :data:`LIMIT`."""
    cfg = dataclasses.replace(scenario.plan, horizon=horizon_s, activation_limit=LIMIT)
    return dataclasses.replace(scenario, plan=cfg)


def stretched_guess(trajectory, horizon_s: float, period_s: float):
    """The plan ``trajectory`` re-timed to ``horizon_s`` [s] on its control-period knots: the same
    path, velocities scaled by T/T', forces and activations by (T/T')^2 (exact for the double
    integrator), activations clipped to :data:`LIMIT`.  A warm start for the stretched plan."""
    from types import SimpleNamespace


    n = knot_count(horizon_s, period_s)
    sol = SimpleNamespace(x=trajectory.x, u=trajectory.u, v=trajectory.v, T=trajectory.duration)
    g = resample(sol, n, horizon_s, LIMIT)
    return Trajectory(t=np.linspace(0.0, horizon_s, n), x=g.x, u=g.u, v=g.v, coils=trajectory.coils,
                      report={"coil_indices": list(trajectory.report.get("coil_indices", []))})


def summary(mode: str, utilisation: np.ndarray | None = None, requested_s: float | None = None,
            planned_s: float | None = None, limit: float | None = None, note: str | None = None) -> HeadroomReport:
    """The report's ``headroom`` entry: what was done (``mode``) and the figures it was decided
    on: the first plan's force ``utilisation`` (per ball and sample), the ``requested_s`` and
    ``planned_s`` horizons [s], the activation ``limit`` of the headroom plan and a ``note``."""
    out = HeadroomReport(mode=mode)
    finite = None if utilisation is None else np.asarray(utilisation, float)
    if finite is not None and np.isfinite(finite).any():
        out.share_above_tight = share_above_tight(finite)
        out.peak_utilisation = float(np.nanmax(finite))
    if requested_s is not None:
        out.requested_horizon_s = float(requested_s)
    if planned_s is not None:
        out.planned_horizon_s = float(planned_s)
    if limit is not None:
        out.activation_limit = float(limit)
    if note:
        out.note = note
    return out
