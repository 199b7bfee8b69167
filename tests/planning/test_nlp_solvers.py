"""IPOPT and SNOPT through Drake (nlp_solvers.solve_nlp) started from the SCP's solution, and the time limit."""

import dataclasses
import time

import numpy as np
import pytest

from magman_drake.planning.nlp import Guess, NlpProblem, evaluate, feasible
from magman_drake.planning.nlp_solvers import knot_constraint, solve_nlp
from magman_drake.model.platform import Platform
from magman_drake.planning.scp import solve_scp
from magman_drake.trajectory import minimum_jerk

P = Platform()


def _one_ball(cost):
    N, T = 21, 1.0
    xs = np.array([[0.025, 0.0, 0.0875, 0.0]])
    xg = np.array([[0.1125, 0.0, 0.0875, 0.0]])
    mj = minimum_jerk(P, xs, xg, T, T / (N - 1))
    pb = NlpProblem(P, xs, xg, N, T, cost=cost, coil_radius_m=0.04).with_coil_sets(mj.x)
    return pb, Guess(x=mj.x, u=mj.u, T=T)


def _two_balls(cost):
    """Two balls swapping places along a line (they must pass each other), 5 mm margin."""
    N, T = 31, 1.5
    xs = np.array([[0.05, 0.0, 0.0875, 0.0], [0.125, 0.0, 0.0875, 0.0]])
    xg = xs[::-1].copy()
    mj = minimum_jerk(P, xs, xg, T, T / (N - 1))
    x = mj.x.copy()
    bend = 0.012 * np.sin(np.linspace(0.0, np.pi, N))
    x[:, 0, 2] -= bend
    x[:, 1, 2] += bend
    sep = 2 * P.ball_radius + 0.005
    pb = NlpProblem(P, xs, xg, N, T, cost=cost, separation_m=sep, coil_radius_m=0.04).with_coil_sets(x)
    return pb, Guess(x=x, T=T)


def _scp_then(solver, make, cost):
    pb, seed = make(cost)
    scp = solve_scp(pb, seed)
    assert scp.success, scp.status
    # The NLP states the problem on the SCP's final coil sets and starts from its solution.
    pb2 = dataclasses.replace(pb, ball_coils=scp.ball_coils)
    sol = solve_nlp(pb2, Guess(x=scp.x, u=scp.u, v=scp.v, T=pb.horizon), solver, time_limit_s=60.0)
    return pb2, scp, sol


@pytest.mark.parametrize("solver", ["ipopt", "snopt"])
# (Two balls with the current cost also agree, but both quasi-Newton solvers need 300-550
# iterations, 20-45 s, to close the last 0.14 % from the SCP's point: too slow for a test.)
@pytest.mark.parametrize("make,cost", [(_one_ball, "current"), (_one_ball, "force"), (_two_balls, "force")],
                         ids=["one-current", "one-force", "two-force"])
def test_nlp_from_scp_solution_agrees_with_scp(solver, make, cost):
    pb, scp, sol = _scp_then(solver, make, cost)
    assert sol.success, sol.status
    viol = evaluate(pb, sol.x, sol.u, sol.v, sol.T)
    assert feasible(viol), viol
    # Same local optimum: within 1 % of the SCP's cost, and not worse by more than rounding.
    assert sol.cost == pytest.approx(scp.cost, rel=0.01)
    assert sol.cost <= scp.cost * (1 + 1e-4)
    # The solver's own iterations (SNOPT may take 0 major iterations from an optimal start;
    # IPOPT always moves off the bounds) and the optimality it reached are reported.
    assert (1 if solver == "ipopt" else 0) <= sol.iterations <= 300
    assert sol.kkt_residual is not None and sol.kkt_residual < 1e-2
    rep = sol.report()
    assert rep["kkt_residual"] == pytest.approx(sol.kkt_residual)
    if make is _two_balls:
        d = np.linalg.norm(sol.x[:, 0, [0, 2]] - sol.x[:, 1, [0, 2]], axis=1)
        assert d.min() >= pb.separation_m - 1e-6


