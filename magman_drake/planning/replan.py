"""Replanning from the measured state while the loop runs.

A :class:`Replanner` watches the estimated ball states against the active plan and asks
for a new plan when

* a ball is further than ``error_threshold_m`` from its plan,
* the rest of the plan, moved to where the balls are measured, brings two balls closer
  than the planned separation (a collision the old plan no longer avoids), or
* a goal changed (:meth:`Replanner.set_goal`).

The new plan starts ``lead_s`` after the request, at the state the balls will be in
then (the estimate moved on at its velocity), and ends at the goals; its horizon is
what is left of the old plan, at least ``min_horizon_s``.  It is planned by the same
planner as any plan, in a worker, and used only after the same independent check as
any plan (:func:`magman_drake.planning.verify.verify_plan`: dynamics, force model,
bounds, separation and clearance in continuous time).  A plan that fails to plan or to
verify is dropped and the old one kept.

``blocking=True`` (simulation): the worker's plan is awaited at its start time, so a
simulation is deterministic and the replanning latency is the modelled ``lead_s``.
``blocking=False`` (real time): the control tick never waits; a plan that is late
starts late (the source follows it from the knot of the current time).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from magman_drake.config import ReplanConfig
from magman_drake.trajectory import Trajectory

log = logging.getLogger(__name__)


@dataclass
class ReplanRecord:
    """One request: when [s, loop time], why, how long it took [s, wall] and how it ended."""

    requested_s: float
    start_s: float
    reason: str
    wall_time_s: float = math.nan
    outcome: str = "pending"  # "used", "failed: ...", "rejected: ...", "pending"


@dataclass
class _Pending:
    future: concurrent.futures.Future
    record: ReplanRecord


def predicted_start(states: np.ndarray, lead_s: float) -> np.ndarray:
    """Ball states (M, 4) [x, xd, y, yd] ``lead_s`` [s] ahead at constant velocity."""
    s = np.array(states, dtype=float).reshape(-1, 4)
    s[:, 0] += s[:, 1] * lead_s
    s[:, 2] += s[:, 3] * lead_s
    return s


def tracking_error(states: np.ndarray, trajectory: Trajectory, t: float) -> np.ndarray:
    """Per-ball position error [m] (M,) of the estimate against the plan at time ``t``."""
    ref = trajectory.reference_at(t)[0]
    s = np.asarray(states, float).reshape(-1, 4)
    return np.hypot(s[:, 0] - ref[:, 0], s[:, 2] - ref[:, 2])


def shifted_min_separation(states: np.ndarray, trajectory: Trajectory, t: float):
    """Smallest centre distance [m] between two balls over the rest of the plan moved by each
    ball's current error (the plan as it will be followed from where the balls are), and the
    pair (i, j); (inf, None) for one ball."""
    s = np.asarray(states, float).reshape(-1, 4)
    m = s.shape[0]
    if m < 2:
        return math.inf, None
    ref = trajectory.reference_at(t)[0]
    offset = s[:, [0, 2]] - ref[:, [0, 2]]
    n = trajectory.index_at(t)
    rest = trajectory.x[n:, :, :][:, :, [0, 2]] + offset[None]  # (K, M, 2)
    d = np.linalg.norm(rest[:, :, None, :] - rest[:, None, :, :], axis=-1)
    iu = np.triu_indices(m, 1)
    pair = d[:, iu[0], iu[1]].min(axis=0)
    k = int(np.argmin(pair))
    return float(pair[k]), (int(iu[0][k]), int(iu[1][k]))


def replan_scenario(scenario, starts: np.ndarray, goals: np.ndarray, horizon_s: float):
    """The scenario of a replan: the same task (obstacles, costs, solver) from the states
    ``starts`` (M, 4) to the positions ``goals`` (M, 2) [m] at rest, over ``horizon_s`` [s]."""
    balls = [dataclasses.replace(b, start=np.array([s[0], s[2]]), start_velocity=np.array([s[1], s[3]]),
                                 goal=np.asarray(g, float), goal_velocity=np.zeros(2))
             for b, s, g in zip(scenario.balls, starts, goals)]
    init = "straight" if not scenario.obstacles and len(balls) == 1 else scenario.plan.init
    plan = dataclasses.replace(scenario.plan, horizon=float(horizon_s), init=init)
    return dataclasses.replace(scenario, balls=balls, plan=plan)


def plan_and_verify(scenario, platform, period_s: float, start_s: float) -> Trajectory:
    """Plan ``scenario``, check it independently, and shift its knot times to start at
    ``start_s`` [s].  Raises PlanningError (planning failed) or ValueError (not verified).
    Module-level, so that a process pool can run it."""
    from magman_drake.planning import planner
    from magman_drake.planning.verify import verify_plan

    result = planner.plan(scenario, platform, period_s=period_s)
    check = verify_plan(scenario, result, platform)
    if not check["ok"]:
        raise ValueError(f"the new plan fails the independent check: {check['worst']}")
    tr = result.trajectory
    return dataclasses.replace(tr, t=tr.t + start_s, report=dict(tr.report))


class Replanner:
    """Decides when to replan, runs the planner in a worker, hands verified plans over.

    Args:
        scenario: the task being run (its goals, obstacles and plan settings).
        platform: the platform model the plans use.
        period_s: control period [s]; plan start times are on its grid.
        settings: the system config's ``replan:`` section (:class:`~magman_drake.config.ReplanConfig`).
        blocking: await each plan at its start time (simulation) or never wait (real time).
        executor: a ``concurrent.futures`` executor for the planning (default: one thread).
        plan_fn: ``plan_fn(scenario, platform, period_s, start_s) -> Trajectory``
            (default :func:`plan_and_verify`).
    """

    def __init__(self, scenario, platform, period_s: float, settings: ReplanConfig | None = None,
                 blocking: bool = True, executor=None, plan_fn=plan_and_verify):
        self.scenario, self.platform, self.period_s = scenario, platform, period_s
        self.settings = settings if settings is not None else ReplanConfig(enabled=True)
        self.blocking = blocking
        self.goals = np.array([b.goal for b in scenario.balls], dtype=float)
        self.records: list[ReplanRecord] = []
        self._executor = executor or concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="replan")
        self._own_executor = executor is None
        self._plan_fn = plan_fn
        self._pending: _Pending | None = None
        self._goal_changed: str | None = None
        self._last_request_s = -math.inf
        self._separation_m = 2 * platform.ball_radius + scenario.plan.safety_margin

    def set_goal(self, ball: int, goal_m) -> None:
        """Move ball ``ball``'s goal to ``goal_m`` (2,) [m]; the next tick replans."""
        if not 0 <= ball < len(self.goals):
            raise ValueError(f"ball {ball} is not one of the {len(self.goals)} balls")
        self.goals[ball] = np.asarray(goal_m, float)
        self._goal_changed = f"goal of ball {ball} moved to {np.round(self.goals[ball], 4).tolist()} m"

    def trigger(self, t: float, states: np.ndarray, trajectory: Trajectory) -> str | None:
        """Why to replan now, or None."""
        if self._goal_changed:
            return self._goal_changed
        err = tracking_error(states, trajectory, t)
        i = int(np.argmax(err))
        if err[i] > self.settings.error_threshold_m:
            return f"ball {i} is {err[i] * 1e3:.1f} mm off its plan"
        if self.settings.check_separation:
            d, pair = shifted_min_separation(states, trajectory, t)
            if pair is not None and d < self._separation_m - 1e-4:
                return f"balls {pair[0]} and {pair[1]} would come {d * 1e3:.1f} mm apart"
        return None

    def consider(self, t: float, states: np.ndarray, active) -> None:
        """Called every tick: start a replan if one is due and none is running."""
        if self._pending is not None or t - self._last_request_s < self.settings.min_interval_s:
            return
        reason = self.trigger(t, states, active.trajectory)
        if reason is not None:
            self.request(t, states, active.trajectory, reason)

    def request(self, t: float, states: np.ndarray, trajectory: Trajectory, reason: str) -> ReplanRecord:
        """Start planning from ``states`` (M, 4) measured at ``t`` [s]; returns its record."""
        steps = max(1, math.ceil(self.settings.lead_s / self.period_s - 1e-9))
        start_s = round((t + steps * self.period_s) / self.period_s) * self.period_s
        starts = predicted_start(states, start_s - t)
        remaining = float(trajectory.t[-1]) - start_s
        horizon = max(self.settings.min_horizon_s, remaining)
        horizon = math.ceil(horizon / self.period_s - 1e-9) * self.period_s
        scen = replan_scenario(self.scenario, starts, self.goals, horizon)
        record = ReplanRecord(t, start_s, reason)
        self.records.append(record)
        self._goal_changed = None
        self._last_request_s = t
        log.info("replan at %.3f s (%s): new plan from %.3f s, horizon %.2f s", t, reason, start_s, horizon)
        t0 = time.perf_counter()
        future = self._executor.submit(self._plan_fn, scen, self.platform, self.period_s, start_s)
        future.add_done_callback(lambda f: setattr(record, "wall_time_s", time.perf_counter() - t0))
        self._pending = _Pending(future, record)
        return record

    def poll(self, t: float) -> Trajectory | None:
        """A verified new plan once its start time is due: the plan if it is ready (blocking: awaited),
        else None (a late plan is handed over at the first tick after it is ready)."""
        p = self._pending
        if p is None or t < p.record.start_s - 1e-9:  # a plan starts at its start time, not before
            return None
        if not p.future.done():
            if not self.blocking:
                return None
            concurrent.futures.wait([p.future])
        self._pending = None
        try:
            traj = p.future.result()
        except Exception as e:  # the old plan stays; the record says why
            p.record.outcome = f"failed: {' '.join(str(e).split())[:200]}"
            log.warning("replan at %.3f s dropped: %s", p.record.requested_s, p.record.outcome)
            return None
        p.record.outcome = "used"
        traj.report["replan_reason"] = p.record.reason
        return traj

    def close(self) -> None:
        """Stop the worker (a running plan is abandoned)."""
        if self._own_executor:
            self._executor.shutdown(wait=False, cancel_futures=True)
