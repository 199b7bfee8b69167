"""Windowed repair of a refined coarse solution (polish.py) and its use by the planner."""

import numpy as np
import pytest

from magman_drake.planning.nlp import Guess, NlpProblem, evaluate, feasible
from magman_drake.planning.planner import COARSE_WINDOW_SEPARATION_M, KNOT_MARGIN_M, plan, refine_solution
from magman_drake.model.platform import Platform
from magman_drake.planning.polish import _chunks, _windows, knot_violations, reallocate, window_polish
from magman_drake.scenario import parse_scenario
from magman_drake.planning.scp import solve_scp
from magman_drake.trajectory import minimum_jerk

P = Platform()
START = np.array([[0.025, 0.0, 0.0875, 0.0]])
GOAL = np.array([[0.1125, 0.0, 0.0875, 0.0]])


def _problem(N, T=1.0, **kw):
    return NlpProblem(P, START, GOAL, N, T, cost="force", coil_radius_m=0.04, coil_margin_m=0.01, **kw)


def test_windows_cover_each_bad_knot_and_merge_overlaps():
    bad = np.zeros(40, bool)
    bad[[3, 5, 20, 39]] = True
    assert _windows(bad, 2, 40) == [(1, 8), (18, 23), (37, 39)]
    assert _windows(np.zeros(5, bool), 2, 5) == []


def test_a_long_window_is_cut_into_chunks_at_its_least_violating_knots():
    ratio = np.full(61, 50.0)
    ratio[[14, 15, 16]] = 0.0            # knot 15 and its neighbours clean
    ratio[[31, 33]] = 0.0                # knot 32: neighbours clean, itself violating
    ratio[[42, 43, 44]] = 0.5            # knot 43: all three below 1
    chunks = _chunks([(2, 60)], ratio, 20)
    # cuts among a + 10 .. a + 20: 15 (clean), then among 25..35: 32 is not clean (50),
    # every candidate scores 50: the latest, 35; then among 45..55 from 35? no: 35 + 10 = 45
    assert chunks == [(2, 15), (15, 35), (35, 55), (55, 60)]
    assert all(b - a <= 20 for a, b in chunks)
    assert _chunks([(2, 60)], ratio, None) == [(2, 60)]
    assert _chunks([(0, 10), (20, 25)], ratio, 20) == [(0, 10), (20, 25)]
    ratio2 = np.full(61, 50.0)
    ratio2[[41, 42, 43]] = 0.5
    assert _chunks([(30, 60)], ratio2, 20) == [(30, 42), (42, 60)]   # the least-violating, not the latest
    with pytest.raises(ValueError):
        _chunks([(0, 10)], ratio, 1)


def test_knot_violations_are_the_hand_computed_ratios():
    pb = NlpProblem(P, np.array([[0.0, 0, 0.0, 0], [0.1, 0, 0.0, 0]]),
                    np.array([[0.0, 0, 0.1, 0], [0.1, 0, 0.1, 0]]), 3, 1.0, separation_m=0.05)
    x = np.zeros((3, 2, 4))
    x[:, 1, 0] = 0.1
    x[1, 1, 0] = 0.03               # knot 1: balls 30 mm apart, 20 mm short
    x[2, :, 2] = 0.1
    u = np.zeros((2, 2, 2))
    u[0, 0, 0] = 2e-3               # knot 0: 2 mN that zero activations cannot give
    r = knot_violations(pb, x, u, np.zeros((2, pb.K)))
    assert r[0] == pytest.approx(2e-3 / 1e-5)
    assert r[1] == pytest.approx(0.02 / 1e-6)
    assert r[2] == 0.0


def test_reallocation_gives_the_held_force_where_the_coils_can():
    pb = _problem(11).with_coil_sets(minimum_jerk(P, START, GOAL, 1.0, 0.1).x)
    x = minimum_jerk(P, START, GOAL, 1.0, 0.1).x
    u = np.full((10, 1, 2), 5e-3)   # 5 mN along +x, +y: reachable from the neighbouring coils
    v = reallocate(pb, x, u, np.zeros((10, pb.K)))
    G = np.stack([P.G(x[n][:, [0, 2]], pb.coils) for n in range(10)])
    np.testing.assert_allclose(np.einsum("nmak,nk->nma", G, v), u, atol=1e-8)
    assert v.min() >= 0 and v.max() <= 1 and not np.any(v[~pb.knot_mask])


