"""``magman plan`` and ``magman sim`` on the platforms planned in their force set (DEPMan, AcouMan).

A scenario whose ``platform:`` is ``!DepMan`` or ``!AcouMan`` takes this path: its system config
(``systems/depman.yaml`` / ``acouman.yaml`` unless ``--system`` names another of the same
platform), the force-set planner (planning.force_set: the transcription in the force disc, then
each knot's inputs allocated and the plan rolled out with their exact forces), the independent
plan check (planning.force_set_verify), and the closed loop of force_set_loop, with the same
outputs as MagMan's commands: ``--out``/``--trajectory`` plan files, ``--plots``, ``--html``,
``--log``, ``--metrics``.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from magman_drake.cli.common import DEFAULT_SYSTEM, UserError, say
from magman_drake.cli.outputs import write_log
from magman_drake.cli.planning_process import run_planning


def force_set_scenario(path: str):
    """The scenario at ``path`` if it names DEPMan or AcouMan, else None (ScenarioError: one line)."""
    from magman_drake.scenario import load_scenario

    scenario = load_scenario(path)
    return scenario if scenario.platform_variant is not None else None


def load_force_set(args, scenario):
    """(system config, its path, the ForceSetPlatform) for a DEPMan or AcouMan ``scenario``: the
    platform's bundled system unless ``--system`` names one, the scenario's platform fields over
    the system's."""
    from magman_drake.config import load_force_set_system_config, resolve_system_path
    from magman_drake.model.platform_variants import default_system, force_set_platform, platform_name
    from magman_drake.scenario import check_scenario_period

    variant = scenario.platform_variant
    given = getattr(args, "system", DEFAULT_SYSTEM)
    system_path = resolve_system_path(default_system(variant) if given == DEFAULT_SYSTEM else given)
    config = load_force_set_system_config(system_path)
    if type(config.platform) is not type(variant):
        raise UserError(f"{system_path}: platform: !{type(config.platform).yaml_tag}, but {scenario.path} is on "
                        f"{platform_name(variant)} (its system: systems/{default_system(variant)})")
    params = dataclasses.replace(config.platform, **scenario.platform_overrides)
    try:
        platform = force_set_platform(params)
    except (ValueError, ArithmeticError) as e:
        raise UserError(f"{scenario.path}: platform: {e} (with {system_path}'s platform)") from None
    check_scenario_period(scenario, config.period_s(), system_path)
    return config, system_path, platform


def plan_force_set_scenario(scenario, platform, interruptible: bool = True):
    """The verified plan of ``scenario`` (Trajectory with its inputs and report); PlanningError
    (one line) when the planner or the independent check refuses it."""
    from magman_drake.planning.force_set import plan_force_set
    from magman_drake.planning.force_set_task import ForceSetTask, ForceSetTaskError, length_text
    from magman_drake.planning.report import ForceSetInfeasible, PlanningError

    plan = scenario.plan
    if plan.horizon is None:
        raise UserError(f"{scenario.file_of('plan.horizon')}: plan.horizon: min: minimum time is MagMan's "
                        f"(thesis Algorithm 2); {platform.name} plans a fixed horizon")
    try:
        task = ForceSetTask.from_scenario(scenario, platform)
    except ForceSetTaskError as e:
        raise UserError(f"{scenario.path}: {e}") from None
    say(f"planning {scenario.name} on {platform.name}: {scenario.num_balls} object(s), horizon {plan.horizon:g} s, "
        f"cost force, init {plan.init}")

    try:
        traj = run_planning(lambda: plan_force_set(task), interruptible)
    except ForceSetInfeasible as e:  # too fast for the force disc: the horizon is the field to change
        raise ForceSetInfeasible(f"{scenario.file_of('plan.horizon')}: plan.horizon: {e}", e.report) from None
    except PlanningError as e:  # the planner names the platform; the user needs the file
        raise type(e)(f"{scenario.path}: {e}", getattr(e, "report", None)) from None
    rep, check = traj.report, traj.report["check"]   # plan_force_set refuses a plan that fails its check
    say(f"planned: T = {traj.duration:.3f} s, {rep.get('iterations')} iterations, "
        f"{rep.get('total_wall_time_s', float('nan')):.2f} s, cost {rep.get('cost', float('nan')):.6g} N^2")
    say(f"  independent check passed: dynamics residual {check['dynamics_residual_m']:.2g} m, forces within "
        f"{check['force_model_relative_error']:.2g} (relative) of the model's force of the stored inputs, final "
        f"error {length_text(platform, max(check['final_position_error_m']))} (tolerance "
        f"{length_text(platform, check['goal_tolerance_m'])})")
    return traj


def _replay(meshcat, platform, path):
    from magman_drake.force_set_visualization import write_replay_html

    write_replay_html(meshcat, path, platform)
    say(f"wrote HTML replay {path}")


