"""The independent check of a plan: what any plan must satisfy, recomputed from its trajectory.

Not the solver's own claim: the dynamics, force model (``platform.G`` at each knot),
bounds, separation and clearance are evaluated from the trajectory alone, and the
separation and clearance also between the knots in continuous time.  Every plan the
loop switches to (replanning) and every benchmark row goes through :func:`verify_plan`.
"""

from __future__ import annotations

import numpy as np

from magman_drake.model.platform import Platform
from magman_drake.planning import geometry
from magman_drake.planning.nlp import NlpProblem, evaluate, worst_family


def verify_plan(scen, res, platform: Platform | None = None) -> dict:
    """Independent check of a plan (not the solver's own): the worst violation of each
    constraint family recomputed from the trajectory with ``platform.G``
    (:func:`~magman_drake.planning.nlp.evaluate`), and separation and clearance between the knots
    in continuous time (:func:`~magman_drake.planning.geometry.continuous_min_distances`).

    Args:
        scen: the scenario planned.
        res: its plan (a :class:`~magman_drake.planning.planner.PlanResult`: ``trajectory``,
            ``report``, ``knot_coils``).
        platform: the platform planned on (default: the scenario's).
    Returns {"ok": bool, "worst": family or None, "violations", "continuous"}."""
    platform = platform if platform is not None else Platform(scen.platform_params())
    tr, cfg = res.trajectory, scen.plan
    rb = platform.ball_radius
    coils = np.asarray(res.report.trajectory.coil_indices, dtype=int)
    circles = geometry.obstacle_circles(scen.obstacles)
    M = scen.num_balls
    N = tr.x.shape[0]
    sets = None if res.knot_coils is None else np.repeat(res.knot_coils[:, None, :], M, axis=1)
    pb = NlpProblem(platform, scen.start_states(), scen.goal_states(), N, float(tr.t[-1]), cost=cfg.cost,
                    circles=geometry.circle_array(circles), separation_m=2 * rb + cfg.safety_margin,
                    clearance_m=rb + cfg.safety_margin, coils=coils, v_max=_planned_limit(res, cfg),
                    drag=cfg.model_drag_n_s_per_m, ball_coils=sets)
    viol = evaluate(pb, tr.x, tr.u, tr.v, float(tr.t[-1]))
    cont = geometry.continuous_min_distances(tr, circles, rb, m_eff=platform.m_eff, plate_min=platform.plate_min,
                                             plate_max=platform.plate_max, drag=cfg.model_drag_n_s_per_m)
    worst = worst_family(viol)
    if worst is None and M > 1 and cont["min_separation_m"] < 2 * rb + cfg.safety_margin - geometry.CONTINUOUS_TOL_M:
        worst = "separation (continuous time)"
    if worst is None and circles and cont["min_clearance_m"] < rb + cfg.safety_margin - geometry.CONTINUOUS_TOL_M:
        worst = "clearance (continuous time)"
    return {"ok": worst is None, "worst": worst, "violations": viol, "continuous": cont}


def _planned_limit(res, cfg) -> float:
    """The activation limit the plan was made with (``plan.headroom`` may have lowered the scenario's)."""
    limit = getattr(res.report, "activation_limit", None)
    return cfg.activation_limit if not isinstance(limit, (int, float)) else float(limit)
