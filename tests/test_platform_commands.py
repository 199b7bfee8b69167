"""`magman plan` and `magman sim` on DEPMan and AcouMan, as a user runs them: the plan files'
forces against an independent implementation of each force model, and the closed loops' errors
against the issue's budgets (DEPMan < 10 um, AcouMan < 2 mm with the 80 ms delay)."""

import json

import numpy as np
import pytest

from magman_drake.cli import main
from magman_drake.model.acouman import AcouManParams
from magman_drake.model.depman import DepManParams
from magman_drake.model.dep_field import ElectrodeField
from magman_drake.trajectory import Trajectory
from magman_drake.visualization import make_meshcat


def dep_force_by_differences(p: DepManParams, r, phases, h=4e-6):
    """The lateral DEP force (platforms.md 2.3) from the electrodes' potential alone, its gradient
    and Hessian by central differences: F_a = 2 k Re[K sum_b E_b conj(dE_b/dr_a)], E = -grad Phi,
    Phi = sum_k A exp(j phi_k) phi_k(r), Richardson-extrapolated from steps h and h/2 (error O(h^4)).
    Independent of the analytic derivatives the planner uses."""
    return (4.0 * _dep_force_fd(p, r, phases, h / 2) - _dep_force_fd(p, r, phases, h)) / 3.0


def _dep_force_fd(p: DepManParams, r, phases, h):
    field = ElectrodeField(p.electrode_cols, p.electrode_rows, p.electrode_pitch_m, p.electrode_origin_m)
    w = p.amplitude_v * np.exp(1j * np.asarray(phases))
    c = np.array([r[0], r[1], p.height_m])

    def Phi(d):
        return field.potential(c + d) @ w

    e = np.eye(3) * h
    grad = np.array([(Phi(e[a]) - Phi(-e[a])) / (2 * h) for a in range(3)])
    hess = np.empty((3, 3), complex)
    for a in range(3):
        for b in range(3):
            hess[a, b] = (Phi(e[a] + e[b]) - Phi(e[a] - e[b]) - Phi(-e[a] + e[b]) + Phi(-e[a] - e[b])) / (4 * h * h)
    E, D = -grad, -hess                      # D[a, b] = d E_b / d r_a
    K = complex(p.cm_factor_real, p.cm_factor_imag)
    F = 2 * p.k_dep_n_m2_per_v2 * np.real(K * (np.conj(D) @ E))
    return F[:2]


def acou_force_by_superposition(p: AcouManParams, r, point, phases):
    """Model A's push from the pressure the 64 pistons make at ``point`` (platforms.md 3.3, written
    out here transducer by transducer): F = (|p| - P_off) / P_c along r - point."""
    k = 2 * np.pi * p.frequency_hz / p.sound_speed_m_s
    total = 0j
    for j in range(p.transducer_rows):
        for i in range(p.transducer_cols):
            a = np.array(p.transducer_origin_m) + p.transducer_pitch_m * np.array([i, j])
            rho = np.linalg.norm(point - a)
            d = np.hypot(rho, p.point_distance_m)
            u = k * p.transducer_radius_m * (rho / d + p.sin_theta_offset)
            from scipy.special import j1
            directivity = 2 * j1(u) / u
            total += p.source_strength_pa_m / d * directivity * np.exp(1j * (k * d + phases[j * p.transducer_cols + i]))
    e = (r - point) / np.linalg.norm(r - point)
    return (abs(total) - p.pressure_offset_pa) / p.pressure_per_force_pa_per_n * e


def test_depman_plan_file_forces_are_the_dep_force_of_its_stored_phases(tmp_path):
    out = tmp_path / "dep.npz"
    assert main(["plan", "scenarios/depman_one_particle.yaml", "--out", str(out)]) == 0
    traj = Trajectory.load(str(out))
    data = np.load(out)
    assert traj.x.shape[2] == 2                                   # first order: [x, y]
    assert traj.inputs.shape == (traj.u.shape[0], 256) and traj.actuators.shape == (256, 2)
    assert float(data["height_m"]) == 100e-6 and float(data["amplitude_v"]) == 20.0
    p = DepManParams()
    worst = 0.0
    for n in np.linspace(0, traj.u.shape[0] - 1, 6).astype(int):   # six knots along the plan
        F = dep_force_by_differences(p, traj.x[n, 0], traj.inputs[n])
        worst = max(worst, float(np.linalg.norm(F - traj.u[n, 0]) / np.linalg.norm(traj.u[n, 0])))
    assert worst < 1e-3
    # the states follow from those forces exactly: x' = mu F held over each step
    h = np.diff(traj.t)[:, None, None]
    np.testing.assert_allclose(np.diff(traj.x, axis=0), p.mobility_m_per_n_s * traj.u * h, rtol=0, atol=1e-12)
    np.testing.assert_allclose(traj.x[-1, 0], [0.0011, 0.0009], atol=5e-6)


