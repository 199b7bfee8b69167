"""Force maps: closed forms, brute force over box vertices, attainment and bounds."""

import itertools
import os

import numpy as np
import pytest

from magman_drake.analysis import maps
from magman_drake.model.platform import Platform, PlatformParams

C = -2.041e-10
D = 0.0133


@pytest.fixture(scope="module")
def platform():
    return Platform()


def small(rows, cols=None):
    return Platform(PlatformParams(coil_rows=rows, coil_cols=cols or rows))


def all_vertices(k):
    return np.array(list(itertools.product([0.0, 1.0], repeat=k)))


def frob_derivative(platform, r, v):
    """||sum_n v_n dG_n/dr||_F for one point r (2,)."""
    dg = platform.dG(np.atleast_2d(r))[0]  # (2, 2, K)
    return np.linalg.norm(np.einsum("abk,k->ab", dg, v))


# ---- closed forms ----------------------------------------------------------

def test_single_coil_closed_forms():
    pl = small(1)
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.04, 0.04, (50, 2))
    rho2 = (pts ** 2).sum(1)
    s = rho2 + D * D
    # eq. 1.6: |G| = |c| rho / s^3; Fx = c x / s^3.
    np.testing.assert_allclose(maps.max_force_magnitude(pl, pts), abs(C) * np.sqrt(rho2) / s ** 3, rtol=1e-12)
    hi, lo = maps.force_x_range(pl, pts)
    gx = C * pts[:, 0] / s ** 3
    np.testing.assert_allclose(hi, np.maximum(gx, 0), rtol=1e-12, atol=0)
    np.testing.assert_allclose(lo, np.minimum(gx, 0), rtol=1e-12, atol=0)
    # dG/dr = c (s^-3 I - 6 s^-4 delta delta^T): eigenvalues c s^-3 and c (s^-3 - 6 rho^2 s^-4).
    expect = abs(C) * np.sqrt(s ** -6 + (s ** -3 - 6 * rho2 * s ** -4) ** 2)
    np.testing.assert_allclose(maps.max_force_derivative(pl, pts), expect, rtol=1e-12)


def test_above_a_coil_of_the_full_grid(platform):
    # At coil 0 = (0, 0) the x force is pushed by the coils with x_n > 0 only.
    cp = platform.coil_positions
    s = (cp ** 2).sum(1) + D * D
    gx = C * (0.0 - cp[:, 0]) / s ** 3
    hi, lo = maps.force_x_range(platform, [[0.0, 0.0]])
    assert hi[0] == pytest.approx(gx[cp[:, 0] > 0].sum(), rel=1e-12)
    assert lo[0] == 0.0  # no coil to the left of x = 0
    # Derivative directly above a lone coil: c s^-3 I, ||.||_F = sqrt(2) |c| / d^6.
    assert maps.max_force_derivative(small(1), [[0.0, 0.0]])[0] == pytest.approx(np.sqrt(2) * abs(C) / D ** 6,
                                                                                  rel=1e-12)


def test_far_away_all_coils_pull_the_same_way(platform):
    # 10 m away along -x all G_n point (almost exactly) along +x: every coil on.
    p = np.array([[-10.0, 0.0875]])
    g = platform.G(p)[0]  # (2, K)
    fmax, v = maps.max_force_magnitude(platform, p, return_activation=True)
    assert np.all(v == 1.0)
    assert fmax[0] == pytest.approx(np.linalg.norm(g.sum(axis=1)), rel=1e-12)
    hi, lo = maps.force_x_range(platform, p)
    assert lo[0] == 0.0 and hi[0] == pytest.approx(g[0].sum(), rel=1e-12)


# ---- brute force over all vertices -----------------------------------------

