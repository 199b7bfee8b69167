"""Replanning from the measured state while the loop runs.

A :class:`Replanner` watches the estimated ball states against the active plan and asks
for a new plan when

* a ball is further than ``error_threshold_m`` from its plan,
* the rest of the plan, moved to where the balls are measured, brings two balls closer
  than the planned separation (a collision the old plan no longer avoids), or
* a goal changed (:meth:`Replanner.set_goal`) or the obstacles did
  (:meth:`Replanner.set_obstacles`; warm-started from the old plan like any replan, also when
  it crosses a new obstacle: one ball around a 10 mm circle put on its path 0.43 / 0.74 s,
  from the scenario's ``plan.init`` 0.61 / 2.1 s), or
* a ball does not follow its plan (:func:`~magman_drake.planning.replan.monitor.unresponsive`: off it and nearly
  at rest while the plan moves it, as when a finger holds it): it is taken as held, at once (no
  ``min_interval_s``; a plan being made is dropped).  From this tick the loop follows the active plan with it at
  rest where it is (:func:`~magman_drake.planning.replan.held.held_at_rest`: the tracker stops driving the coils
  against the hold, which pulled the balls nearby towards it) until the plan around it starts.  Until
  ``held_retry_s`` later (or until it is seen moving) every new plan keeps it at rest where it was measured, a
  stationary obstacle for the others (:func:`~magman_drake.planning.replan.scenario.replan_scenario`,
  :func:`~magman_drake.planning.replan.held.with_held`); then it is planned to its goal again, and taken as held
  again if it still does not follow.

When a replan is due and the active plan would take a pair inside the safety margin
before the new plan could start (a ball pushed towards another), the pair brakes first
and is planned from rest (:func:`~magman_drake.planning.replan.braking.braking_plan`).

The new plan starts ``lead_s`` after the request, at the state the balls will be in then (the tracker's law on
the active plan rolled forward from the estimate with the coils' force limits:
:func:`~magman_drake.planning.replan.start.closed_loop_start`), and ends at the goals; its horizon is what is
left of the old plan, at least ``min_horizon_s`` and at least what the coils need to take out the deviation from
the plan (:func:`~magman_drake.planning.replan.braking.braking_horizon`; for a ball let go after a hold: to take
it from where it is to its goal).  A start already inside the scenario's safety margin (a ball pushed towards
another) is planned with the margin the start allows
(:func:`~magman_drake.planning.replan.margin.replan_margin`, held over the whole new plan); balls that already
touch are not planned from (the request fails at once).  The plan is warm-started from the rest of the old plan
moved to the start (:func:`~magman_drake.planning.replan.warm.warm_start`), planned by the same planner as any
plan, in a worker, and used only after the same independent check as any plan
(:func:`magman_drake.planning.verify.verify_plan`: dynamics, force model, bounds, separation and clearance in
continuous time) at the margin it was planned with (``ReplanRecord.safety_margin_m``, the plan's
``report["verified_safety_margin_m"]``).  A plan that fails to plan or to verify is dropped and the old one
kept.

``blocking=True`` (simulation): the worker's plan is awaited at its start time, so a
simulation is deterministic and the replanning latency is the modelled ``lead_s``.
``blocking=False`` (real time): the control tick never waits; a plan that is late
starts late (the source follows it from the knot of the current time).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import inspect
import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from magman_drake.config import ReplanConfig, TrackerConfig
from magman_drake.control.tracker import lqr_gain
from magman_drake.planning.replan.braking import (BRAKE_MAX_S, BRAKED_SPEED_MPS, braking_force, braking_horizon,
                                                  braking_plan)
from magman_drake.planning.replan.coarse import COARSE_KNOT_FACTOR, COARSE_MAX_BALLS
from magman_drake.planning.replan.held import held_at_rest, with_held, without_held
from magman_drake.planning.replan.margin import ReplanInfeasible, replan_margin
from magman_drake.planning.replan.monitor import shifted_min_separation, tracking_error, unresponsive
from magman_drake.planning.replan.scenario import replan_scenario
from magman_drake.planning.replan.start import closed_loop_start
from magman_drake.planning.replan.subset import SUBSET_MAX_BALLS, balls_off_plan
from magman_drake.planning.replan.verified_plan import plan_and_verify
from magman_drake.planning.replan.warm import warm_start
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
    horizon_s: float = math.nan
    safety_margin_m: float = math.nan  # the margin the new plan was planned and verified with [m]
    held: tuple = ()     # the balls planned at rest where they are (taken as held)
    resumed: tuple = ()  # the held balls planned to their goals again
    replanned: tuple = ()  # the balls planned alone, the others keeping their plans (() : every ball)


@dataclass
class _Pending:
    future: concurrent.futures.Future
    record: ReplanRecord
    starts: np.ndarray | None = None  # the start states (M, 4) the plan was asked from


VELOCITY_STEP_MPS = 0.05     # a displacement over one tick this far off the estimate's velocity is a push [m/s]


class Replanner:
    """Decides when to replan, runs the planner in a worker, hands verified plans over.

    A ball that does not follow its plan (:func:`~magman_drake.planning.replan.monitor.unresponsive`: far off it
    and nearly at rest while the plan moves it, as when it is held) is taken as held: at once (no
    ``min_interval_s``; a plan being made for the old picture is dropped) a plan is asked for with it at rest
    where it is measured, the others planned around it; every later plan keeps it there until ``held_retry_s``
    after it was taken as held (or it is seen moving), when it is planned to its goal again; if it still does
    not follow, it is taken as held again.

    Args:
        scenario: the task being run (its goals, obstacles and plan settings).
        platform: the platform model the plans use.
        period_s: control period [s]; plan start times are on its grid.
        settings: the system config's ``replan:`` section (:class:`~magman_drake.config.ReplanConfig`).
        blocking: await each plan at its start time (simulation) or never wait (real time).
        executor: a ``concurrent.futures`` executor for the planning (default: one thread).
        plan_fn: ``plan_fn(scenario, platform, period_s, start_s[, initial]) -> Trajectory``
            (default :func:`~magman_drake.planning.replan.verified_plan.plan_and_verify`).
        warm: warm-start each replan from the rest of the active plan
            (:func:`~magman_drake.planning.replan.warm.warm_start`, passed to ``plan_fn`` as ``initial=`` if it
            takes that argument); False: plan from ``plan.init``.
        tracker_gain: the loop's LQR gain (2, 4) [N/m, N s/m] the start prediction runs
            (default: :func:`~magman_drake.control.tracker.lqr_gain` of the default tracker).
        knot_multiple: a warm-started replan of at most ``COARSE_MAX_BALLS`` balls has a horizon of a multiple
            of this many periods (the coarse grid of
            :func:`~magman_drake.planning.replan.verified_plan.plan_and_verify`).
    """

    def __init__(self, scenario, platform, period_s: float, settings: ReplanConfig | None = None,
                 blocking: bool = True, executor=None, plan_fn=plan_and_verify, warm: bool = True,
                 tracker_gain=None, knot_multiple: int = COARSE_KNOT_FACTOR):
        self.scenario, self.platform, self.period_s = scenario, platform, period_s
        self.settings = settings if settings is not None else ReplanConfig(enabled=True)
        self.blocking = blocking
        self.goals = np.array([b.goal for b in scenario.balls], dtype=float)
        self.records: list[ReplanRecord] = []
        self.held: dict[int, float] = {}  # ball -> loop time [s] it was taken as held
        self._resumed: tuple = ()  # the balls let go for the next request
        self._stop: tuple = ()  # the balls just taken as held
        self._prev = None  # the last tick's (time [s], estimate (M, 4))
        self._at_rest: Trajectory | None = None  # the active plan with them at rest, for the next poll
        self._executor = executor or concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="replan")
        self._own_executor = executor is None
        self._plan_fn = plan_fn
        params = inspect.signature(plan_fn).parameters
        self.warm = warm and "initial" in params
        self.subset = self.warm and "replanned" in params and self.settings.pushed_alone
        self.knot_multiple = max(1, int(knot_multiple))
        self._pending: _Pending | None = None
        self._task_changed: str | None = None
        self._last_request_s = -math.inf
        self._separation_m = 2 * platform.ball_radius + scenario.plan.safety_margin
        self._brake_n = braking_force(platform, scenario.plan.activation_limit)
        if tracker_gain is None:
            tracker_gain = lqr_gain(platform, period_s, TrackerConfig())
        self.tracker_gain = np.asarray(tracker_gain, float)

    def set_goal(self, ball: int, goal_m) -> None:
        """Move ball ``ball``'s goal to ``goal_m`` (2,) [m]; the next tick replans."""
        if not 0 <= ball < len(self.goals):
            raise ValueError(f"ball {ball} is not one of the {len(self.goals)} balls")
        self.goals[ball] = np.asarray(goal_m, float)
        self._task_changed = f"goal of ball {ball} moved to {np.round(self.goals[ball], 4).tolist()} m"

    @property
    def obstacles(self) -> list:
        """The obstacles every new plan keeps clear of (the scenario's, as changed by
        :meth:`set_obstacles`)."""
        return list(self.scenario.obstacles)

    def set_obstacles(self, obstacles, reason: str = "obstacles changed") -> str:
        """Plan around ``obstacles`` (scenario Circle / Rectangle [m]) from now on; the next
        tick replans.  Returns the replan's reason."""
        self.scenario = dataclasses.replace(self.scenario, obstacles=list(obstacles))
        self._task_changed = f"{reason} ({len(self.scenario.obstacles)} obstacle(s))"
        return self._task_changed

    @property
    def last_estimate(self) -> np.ndarray | None:
        """The states (M, 4) [m, m/s] of the last tick :meth:`consider` saw, or None before it."""
        return None if self._prev is None else self._prev[1].copy()

    @property
    def starts_m(self) -> np.ndarray:
        """The scenario's start positions (M, 2) [m]."""
        return np.array([b.start for b in self.scenario.balls], float)

    def trigger(self, t: float, states: np.ndarray, trajectory: Trajectory) -> str | None:
        """Why to replan now, or None."""
        if self._task_changed:
            return self._task_changed
        err = tracking_error(states, trajectory, t)
        i = int(np.argmax(err))
        if err[i] > self.settings.error_threshold_m:
            return f"ball {i} is {err[i] * 1e3:.1f} mm off its plan"
        if self.settings.check_separation:
            d, pair = shifted_min_separation(states, trajectory, t)
            margin = trajectory.report.get("verified_safety_margin_m") if isinstance(trajectory.report, dict) else None
            need = self._separation_m if margin is None else min(self._separation_m, 2 * self.platform.ball_radius
                                                                 + float(margin))
            if pair is not None and d < need - 1e-4:
                return f"balls {pair[0]} and {pair[1]} would come {d * 1e3:.1f} mm apart"
        return None

    def held_event(self, t: float, states: np.ndarray, trajectory: Trajectory) -> str | None:
        """Why to replan at once because a ball is taken as held or let go again, or None;
        updates :attr:`held`."""
        s = np.asarray(states, float).reshape(-1, 4)
        new = [i for i in unresponsive(s, trajectory, t, self.settings.held_error_m,
                                       self.settings.held_speed_mps) if i not in self.held]
        if new:
            self.held.update({i: t for i in new})
            self._stop = tuple(new)
            err = tracking_error(s, trajectory, t)
            return "; ".join(f"ball {i} does not follow its plan ({err[i] * 1e3:.1f} mm off, "
                             f"{np.hypot(s[i, 1], s[i, 3]) * 1e3:.0f} mm/s): held" for i in new)
        if self._pending is not None:
            return None
        moving = [i for i in self.held if np.hypot(s[i, 1], s[i, 3]) > 2 * self.settings.held_speed_mps]
        due = [i for i, since in self.held.items() if t - since >= self.settings.held_retry_s - 1e-9]
        free = sorted(set(moving) | set(due))
        if not free:
            return None
        for i in free:
            del self.held[i]
        self._resumed = tuple(free)
        return "; ".join(f"ball {i} " + ("moves again" if i in moving else "held for a while: planned to its goal again")
                         for i in free)

    def consider(self, t: float, states: np.ndarray, active) -> None:
        """Called every tick: start a replan if one is due (a ball taken as held or let go:
        at once, dropping a plan being made) and none is running; where the active plan would take a pair inside
        the margin before it could start, brake the pair first
        (:func:`~magman_drake.planning.replan.braking.braking_plan`, followed from this tick) and ask for the
        plan once they are slower than :data:`~magman_drake.planning.replan.braking.BRAKED_SPEED_MPS` or
        :data:`~magman_drake.planning.replan.braking.BRAKE_MAX_S` later."""
        prev, self._prev = self._prev, (t, np.array(states, float).reshape(-1, 4))
        states = self._start_estimate(prev, t, self._prev[1])
        event = self.held_event(t, self._prev[1], active.trajectory)
        if event is not None:
            if self._stop:
                self._at_rest = held_at_rest(active.trajectory, states, self._stop)
                self._at_rest.report["replan_reason"] = f"{event} (at rest until the plan around it)"
                self._stop = ()
            if self._pending is not None:
                self._drop_pending(f"superseded: {event}")
            self.request(t, states, active.trajectory, event)
            return
        if self._pending is not None or t - self._last_request_s < self.settings.min_interval_s:
            return
        braked = active.trajectory.report.get("braking") if isinstance(active.trajectory.report, dict) else None
        if braked:  # the loop brakes these balls: a plan to the goals once they are nearly at rest
            s = self._prev[1]
            slow = all(np.hypot(s[i, 1], s[i, 3]) < BRAKED_SPEED_MPS for i in braked)
            if slow or t - active.trajectory.report["braking_since_s"] >= BRAKE_MAX_S - 1e-9:
                self.request(t, states, active.trajectory, f"balls {list(braked)} braked "
                             + ("to rest" if slow else f"for {BRAKE_MAX_S:.1f} s") + ": planned to their goals")
            return
        reason = self.trigger(t, self._prev[1], active.trajectory)
        if reason is None:
            return
        interim = braking_plan(self.scenario, self.platform, t, self._start_time(t), states, active.trajectory,
                               self.tracker_gain, self.period_s, self._brake_n, held=tuple(self.held))
        if interim is not None:
            balls = list(interim.report["braking"])
            interim.report["replan_reason"] = f"{reason}: balls {balls} brake at once"
            log.info("replan at %.3f s (%s): balls %s brake first", t, reason, balls)
            self._at_rest = interim
            return
        self.request(t, states, active.trajectory, reason)

    def _start_estimate(self, prev, t: float, states: np.ndarray) -> np.ndarray:
        """The estimate (M, 4) a new plan is predicted from: ``states``, with a ball's velocity
        replaced by its displacement since the last tick's estimate ``prev`` (time [s],
        states) where the two differ by more than :data:`VELOCITY_STEP_MPS` (a push the
        estimator's velocity filter has not caught up with)."""
        if prev is None or not 0 < t - prev[0] <= 1.5 * self.period_s:
            return states
        out = states.copy()
        moved = (states[:, [0, 2]] - prev[1][:, [0, 2]]) / (t - prev[0])
        step = np.linalg.norm(moved - states[:, [1, 3]], axis=1) > VELOCITY_STEP_MPS
        out[np.ix_(step, [1, 3])] = moved[step]
        return out

    def _drop_pending(self, outcome: str) -> None:
        """Drop the plan being made: cancelled if it has not started, else its result is ignored
        and the next plan queues behind it on the same worker (two planners in parallel threads
        broke pydrake's argument conversions: the second plan failed)."""
        p, self._pending = self._pending, None
        p.future.cancel()
        p.record.outcome = outcome
        log.info("replan at %.3f s dropped: %s", p.record.requested_s, outcome)

    def _start_time(self, t: float) -> float:
        """The start time [s] of a new plan asked for at ``t`` [s]: ``lead_s`` later, on the period grid."""
        steps = max(1, math.ceil(self.settings.lead_s / self.period_s - 1e-9))
        return round((t + steps * self.period_s) / self.period_s) * self.period_s

    def _starts_and_goals(self, t: float, start_s: float, states: np.ndarray, trajectory: Trajectory):
        """The new plan's start states (M, 4) and goals (M, 2): the estimate moved on to
        ``start_s`` by the tracker on ``trajectory`` (the plan the loop follows until then,
        :func:`~magman_drake.planning.replan.start.closed_loop_start`), and the held balls at rest where they
        are, their goals there."""
        starts = closed_loop_start(states, trajectory, t, start_s, self.platform, self.tracker_gain, self.period_s)
        goals = self.goals.copy()
        s = np.asarray(states, float).reshape(-1, 4)
        for i in self.held:
            starts[i] = [s[i, 0], 0.0, s[i, 2], 0.0]
            goals[i] = s[i, [0, 2]]
        return starts, goals

    def _replanned(self, trajectory: Trajectory, start_s: float, starts: np.ndarray) -> tuple:
        """The balls a warm replan (to the old plan's goals) plans alone, the others keeping
        their plans (:func:`~magman_drake.planning.replan.subset.balls_off_plan`, at most
        ``SUBSET_MAX_BALLS`` of several, none held); () for every ball."""
        M = len(self.goals)
        if not (self.subset and M > 1 and not self.held):
            return ()
        off = balls_off_plan(starts, trajectory.reference_at(start_s)[0])
        return off if 0 < len(off) <= SUBSET_MAX_BALLS and len(off) < M else ()

    def _horizon(self, trajectory: Trajectory, start_s: float, starts: np.ndarray, goals: np.ndarray,
                 resumed=(), planned_balls: int | None = None) -> float:
        """What is left of the old plan, at least ``min_horizon_s``, what the coils need to take
        out each ball's deviation from the old plan (a held ball: none) and to take each ball let go again,
        braked to rest or given a new goal (``resumed``; its old plan does not end at its goal) to its goal
        (:func:`~magman_drake.planning.replan.braking.braking_horizon`), on the period grid [s] (on
        ``knot_multiple`` periods when coarse)."""
        planned = np.array(trajectory.reference_at(start_s)[0], float)
        for i in self.held:
            planned[i] = starts[i]
        horizon = max(self.settings.min_horizon_s, float(trajectory.t[-1]) - start_s,
                      braking_horizon(self.platform, starts, planned, self._brake_n))
        if resumed:
            r = list(resumed)
            at_goal = np.zeros((len(r), 4))
            at_goal[:, 0], at_goal[:, 2] = goals[r, 0], goals[r, 1]
            horizon = max(horizon, braking_horizon(self.platform, starts[r], at_goal, self._brake_n))
        if planned_balls is None:
            planned_balls = len(self.goals) - len(self.held)
        coarse = self.warm and planned_balls <= COARSE_MAX_BALLS
        step = self.period_s * (self.knot_multiple if coarse else 1)
        return math.ceil(horizon / step - 1e-9) * step

    def request(self, t: float, states: np.ndarray, trajectory: Trajectory, reason: str) -> ReplanRecord:
        """Start planning from ``states`` (M, 4) measured at ``t`` [s]; returns its record (its
        outcome "failed: ..." at once when no replan can be asked for from that state)."""
        start_s = self._start_time(t)
        starts, goals = self._starts_and_goals(t, start_s, states, trajectory)
        record = ReplanRecord(t, start_s, reason, held=tuple(sorted(self.held)), resumed=self._resumed)
        self._resumed = ()
        self.records.append(record)
        self._task_changed = None
        self._last_request_s = t
        try:
            record.safety_margin_m = replan_margin(self.scenario, self.platform, starts, self._brake_n)
        except ReplanInfeasible as e:
            record.outcome, record.wall_time_s = f"failed: {e}", 0.0
            log.info("replan at %.3f s not asked for: %s", t, e)
            self._hold_again(record, t)
            return record
        braked = trajectory.report.get("braking", ()) if isinstance(trajectory.report, dict) else ()
        same_goals = np.allclose(trajectory.x[-1][:, [0, 2]], goals, rtol=0.0, atol=1e-3)  # else no guess
        alone = same_goals and not braked and not record.resumed
        replanned = self._replanned(trajectory, start_s, starts) if alone else ()
        # a ball whose goal is not where the old plan ends (a goal moved): the horizon must take it there
        moved = tuple(int(i) for i in np.flatnonzero(np.hypot(*(trajectory.x[-1][:, [0, 2]] - goals).T) > 1e-3)
                      if int(i) not in self.held)
        horizon = record.horizon_s = self._horizon(trajectory, start_s, starts, goals,
                                                   tuple(record.resumed) + tuple(braked) + moved,
                                                   len(replanned) if replanned else None)
        held = record.held
        scen = replan_scenario(self.scenario, starts, goals, horizon, record.safety_margin_m, held,
                               self.platform.ball_radius, self.settings.time_limit_s)
        log.info("replan at %.3f s (%s): new plan from %.3f s, horizon %.2f s, margin %.1f mm", t, reason,
                 start_s, horizon, record.safety_margin_m * 1e3)
        t0 = time.perf_counter()
        extra = {}
        if self.warm and same_goals:
            n = int(round(horizon / self.period_s)) + 1
            extra["initial"] = without_held(warm_start(trajectory, start_s, starts, n, self.period_s, self.platform,
                                                       self.scenario.plan.model_drag_n_s_per_m), held)
            if replanned:
                extra["replanned"] = replanned
                record.replanned = replanned
        if len(held) == len(goals):  # nothing to plan: all at rest
            future = concurrent.futures.Future()
            future.set_result(Trajectory(t=start_s + np.array([0.0, horizon]), x=np.zeros((2, 0, 4)),
                                         u=np.zeros((1, 0, 2)), report={"verified_safety_margin_m": 0.0}))
        else:
            future = self._executor.submit(self._plan_fn, scen, self.platform, self.period_s, start_s, **extra)
        future.add_done_callback(lambda f: setattr(record, "wall_time_s", time.perf_counter() - t0))
        self._pending = _Pending(future, record, starts)
        return record

    def _hold_again(self, record: ReplanRecord, t: float) -> None:
        """A plan that would have taken held balls to their goals failed: they stay held
        (planned at rest) and are tried again ``held_retry_s`` after ``t``."""
        for i in record.resumed:
            self.held.setdefault(i, t)

    def poll(self, t: float) -> Trajectory | None:
        """A verified new plan once its start time is due: the plan if it is ready (blocking: awaited),
        else None (a late plan is handed over at the first tick after it is ready)."""
        if self._at_rest is not None:
            out, self._at_rest = self._at_rest, None
            return out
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
            log.info("replan at %.3f s dropped: %s", p.record.requested_s, p.record.outcome)
            self._hold_again(p.record, t)
            return None
        p.record.outcome = "used"
        if p.record.held:
            traj = with_held(traj, p.starts, p.record.held)
        traj.report["replan_reason"] = p.record.reason
        return traj

    def close(self) -> None:
        """Stop the worker (a running plan is abandoned)."""
        if self._own_executor:
            self._executor.shutdown(wait=False, cancel_futures=True)
