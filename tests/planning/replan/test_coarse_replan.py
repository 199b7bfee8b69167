"""The coarse replan (magman_drake.planning.replan.coarse): a warm replan solved on every third
knot and made exact on the control grid, verified, at a cost near the ordinary replan's."""

import functools

import numpy as np
import pytest

from magman_drake.config import ReplanConfig
from magman_drake.model.platform import Platform
from magman_drake.planning.nlp import Guess, NlpProblem
from magman_drake.planning.polish import reallocate
from magman_drake.planning.replan import Replanner, plan_and_verify
from magman_drake.planning.replan.coarse import COARSE_KNOT_FACTOR, coarse_factor_for, coarse_guess
from magman_drake.trajectory import minimum_jerk

PERIOD = 0.01


def test_coarse_grid_and_guess():
    assert coarse_factor_for(61, 3) == 3          # 60 intervals: 20 coarse ones
    assert coarse_factor_for(62, 3) is None       # 61 intervals do not divide
    assert coarse_factor_for(16, 3) is None       # 5 coarse intervals: too few
    assert coarse_factor_for(61, 1) is None
    x = np.arange(7 * 1 * 4, dtype=float).reshape(7, 1, 4)
    u = np.arange(6 * 2, dtype=float).reshape(6, 1, 2)
    v = np.arange(6 * 3, dtype=float).reshape(6, 3)
    g = coarse_guess(Guess(x=x, u=u, v=v, T=0.06), 3)
    np.testing.assert_array_equal(g.x, x[[0, 3, 6]])
    np.testing.assert_allclose(g.u, [u[:3].mean(axis=0), u[3:].mean(axis=0)])
    np.testing.assert_allclose(g.v, [v[:3].mean(axis=0), v[3:].mean(axis=0)])
    assert g.T == 0.06


def test_the_coarse_replan_is_exact_on_the_control_grid_and_costs_near_the_ordinary_one(simple):
    """The default (coarse) warm replan against the ordinary one (coarse_factor=1) on the same
    request and horizon: both verified, the same start and goal; the coarse one holds the
    dynamics and the force model exactly on every 10 ms knot, and costs at most 15 % more."""
    scen, platform, first = simple
    t = 0.3
    state = first.trajectory.reference_at(t)[0].copy()
    state[0, 2] += 0.006
    state[0, 3] += 0.04
    out = {}
    for factor in (COARSE_KNOT_FACTOR, 1):
        fn = functools.partial(plan_and_verify, coarse_factor=factor)
        rp = Replanner(scen, platform, PERIOD, ReplanConfig(enabled=True), blocking=True, plan_fn=fn)
        record = rp.request(t, state, first.trajectory, "pushed")
        out[factor] = rp.poll(record.start_s), record
        rp.close()
        assert record.outcome == "used", record.outcome
    (fast, rec), (ordinary, rec1) = out[COARSE_KNOT_FACTOR], out[1]
    assert "coarse x3" in fast.report["init"]
    assert fast.report["verified_safety_margin_m"] == pytest.approx(rec.safety_margin_m)
    assert rec.horizon_s == pytest.approx(rec1.horizon_s)
    assert fast.t.shape == ordinary.t.shape and np.all(np.diff(fast.t) == pytest.approx(PERIOD))
    np.testing.assert_allclose(fast.x[0], ordinary.x[0], atol=1e-12)   # the predicted start
    np.testing.assert_allclose(fast.x[-1], ordinary.x[-1], atol=1e-7)  # at rest at the goal
    Ad, Bd = platform.discrete_double_integrator(PERIOD)
    np.testing.assert_allclose(fast.x[1:, 0], fast.x[:-1, 0] @ Ad.T + fast.u[:, 0] @ Bd.T, atol=1e-9)
    G = platform.G(fast.x[:-1, 0][:, [0, 2]], np.asarray(fast.report["coil_indices"]))  # (N-1, 2, K')
    np.testing.assert_allclose(np.einsum("nak,nk->na", G, fast.v), fast.u[:, 0], atol=1e-5)
    assert np.all(fast.v >= -1e-9) and np.all(fast.v <= 1 + 1e-9)
    assert ordinary.report["cost"] <= fast.report["cost"] <= 1.15 * ordinary.report["cost"]


def test_reallocation_of_a_single_bad_knot():
    """polish.reallocate with one knot short of its force (the coarse replan's window repair
    met it: it built a 2-knot problem and raised)."""
    P = Platform()
    start, goal = np.array([[0.025, 0.0, 0.0875, 0.0]]), np.array([[0.1125, 0.0, 0.0875, 0.0]])
    x = minimum_jerk(P, start, goal, 1.0, 0.1).x
    pb = NlpProblem(P, start, goal, 11, 1.0, cost="current", coil_radius_m=0.04, coil_margin_m=0.01).with_coil_sets(x)
    u = np.zeros((10, 1, 2))
    u[4] = 5e-3                     # only knot 4 asks for a force the zero activations do not give
    v = reallocate(pb, x, u, np.zeros((10, pb.K)))
    G = P.G(x[4][:, [0, 2]], pb.coils)
    np.testing.assert_allclose(np.einsum("mak,k->ma", G, v[4]), u[4], atol=1e-8)
    assert not np.any(v[np.arange(10) != 4])
