"""The per-knot minimum-current allocation (knot_allocation.py) against an independent
solver, and the planner's use of it: a current-cost plan's activations are the per-knot
minimum for its trajectory, and a plan started from a perturbed optimum returns to it."""

import numpy as np
import pytest
import yaml
from scipy.optimize import minimize

from magman_drake.planning.knot_allocation import knot_force_matrices, min_current_allocation
from magman_drake.planning.nlp import Guess, NlpProblem, evaluate, feasible, initial_activations
from magman_drake.planning.planner import PlanningError, plan
from magman_drake.model.platform import Platform
from magman_drake.scenario import parse_scenario as _parse


def parse_scenario(text, path):
    return _parse(yaml.safe_load(text), path)
from magman_drake.planning.scp import solve_scp

P = Platform()


def _slsqp_min_current(G, u, v_max=1.0):
    """Independent reference: min v'v s.t. G v = u, 0 <= v <= v_max by SciPy's SLSQP."""
    K = G.shape[1]
    v0 = np.clip(np.linalg.lstsq(G, u, rcond=None)[0], 0, v_max)
    res = minimize(lambda v: v @ v, v0, jac=lambda v: 2 * v, method="SLSQP",
                   bounds=[(0.0, v_max)] * K,
                   constraints=[{"type": "eq", "fun": lambda v: G @ v - u, "jac": lambda v: G}],
                   options={"ftol": 1e-14, "maxiter": 500})
    assert res.success, res.message
    return res.x


def _two_ball_problem(N=6):
    starts = np.array([[0.03, 0, 0.05, 0], [0.12, 0, 0.1, 0]])
    goals = np.array([[0.03, 0, 0.15, 0], [0.12, 0, 0.02, 0]])
    pb = NlpProblem(P, starts, goals, N, 1.0, cost="current", coil_radius_m=0.04, coil_margin_m=0.01)
    s = np.linspace(0, 1, N)[:, None, None]
    x = starts[None] + s * (goals - starts)[None]
    return pb.with_coil_sets(x), x


def test_allocation_is_the_independent_per_knot_minimum():
    pb, x = _two_ball_problem()
    rng = np.random.default_rng(3)
    G = knot_force_matrices(pb, x)
    mask = pb.knot_mask
    # forces that the knot's coils can give: G times random activations in [0, 0.6]
    u = np.stack([np.einsum("mak,k->ma", G[n], np.where(mask[n], rng.uniform(0, 0.6, pb.K), 0.0))
                  for n in range(pb.num_knots - 1)])
    a = min_current_allocation(pb, x, u)
    assert a.success
    assert a.defect_n.max() < 1e-9
    for n in range(pb.num_knots - 1):
        cols = np.flatnonzero(mask[n])
        ref = _slsqp_min_current(G[n][:, :, cols].reshape(-1, cols.size), u[n].ravel())
        assert np.sum(a.v[n] ** 2) == pytest.approx(ref @ ref, rel=1e-6)
        assert not np.any(a.v[n][~mask[n]])
    # and never above the bounded least-squares fit of the force (what polish used to do)
    bvls = initial_activations(pb, x, u, regularisation=0.0)
    assert a.cost <= float(np.sum(bvls ** 2)) + 1e-12


def test_unreachable_force_is_reported_as_defect_and_its_multiplier_is_the_cost_slope():
    pb, x = _two_ball_problem(N=3)
    G = knot_force_matrices(pb, x)
    u = np.zeros((2, 2, 2))
    u[0, 0, 0] = 1.0            # 1 N: far beyond any coil
    u[1] = 0.5 * np.einsum("mak,k->ma", G[1], pb.knot_mask[1].astype(float))
    a = min_current_allocation(pb, x, u)
    assert a.defect_n[0] > 0.5 and a.defect_n[1] < 1e-9
    # d(cost)/d(u) at knot 1 by finite differences matches the multiplier (up to sign)
    du = np.zeros_like(u)
    du[1, 1, 1] = 1e-6
    a2 = min_current_allocation(pb, x, u + du)
    slope = (np.sum(a2.v[1] ** 2) - np.sum(a.v[1] ** 2)) / 1e-6
    assert abs(abs(a.multipliers[1, 1, 1]) - abs(slope)) <= 0.02 * abs(slope) + 1e-6


WINDOWED = """
name: two_ball_current
balls:
  - {start: [0.02, 0.03], goal: [0.16, 0.12]}
  - {start: [0.15, 0.04], goal: [0.03, 0.15]}
obstacles:
  - circle: {center: [0.0875, 0.0875], radius: 0.015}
plan:
  horizon: 1.2
  cost: current
  safety_margin: 0.005
  init: straight
  solver_options: {fine_solve: window}
"""


@pytest.fixture(scope="module")
def windowed_plan():
    return plan(parse_scenario(WINDOWED, "two_ball_current.yaml"))


