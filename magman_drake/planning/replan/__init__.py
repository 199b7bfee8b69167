"""Replanning from the measured state while the loop runs, one concept per module.

* :mod:`.replanner`: the loop's side, :class:`Replanner` (when to replan, the request, the
  worker, the hand-over of verified plans) and its :class:`ReplanRecord` per request;
* :mod:`.monitor`: how the balls follow the active plan (the triggers: off the plan, a pair
  the shifted plan brings too close, a ball that does not follow and is taken as held);
* :mod:`.start`: where the balls will be when the new plan starts (the tracker's law rolled
  forward from the estimate with the coils' force limits);
* :mod:`.margin`: the safety margin the start allows (:class:`ReplanInfeasible` when the
  balls touch);
* :mod:`.braking`: what the coils can do to stop a ball (the braking force and horizon) and
  the interim plan that brakes a pair at once;
* :mod:`.held`: plans with balls at rest where they are measured (held or braked);
* :mod:`.scenario`: the scenario of one replan (starts, goals, horizon, margin, held balls as
  obstacles);
* :mod:`.warm`: the warm start, the rest of the active plan moved to the new start;
* :mod:`.verified_plan`: what the worker runs, :func:`plan_and_verify`: the fastest path to a
  plan that passes :func:`~magman_drake.planning.verify.verify_plan` (a subset of the balls,
  the coarse grid, the ordinary plan);
* :mod:`.subset`: a replan of only the balls that left their plan, the others kept;
* :mod:`.coarse`: a warm replan solved on a coarser knot grid and made exact on the control grid.

The names below are the package's public face (``from magman_drake.planning.replan import
Replanner``); the modules' other names are imported from their modules.
"""

from magman_drake.planning.replan.braking import braking_plan
from magman_drake.planning.replan.margin import ReplanInfeasible, replan_margin
from magman_drake.planning.replan.replanner import Replanner, ReplanRecord
from magman_drake.planning.replan.scenario import replan_scenario
from magman_drake.planning.replan.start import closed_loop_start
from magman_drake.planning.replan.verified_plan import plan_and_verify
from magman_drake.planning.replan.warm import warm_start

__all__ = ["Replanner", "ReplanRecord", "ReplanInfeasible", "braking_plan", "closed_loop_start", "plan_and_verify",
           "replan_margin", "replan_scenario", "warm_start"]
