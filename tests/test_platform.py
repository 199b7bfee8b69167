"""Platform model against hand-computed values (thesis eq. 1.2, 1.5-1.8, 1.10)."""

import math

import numpy as np
import pytest

from magman_drake.model.platform import Platform, PlatformParams


@pytest.fixture(scope="module")
def platform():
    return Platform()


def test_coil_grid_positions(platform):
    assert platform.num_coils == 64
    np.testing.assert_allclose(platform.coil_positions[0], [0.0, 0.0])
    np.testing.assert_allclose(platform.coil_positions[1], [0.025, 0.0])  # row-major: i along x
    np.testing.assert_allclose(platform.coil_positions[8], [0.0, 0.025])
    np.testing.assert_allclose(platform.coil_positions[63], [0.175, 0.175])


def test_configurable_grid():
    p = Platform(PlatformParams(coil_rows=2, coil_cols=3, coil_pitch_m=0.03, coil_origin_m=[0.01, 0.02]))
    assert p.num_coils == 6
    np.testing.assert_allclose(p.coil_positions[-1], [0.07, 0.05])


def test_ball_mass_and_effective_mass(platform):
    m = 4 / 3 * math.pi * 0.01 ** 3 * 7850
    assert platform.ball_mass == pytest.approx(m)
    assert platform.ball_mass == pytest.approx(0.0329, abs=1e-4)  # 10 mm steel ball: 32.9 g
    assert platform.m_eff == pytest.approx(1.4 * m)


def test_current_scaling_hand_values(platform):
    # f(0.2) = 0.998 atan(2.51 * 0.2 + 5.38 * 0.04) = 0.998 atan(0.7172)
    assert platform.f(0.2) == pytest.approx(0.998 * math.atan(0.7172))
    assert platform.f(-0.2) == pytest.approx(-0.998 * math.atan(0.7172))
    assert platform.f(0.0) == 0.0
    # v = 1 is reached at i with 0.998 atan(z) = 1: z = tan(1/0.998)
    z = math.tan(1 / 0.998)
    i1 = (-2.51 + math.sqrt(2.51 ** 2 + 4 * 5.38 * z)) / (2 * 5.38)
    assert platform.current_at_full == pytest.approx(i1)
    assert platform.current_at_full < platform.current_limit


def test_f_inverse_round_trip(platform):
    i = np.linspace(0.0, 0.44, 50)
    np.testing.assert_allclose(platform.f_inv(platform.f(i)), i, atol=1e-12)
    v = np.linspace(0.0, 1.0, 50)
    np.testing.assert_allclose(platform.current_to_activation(platform.activation_to_current(v)), v, atol=1e-12)


def test_force_of_one_coil_by_hand(platform):
    # Ball 10 mm right of and 5 mm above coil 0 (at the origin).
    r = np.array([0.010, 0.005])
    s = 0.010 ** 2 + 0.005 ** 2 + 0.0133 ** 2
    expected = -2.041e-10 * r / s ** 3
    G = platform.G(r)
    assert G.shape == (2, 64)
    np.testing.assert_allclose(G[:, 0], expected, rtol=1e-12)
    assert expected[0] < 0  # attractive: pulls the ball back toward the coil


def test_force_superposition(platform):
    r = np.array([[0.03, 0.04], [0.11, 0.12]])
    rng = np.random.default_rng(0)
    currents = rng.uniform(0, 0.3, 64)
    v = platform.f(currents) ** 2
    F = platform.forces(r, currents)
    for k in range(2):
        manual = sum(v[n] * platform.G(r[k])[:, n] for n in range(64))
        np.testing.assert_allclose(F[k], manual, rtol=1e-12)


def test_force_zero_directly_above_coil(platform):
    G = platform.G(platform.coil_positions[10])
    assert np.all(G[:, 10] == 0.0)


def test_dG_matches_finite_differences(platform):
    r = np.array([[0.031, 0.047], [0.1, 0.066], [0.0, 0.0]])
    e = 1e-7
    num = np.stack([(platform.G(r + e * np.eye(2)[b]) - platform.G(r - e * np.eye(2)[b])) / (2 * e)
                    for b in range(2)], axis=2)
    np.testing.assert_allclose(platform.dG(r), num, rtol=1e-6, atol=1e-9 * np.abs(num).max())


def test_discrete_double_integrator_is_exact(platform):
    h = 0.01
    Ad, Bd = platform.discrete_double_integrator(h)
    x0 = np.array([0.01, 0.2, -0.02, 0.1])
    u = np.array([0.01, -0.02])
    a = u / platform.m_eff
    expected = np.array([x0[0] + x0[1] * h + 0.5 * a[0] * h * h, x0[1] + a[0] * h,
                         x0[2] + x0[3] * h + 0.5 * a[1] * h * h, x0[3] + a[1] * h])
    np.testing.assert_allclose(Ad @ x0 + Bd @ u, expected)


def test_plate_bounds(platform):
    assert platform.on_plate([[-0.025, 0.2], [0.1, 0.1]]).all()
    assert not platform.on_plate([[0.201, 0.1]])[0]
    np.testing.assert_array_equal(platform.coils_near([[0.0, 0.0]], 0.026), [0, 1, 8])


def test_a_grid_larger_than_its_plate_is_refused_with_the_plate_to_set():
    import pytest
    from magman_drake.model.platform import Platform, PlatformParams, check_grid_within_plate
    with pytest.raises(ValueError, match=r"plate_max_m.*\[0\.3, 0\.3\]"):
        check_grid_within_plate(Platform(PlatformParams(coil_rows=12, coil_cols=12)))
    big = Platform(PlatformParams(coil_rows=12, coil_cols=12, plate_max_m=[0.3, 0.3]))
    check_grid_within_plate(big)
    # a region of the plate on its own (a xylophone lane) may be narrower than the grid
    lane = Platform(PlatformParams(plate_min_m=[-0.025, -0.025], plate_max_m=[0.0515, 0.2]))
    assert lane.num_coils == 64
    assert big.num_coils == 144 and big.coil_positions.max() == pytest.approx(0.275)


def test_a_scenario_that_enlarges_the_grid_alone_is_one_line(tmp_path, capsys):
    from magman_drake import cli
    scen = tmp_path / "big.yaml"
    scen.write_text("name: big\nplatform: {coil_rows: 12, coil_cols: 12}\n"
                    "balls:\n  - {start: [0.02, 0.02], goal: [0.1, 0.1]}\nplan: {horizon: 1.0}\n")
    assert cli.main(["plan", str(scen), "--out", str(tmp_path / "p.npz")]) == cli.EXIT_USAGE
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"magman: error: {scen}: platform: the 12 x 12 coil grid spans")
    assert "plate_max_m" in err and "\n" not in err
    assert not (tmp_path / "p.npz").exists()
