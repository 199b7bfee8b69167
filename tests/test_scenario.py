"""Scenario loading: the bundled files load; bad input is one line naming file and field."""

import glob

import numpy as np
import pytest

from magman_drake.scenario import Circle, Rectangle, ScenarioError, load_scenario, parse_scenario


def good(**over):
    raw = {"balls": [{"start": [0.0, 0.0], "goal": [0.1, 0.0]}]}
    raw.update(over)
    return raw


@pytest.mark.parametrize("path", sorted(set(glob.glob("scenarios/*.yaml")) - set(glob.glob("scenarios/xylophone_*"))))
def test_bundled_scenarios_load(path):
    s = load_scenario(path)
    assert s.num_balls >= 1
    assert s.description, f"{path} should say what it reproduces"


def test_simple_is_87_5_mm_along_x():
    s = load_scenario("scenarios/simple.yaml")
    d = s.balls[0].goal - s.balls[0].start
    np.testing.assert_allclose(d, [0.0875, 0.0])
    assert s.plan.horizon == 1.0


@pytest.mark.parametrize("raw, field", [
    (good(bogus=1), "bogus: unknown key"),
    (good(balls=[{"start": [0.0, 0.0, 0.0], "goal": [0.1, 0.0]}]), "balls[0].start: expected [x, y]"),
    (good(balls=[{"start": [0.0, "a"], "goal": [0.1, 0.0]}]), "balls[0].start[1]: expected a finite number"),
    (good(balls=[{"start": [0.3, 0.0], "goal": [0.1, 0.0]}]), "balls[0].start: [0.3, 0.0] is off the plate"),
    (good(balls=[{"start": [0.0, 0.0], "goal": [0.1, 0.0]}, {"start": [0.015, 0.0], "goal": [0.1, 0.1]}]),
     "balls[1].start: overlaps balls[0].start"),
    (good(obstacles=[{"circle": {"center": [0.1, 0.0], "radius": 0.02}}]), "balls[0].goal: [0.1, 0.0] overlaps obstacles[0]"),
    (good(obstacles=[{"square": {}}]), "obstacles[0].square: unknown key"),
    (good(obstacles=[{"rectangle": {"min": [0.1, 0.1], "max": [0.05, 0.2]}}]), "obstacles[0].rectangle: max"),
    (good(plan={"cost": "energy"}), "plan.cost: must be one of current, force"),
    (good(plan={"horizon": -1}), "plan.horizon: must be in [0.05, 60]"),
    (good(plan={"horizn": 1}), "plan.horizn: unknown key"),
    (good(platform={"ball_radius_m": "big"}), "platform.ball_radius_m: expected a finite number"),
    (good(balls=[]), "balls: expected a non-empty list"),
    (good(balls=[{"start": [0.0, 0.0]}]), "balls[0].goal: missing"),
])
def test_bad_input_names_file_and_field(raw, field):
    with pytest.raises(ScenarioError) as e:
        parse_scenario(raw, "scenarios/x.yaml")
    msg = str(e.value)
    assert msg.startswith("scenarios/x.yaml: ")
    assert field in msg
    assert "\n" not in msg


def test_invalid_yaml_and_missing_file(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("balls: [\n")
    with pytest.raises(ScenarioError, match=r"bad.yaml: line \d+, column \d+: invalid YAML"):
        load_scenario(p)
    with pytest.raises(ScenarioError, match="no such file"):
        load_scenario(tmp_path / "none.yaml")


def test_minimum_time_and_overrides():
    s = parse_scenario(good(plan={"horizon": "min", "phase1_knots": 30}, platform={"ball_radius_m": 0.006}))
    assert s.plan.horizon is None and s.plan.phase1_knots == 30
    assert s.platform_params().ball_radius_m == 0.006


def test_obstacle_distances():
    c = Circle(np.array([0.0, 0.0]), 0.01)
    assert c.distance([0.03, 0.04]) == pytest.approx(0.04)
    r = Rectangle(np.array([0.0, 0.0]), np.array([0.02, 0.01]))
    assert r.distance([0.05, 0.005]) == pytest.approx(0.03)
    assert r.distance([0.05, 0.05]) == pytest.approx(np.hypot(0.03, 0.04))
    assert r.distance([0.01, 0.005]) == pytest.approx(-0.005)


def test_exponent_without_decimal_point_is_a_number():
    # PyYAML (YAML 1.1) reads 1e-2 as a string; users write it anyway
    import yaml

    s = parse_scenario(yaml.safe_load("balls: [{start: [0, 0], goal: [0.1, 0]}]\n"
                                      "obstacles: [{circle: {center: [0.05, 0.1], radius: 1e-2}}]\n"))
    assert s.obstacles[0].radius == 0.01


def test_song_scenario_points_to_magman_play():
    with pytest.raises(ScenarioError, match=r"xylophone_mary.yaml: (xylophone|song): this section is for `magman play`"):
        load_scenario("scenarios/xylophone_mary.yaml")