def cmd_plan(args, scenario) -> int:
    config, system_path, platform = load_force_set(args, scenario)
    traj = plan_force_set_scenario(scenario, platform)
    traj.save(args.out)
    say(f"wrote {args.out}")
    if args.plots:
        from magman_drake.analysis.force_set_plots import plot_force_set_plan

        os.makedirs(args.plots, exist_ok=True)
        files = plot_force_set_plan(traj, platform, scenario.obstacles, args.plots)
        say(f"wrote {len(files)} plots to {args.plots}/")
    if args.html:
        from magman_drake.force_set_visualization import draw_force_set_scene
        from magman_drake.visualization import make_meshcat

        meshcat = make_meshcat()
        draw_force_set_scene(meshcat, platform, traj, scenario.obstacles,
                             inputs=None if traj.inputs is None else traj.inputs[0])
        _replay(meshcat, platform, args.html)
    return 0


def _reference(args, scenario, platform, period_s):
    """The trajectory to track: --trajectory, the straight minimum-jerk line, or the plan."""
    from magman_drake.trajectory import Trajectory, minimum_jerk_rollout

    if getattr(args, "trajectory", None):
        traj = Trajectory.load(args.trajectory)
        if traj.num_balls != scenario.num_balls:
            raise UserError(f"{args.trajectory}: x: has {traj.num_balls} objects, {scenario.path} has "
                            f"{scenario.num_balls}")
        w = platform.dynamics.state_width
        if traj.state_width != w:
            raise UserError(f"{args.trajectory}: x: {traj.state_width} entries per object; {platform.name}'s states "
                            f"are {'[x, y]' if w == 2 else '[x, xd, y, yd]'}")
        return traj, False
    if getattr(args, "reference", "plan") == "straight":
        starts = np.array([b.start for b in scenario.balls])
        goals = np.array([b.goal for b in scenario.balls])
        return minimum_jerk_rollout(platform.dynamics, starts, goals, scenario.plan.horizon or 1.0, period_s), False
    return plan_force_set_scenario(scenario, platform), True


def cmd_sim(args, scenario) -> int:
    from magman_drake.analysis.metrics import allocation_timing, tracking_metrics
    from magman_drake.force_set_loop import ForceSetLoopConfig, build_force_set_loop, run_force_set_loop

    config, system_path, platform = load_force_set(args, scenario)
    if scenario.disturbances:
        raise UserError(f"{scenario.file_of('disturbances')}: disturbances: pushes and holds are MagMan's "
                        f"(its simulated physics); {platform.name}'s plant has none")
    traj, planned = _reference(args, scenario, platform, config.period_s())
    duration = args.duration or max(scenario.duration or 0.0, traj.duration + 0.5)
    meshcat = None
    if args.html:
        from magman_drake.visualization import make_meshcat

        meshcat = make_meshcat()
    loop = build_force_set_loop(platform, traj, ForceSetLoopConfig.from_system(config), meshcat=meshcat,
                                obstacles=scenario.obstacles)
    say(f"simulating {duration:.2f} s of {scenario.name} on {platform.name} with {system_path}")
    try:
        log = run_force_set_loop(loop, duration, progress=say if args.verbose else None)
    except KeyboardInterrupt:
        if loop.last_log is not None and args.log:
            write_log(args.log, loop.last_log)
        raise
    say(f"simulated {duration:.2f} s in {float(log['wall_time_s']):.2f} s wall")
    if args.log:
        write_log(args.log, log)
    metrics = {**tracking_metrics(log, traj, platform, scenario.obstacles),
               **allocation_timing(log, loop.period_s), "platform": platform.name}
    scale, unit = platform.display_unit
    say(f"tracking: RMS error {metrics['rms_error_m'] / scale:.3g} {unit}, max {metrics['max_error_m'] / scale:.3g} "
        f"{unit}, final error {metrics['final_error_m'] / scale:.3g} {unit}; allocation "
        f"{1e3 * metrics['allocation_time_median_s']:.1f} ms median, {1e3 * metrics['allocation_time_p95_s']:.1f} ms "
        f"p95 per {1e3 * loop.period_s:.0f} ms period, {metrics['allocation_failures']} tick(s) short of the force")
    if np.isfinite(metrics["min_separation_m"]):
        say(f"          min separation {metrics['min_separation_m'] / scale:.4g} {unit} (the plan keeps "
            f"{platform.min_separation_m / scale:.4g} {unit} + margin)")
    for e in metrics["left_plate"]:
        say(f"          LEFT THE WORKSPACE: object {e['ball']} at {e['time_s']:.2f} s")
    if metrics["collision"]:
        say("          FAULT: objects touched each other or an obstacle")
    if np.isfinite(metrics["min_clearance_m"]):
        say(f"          min obstacle clearance {metrics['min_clearance_m'] / scale:.4g} {unit}")
    if meshcat is not None:
        _replay(meshcat, platform, args.html)
    if args.plots:
        from magman_drake.analysis.force_set_plots import plot_force_set_plan, plot_force_set_tracking

        os.makedirs(args.plots, exist_ok=True)
        files = plot_force_set_tracking(log, platform, args.plots)
        if planned or traj.inputs is not None:
            files += plot_force_set_plan(traj, platform, scenario.obstacles, args.plots)
        say(f"wrote {len(files)} plots to {args.plots}/")
    if args.metrics:
        from magman_drake.atomic import write_json

        write_json(args.metrics, metrics)
    return 0