def test_acouman_plan_file_forces_are_model_a_of_its_stored_phases(tmp_path):
    out = tmp_path / "acou.npz"
    assert main(["plan", "scenarios/acouman_one_ball.yaml", "--out", str(out)]) == 0
    traj = Trajectory.load(str(out))
    assert traj.x.shape[2] == 4 and traj.inputs.shape[1] == 64
    pts = traj.input_detail["pressure_points"]
    p = AcouManParams()
    for n in (0, traj.u.shape[0] // 2, traj.u.shape[0] - 1):
        r = traj.x[n, 0, [0, 2]]
        F = acou_force_by_superposition(p, r, pts[n, 0, :2], traj.inputs[n])
        assert np.linalg.norm(F - traj.u[n, 0]) <= 1e-6 * np.linalg.norm(traj.u[n, 0]) + 1e-12
        # the point is R + gap behind the ball, against the push
        assert np.linalg.norm(r - pts[n, 0, :2]) == pytest.approx(p.ball_radius_m + p.push_gap_m)


@pytest.mark.parametrize("scenario, budget_m", [("depman_one_particle", 10e-6), ("acouman_one_ball", 2e-3)])
def test_sim_tracks_within_the_budget_and_writes_the_platforms_replay(tmp_path, scenario, budget_m):
    metrics, html, log = tmp_path / "m.json", tmp_path / "r.html", tmp_path / "log.npz"
    assert main(["sim", f"scenarios/{scenario}.yaml", "--metrics", str(metrics), "--html", str(html),
                 "--log", str(log)]) == 0
    m = json.loads(metrics.read_text())
    assert m["final_error_m"] < budget_m and m["max_error_m"] < 5 * budget_m
    assert m["allocation_failures"] == 0 and not m["collision"] and not m["left_plate"]
    data = np.load(log)
    # the log's true final position, recomputed, is the metric's (up to the plan's own final error)
    goal = np.array([0.0011, 0.0009]) if scenario.startswith("dep") else np.array([0.050, 0.055])
    pos = data["x"][-1, 0] if data["x"].shape[2] == 2 else data["x"][-1, 0, [0, 2]]
    assert np.linalg.norm(pos - goal) == pytest.approx(m["final_error_m"], abs=1e-3 * budget_m)
    # the page holds the scene and its animation (an empty Meshcat page is ~2.2 MB; what it draws,
    # path by path, is tests/test_force_set_visualization.py's)
    empty = len(make_meshcat().StaticHtml())
    assert len(html.read_text()) > empty + 200_000


@pytest.mark.parametrize("args, expect", [
    (["run", "scenarios/depman_one_particle.yaml"], "hardware, live and xylophone runs are MagMan's"),
    (["sim", "scenarios/depman_one_particle.yaml", "--system", "systems/acouman.yaml"],
     "systems/acouman.yaml: platform: !AcouMan, but scenarios/depman_one_particle.yaml is on DEPMan"),
    (["sim", "scenarios/simple.yaml", "--system", "systems/depman.yaml"], "systems/depman.yaml: platform: !DepMan"),
])
def test_platform_mismatches_are_one_line(capsys, args, expect):
    assert main(args) == 2
    err = capsys.readouterr().err
    assert expect in err and "Traceback" not in err


def test_a_task_too_fast_for_the_force_disc_names_the_horizon(tmp_path, capsys):
    task = tmp_path / "fast.yaml"
    task.write_text("platform: !DepMan {}\nballs:\n  - start: [0.0004, 0.0004]\n    goal: [0.0012, 0.0012]\n"
                    "plan: {horizon: 1.0, cost: force, init: straight}\n")
    assert main(["plan", str(task), "--out", str(tmp_path / "p.npz")]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    # 1131 um in 1 s needs 1131e-6 / (mu T) = 2.08 nN on a straight line at constant speed (> 0.9 nN)
    assert err.startswith(f"magman: error: {task}: plan.horizon: DEPMan: object 0 must move 1131 um in 1 s")
    assert "2.079 nN" in err and not (tmp_path / "p.npz").exists()


@pytest.mark.parametrize("scenario, expect", [
    ("scenarios/simple.yaml", "x: [x, y] per object (a first-order plan, DEPMan's); MagMan's states are [x, xd, y, yd]"),
    ("scenarios/acouman_one_ball.yaml", "x: 2 entries per object; AcouMan's states are [x, xd, y, yd]"),
])
def test_a_first_order_plan_is_refused_where_the_states_are_second_order(tmp_path, capsys, scenario, expect):
    t = np.linspace(0.0, 1.0, 26)
    x = np.zeros((26, 1, 2))
    x[:, 0] = np.linspace([4e-4, 4e-4], [6e-4, 4e-4], 26)
    plan = tmp_path / "first_order.npz"
    Trajectory(t=t, x=x, u=np.zeros((25, 1, 2))).save(str(plan))
    assert main(["sim", scenario, "--trajectory", str(plan)]) == 2
    err = capsys.readouterr().err
    assert expect in err and "Traceback" not in err