def test_window_repair_of_a_refined_coarse_solution_is_feasible_and_near_the_fine_optimum():
    coarse_pb = _problem(11).with_coil_sets(minimum_jerk(P, START, GOAL, 1.0, 0.1).x)
    coarse = solve_scp(coarse_pb, Guess(x=minimum_jerk(P, START, GOAL, 1.0, 0.1).x, T=1.0))
    assert coarse.success
    guess = refine_solution(P, coarse, 5)                       # 51 knots, h = 20 ms
    fine_pb = _problem(51).with_coil_sets(guess.x)
    before = knot_violations(fine_pb, guess.x, guess.u, reallocate(fine_pb, guess.x, guess.u, guess.v))
    assert np.any(before > 1.0)                                 # there is something to repair
    sol = window_polish(fine_pb, guess, lambda sub, g: solve_scp(sub, g))
    assert sol.success and sol.windows
    viol = evaluate(fine_pb, sol.x, sol.u, sol.v)               # independent recomputation
    assert feasible(viol)
    # every violating knot is inside a window, and outside the windows nothing moved
    inside = np.zeros(51, bool)
    for lo, hi in sol.windows:
        inside[lo:hi + 1] = True
    assert np.all(inside[before > 1.0])
    np.testing.assert_array_equal(sol.x[~inside], guess.x[~inside])
    # the cost is within 5 % of the whole fine problem solved from the same guess (windows
    # with fixed ends are a restriction: measured +3.1 % here, +0.5 % for the eight-ball swap)
    full = solve_scp(fine_pb, Guess(x=guess.x, u=guess.u, v=guess.v, T=1.0))
    assert full.success
    assert full.cost * (1 - 1e-6) <= sol.cost <= full.cost * 1.05


def test_chunked_window_repair_keeps_the_states_at_its_cuts_and_is_feasible():
    coarse_pb = _problem(11).with_coil_sets(minimum_jerk(P, START, GOAL, 1.0, 0.1).x)
    coarse = solve_scp(coarse_pb, Guess(x=minimum_jerk(P, START, GOAL, 1.0, 0.1).x, T=1.0))
    guess = refine_solution(P, coarse, 5)                       # 51 knots
    fine_pb = _problem(51).with_coil_sets(guess.x)
    seen = []

    def solve(sub, g):
        seen.append((sub.x_start.copy(), sub.x_goal.copy(), sub.num_knots))
        return solve_scp(sub, g)
    whole = window_polish(fine_pb, guess, lambda sub, g: solve_scp(sub, g))
    sol = window_polish(fine_pb, guess, solve, max_knots=8)
    assert max(b - a for a, b in whole.windows) > 8                # the uncut repair has a longer window
    assert sol.success and feasible(evaluate(fine_pb, sol.x, sol.u, sol.v))   # independent recomputation
    assert sol.windows and all(b - a <= 8 for a, b in sol.windows)
    inside = np.zeros(51, bool)
    for (a, b), (xs, xg, n) in zip(sol.windows, seen):
        assert n == b - a + 1
        # each chunk from the state at its cut to the state at the next, kept (to the SCP's
        # rounding of its fixed end states, 1e-17 m): the guess's
        for got, want in ((sol.x[a], xs), (sol.x[b], xg), (xs, guess.x[a]), (xg, guess.x[b])):
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
        inside[a + 1:b] = True
    np.testing.assert_allclose(sol.x[~inside], guess.x[~inside], rtol=0, atol=1e-12)   # a clean chunk: skipped
    assert sol.stop.value in ("converged", "feasible") and whole.stop.value == "converged"
    assert sol.cost == pytest.approx(whole.cost, rel=0.05)


