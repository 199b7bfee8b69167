"""Validation before work: ranges and cross-field checks of scenarios and system configs, the fuzz corpus.

The generated corpus (tests/fuzz_inputs.py) goes through the real loaders in-process (fast); a
sample of it, and the cross-field and interrupt cases, through the real ``magman`` command.
``python tests/fuzz_inputs.py`` runs the whole corpus through the command.
"""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fuzz_inputs import (GOOD_SCENARIO, bad_configs, bad_scenarios, run_command,  # noqa: E402
                         verdict)

from magman_drake.config import ConfigError, load_any_system_config, load_system_config  # noqa: E402
from magman_drake.scenario import ScenarioError, load_scenario  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = bad_scenarios()
CONFIGS = bad_configs()


def test_corpus_size():
    assert len(SCENARIOS) >= 200 and len(CONFIGS) >= 40


def _one_line(text, path):
    assert "\n" not in text and text.startswith(f"{path}: "), text


def test_every_bad_scenario_is_one_line_from_the_loader(tmp_path):
    for i, (cid, data) in enumerate(SCENARIOS):
        f = tmp_path / f"s{i}.yaml"
        f.write_bytes(data)
        try:
            load_scenario(f)
        except ScenarioError as e:
            _one_line(str(e), f)
        else:
            pytest.fail(f"accepted: {cid}")


def test_every_bad_config_is_one_line_from_the_loader(tmp_path):
    for i, (cid, data) in enumerate(CONFIGS):
        f = tmp_path / f"c{i}.yaml"
        f.write_bytes(data)
        try:
            load_system_config(str(f))
        except ConfigError as e:
            _one_line(str(e), f)
        else:
            pytest.fail(f"accepted: {cid}")


def _scenario(tmp_path, name="s.yaml", **changes):
    doc = yaml.safe_load(yaml.safe_dump(GOOD_SCENARIO))
    for k, v in changes.items():
        if k in ("horizon", "seed", "rrt_iterations", "rrt_time_limit_s", "solver_options", "solver"):
            doc["plan"][k] = v
        else:
            doc[k] = v
    f = tmp_path / name
    f.write_text(yaml.safe_dump(doc))
    return f


@pytest.mark.parametrize("changes, field, text", [
    ({"horizon": 1e9}, "plan.horizon", "must be in [0.05, 60]"),
    ({"horizon": 0.004}, "plan.horizon", "control periods of 10 ms"),
    ({"seed": 2 ** 32}, "plan.seed", "32-bit"),
    ({"seed": -1}, "plan.seed", "0..4294967294"),
    ({"rrt_iterations": 10 ** 12}, "plan.rrt_iterations", "1..1000000"),
    ({"rrt_time_limit_s": 1e6}, "plan.rrt_time_limit_s", "<= 86400"),
    ({"duration": 1e9}, "duration", "[0.01, 600]"),
    ({"obstacles": {"circle": {"center": [0.1, 0.1], "radius": 0.01}}}, "obstacles", "expected a list"),
    ({"obstacles": 5}, "obstacles", "expected a list"),
    ({"solver_options": {"bogus": 1}}, "plan.solver_options.bogus", "unknown key"),
    ({"solver": "ipopt", "solver_options": {"tol": [1, 2]}}, "plan.solver_options.tol", "expected a number"),
    ({"platform": {"ball_density_kg_m3": 0}}, "platform.ball_density_kg_m3", "must be in"),
    ({"platform": {"current_max_a": -1}}, "platform.current_max_a", "must be in"),
])
def test_scenario_ranges(tmp_path, changes, field, text):
    f = _scenario(tmp_path, **changes)
    with pytest.raises(ScenarioError) as e:
        load_scenario(f)
    assert str(e.value).startswith(f"{f}: {field}: ") and text in str(e.value), str(e.value)


