"""Replanning benchmark: time from a trigger to a verified new plan, for 1, 4 and 8 balls.

For each case the scenario is planned once; then at several times along that plan one
ball is displaced (a push: 6 mm sideways, 40 mm/s) and the replanner plans from the
pushed state to the goals (:func:`~magman_drake.planning.replan.verified_plan.plan_and_verify`: the
planner, then the independent check).  The wall time of each request, from the trigger
to the verified plan (for the warm ones the median of :data:`ROUNDS` plans of the same request),
is reported as median and 95th percentile over the requests with the share of
requests that gave a verified plan, and the median SCP iterations of the verified ones;
each case twice, planned cold (the scenario's ``plan.init``) and warm-started from the
rest of the plan (:func:`~magman_drake.planning.replan.warm.warm_start`; for one ball solved on
every third knot and refined exactly onto the control grid,
:mod:`~magman_drake.planning.replan.coarse`); with several balls also warm with every ball
replanned against the default, the pushed ball alone with the others keeping their plans
(:mod:`~magman_drake.planning.replan.subset`), side by side.  Targets: 1 ball under 50 ms
and 8 balls under 500 ms at p95.

Cases: ``simple`` (1 ball, no obstacle), ``four_balls_current`` (4 balls, current cost, a
central obstacle), ``thesis_eight_balls`` (8 balls, the thesis's swap).

Recovery rows (:func:`recovery_rows`): the disturbance scenarios (``hold_crossing``,
``push_three_balls``) run in the closed loop on the nominal plant and on the realistic one
(seeds 0-2) of ``systems/simulation.yaml`` and ``realistic.yaml``, with replanning switched off
explicitly (the thesis's open loop; the case says "without replanning") and with the files' own
``replan:`` section (on by default; "with replanning"): the share of runs that end at the
goals (final error under 2 mm) with no collision (no ball-ball contact in the physics either),
and the smallest distance between two ball centres over the runs [mm] (under 20 mm the balls
touch; with ball-ball contact in the physics they bounce off instead of passing through).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from magman_drake.analysis.metrics import tracking_metrics
from magman_drake.config import ReplanConfig, load_system_config, without_replanning
from magman_drake.controller import make_controller
from magman_drake.diagram import assemble_closed_loop, run_closed_loop, scenario_platform
from magman_drake.model.platform import Platform
from magman_drake.planning import planner
from magman_drake.planning.replan import Replanner
from magman_drake.scenario import load_scenario
from magman_drake.station import make_station

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = ROOT / "scenarios"
RECOVERY_SCENARIOS = ("hold_crossing.yaml", "push_three_balls.yaml")
RECOVERY_PLANTS = (("nominal", "simulation", (0,)), ("realistic", "realistic", (0, 1, 2)))
RECOVERY_FINAL_M = 0.002
CASES = (("1 ball", "simple.yaml"), ("4 balls", "four_balls_current.yaml"), ("8 balls", "thesis_eight_balls.yaml"))
PERIOD_S = 0.01
PUSH_M, PUSH_MPS = 0.006, 0.04
ROUNDS = 3   # each warm request timed this often, its median counted: the VM's 40-100 ms freezes
             # every few seconds otherwise set the p95 of 8 one-ball requests (~50 ms each)


def _requests(trajectory, n: int, rng):
    """n (time [s], pushed states (M, 4), pushed ball) spread over the first 70 % of the plan."""
    out = []
    for t in np.linspace(0.1, 0.7, n) * trajectory.duration:
        t = round(t / PERIOD_S) * PERIOD_S
        state = trajectory.reference_at(t)[0].copy()
        b = int(rng.integers(trajectory.num_balls))
        angle = rng.uniform(0, 2 * np.pi)
        state[b, 0] += PUSH_M * np.cos(angle)
        state[b, 2] += PUSH_M * np.sin(angle)
        state[b, 1] += PUSH_MPS * np.cos(angle)
        state[b, 3] += PUSH_MPS * np.sin(angle)
        out.append((t, state, b))
    return out


def case_rows(label: str, file: str, repeats: int, rounds: int = ROUNDS) -> list[dict]:
    """The rows of one case: cold and warm-started replans of the same requests, and with
    several balls the warm replans of every ball against those of the pushed ball alone (the
    default, :mod:`~magman_drake.planning.replan.subset`; ``pushed_alone`` the share of
    requests that took that path); ``cost_p50`` the median cost of the verified plans.  Each
    warm request is planned ``rounds`` times (the same plan) and counts with its median time
    (``trigger_to_verified_p95_every_round``: the p95 over every round's time instead)."""
    scen = load_scenario(SCENARIOS / file)
    platform = Platform(scen.platform_params())
    first = planner.plan(scen, platform, period_s=PERIOD_S).trajectory
    out = []
    modes = [("cold", False, False), ("warm", True, False)]
    if scen.num_balls > 1:
        modes = [("cold", False, False), ("warm, every ball", True, False), ("warm", True, True)]
    for mode, warm, subset in modes:
        rp = Replanner(scen, platform, PERIOD_S, ReplanConfig(enabled=True, pushed_alone=subset), blocking=True,
                       warm=warm)
        times, every, iters, costs, alone, ok = [], [], [], [], 0, 0
        for t, state, b in _requests(first, repeats, np.random.default_rng(7)):
            spent = []
            for _ in range(rounds if warm else 1):
                rec = rp.request(t, state, first, f"ball {b} pushed")
                t0 = time.perf_counter()
                new = rp.poll(rec.start_s)
                spent.append(time.perf_counter() - t0 if np.isnan(rec.wall_time_s) else rec.wall_time_s)
            times.append(float(np.median(spent)))
            every += spent
            if new is not None:
                ok += 1
                iters.append(new.report.get("iterations", np.nan))
                costs.append(new.report.get("cost", np.nan))
                alone += bool(rec.replanned)
        rp.close()
        ms = np.array(times) * 1e3
        case = f"replan/{label} {mode} ({scen.name})"
        out += [{"case": case, "metric": "trigger_to_verified_p50", "value": float(np.median(ms)), "unit": "ms"},
                {"case": case, "metric": "trigger_to_verified_p95", "value": float(np.percentile(ms, 95)),
                 "unit": "ms"},
                {"case": case, "metric": "trigger_to_verified_p95_every_round",
                 "value": float(np.percentile(np.array(every) * 1e3, 95)), "unit": "ms"},
                {"case": case, "metric": "verified", "value": ok / len(times), "unit": "share"},
                {"case": case, "metric": "scp_iterations_p50", "value": float(np.median(iters)) if iters else np.nan,
                 "unit": ""},
                {"case": case, "metric": "cost_p50", "value": float(np.median(costs)) if costs else np.nan,
                 "unit": "plan cost"},
                {"case": case, "metric": "requests", "value": len(times), "unit": ""}]
        if subset:
            out.append({"case": case, "metric": "pushed_alone", "value": alone / len(times), "unit": "share"})
    return out


def disturbed_run(scenario_file: str, system_file: str, seed: int, replan: bool | None = None) -> dict:
    """One closed-loop run of a scenario with its disturbances (as ``magman sim`` runs it),
    the plant's and sensor's seeds set to ``seed``; the tracking metrics.  ``replan``: False
    switches the file's replanning off (config.without_replanning), True requires it on, None
    takes the file as it is."""
    import dataclasses


    path = str(ROOT / "systems" / system_file)
    config = load_system_config(path)
    if replan is False:
        config = without_replanning(config)
    elif replan and not config.replan.enabled:
        raise ValueError(f"{path}: replan.enabled is false; a run with replanning needs it on")
    config = dataclasses.replace(config, plant=dataclasses.replace(config.plant, seed=seed),
                                 sensor=dataclasses.replace(config.sensor, seed=seed),
                                 visualization=dataclasses.replace(config.visualization, meshcat=False))
    scen = load_scenario(SCENARIOS / scenario_file)
    platform = scenario_platform(config, scen.platform_overrides)
    traj = planner.plan(scen, platform, period_s=config.control_period_s).trajectory
    rp = None
    if config.replan.enabled:
        rp = Replanner(scen, platform, config.control_period_s, config.replan, blocking=True)
    station = make_station(config, platform, traj.x[0], config_path=path, disturbances=scen.disturbances)
    loop = assemble_closed_loop(config, platform, traj, station, make_controller(config, platform, traj, replanner=rp),
                                meshcat=None)
    try:
        log = run_closed_loop(loop, max(scen.duration or 0.0, traj.duration + 0.5))
    finally:
        if rp is not None:
            rp.close()
    return tracking_metrics(log, traj, platform, scen.obstacles, contacts=loop.ball_contacts())


def recovery_rows() -> list[dict]:
    """Per disturbance scenario and plant, without and with replanning: the share of runs
    ending at the goals with no collision, and the smallest centre distance [mm]."""
    out = []
    for file in RECOVERY_SCENARIOS:
        for plant, system, seeds in RECOVERY_PLANTS:
            for mode, replan in (("without", False), ("with", True)):
                runs = [disturbed_run(file, f"{system}.yaml", s, replan=replan) for s in seeds]
                ok = [not m["collision"] and m["final_error_m"] < RECOVERY_FINAL_M for m in runs]
                case = f"replan/recovery {file[:-5]} {plant} {mode} replanning"
                out += [{"case": case, "metric": "success", "value": sum(ok) / len(ok),
                         "unit": f"share of {len(ok)} seeds"},
                        {"case": case, "metric": "min_separation_worst",
                         "value": min(m["min_separation_m"] for m in runs) * 1e3, "unit": "mm"},
                        {"case": case, "metric": "final_error_worst",
                         "value": max(m["final_error_m"] for m in runs) * 1e3, "unit": "mm"}]
    return out


def rows(quick: bool = False) -> list[dict]:
    """Rows per case; ``quick``: 3 requests and the 1- and 4-ball cases only; then the
    recovery rows (the same in both)."""
    out = []
    for label, file in CASES[:2] if quick else CASES:
        out += case_rows(label, file, 3 if quick else 8)
    return out + recovery_rows()