def test_a_guess_already_allocated_skips_the_reallocation_and_gets_the_same_repair():
    from magman_drake.planning.knot_allocation import min_current_allocation
    coarse_pb = _problem(11).with_coil_sets(minimum_jerk(P, START, GOAL, 1.0, 0.1).x)
    coarse = solve_scp(coarse_pb, Guess(x=minimum_jerk(P, START, GOAL, 1.0, 0.1).x, T=1.0))
    guess = refine_solution(P, coarse, 5)
    fine_pb = _problem(51).with_coil_sets(guess.x)
    a = min_current_allocation(fine_pb, guess.x, guess.u)
    assert a.success and a.defect_n.max() > 1e-5          # the coils fall short somewhere
    allocated = Guess(x=guess.x, u=guess.u, v=a.v, T=1.0)
    # the re-allocation of an allocated guess changes nothing (what allocated=True skips)
    np.testing.assert_allclose(reallocate(fine_pb, guess.x, guess.u, a.v), a.v, atol=1e-9)
    skip = window_polish(fine_pb, allocated, lambda sub, g: solve_scp(sub, g), allocated=True)
    full = window_polish(fine_pb, allocated, lambda sub, g: solve_scp(sub, g))
    assert skip.success and full.success and skip.windows == full.windows
    assert feasible(evaluate(fine_pb, skip.x, skip.u, skip.v))
    assert skip.cost == pytest.approx(full.cost, rel=1e-6)


def scen_dict(balls, fine_solve):
    return {"balls": balls, "plan": {"horizon": 1.6, "cost": "force", "init": "rrt_star", "safety_margin": 0.01,
                                     "rrt_iterations": 1, "solver_options": {"fine_solve": fine_solve}}}


def test_many_balls_without_an_rrt_path_get_the_detour_seed_and_a_valid_plan():
    # Four balls swap head-on in pairs; RRT* is given 1 iteration so it finds nothing at
    # the full margin, and the planner falls back to the sideways-detour seed.
    balls = [{"start": [0.025, 0.0875], "goal": [0.15, 0.0875]},
             {"start": [0.15, 0.0875], "goal": [0.025, 0.0875]},
             {"start": [0.0875, 0.025], "goal": [0.0875, 0.15]},
             {"start": [0.0875, 0.15], "goal": [0.0875, 0.025]}]
    scen = parse_scenario(scen_dict(balls, "window"), "t.yaml")
    res = plan(scen, P, period_s=0.04)
    rep = res.report
    assert rep.rrt.planner == "detour"
    assert rep.phases[0]["phase"] == "coarse" and rep.solve.solver == "scp/windows"
    assert rep.phases[1]["windows"] and all(0 <= a < b <= len(res.trajectory.t) - 1 for a, b in rep.phases[1]["windows"])
    tr = res.trajectory
    coils = np.array(rep.trajectory.coil_indices)
    for n in range(len(tr.t) - 1):
        np.testing.assert_allclose(tr.u[n], P.G(tr.positions()[n], coils) @ tr.v[n], atol=1e-5)
    assert rep.trajectory.continuous["min_separation_m"] >= 0.03 - 1e-6
    np.testing.assert_allclose(tr.x[-1], scen.goal_states(), atol=1e-12)
    # the coarse grid of a windowed repair keeps the larger separation margin (passes cut the
    # chord between its knots); re-solved whole, the knot margin
    assert rep.phases[0]["extra_separation_m"] == COARSE_WINDOW_SEPARATION_M == 5e-4
    raw = scen_dict(balls, "full")
    full = plan(parse_scenario(raw, "t.yaml"), P, period_s=0.04)
    assert full.report.phases[0]["phase"] == "coarse" and full.report.phases[0]["extra_separation_m"] == KNOT_MARGIN_M


def test_unknown_fine_solve_mode_is_a_clear_error():
    from magman_drake.scenario import ScenarioError
    with pytest.raises(ScenarioError, match="t.yaml: plan.solver_options.fine_solve"):
        parse_scenario({"balls": [{"start": [0.025, 0.0875], "goal": [0.1125, 0.0875]}],
                        "plan": {"horizon": 1.0, "init": "straight",
                                 "solver_options": {"fine_solve": "sometimes"}}}, "t.yaml")
