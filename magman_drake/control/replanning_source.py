"""A trajectory source that switches to new plans while the loop runs.

:class:`ReplanningTrajectorySource` has the ports of
:class:`~magman_drake.trajectory.TrajectorySource` (``reference_states`` 4M,
``reference_forces`` 2M [N]) plus the input ``estimated_states`` (4M).  Every control
period it asks its *replanner* two things, and never waits for an answer:

* ``poll(t)``: a verified new plan, or None.  A plan is a
  :class:`~magman_drake.trajectory.Trajectory` whose knot times are absolute (its
  ``t[0]`` is the time it was planned to start at, a little after it was requested);
  the source follows it from the tick at which it arrives.
* ``consider(t, estimated_states (M, 4), active)``: look at the estimate against the
  active plan and, if it asks for a new plan, start one in the background;

and then ``poll(t)`` once more: a plan the replanner decided on in ``consider`` for this
very tick (the real replanner's: the balls it takes as held at rest, or the balls it
brakes at once) is followed from this tick, not the next.

The outputs depend on time and on the active plan only (no direct feedthrough from
``estimated_states``), so the source closes the loop without an algebraic cycle.

The replanner is duck-typed (see :class:`~magman_drake.planning.replan.Replanner`); a
replanner whose ``poll`` blocks until its plan is ready gives deterministic
simulations, one that never blocks suits the real-time loop.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from magman_drake.trajectory import Trajectory


@dataclass
class ActivePlan:
    """The plan being followed, since when [s], and every switch so far (time [s], reason)."""

    trajectory: Trajectory
    since_s: float = 0.0
    switches: list = field(default_factory=list)


class ReplanningTrajectorySource(LeafSystem):
    """Reference signals from the active plan; new plans taken at control ticks.

    Args:
        trajectory: the first plan (knot times absolute, normally from 0).
        replanner: an object with ``poll(t) -> Trajectory | None`` and
            ``consider(t, states (M, 4), active: ActivePlan) -> None``.
        period_s: the control period [s] at which the replanner is asked.
    """

    def __init__(self, trajectory: Trajectory, replanner, period_s: float):
        super().__init__()
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s!r}")
        m = trajectory.num_balls
        self._replanner = replanner
        self._m = m
        self._estimate = self.DeclareVectorInputPort("estimated_states", 4 * m)
        self._active = self.DeclareAbstractState(AbstractValue.Make(ActivePlan(trajectory)))
        deps = {self.time_ticket(), self.abstract_state_ticket(self._active)}
        self.DeclareVectorOutputPort("reference_states", 4 * m, self._calc_x, prerequisites_of_calc=deps)
        self.DeclareVectorOutputPort("reference_forces", 2 * m, self._calc_u, prerequisites_of_calc=deps)
        self.DeclarePeriodicUnrestrictedUpdateEvent(period_s, 0.0, self._tick)

    def active(self, context) -> ActivePlan:
        """The plan this context follows (and its switch history)."""
        return context.get_abstract_state(self._active).get_value()

    def _tick(self, context, state):
        t = context.get_time()
        active = self._switch(t, self.active(context), state)
        estimate = np.asarray(self._estimate.Eval(context), float).reshape(self._m, 4)
        self._replanner.consider(t, estimate, active)
        self._switch(t, active, state)  # a plan for this very tick (e.g. balls to brake at once)

    def _switch(self, t: float, active: ActivePlan, state) -> ActivePlan:
        """The active plan after asking the replanner for a new one at ``t`` [s] (set in ``state``)."""
        new = self._replanner.poll(t)
        if new is None:
            return active
        if new.num_balls != self._m:
            raise ValueError(f"replanner returned a plan of {new.num_balls} balls, the loop has {self._m}")
        reason = new.report.get("replan_reason", "new plan") if isinstance(new.report, dict) else "new plan"
        active = ActivePlan(new, t, [*active.switches, (t, reason)])
        state.get_mutable_abstract_state(self._active).set_value(active)
        return active

    def _calc_x(self, context, output):
        output.SetFromVector(self.active(context).trajectory.reference_at(context.get_time())[0].ravel())

    def _calc_u(self, context, output):
        output.SetFromVector(self.active(context).trajectory.reference_at(context.get_time())[1].ravel())