def test_edges_that_are_accepted(tmp_path):
    sc = load_scenario(_scenario(tmp_path, seed=2 ** 32 - 2, horizon=60, rrt_iterations=10 ** 6,
                                 solver_options={"multires": False, "fine_solve": "full", "max_iterations": 50,
                                                 "clarabel_settings": {"max_iter": 200}}))
    assert sc.plan.seed == 2 ** 32 - 2 and sc.plan.horizon == 60.0
    assert load_scenario(_scenario(tmp_path, "t.yaml", horizon=0.05)).plan.horizon == 0.05
    assert load_scenario(_scenario(tmp_path, "u.yaml", solver="ipopt",
                                   solver_options={"max_iter": 10, "linear_solver": "mumps"})).plan.solver == "ipopt"


def test_bundled_files_pass():
    for f in sorted((ROOT / "scenarios").glob("*.yaml")):
        load_scenario(f, extra_keys={"xylophone", "song"})
    kinds = {}
    for f in sorted((ROOT / "systems").glob("*.yaml")):
        kinds[f.name] = type(load_any_system_config(str(f))).__name__
    assert kinds["depman.yaml"] == kinds["acouman.yaml"] == "ForceSetSystemConfig"
    assert kinds["simulation.yaml"] == kinds["hardware.yaml"] == "SystemConfig"


def test_bundled_xylophone_scenarios_load_their_sections():
    from magman_drake.demos.xylophone import load_song_scenario

    files = sorted((ROOT / "scenarios").glob("xylophone_*.yaml"))
    assert files
    for f in files:
        _, inst, song = load_song_scenario(str(f))
        assert inst.bars and song.notes


@pytest.mark.parametrize("text, field", [
    ("control_period_s: .nan\n", "control_period_s: must be a finite number"),
    ("control_period_s: .inf\n", "control_period_s: must be a finite number"),
    ("control_period_s: 10.0\n", "control_period_s: must be in [0.001, 0.1]"),
    ("tracker: {r: [0, 0]}\n", "tracker.r[0]: must be in (0, 1e+06]"),
    ("tracker: {q: [-1, 3, 2, 3]}\n", "tracker.q[0]"),
    ("estimator: {time_constant_s: 0}\n", "estimator.time_constant_s"),
    ("sensor: {noise_std_m: -0.001}\n", "sensor.noise_std_m"),
    ("sensor: {drop_probability: 1.0}\n", "sensor.drop_probability: must be in [0, 1)"),
    ("allocator: {neighbourhood_radius_m: -0.06}\n", "allocator.neighbourhood_radius_m"),
    ("allocator: {regularization: -1.0e-6}\n", "allocator.regularization"),
    ("platform: {coil_rows: 0}\n", "platform.coil_rows: must be in 1..64"),
    ("platform: {current_max_a: -1}\n", "platform.current_max_a"),
    ("plant: {current_lag_s: -0.01}\n", "plant.current_lag_s"),
    ("kind: simulation\nkind: emulated\n", "duplicate key 'kind'"),
])
def test_config_ranges(tmp_path, text, field):
    f = tmp_path / "c.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_system_config(str(f))
    assert str(e.value).startswith(f"{f}: ") and field in str(e.value), str(e.value)


# ---- the real command ------------------------------------------------------------------

def _real(tmp_path, args):
    rc, out, err = run_command(args, timeout=60)
    assert verdict(rc, err) == "ok", (rc, err)
    return err.strip().splitlines()[-1]


def test_sample_of_the_corpus_through_the_real_command(tmp_path):
    texts = [s for s in SCENARIOS if s[0].startswith("text:")]
    picks = [SCENARIOS[0], texts[0], texts[4]]  # horizon 1e9, a binary file, 5000-deep nesting
    picks += [s for s in SCENARIOS if s[0] == "obstacles=5"]
    for i, (cid, data) in enumerate(picks):
        f = tmp_path / f"s{i}.yaml"
        f.write_bytes(data)
        line = _real(tmp_path, ["plan", str(f), "--out", str(tmp_path / f"o{i}.npz")])
        assert line.startswith(f"magman: error: {f}: "), (cid, line)
    picks = [c for c in CONFIGS if c[0] in ("control_period_s=inf", "tracker.r=[0, 0]")]
    assert len(picks) == 2
    for i, (cid, data) in enumerate(picks):
        f = tmp_path / f"c{i}.yaml"
        f.write_bytes(data)
        line = _real(tmp_path, ["sim", "scenarios/simple.yaml", "--system", str(f)])
        assert line.startswith(f"magman: error: {f}: "), (cid, line)