@pytest.mark.parametrize("rows,cols", [(2, 2), (3, 3), (2, 4)])
def test_small_platforms_match_brute_force(rows, cols):
    pl = small(rows, cols)
    rng = np.random.default_rng(rows * 10 + cols)
    pts = rng.uniform(-0.03, 0.1, (60, 2))
    pts[:3] = pl.coil_positions[:3]  # exactly above coils
    pts[3] = [0.0125, 0.0125]  # symmetric point between four coils
    verts = all_vertices(pl.num_coils)
    G = pl.G(pts)  # (P, 2, K)
    F = np.einsum("pak,vk->pva", G, verts)
    np.testing.assert_allclose(maps.max_force_magnitude(pl, pts), np.linalg.norm(F, axis=-1).max(1), rtol=1e-12)
    hi, lo = maps.force_x_range(pl, pts)
    np.testing.assert_allclose(hi, F[..., 0].max(1), rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(lo, F[..., 0].min(1), rtol=1e-12, atol=1e-18)
    J = np.einsum("pabk,vk->pvab", pl.dG(pts), verts)
    brute = np.sqrt((J ** 2).sum((-1, -2))).max(1)
    np.testing.assert_allclose(maps.max_force_derivative(pl, pts), brute, rtol=1e-10)
    # With fewer exactly-enumerated coils the result is still attained and within its bound.
    d, up = maps.max_force_derivative(pl, pts, num_exact_coils=2, return_bound=True)
    assert np.all(d <= brute * (1 + 1e-12)) and np.all(up >= brute * (1 - 1e-12))


# ---- the full platform -------------------------------------------------------

def test_max_force_is_an_attained_upper_bound(platform):
    rng = np.random.default_rng(1)
    pts = rng.uniform(-0.025, 0.2, (40, 2))
    fmax, vstar = maps.max_force_magnitude(platform, pts, return_activation=True)
    G = platform.G(pts)
    # attained
    np.testing.assert_allclose(np.linalg.norm(np.einsum("pak,pk->pa", G, vstar), axis=-1), fmax, rtol=1e-12)
    # an upper bound over random points of the box and random vertices
    for sampler in (lambda: rng.uniform(0, 1, (2000, platform.num_coils)),
                    lambda: (rng.uniform(0, 1, (2000, platform.num_coils)) < 0.5).astype(float)):
        f = np.linalg.norm(np.einsum("pak,vk->pva", G, sampler()), axis=-1)
        assert np.all(f.max(1) <= fmax * (1 + 1e-12))
    # and no single-coil flip of the maximiser improves it (a local optimality check)
    for p in range(len(pts)):
        flips = np.abs(vstar[p][None, :] - np.eye(platform.num_coils))
        assert np.linalg.norm(G[p] @ flips.T, axis=0).max() <= fmax[p] * (1 + 1e-12)


def test_dG_is_symmetric(platform):
    # The R^3 embedding of max_force_derivative relies on dG_n/dr being symmetric.
    dg = platform.dG(np.random.default_rng(2).uniform(-0.025, 0.2, (20, 2)))
    np.testing.assert_allclose(dg[:, 0, 1], dg[:, 1, 0], rtol=1e-12, atol=0)


def test_max_force_derivative_full_platform(platform):
    x = np.array([-0.0175, 0.0375, 0.0625, 0.1125, 0.1925])
    pts = np.concatenate([np.column_stack([x, np.full(5, 0.05)]),  # on a coil row (coplanar w_n)
                          np.column_stack([x, x]),  # on the diagonal (mirror-image optima)
                          np.random.default_rng(3).uniform(-0.025, 0.2, (6, 2))])
    d, v, up = maps.max_force_derivative(platform, pts, return_activation=True, return_bound=True)
    # attained by the returned vertex
    attained = np.array([frob_derivative(platform, p, vv) for p, vv in zip(pts, v)])
    np.testing.assert_allclose(attained, d, rtol=1e-12)
    # equals the exact enumeration over all 64 coils
    exact = maps.max_force_derivative(platform, pts, num_exact_coils=platform.num_coils)
    np.testing.assert_allclose(d, exact, rtol=1e-12)
    # bound holds and is tight to a few per cent
    assert np.all(up >= exact) and np.all((up - d) / d < 0.02)
    # no random vertex does better
    rng = np.random.default_rng(4)
    V = (rng.uniform(size=(500, platform.num_coils)) < 0.5).astype(float)
    J = np.einsum("pabk,vk->pvab", platform.dG(pts), V)
    assert np.all(np.sqrt((J ** 2).sum((-1, -2))).max(1) <= d * (1 + 1e-12))


def test_force_maps_grid_and_symmetry(platform):
    m = maps.force_maps(platform, resolution_m=0.0125)
    assert m["x"][0] == pytest.approx(-0.025) and m["x"][-1] == pytest.approx(0.2)
    assert m["max_force"].shape == (len(m["y"]), len(m["x"])) == (19, 19)
    # The plate and the coil grid are symmetric about x = y = 87.5 mm and about the diagonal.
    for key in ("max_force", "max_force_derivative"):
        a = m[key]
        np.testing.assert_allclose(a, a[:, ::-1], rtol=1e-9)
        np.testing.assert_allclose(a, a.T, rtol=1e-9)
    np.testing.assert_allclose(m["fx_max"], -m["fx_min"][:, ::-1], rtol=1e-9)
    assert np.all(m["max_force"] >= np.maximum(m["fx_max"], -m["fx_min"]) * (1 - 1e-12))
    assert np.all(m["max_force_derivative_upper"] >= m["max_force_derivative"])
    # On a coil the achievable force is smaller than a quarter pitch away (fig. 4.1 (a)).
    i0 = int(np.argmin(np.abs(m["x"] - 0.075)))
    assert m["max_force"][i0, i0] < m["max_force"][i0, i0 + 1]


def test_plot_force_maps(tmp_path, platform):
    m = maps.force_maps(platform, resolution_m=0.025)
    path = np.column_stack([np.linspace(0.025, 0.1125, 20), np.full(20, 0.0875)])
    out = maps.plot_force_maps(platform, str(tmp_path), paths={"ball 0": path},
                               markers=[("peaks", path[[2, 17]])], maps=m)
    assert [os.path.basename(p) for p in out] == ["max_force.png", "force_x_range.png", "max_force_derivative.png"]
    for p in out:
        with open(p, "rb") as fh:
            assert fh.read(8) == b"\x89PNG\r\n\x1a\n"
        assert os.path.getsize(p) > 10_000


def test_bad_input_is_one_line_error(platform):
    with pytest.raises(maps.MapError, match="points must be"):
        maps.max_force_magnitude(platform, np.zeros((3, 3)))
    with pytest.raises(maps.MapError, match="resolution_m"):
        maps.force_maps(platform, resolution_m=0.0)
    with pytest.raises(maps.MapError, match="num_exact_coils"):
        maps.max_force_derivative(platform, [[0.0, 0.0]], num_exact_coils=0)
    with pytest.raises(maps.MapError, match=r"paths\[0\]"):
        maps.plot_force_maps(platform, "/tmp", paths=[np.zeros(3)], maps={})
