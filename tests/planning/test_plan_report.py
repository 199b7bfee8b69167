"""The planner's typed report and options (magman_drake.planning.report, .options)."""

import dataclasses
import json
import logging
import pickle

import pytest

from magman_drake.planning.options import DEFAULT_OPTIONS, FineSolveError, PlanOptions, ScpOptions
from magman_drake.planning.report import (NOT_SET, HeadroomReport, OptimalityReport, PlanningError, PlanReport, RrtReport,
                                          SolveReport, TaskReport, fail)


def test_to_dict_lists_set_fields_in_declaration_order_nests_records_and_inlines_concerns():
    rep = PlanReport(task=TaskReport(scenario="s", balls=2))
    rep.rrt = RrtReport(planner="straight", margin_m=0.0, straight=True)
    rep.optimality = OptimalityReport(cost_before_allocation=1.5)
    rep.solve.cost = 1.25
    d = rep.to_dict()
    assert list(d) == ["scenario", "balls", "rrt", "cost", "optimality"]
    assert d["rrt"] == {"planner": "straight", "margin_m": 0.0, "straight": True}
    assert d["optimality"] == {"cost_before_allocation": 1.5}
    json.dumps(d)
    assert PlanReport.from_dict(d) == rep


def test_none_is_a_value_and_not_set_survives_pickling():
    rep = PlanReport(rrt=None, solve=SolveReport(num_variables=None))
    assert rep.to_dict() == {"rrt": None, "num_variables": None}
    back = pickle.loads(pickle.dumps(rep))
    assert back.task.scenario is NOT_SET and back.to_dict() == rep.to_dict()
    assert PlanReport.from_dict(rep.to_dict()) == rep


def test_every_key_of_the_json_form_belongs_to_one_record():
    """The JSON form is flat for the inline concerns: no key may be held by two of them (the
    nested records, rrt, headroom and optimality, have keys of their own)."""
    keys = PlanReport.keys()
    inline = [f for f in dataclasses.fields(PlanReport) if f.metadata.get("inline")]
    assert len(keys) == sum(len(dataclasses.fields(f.default_factory)) for f in inline) + \
        len(dataclasses.fields(PlanReport)) - len(inline)
    assert keys["cost"] == "solve" and keys["coil_indices"] == "trajectory" and keys["success"] == "outcome"
    assert keys["time_limit_reached"] == "outcome" and keys["rrt"] is None


def test_update_and_from_dict_route_keys_to_their_records():
    rep = PlanReport()
    rep.update({"solver": "scp/clarabel", "success": True, "cost": 2.0, "knots": 11})
    assert (rep.solve.solver, rep.outcome.success, rep.solve.cost, rep.trajectory.knots) == ("scp/clarabel", True,
                                                                                             2.0, 11)
    d = {"scenario": "s", "rrt": {"planner": "rrtstar", "iterations": 5000},
         "headroom": {"mode": "as asked", "peak_utilisation": 0.4}, "phase1_horizon_s": 0.7,
         "phases": [{"phase": 0, "iterations": 3}], "iterations": 3, "optimality": {"allocation_gap": 0.0},
         "coils_per_knot": {"min": 2, "mean": 3.5, "max": 5}, "time_limit_reached": False}
    back = PlanReport.from_dict(d)
    assert back.rrt.iterations == 5000 and back.headroom == HeadroomReport(mode="as asked", peak_utilisation=0.4)
    assert back.min_time.phase1_horizon_s == 0.7 and back.trajectory.coils_per_knot.max == 5
    assert back.optimality.allocation_gap == 0.0 and back.outcome.time_limit_reached is False
    assert back.to_dict() == d and list(back.to_dict()) == list(d)
    with pytest.raises(KeyError, match="no field 'bogus'"):
        PlanReport.from_dict({"bogus": 1})


def test_fail_raises_with_the_report_so_far():
    rep = PlanReport(task=TaskReport(scenario="s"))
    with pytest.raises(PlanningError, match="^s: boom$") as e:
        fail("s: boom", rep)
    assert e.value.report == {"scenario": "s", "success": False, "error": "s: boom"}


def test_update_rejects_unknown_fields():
    with pytest.raises(KeyError):
        PlanReport().update({"no_such_field": 1})


def test_scp_options_defaults_unknown_keys_and_explicit_settings():
    assert ScpOptions.parse(None) == ScpOptions()
    assert DEFAULT_OPTIONS["max_iterations"] == 120 and DEFAULT_OPTIONS["clarabel_settings"] == {}
    with pytest.raises(ValueError, match=r"^unknown scp solver_options: bogus \(allowed: activation_trust_length_mm"):
        ScpOptions.parse({"bogus": 1})
    user = ScpOptions.parse({"max_iterations": 7})
    assert user.with_defaults(max_iterations=30, penalty_reset=False).max_iterations == 7
    assert user.with_defaults(penalty_reset=False).penalty_reset is False
    assert user.override(warm_trust_radius_mm=2.0).explicit == {"max_iterations", "warm_trust_radius_mm"}


def test_plan_options_split_planner_switches_and_nlp_options():
    opt = PlanOptions.parse("scp", {"multires": False, "fine_solve": "full", "max_iterations": 50}, 12.0)
    assert (opt.multires, opt.min_time_starts, opt.fine_solve) == (False, True, "full")
    assert opt.scp.max_iterations == 50 and opt.scp.deadline_s == 12.0 and opt.nlp == {}
    nlp = PlanOptions.parse("ipopt", {"max_iter": 5}, 3.0)
    assert nlp.nlp == {"max_iter": 5} and nlp.scp == ScpOptions(deadline_s=3.0)
    with pytest.raises(FineSolveError, match="fine_solve must be auto, full or window, got 'half'"):
        PlanOptions.parse("scp", {"fine_solve": "half"}, None)
    # the eta penalty tightens the default stopping tolerance; a scenario's own rtol stays
    from magman_drake.planning.options import ETA_RTOL
    assert PlanOptions.parse("scp", {}, None, eta=0.1).scp.rtol == ETA_RTOL < ScpOptions().rtol
    assert PlanOptions.parse("scp", {"rtol": 2e-3}, None, eta=0.1).scp.rtol == 2e-3
    assert PlanOptions.parse("scp", {}, None).scp.rtol == ScpOptions().rtol


def test_cli_shows_planning_progress_only_while_planning(capsys):
    from magman_drake.cli.planning_process import _planning_progress
    log = logging.getLogger("magman_drake.planning.planner")
    with _planning_progress():
        log.info("coarse phase: 3 knots")
    log.info("not shown")
    assert capsys.readouterr().err == "  coarse phase: 3 knots\n"
