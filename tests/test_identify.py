"""Identification recovers known drag, rolling resistance and force gain from a simulated log."""

import dataclasses

import numpy as np
import pytest
import yaml

from magman_drake.cli import main
from magman_drake.config import PlantEffectsConfig, load_system_config
from magman_drake.diagram import build_closed_loop, run_closed_loop, scenario_platform
from magman_drake.analysis.identify import IdentificationError, identify
from magman_drake.scenario import load_scenario
from magman_drake.trajectory import minimum_jerk


@pytest.fixture(scope="module")
def log_and_platform():
    cfg = load_system_config("systems/simulation.yaml")
    cfg = dataclasses.replace(cfg, plant=PlantEffectsConfig(
        rolling_resistance=0.003, viscous_drag_n_s_per_m=0.015, force_model_bias=-0.15))
    sc = load_scenario("scenarios/three_balls.yaml")
    pf = scenario_platform(cfg, {})
    tr = minimum_jerk(pf, sc.start_states(), sc.goal_states(), 1.0, 0.01)
    return run_closed_loop(build_closed_loop(cfg, pf, tr), 1.5), pf


def test_recovers_known_parameters_within_10_percent(log_and_platform):
    log, pf = log_and_platform
    r = identify(log, pf)
    assert r.force_gain == pytest.approx(0.85, rel=0.1)
    assert r.viscous_drag_n_s_per_m == pytest.approx(0.015, rel=0.1)
    assert r.rolling_resistance == pytest.approx(0.003, rel=0.1)


def test_cli_writes_a_config_fragment(tmp_path, log_and_platform):
    log, pf = log_and_platform
    path = tmp_path / "log.npz"
    np.savez(path, **log)
    out = tmp_path / "id.yaml"
    assert main(["identify", str(path), "--out", str(out)]) == 0
    doc = yaml.safe_load(out.read_text())
    assert doc["platform"]["force_c"] == pytest.approx(pf.params.force_c * 0.85, rel=0.1)
    assert doc["plant"]["viscous_drag_n_s_per_m"] == pytest.approx(0.015, rel=0.1)


def test_a_log_at_rest_is_refused(log_and_platform):
    log, pf = log_and_platform
    still = dict(log)
    still["x"] = np.repeat(log["x"][:1], len(log["t"]), axis=0)
    with pytest.raises(IdentificationError, match="hardly move"):
        identify(still, pf)


def test_current_lag_is_identified_and_does_not_bias_the_gain():
    cfg = load_system_config("systems/simulation.yaml")
    cfg = dataclasses.replace(cfg, plant=PlantEffectsConfig(
        viscous_drag_n_s_per_m=0.02, force_model_bias=-0.12, current_lag_s=0.008))
    sc = load_scenario("scenarios/three_balls.yaml")
    pf = scenario_platform(cfg, {})
    tr = minimum_jerk(pf, sc.start_states(), sc.goal_states(), 1.0, 0.01)
    log = run_closed_loop(build_closed_loop(cfg, pf, tr), 1.5)
    r = identify(log, pf)
    assert r.current_lag_s == pytest.approx(0.008, rel=0.2)
    assert r.force_gain == pytest.approx(0.88, rel=0.05)
    assert r.viscous_drag_n_s_per_m == pytest.approx(0.02, rel=0.1)
    assert r.residual_rms_n < identify(log, pf, lag_s=0.0).residual_rms_n
