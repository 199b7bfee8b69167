"""The planning of one replan, run in the replanner's worker: the fastest path that gives a
verified plan.

:func:`plan_and_verify` tries, from a warm start, the pushed ball alone
(:mod:`~magman_drake.planning.replan.subset`), then (one ball) the coarse grid
(:mod:`~magman_drake.planning.replan.coarse`), then the ordinary plan, each checked
independently (:func:`~magman_drake.planning.verify.verify_plan`) before it counts, all within the
replan's ``plan.time_limit_s``.
"""

from __future__ import annotations

import dataclasses
import logging
import time

from magman_drake.planning.planner import PlanningError, PlanningTimeLimit, plan
from magman_drake.planning.replan.coarse import COARSE_KNOT_FACTOR, plan_coarse
from magman_drake.planning.replan.subset import plan_subset
from magman_drake.planning.verify import verify_plan
from magman_drake.trajectory import Trajectory

log = logging.getLogger(__name__)


def plan_and_verify(scenario, platform, period_s: float, start_s: float, initial: Trajectory | None = None,
                    coarse_factor: int = COARSE_KNOT_FACTOR, replanned: tuple | None = None) -> Trajectory:
    """Plan ``scenario``, check it independently against the same (possibly relaxed) margin
    it was planned with, and shift its knot times to start at ``start_s`` [s]; ``initial``: a warm start on the
    plan's knots (:func:`~magman_drake.planning.replan.warm.warm_start`; solved on every ``coarse_factor``-th
    knot and refined, :func:`~magman_drake.planning.replan.coarse.plan_coarse`, falling back to the ordinary
    plan if that fails to plan or to verify; 1: the ordinary plan) or None (the scenario's ``plan.init``).
    ``replanned``: with ``initial``, plan only these balls and keep the others' warm start
    (:func:`~magman_drake.planning.replan.subset.plan_subset`), every ball planned if that fails to plan or to
    verify.  ``plan.time_limit_s`` bounds the whole call (the fallback gets what the coarse attempt left).
    Raises PlanningError (planning failed; at the time limit its message starts "replan.time_limit_s") or
    ValueError (not verified).  Module-level, so that a
    process pool can run it."""
    t0 = time.perf_counter()
    limit_s = float(scenario.plan.time_limit_s)
    result = check = None
    try:
        if initial is not None and replanned:
            result = plan_subset(scenario, platform, period_s, initial, replanned)
            check = None if result is None else verify_plan(scenario, result, platform)
            if check is not None and not check["ok"]:
                log.info("replan of balls %s alone not verified (%s): every ball", list(replanned), check["worst"])
                result = None
        if result is None and initial is not None and coarse_factor > 1:
            try:
                result = plan_coarse(scenario, platform, period_s, initial, coarse_factor)
            except PlanningError as e:
                if isinstance(e, PlanningTimeLimit):
                    raise
                log.info("coarse replan failed (%s): the ordinary plan", e)
            check = None if result is None else verify_plan(scenario, result, platform)
            if check is not None and not check["ok"]:
                log.info("coarse replan not verified (%s): the ordinary plan", check["worst"])
                result = None
        if result is None:
            left = limit_s - (time.perf_counter() - t0)
            if left <= 0:
                raise PlanningTimeLimit("time limit", {"time_limit_reached": True})
            rest = dataclasses.replace(scenario, plan=dataclasses.replace(scenario.plan, time_limit_s=left))
            result = plan(rest, platform, period_s=period_s, initial=initial)
            check = verify_plan(scenario, result, platform)
    except PlanningError as e:
        if not isinstance(e, PlanningTimeLimit):
            raise
        raise PlanningTimeLimit(f"replan.time_limit_s: no plan within {limit_s:g} s "
                                    f"(stopped after {time.perf_counter() - t0:.2f} s)", e.report) from None
    if not check["ok"]:
        raise ValueError(f"the new plan fails the independent check: {check['worst']}")
    tr = result.trajectory
    report = dict(tr.report, verified_safety_margin_m=float(scenario.plan.safety_margin))
    return dataclasses.replace(tr, t=tr.t + start_s, report=report)
