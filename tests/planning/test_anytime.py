"""Anytime plans: at plan.time_limit_s the planner answers with its best verified plan.

The clock is made deterministic: the deadline "passes" right after the fine solve's first
feasible iterate (the trust-region loop's own bookkeeping says when), so the test does not
depend on the machine's speed."""

import logging
import time
from types import SimpleNamespace

import numpy as np
import pytest

from magman_drake.model.platform import Platform
from magman_drake.planning import planner, task, trust_region
from magman_drake.planning.nlp import Guess, NlpProblem, StopReason, evaluate, feasible
from magman_drake.planning.report import PlanningTimeLimit
from magman_drake.planning.scp import solve_scp
from magman_drake.planning.verify import verify_plan
from magman_drake.scenario import parse_scenario

P = Platform()


def _scenario(limit_s=120.0):
    return parse_scenario({"balls": [{"start": [0.025, 0.0875], "goal": [0.1125, 0.0875]}],
                           "plan": {"horizon": 1.0, "cost": "current", "init": "straight",
                                    "time_limit_s": limit_s}}, "anytime.yaml")


def _problem():
    starts = np.array([[0.025, 0, 0.0875, 0]])
    goals = np.array([[0.1125, 0, 0.0875, 0]])
    return NlpProblem(P, starts, goals, 41, 1.0, cost="current")


def test_scp_at_the_deadline_returns_its_cheapest_feasible_iterate():
    pb = _problem()
    opt = solve_scp(pb, Guess(x=np.linspace(pb.x_start, pb.x_goal, 41), T=1.0))
    assert opt.success and opt.stop is StopReason.CONVERGED
    # From a feasible start with the deadline already behind: no QP, the start is the answer.
    late = solve_scp(pb, Guess(x=opt.x, u=opt.u, v=opt.v, T=1.0), {"deadline_s": time.perf_counter() - 1.0})
    assert late.success and late.stop is StopReason.TIME_LIMIT and late.iterations == 1
    np.testing.assert_array_equal(late.x, opt.x)
    assert late.cost == pytest.approx(opt.cost, rel=1e-12)
    assert feasible(evaluate(pb, late.x, late.u, late.v, 1.0))
    # From an infeasible start (a straight line without forces) there is nothing to return.
    none = solve_scp(pb, Guess(x=np.linspace(pb.x_start, pb.x_goal, 41), T=1.0),
                     {"deadline_s": time.perf_counter() - 1.0})
    assert not none.success and none.stop is StopReason.TIME_LIMIT


@pytest.fixture
def deadline_after_first_feasible_fine_iterate(monkeypatch):
    """A clock for the planner and the SCP loop that jumps a day ahead once a solve on more
    than 60 knots (the fine grid, not the coarse one) has a feasible iterate."""
    state = {"jump": 0.0, "armed": False}
    clock = SimpleNamespace(perf_counter=lambda: time.perf_counter() + state["jump"])
    monkeypatch.setattr(trust_region, "time", clock)
    monkeypatch.setattr(planner, "time", clock)
    monkeypatch.setattr(task, "time", clock)
    keep = trust_region._Loop.keep_if_feasible

    def watched(self, parts):
        keep(self, parts)
        if state["armed"] and self.best is not None and self.prog.N > 60:
            state["jump"] = 86400.0
    monkeypatch.setattr(trust_region._Loop, "keep_if_feasible", watched)
    return state


def test_plan_stopped_by_the_time_limit_returns_its_best_verified_plan(deadline_after_first_feasible_fine_iterate,
                                                                        caplog):
    full = planner.plan(_scenario())
    assert not full.report.outcome.time_limit_reached and full.report.solve.stop == "converged"
    deadline_after_first_feasible_fine_iterate["armed"] = True
    scen = _scenario()
    with caplog.at_level(logging.WARNING, logger="magman_drake.planning"):
        res = planner.plan(scen)
    rep = res.report
    assert rep.outcome.time_limit_reached is True and rep.solve.stop == "time limit" and rep.outcome.success is True
    assert verify_plan(scen, res)["ok"]
    # Not better than the converged plan (it is an earlier iterate of the same search), and
    # its optimality measures are reported in the one line.
    assert rep.solve.cost >= full.report.solve.cost * (1 - 1e-9)
    lines = [r.getMessage() for r in caplog.records if "plan.time_limit_s" in r.getMessage()]
    assert len(lines) == 1 and f"cost {rep.solve.cost:.6g}" in lines[0] and "per-knot minimum current" in lines[0]
    assert res.trajectory.report["time_limit_reached"] is True


def test_no_verified_plan_at_the_limit_is_a_time_limit_error():
    with pytest.raises(PlanningTimeLimit, match="no verified plan within the time limit of 0.01 s") as e:
        planner.plan(_scenario(limit_s=0.01))
    assert e.value.report["time_limit_reached"] is True and e.value.report["success"] is False