@pytest.mark.parametrize("solver", ["ipopt", "snopt"])
def test_time_limit_gives_a_clean_failure(solver):
    # The 101-knot simple task from the plain seed needs far longer than 0.3 s.
    N, T = 101, 1.0
    xs = np.array([[0.025, 0.0, 0.0875, 0.0]])
    xg = np.array([[0.1125, 0.0, 0.0875, 0.0]])
    mj = minimum_jerk(P, xs, xg, T, T / (N - 1))
    pb = NlpProblem(P, xs, xg, N, T, cost="current", coil_radius_m=0.04).with_coil_sets(mj.x)
    t0 = time.perf_counter()
    sol = solve_nlp(pb, Guess(x=mj.x, u=mj.u, T=T), solver, time_limit_s=0.3)
    wall = time.perf_counter() - t0
    assert not sol.success
    assert "time limit" in sol.status
    assert wall < 3.0
    # What is handed back is a whole trajectory from the start (the last iterate).
    assert sol.x.shape == (N, 1, 4) and sol.v.shape == (N - 1, pb.K)
    np.testing.assert_allclose(sol.x[0], xs, atol=1e-9)
    assert np.isfinite(sol.cost)


def test_time_limit_must_be_positive():
    pb, seed = _one_ball("force")
    with pytest.raises(ValueError, match="time_limit_s"):
        solve_nlp(pb, seed, "ipopt", time_limit_s=0.0)


def test_knot_constraint_jacobian_matches_finite_differences_and_sparsity():
    M, coils = 2, np.array([3, 10, 11, 20, 27])
    circles = np.array([[60.0, 80.0], [100.0, 40.0]])
    fun, nrow, sparsity = knot_constraint(P, coils, M, [(1, 0)], circles, True, True)
    rng = np.random.default_rng(3)
    z = np.concatenate([[40.0, 70.0, 90.0, 95.0], rng.normal(size=2 * M), rng.uniform(0, 1, coils.size)])
    val, J = fun(z)
    assert val.shape == (nrow,) == (2 * M + 1 + M * len(circles),)
    # Values against the platform's own force model and plain distances.
    r = z[:4].reshape(M, 2) / 1e3
    G = P.G(r, coils) * 1e3
    np.testing.assert_allclose(val[:4], (z[4:8].reshape(M, 2) - G @ z[8:]).ravel(), rtol=1e-12, atol=1e-12)
    assert val[4] == pytest.approx(np.sum((z[2:4] - z[0:2]) ** 2))
    assert val[5] == pytest.approx(np.sum((z[0:2] - circles[0]) ** 2))
    eps = 1e-6
    fd = np.column_stack([(fun(z + eps * e)[0] - fun(z - eps * e)[0]) / (2 * eps) for e in np.eye(z.size)])
    np.testing.assert_allclose(J, fd, rtol=1e-6, atol=1e-8 * np.abs(fd).max())
    # Every non-zero of the Jacobian is in the declared pattern, and the pattern has no extras
    # beyond the structural ones (ball k's rows never touch ball j's position or force).
    pattern = np.zeros_like(J, dtype=bool)
    for i, j in sparsity:
        pattern[i, j] = True
    assert not np.any((np.abs(J) > 0) & ~pattern)
    assert not pattern[0, 2] and not pattern[0, 6] and not pattern[2, 0]


def test_ipopt_out_of_time_hands_back_the_scps_verified_plan():
    """IPOPT from the SCP's plan of thesis_simple_current needs about 8 s here; with 3 s the
    planner stops at the limit and answers with the SCP's own plan (anytime), verified."""
    from magman_drake.planning.planner import plan
    from magman_drake.planning.verify import verify_plan
    from magman_drake.scenario import load_scenario
    from pathlib import Path
    scen = load_scenario(Path(__file__).resolve().parents[2] / "scenarios" / "thesis_simple_current.yaml")
    scen.plan.time_limit_s = 3.0
    scp = plan(scen)
    scen.plan.solver = "ipopt"
    res = plan(scen)
    assert res.report.outcome.time_limit_reached is True and res.report.solve.stop == "time limit"
    assert verify_plan(scen, res)["ok"]
    ipopt_rows = [p for p in res.report.phases if p["solver"] == "ipopt"]
    assert ipopt_rows and ipopt_rows[-1]["stop"] == "time limit" and not ipopt_rows[-1]["success"]
    # the answer is the SCP's plan: the same trajectory as solver: scp gives
    np.testing.assert_allclose(res.trajectory.x, scp.trajectory.x, atol=1e-12)
    assert res.report.solve.cost == pytest.approx(scp.report.solve.cost, rel=1e-9)