def test_current_cost_plan_activations_are_the_per_knot_minimum(windowed_plan):
    res = windowed_plan
    tr = res.trajectory
    coils = np.asarray(res.report.trajectory.coil_indices)
    sets = res.knot_coils
    opt = res.report.optimality
    assert opt.allocation_gap < 1e-3
    total = 0.0
    for n in range(tr.x.shape[0] - 1):
        cols = np.flatnonzero(sets[n])
        G = P.G(tr.x[n][:, [0, 2]], coils[cols]).reshape(-1, cols.size)
        ref = _slsqp_min_current(G, tr.u[n].ravel())
        total += ref @ ref
    assert float(np.sum(tr.v ** 2)) == pytest.approx(total, rel=2e-3)
    assert res.report.solve.cost == pytest.approx(float(np.sum(tr.v ** 2)), rel=1e-9)


def test_windowed_current_plan_is_refined_to_the_whole_grid_optimum(windowed_plan):
    """The windowed repair alone leaves the coarse grid's current cost; the refinement
    must bring it to the full fine solve's optimum (within 2 %)."""
    full = plan(parse_scenario(WINDOWED.replace("fine_solve: window", "fine_solve: full"), "full.yaml"))
    assert windowed_plan.report.solve.cost <= 1.02 * full.report.solve.cost
    assert "refined on the whole grid" in windowed_plan.report.solve.status


def test_scp_started_from_a_perturbed_optimum_returns_to_it():
    starts = np.array([[0.025, 0.0, 0.0875, 0.0]])
    goals = np.array([[0.1125, 0.0, 0.0875, 0.0]])
    pb = NlpProblem(P, starts, goals, 41, 1.0, cost="current")
    s = np.linspace(0, 1, 41)[:, None, None]
    x0 = starts[None] + s * (goals - starts)[None]
    opt = solve_scp(pb, Guess(x=x0, T=1.0))
    assert opt.success
    rng = np.random.default_rng(0)
    xp = opt.x.copy()
    xp[1:-1, :, [0, 2]] += rng.normal(0, 2e-3, xp[1:-1, :, [0, 2]].shape)   # 2 mm off
    again = solve_scp(pb, Guess(x=xp, T=1.0))
    assert again.success and feasible(evaluate(pb, again.x, again.u, again.v, 1.0))
    assert again.cost == pytest.approx(opt.cost, rel=2e-3)
    assert np.max(np.abs(again.x[:, :, [0, 2]] - opt.x[:, :, [0, 2]])) < 1e-3   # the optimum is flat across the line


def test_time_limit_is_a_clean_failure():
    scen = parse_scenario(WINDOWED.replace("fine_solve: window", "fine_solve: full")
                          + "  time_limit_s: 0.05\n", "limited.yaml")
    with pytest.raises(PlanningError, match="time limit of 0.05 s") as e:
        plan(scen)
    assert e.value.report["success"] is False and e.value.report["time_limit_reached"] is True


@pytest.mark.parametrize("M", [1, 2, 4, 8])
def test_dual_newton_meets_the_optimality_conditions_and_matches_clarabel(M):
    """Random batches (coils missing from the sets, activations at both bounds, three
    unreachable knots): every knot the Newton solve finishes satisfies the QP's optimality
    conditions exactly (v = clip(G'lam/2, 0, 1), G v = b) and costs no more than Clarabel's
    interior-point answer; the unreachable ones are left to the elastic QP."""
    from magman_drake.planning.knot_allocation import _elastic_qp, dual_newton
    rng = np.random.default_rng(M)
    B, K = 60, 6 * M + 6
    mask = rng.uniform(size=(B, K)) < 0.7
    G = rng.normal(size=(B, 2 * M, K)) * 5.0 * mask[:, None, :]
    vt = np.where(mask, np.clip(rng.uniform(-0.3, 1.3, (B, K)), 0, 1), 0.0)
    b = np.einsum("brk,bk->br", G, vt)
    b[:3] *= 100.0
    v, lam, done = dual_newton(G, b, 1.0)
    assert not done[:3].any() and done[3:].sum() >= B - 8
    assert np.allclose(v[done], np.clip(0.5 * np.einsum("brk,br->bk", G[done], lam[done]), 0, 1), atol=1e-12)
    assert np.max(np.abs(np.einsum("brk,bk->br", G[done], v[done]) - b[done])) <= 1e-9
    assert not np.any(v[~mask])
    vc, _, ok = _elastic_qp(G[done], b[done], mask[done], 1.0)
    assert ok
    assert np.all(np.sum(v[done] ** 2, axis=1) <= np.sum(vc ** 2, axis=1) + 1e-9)
    assert np.sum(v[done] ** 2) == pytest.approx(np.sum(vc ** 2), rel=1e-5)
