"""Replanning in the closed loop recovers a held ball (nominal and realistic plant) and a
pushed one (nominal and realistic plant: the pair the push sends towards each other
brakes at once, then is planned from rest); `magman run` replans as `magman live` does.
(The replanning package's parts are tested beside it, in tests/planning/replan/.)"""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from magman_drake.cli import main
from magman_drake.model.platform import Platform
from magman_drake.scenario import load_scenario

HOLD = "scenarios/hold_crossing.yaml"


def _sim(tmp_path, scenario, system):
    out = tmp_path / "metrics.json"
    assert main(["sim", scenario, "--system", system, "--metrics", str(out)]) == 0
    return json.loads(out.read_text())


def _open_loop(tmp_path, system="systems/simulation.yaml"):
    """``system`` with replanning switched off, as a user does it: a file on top of it with
    ``replan: {enabled: false}``."""
    path = tmp_path / "open_loop.yaml"
    path.write_text(f"base: {Path(system).resolve()}\nreplan:\n  enabled: false\n")
    return str(path)


def test_without_replanning_the_held_ball_is_run_into(tmp_path):
    without = _sim(tmp_path, HOLD, _open_loop(tmp_path))
    # the balls touch: the physics records the contact (they bounce, they do not pass through)
    assert without["collision"] and without["ball_contacts"] >= 1
    assert without["ball_contact_pairs"] == [[0, 1]]
    assert min(c["min_distance_m"] for c in without["ball_contact_list"]) > 0.019


def test_with_replanning_the_held_ball_is_avoided_and_the_goals_reached(tmp_path):
    with_replan = _sim(tmp_path, HOLD, "systems/simulation.yaml")  # replanning is the default
    assert with_replan["min_separation_m"] >= 0.020 and with_replan["ball_contacts"] == 0
    assert with_replan["final_error_m"] < 0.002


PUSH = "scenarios/push_three_balls.yaml"


def test_without_replanning_the_ball_behind_the_pushed_one_runs_into_it(tmp_path):
    without = _sim(tmp_path, PUSH, _open_loop(tmp_path))
    assert without["collision"] and without["ball_contacts"] >= 1
    assert without["min_separation_m"] > 0.019  # no longer 12.9 mm: the balls bounce off each other


def test_with_replanning_the_ball_behind_brakes_and_the_goals_are_reached(tmp_path):
    with_replan = _sim(tmp_path, PUSH, "systems/simulation.yaml")
    assert with_replan["min_separation_m"] >= 0.020 and with_replan["ball_contacts"] == 0
    assert with_replan["final_error_m"] < 0.002


@pytest.mark.parametrize("scenario, seed, min_separation_m", [
    ("hold_crossing.yaml", 1, 0.021),
    # seed 2, the closest of seeds 0-2 (21.4 mm; before the pair braked first: 2.8 mm, a collision)
    ("push_three_balls.yaml", 2, 0.0205),
])
def test_on_the_realistic_plant_the_disturbed_balls_recover_with_replanning_only(scenario, seed, min_separation_m):
    from magman_drake.bench.replan import disturbed_run

    without = disturbed_run(scenario, "realistic.yaml", seed, replan=False)
    # the contacts fall between the 10 ms log samples (min_separation_m may stay above 20 mm): the
    # physics recorded them
    assert without["collision"] and without["ball_contacts"] >= 1
    with_replan = disturbed_run(scenario, "realistic.yaml", seed, replan=True)
    assert not with_replan["collision"] and with_replan["min_separation_m"] >= min_separation_m
    assert with_replan["final_error_m"] < 0.002


def test_magman_run_replans_on_the_emulated_platform_as_live_does(tmp_path, capsys):
    """emulated.yaml replans by default: `magman run` builds the real-time replanner (planning in a
    child process) and the held ball is planned around; the report counts the replans and the
    emulator's record of ball-ball contacts (none)."""
    report = tmp_path / "run.json"
    # in its own process, as a user runs it (inside the test process, grown by the suite before it,
    # the real-time run failed in 2 of 3 full-suite runs, its replan unused or late, and passed alone
    # every time)
    done = subprocess.run([sys.executable, "-m", "magman_drake.cli", "run", HOLD, "--system", "systems/emulated.yaml",
                           "--duration", "5", "--report", str(report)], capture_output=True, text=True, timeout=300)
    out = done.stdout + done.stderr
    assert done.returncode == 0, out
    r = json.loads(report.read_text())
    assert r["replans"] >= 1 and r["replans_used"] >= 1, out
    assert r["ball_contacts"] == 0 and r["ball_contact_list"] == []
    assert r["final_error_m"] < 0.002


def test_magman_run_says_when_replanning_is_off(tmp_path, capsys):
    from magman_drake.cli.commands import realtime_replanner
    from magman_drake.config import load_system_config, without_replanning

    config = without_replanning(load_system_config("systems/emulated.yaml"))
    scen = load_scenario(HOLD)
    assert realtime_replanner(scen, config, Platform(config.platform), "x.yaml") is None
    assert "replanning off (x.yaml: replan.enabled false)" in capsys.readouterr().err


def test_the_folded_replan_files_are_named_where_they_went(capsys):
    assert main(["sim", HOLD, "--system", "systems/simulation_replan.yaml"]) == 2
    err = capsys.readouterr().err
    assert "simulation_replan.yaml: no such system config: it was folded into systems/simulation.yaml" in err


def test_a_config_on_top_of_the_defaults_with_the_mpc_tracker_is_told_to_switch_replanning_off(tmp_path, capsys):
    path = tmp_path / "mpc.yaml"
    path.write_text(f"base: {Path('systems/simulation.yaml').resolve()}\ntracker: {{kind: mpc}}\n")
    assert main(["sim", HOLD, "--system", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{path}: tracker.kind: the mpc tracker follows one plan" in err and "set replan.enabled false" in err
    path.write_text(path.read_text() + "replan: {enabled: false}\n")
    from magman_drake.config import load_system_config

    assert load_system_config(str(path)).tracker.kind == "mpc"