def test_config_error_before_planning_and_cross_field_horizon(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("control_period_s: 0.05\n")
    sc = _scenario(tmp_path, horizon=0.1)
    rc, _, err = run_command(["plan", str(sc), "--out", str(tmp_path / "o.npz"), "--system", str(cfg)])
    assert rc == 2 and "planning" not in err
    assert err.strip() == (f"magman: error: {sc}: plan.horizon: 0.1 s is 2 control periods of 0.05 s ({cfg}); "
                           "need >= 5")
    bad = tmp_path / "bad.yaml"
    bad.write_text("tracker: {q: [-1, 3, 2, 3]}\n")
    rc, _, err = run_command(["sim", "scenarios/simple.yaml", "--system", str(bad)])
    assert rc == 2 and "planning" not in err and err.strip().startswith(f"magman: error: {bad}: tracker.q[0]")
    rc, _, err = run_command(["sim", "scenarios/simple.yaml", "--duration", "1e9"])
    assert rc == 2 and err.strip().startswith("magman: error: --duration: must be in [0.01, 600]")


def test_planner_error_names_the_file(tmp_path):
    doc = yaml.safe_load(yaml.safe_dump(GOOD_SCENARIO))
    doc["name"] = "a-name-not-a-file"
    doc["plan"]["horizon"] = 0.06  # too short for 87.5 mm: the planner fails
    f = tmp_path / "short.yaml"
    f.write_text(yaml.safe_dump(doc))
    rc, _, err = run_command(["plan", str(f), "--out", str(tmp_path / "o.npz")])
    assert rc == 2 and "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith(f"magman: error: {f}: "), err


SLOW = {"balls": [{"start": [0.0, 0.0], "goal": [0.175, 0.175]}, {"start": [0.175, 0.175], "goal": [0.0, 0.0]},
                  {"start": [0.0, 0.175], "goal": [0.175, 0.0]}, {"start": [0.175, 0.0], "goal": [0.0, 0.175]}],
        "plan": {"horizon": 3.0, "cost": "current", "solver_options": {"fine_solve": "full"}}}


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_stops_planning_within_a_second(tmp_path, sig):
    f = tmp_path / "slow.yaml"
    f.write_text(yaml.safe_dump(SLOW))
    out = tmp_path / "o.npz"
    exe = Path(sys.executable).parent / "magman"
    p = subprocess.Popen([str(exe), "plan", str(f), "--out", str(out)], stderr=subprocess.PIPE, text=True,
                         cwd=ROOT, env=os.environ.copy())
    lines = []
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # wait until the solver phase (past RRT*) has started
        line = p.stderr.readline()
        lines.append(line)
        if "coarse phase" in line or "solving:" in line or not line:
            break
    assert any("coarse phase" in ln or "solving:" in ln for ln in lines), lines
    time.sleep(1.0)  # inside a QP by now
    t0 = time.monotonic()
    p.send_signal(sig)
    try:
        rest = p.communicate(timeout=10)[1]
    finally:
        p.kill()
    elapsed = time.monotonic() - t0
    assert elapsed < 1.5, elapsed
    assert p.returncode == 128 + sig
    assert "Traceback" not in rest
    want = "magman: interrupted while planning" + ("" if sig == signal.SIGINT else " (SIGTERM)")
    assert rest.strip().splitlines()[-1] == want
    assert not out.exists()
