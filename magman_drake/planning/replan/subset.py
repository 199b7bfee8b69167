"""A replan of only the balls that left their plan; the others keep theirs.

When one ball of several is pushed, the others are still on their plans.  Replanning every
ball (:func:`~magman_drake.planning.replan.verified_plan.plan_and_verify`) costs seconds for eight balls;
:func:`plan_subset` instead

1. plans the balls ``replanned`` alone (for one ball on the coarse grid,
   :func:`~magman_drake.planning.replan.coarse.plan_coarse`), warm-started from the rest of
   the old plan moved to their starts, the other balls keep-out circles that move with the
   knots along the warm start's states for them (what they will do: the old plan, its small
   start offset brought to zero exactly, :func:`~magman_drake.planning.replan.warm.warm_start`);
2. joins the new trajectories with the kept ones and gives every knot the minimum-current
   activations that produce all the balls' forces together
   (:func:`~magman_drake.planning.knot_allocation.min_current_allocation` over the coils
   near every ball): a coil that pulls the replanned ball also pulls its neighbours; the
   knots where the coils cannot give every ball its force together are repaired window by
   window (:func:`~magman_drake.planning.polish.window_polish`, every ball a variable there;
   each window's SCP stops at its first iterate that the plan check accepts,
   :data:`JOINED_WINDOW_OPTIONS`: the repair removes defects of a few mN from a plan that is
   already near its optimum, and the iterations after it change the plan's cost by under
   0.5 %), and the plan's report gets a ``joined`` phase that says where.  (Windows with the
   kept balls fixed, :attr:`~magman_drake.planning.nlp.NlpProblem.fixed_balls`, were measured
   and are not used: with only the pushed ball free 7 of 13 windows of the bench's eight-ball
   requests are locally infeasible, since the kept balls' own forces need the coils that
   pull the pushed ball; with its neighbours free too the windows cost up to 12 % more, and
   their QPs are not much faster, the activations being most of them.)

The result is a plan of every ball like the planner's (a
:class:`~magman_drake.planning.planner.PlanResult`); it is not verified here
(:func:`~magman_drake.planning.replan.verified_plan.plan_and_verify` checks it against the whole task, in
continuous time, exactly as any plan, and plans every ball when this fails).  Its cost is not
the whole task's optimum: the kept balls' plans are not reconsidered.
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np

from magman_drake.planning import geometry
from magman_drake.planning.knot_allocation import min_current_allocation
from magman_drake.planning.nlp import DEFAULT_TOLERANCES, FORCE, Guess, NlpProblem, cost_si
from magman_drake.planning.options import ScpOptions
from magman_drake.planning.planner import KNOT_MARGIN_M, PlanningError, PlanningTimeLimit, plan
from magman_drake.planning.polish import window_polish
from magman_drake.planning.replan.coarse import plan_coarse
from magman_drake.planning.scp import solve_scp
from magman_drake.planning.task import COIL_MARGIN_M, PlanResult
from magman_drake.trajectory import Trajectory, jsonable

log = logging.getLogger(__name__)

SUBSET_ERROR_M = 1e-3      # a ball whose new start is this far [m] from its old plan there is replanned
SUBSET_SPEED_MPS = 0.01    # ... or whose velocity is this far [m/s] from the plan's
SUBSET_MAX_BALLS = 1       # at most this many replanned alone (one ball: the coarse grid)
# The joined plan's repair windows stop at their first iterate that the plan check accepts: a
# force-model defect under 90 % of its 1e-5 N (the default SCP tolerance, 1e-6 N, took another
# 1-3 iterations of ~70 ms per window for no change the check can see), with the QPs solved to
# 1e-6 (Clarabel's 1e-8 for many balls: 2-3 of its ~14 interior-point iterations more).
JOINED_WINDOW_OPTIONS = {"warm_trust_radius_mm": 3.0, "stop_when_feasible": True,
                         "defect_tol_mN": 0.9 * DEFAULT_TOLERANCES["force_model"] * FORCE,
                         "clarabel_settings": {"tol_gap_abs": 1e-6, "tol_gap_rel": 1e-6, "tol_feas": 1e-7}}


def balls_off_plan(starts: np.ndarray, planned: np.ndarray) -> tuple:
    """The balls (indices) whose start states ``starts`` (M, 4) differ from the old plan's
    ``planned`` (M, 4) at the same time by more than :data:`SUBSET_ERROR_M` in position or
    :data:`SUBSET_SPEED_MPS` in velocity."""
    d = np.asarray(starts, float).reshape(-1, 4) - np.asarray(planned, float).reshape(-1, 4)
    off = (np.hypot(d[:, 0], d[:, 2]) > SUBSET_ERROR_M) | (np.hypot(d[:, 1], d[:, 3]) > SUBSET_SPEED_MPS)
    return tuple(int(i) for i in np.flatnonzero(off))


def moving_circles(x_kept: np.ndarray, radius_m: float):
    """``moving(N, T)`` for the planner: the kept balls' positions of ``x_kept`` (N0, k, 4) (on
    N0 evenly spaced knots over the same T) resampled onto N knots, as (N, k, 3) circles
    [x, y, radius_m]."""
    x_kept = np.asarray(x_kept, float)
    n0, k = x_kept.shape[:2]

    def moving(N: int, T: float) -> np.ndarray:
        s0, s = np.linspace(0.0, 1.0, n0), np.linspace(0.0, 1.0, N)
        out = np.empty((N, k, 3))
        for j in range(k):
            out[:, j, 0] = np.interp(s, s0, x_kept[:, j, 0])
            out[:, j, 1] = np.interp(s, s0, x_kept[:, j, 2])
        out[:, :, 2] = radius_m
        return out

    return moving


def plan_subset(scenario, platform, period_s: float, initial: Trajectory, replanned: tuple):
    """The plan of every ball of ``scenario`` with only the balls ``replanned`` planned anew
    (module docstring), or None when that does not give a plan (it failed, or the coils
    cannot give the joined forces); ``initial``: the warm start of every ball on the plan's
    control knots (period ``period_s`` [s])."""
    t0 = time.perf_counter()
    M = scenario.num_balls
    sub_idx = [int(i) for i in replanned]
    kept = [i for i in range(M) if i not in sub_idx]
    sub = dataclasses.replace(scenario, balls=[scenario.balls[i] for i in sub_idx])
    guess = Trajectory(t=initial.t, x=initial.x[:, sub_idx], u=initial.u[:, sub_idx], report={})
    moving = moving_circles(initial.x[:, kept], platform.ball_radius)
    try:
        res = plan_coarse(sub, platform, period_s, guess, moving=moving) if len(sub_idx) == 1 else None
        if res is None:
            res = plan(sub, platform, period_s=period_s, initial=guess, moving=moving)
    except PlanningError as e:
        if isinstance(e, PlanningTimeLimit):
            raise
        log.info("replan of balls %s alone failed (%s): every ball", sub_idx, e)
        return None
    x, u = np.array(initial.x, float), np.array(initial.u, float)
    x[:, sub_idx], u[:, sub_idx] = res.trajectory.x, res.trajectory.u
    return _joined(scenario, platform, res, x, u, sub_idx, t0)


def _joined(scenario, platform, sub_res, x, u, sub_idx, t0: float):
    """The joined plan (x, u of every ball) with joint minimum-current activations over the
    coils near every ball, as a PlanResult; None where the coils cannot give every force."""
    cfg = scenario.plan
    N = x.shape[0]
    T = float(sub_res.trajectory.duration)
    rb = platform.ball_radius
    pb = NlpProblem(platform, scenario.start_states(), scenario.goal_states(), N, T, cost=cfg.cost,
                    circles=geometry.circle_array(geometry.obstacle_circles(scenario.obstacles)),
                    separation_m=2 * rb + cfg.safety_margin + KNOT_MARGIN_M,
                    clearance_m=rb + cfg.safety_margin + KNOT_MARGIN_M,
                    coils=np.arange(platform.num_coils), v_max=cfg.activation_limit,
                    drag=cfg.model_drag_n_s_per_m, coil_radius_m=cfg.coil_radius_m,
                    coil_margin_m=COIL_MARGIN_M).with_coil_sets(x)
    a = min_current_allocation(pb, x, u)
    v_all = a.v
    joined = {"phase": "joined", "replanned": sub_idx, "knots_repaired": 0, "windows": [], "iterations": 0,
              "wall_time_s": 0.0}
    if not a.success or float(a.defect_n.max()) > DEFAULT_TOLERANCES["force_model"]:
        worst = float(a.defect_n.max()) if a.success else float("nan")
        bad = int(np.sum(a.defect_n > DEFAULT_TOLERANCES["force_model"])) if a.success else N - 1
        log.info("replan of balls %s alone: the coils cannot give the joined forces at %d knots (defect %.3g N): "
                 "repaired window by window", sub_idx, bad, worst)
        opts = ScpOptions().with_defaults(**JOINED_WINDOW_OPTIONS)
        sol = window_polish(pb, Guess(x=x, u=u, v=v_all, T=T), lambda w, g: solve_scp(w, g, opts, verbose=False),
                            allocated=bool(a.success))
        if not sol.success:
            log.info("replan of balls %s alone: %s", sub_idx, sol.status)
            return None
        x, u, v_all = sol.x, sol.u, sol.v
        joined.update(knots_repaired=bad, windows=[[int(w0), int(w1)] for w0, w1 in sol.windows],
                      iterations=sol.iterations, wall_time_s=sol.wall_time_s)
    mask = pb.knot_mask
    used = np.flatnonzero(mask.any(axis=0))
    v = v_all[:, used]
    old = sub_res.report
    report = dataclasses.replace(
        old, task=dataclasses.replace(old.task, balls=scenario.num_balls,
                                      init=f"balls {sub_idx} replanned, the others kept"),
        solve=dataclasses.replace(old.solve, cost=float(cost_si(pb, x, u, v_all, T))),
        trajectory=dataclasses.replace(old.trajectory, num_coils=int(used.size), coil_indices=[int(c) for c in used],
                                       max_activation=float(v.max()) if v.size else 0.0),
        outcome=dataclasses.replace(old.outcome, total_wall_time_s=time.perf_counter() - t0),
        phases=list(old.phases or []) + [joined])
    traj = Trajectory(t=np.linspace(0.0, T, N), x=x, u=u, v=v, currents=platform.activation_to_current(v),
                      coils=platform.coil_positions[used], report=jsonable(report.to_dict()))
    return PlanResult(trajectory=traj, report=report, circles=sub_res.circles, knot_coils=mask[:, used])
