"""The magman subcommands: sim, plan, run, maps, bench, identify, play, study, calibrate."""

from __future__ import annotations

import json
import os

import numpy as np  # noqa: E402

from magman_drake.cli import force_set
from magman_drake.cli.common import EXIT_LEFT_PLATE, UserError, say
from magman_drake.cli.outputs import contact_lines, cover, finish_outputs, meshcat_for, write_log
from magman_drake.cli.planning_process import plan_scenario


def _load(scenario_path: str, system_path: str):
    from magman_drake.config import load_system_config, resolve_system_path
    from magman_drake.diagram import scenario_platform
    from magman_drake.model.platform import check_grid_within_plate
    from magman_drake.scenario import check_scenario_period, load_scenario

    system_path = resolve_system_path(system_path)
    config = load_system_config(system_path)  # the system config first: its errors before any work
    scenario = load_scenario(scenario_path)
    if scenario.platform_variant is not None:
        from magman_drake.model.platform_variants import platform_name

        raise UserError(f"{scenario.path}: platform: {platform_name(scenario.platform_variant)} is planned and "
                        "simulated (`magman plan`, `magman sim`); hardware, live and xylophone runs are MagMan's")
    check_scenario_period(scenario, config.control_period_s, system_path)
    try:
        platform = scenario_platform(config, scenario.platform_overrides)
        check_grid_within_plate(platform)
    except (ValueError, ArithmeticError) as e:
        raise UserError(f"{scenario.path}: platform: {e} (with {system_path}'s platform)") from None
    return scenario, config, system_path, platform


DURATION_RANGE_S = (0.01, 600.0)


def check_duration(args) -> None:
    """--duration in DURATION_RANGE_S (simulated or real-time seconds)."""
    import math

    d = getattr(args, "duration", None)
    if d is None:
        return
    lo, hi = DURATION_RANGE_S
    if not math.isfinite(d) or not lo <= d <= hi:
        raise UserError(f"--duration: must be in [{lo:g}, {hi:g}] s, got {d!r}")


def _check_disturbance_times(args, scenario, duration_s: float, plan_s: float | None = None) -> None:
    """Every push and hold of the scenario starts within the run of ``duration_s`` [s] (one after it
    would be dropped without a word); ``plan_s``: the plan's duration, when the run's default
    length comes from it."""
    from magman_drake.model.disturbances import check_within

    if not scenario.disturbances:
        return
    if getattr(args, "duration", None):
        end = f"--duration {duration_s:g} s"
    elif plan_s is not None and duration_s > (scenario.duration or 0.0):
        end = f"{duration_s:.2f} s, the plan's {plan_s:.2f} s plus 0.5 s; set duration: or --duration to run longer"
    else:
        end = f"duration: {duration_s:g} s"
    check_within(scenario.disturbances, duration_s, scenario.file_of("disturbances"), end)


START_GAP_WARN_M = 1e-3  # a --trajectory that starts this far from the scenario's start is said


def _reference(args, scenario, platform, period_s):
    """The trajectory to track: --trajectory file, the planner, or the straight minimum-jerk line."""
    from magman_drake.trajectory import Trajectory, check_on_platform, minimum_jerk

    if getattr(args, "trajectory", None):
        traj = Trajectory.load(args.trajectory)  # NpzError: one line naming the file and the array
        if traj.state_width != 4:
            raise UserError(f"{args.trajectory}: x: [x, y] per object (a first-order plan, DEPMan's); MagMan's "
                            "states are [x, xd, y, yd]")
        if traj.num_balls != scenario.num_balls:
            raise UserError(f"{args.trajectory}: x: has {traj.num_balls} balls, "
                            f"{scenario.path} has {scenario.num_balls}")
        ends = np.concatenate([scenario.start_states(), scenario.goal_states()])[:, [1, 3]]
        check_on_platform(traj, platform, args.trajectory, float(np.linalg.norm(ends, axis=1).max()))
        gap = np.linalg.norm(traj.positions()[0] - scenario.start_states()[:, [0, 2]], axis=1)
        k = int(np.argmax(gap))
        if gap[k] > START_GAP_WARN_M:
            where = scenario.file_of(f"balls[{k}].start")
            say(f"warning: {args.trajectory}: x: knot 0, ball {k}: starts {gap[k] * 1e3:.1f} mm from {where}'s "
                f"balls[{k}].start; the balls start where the trajectory does")
        return traj, None
    if getattr(args, "reference", "plan") == "straight":
        horizon = scenario.plan.horizon or 1.0
        return minimum_jerk(platform, scenario.start_states(), scenario.goal_states(), horizon, period_s), None
    result = plan_scenario(scenario, platform, period_s)
    return result.trajectory, result


def _check_reach(traj, config) -> None:
    """Warn when the plan pulls with coils the allocator will not use."""
    reach = traj.coil_reach()
    radius = config.allocator.neighbourhood_radius_m
    if reach == reach and reach > radius + 1e-9:
        say(f"warning: the plan uses coils up to {reach * 1e3:.0f} mm from a ball, beyond the allocator's "
             f"neighbourhood ({radius * 1e3:.0f} mm): tracking will fall short; raise "
             "allocator.neighbourhood_radius_m or lower plan.coil_radius_m")


HOMING_SPEED_MPS = 0.05  # average speed of a homing move


HOMING_MIN_S = 0.5


def _homing(args, scenario, platform, period_s, trajectory):
    """homing(measured (M, 2)) -> a move from the measured positions to the plan's start, then the plan."""
    import dataclasses

    from magman_drake.scenario import Ball
    from magman_drake.trajectory import concatenate, knot_count, minimum_jerk

    def homing(measured):
        start = trajectory.x[0]
        dist = float(np.max(np.linalg.norm(measured - start[:, [0, 2]], axis=1)))
        say(f"homing: balls found {dist * 1e3:.1f} mm (max) from the plan's start")
        if dist < 1e-3:
            return trajectory
        horizon = (knot_count(max(HOMING_MIN_S, dist / HOMING_SPEED_MPS), period_s) - 1) * period_s
        rest = np.zeros((len(measured), 4))
        rest[:, 0], rest[:, 2] = measured[:, 0], measured[:, 1]
        if args.reference == "straight":
            move = minimum_jerk(platform, rest, start, horizon, period_s)
        else:
            balls = [Ball(start=np.array(measured[i]), goal=start[i, [0, 2]].copy(),
                          goal_velocity=start[i, [1, 3]].copy()) for i in range(len(measured))]
            plan = dataclasses.replace(scenario.plan, horizon=horizon,
                                       init="rrt_star" if scenario.obstacles else "straight")
            home = dataclasses.replace(scenario, name=f"{scenario.name} (homing)", balls=balls, plan=plan)
            move = plan_scenario(home, platform, period_s, interruptible=False).trajectory
        say(f"homing: {horizon:.2f} s move, then the plan")
        return concatenate(move, trajectory)

    return homing


def cmd_sim(args) -> int:
    from magman_drake.controller import make_controller
    from magman_drake.diagram import assemble_closed_loop, run_closed_loop
    from magman_drake.station import make_station

    other = force_set.force_set_scenario(args.scenario)
    if other is not None:
        return force_set.cmd_sim(args, other)
    scenario, config, system_path, platform = _load(args.scenario, args.system)
    if config.kind != "simulation":
        raise UserError(f"{system_path}: kind is {config.kind!r}; use `magman run` for hardware and emulated systems")
    if args.duration:  # before planning
        _check_disturbance_times(args, scenario, args.duration)
    traj, plan_result = _reference(args, scenario, platform, config.control_period_s)
    duration = args.duration or max(scenario.duration or 0.0, traj.duration + 0.5)
    _check_disturbance_times(args, scenario, duration, traj.duration)
    _check_reach(traj, config)
    meshcat = meshcat_for(args, args.wait)
    if meshcat is not None:
        from magman_drake.visualization import draw_scene

        draw_scene(meshcat, platform, scenario.obstacles, traj)
    replanner = None
    if config.replan.enabled:
        from magman_drake.planning.replan import Replanner

        replanner = Replanner(scenario, platform, config.control_period_s, config.replan, blocking=True)
    controller = make_controller(config, platform, traj, replanner=replanner)
    station = make_station(config, platform, traj.x[0], config_path=system_path, disturbances=scenario.disturbances)
    loop = assemble_closed_loop(config, platform, traj, station, controller, meshcat=meshcat)
    say(f"simulating {duration:.2f} s of {scenario.name} with {system_path}")
    try:
        log = run_closed_loop(loop, duration, progress=say if args.verbose else None)
    except KeyboardInterrupt:
        log = loop.last_log
        if log is not None and args.log:
            write_log(args.log, log)
        raise
    say(f"simulated {duration:.2f} s in {float(log['wall_time_s']):.2f} s wall "
         f"({duration / max(float(log['wall_time_s']), 1e-9):.1f}x real time)")
    tracker = loop.systems.get("tracker")
    if hasattr(tracker, "summary"):
        say(tracker.summary())
    if replanner is not None:
        replanner.close()
        for r in replanner.records:
            say(f"replan at {r.requested_s:.2f} s ({r.reason}): {r.outcome}, {1e3 * r.wall_time_s:.0f} ms, "
                f"horizon {r.horizon_s:.2f} s, margin {r.safety_margin_m * 1e3:.1f} mm")
    metrics = finish_outputs(args, loop, log, scenario, plan_result)
    if args.metrics:
        from magman_drake.atomic import write_json

        write_json(args.metrics, metrics)
    status = 0
    if metrics["left_plate"]:  # the run's figures mean nothing for a ball that fell off
        say(f"magman: {len(metrics['left_plate'])} ball(s) left the plate (ball "
            + ", ".join(f"{e['ball']} at {e['time_s']:.2f} s" for e in metrics["left_plate"]) + "): exit status 1")
        status = EXIT_LEFT_PLATE
    if args.wait and meshcat is not None:
        say(f"Meshcat at {meshcat.web_url()}; press Ctrl+C to quit")
        import time

        while True:
            time.sleep(1.0)
    return status


def cmd_live(args) -> int:
    from magman_drake.live import PAGE_HELP, LiveSession, wait_for_page
    from magman_drake.live_page import StatusPage
    from magman_drake.visualization import draw_scene, make_meshcat

    scenario, config, system_path, platform = _load(args.scenario, args.system)
    traj, _ = _reference(args, scenario, platform, config.control_period_s)
    _check_reach(traj, config)
    meshcat = make_meshcat()
    page = StatusPage(meshcat, help_text=PAGE_HELP)
    realtime = config.kind != "simulation"
    if scenario.disturbances and config.kind == "hardware":
        say(f"warning: {scenario.path}: disturbances are not applied on hardware (only simulated and emulated)")
    try:
        if realtime:  # the page before the platform opens: the coils stay off while nobody watches
            draw_scene(meshcat, platform, scenario.obstacles, traj)
            _wait_for_page(args, meshcat, page, wait_for_page, f"the {config.kind} session")
        session = LiveSession(scenario, config, platform, traj, meshcat=meshcat, config_path=system_path, page=page)
        try:
            say("choose a ball and its goal with the sliders, press 'Move goal'; 'Add obstacle' / 'Remove "
                "obstacle' at the obstacle sliders' point; 'Stop', closing the page or Ctrl+C ends the session"
                + (" (coils off)" if realtime else "") + "; what each does is said here and in the page")
            if not realtime:
                _wait_for_page(args, meshcat, page, wait_for_page, "the session")
            duration = args.duration or 600.0
            if realtime:
                pid = getattr(getattr(session.loop.hardware_session, "emulator", None), "pid", None)
                say(f"running {scenario.name} live on {system_path} ({config.kind}) for at most {duration:.2f} s "
                    "at real-time rate 1.0" + (f" (emulator pid {pid})" if pid else ""))
            else:
                say(f"session started: {scenario.name} live on {system_path} (simulation) for at most "
                    f"{duration:.2f} s")
        except BaseException:
            session.close()
            raise
        session.run(duration, say=say)
        if meshcat.GetNumActiveConnections() > 0:  # the page shows that the session has ended before its server goes
            page.wait_seen_end(2.0)
    finally:
        page.close()
    errors = session.final_errors_m()
    seen = "measured" if realtime else "true"
    say(f"final distance to the goals ({seen}): "
        + ", ".join(f"ball {k} {1e3 * e:.2f} mm" for k, e in enumerate(errors)))
    if realtime:
        return _live_end(args, session.end, session.report())
    _write_live_report(args, session.report())
    return 0


def _wait_for_page(args, meshcat, page, wait_for_page, what: str) -> None:
    """Say where the page is and (unless --no-wait) wait until a browser has it open."""
    if args.no_wait:
        page.set_state("running (it did not wait for the page)")
        say(f"open {page.url} (the Meshcat page with the session's status; plain Meshcat at {meshcat.web_url()}); "
            f"{what} starts now (--no-wait)")
        return
    page.set_state("page connected: starting...")
    say(f"open {page.url} to start {what} (the Meshcat page with the session's status; plain Meshcat at "
        f"{meshcat.web_url()})")
    wait_for_page(meshcat, say)
    say(f"page connected: {what} starts now")


def _write_live_report(args, report: dict) -> None:
    if getattr(args, "report", None):
        from magman_drake.atomic import write_text
        from magman_drake.trajectory import jsonable

        write_text(args.report, json.dumps(jsonable(report), indent=2, default=float))
        say(f"wrote {args.report}")


def _live_end(args, end, report: dict) -> int:
    """Say (and with --report write ``report``) a real-time live session's report; its exit status."""
    from magman_drake.interrupts import GUARD

    with GUARD.deferred():
        for k, v in end.report.items():
            if k != "ball_contact_list":  # in the --report file; the contact lines below say them
                say(f"  {k}: {v}")
        for line in contact_lines(end.report):
            say("  " + line)
        _write_live_report(args, report)
    if end.unexpected:
        raise end.error
    if end.error is not None and end.exit_status < 128:
        say(f"magman: error: run ended by a fault: {end.fault}")
    elif end.exit_status >= 128:
        say(f"magman: interrupted by {end.fault.removeprefix('signal ')}")
    return end.exit_status


def cmd_plan(args) -> int:
    other = force_set.force_set_scenario(args.scenario)
    if other is not None:
        return force_set.cmd_plan(args, other)
    scenario, config, system_path, platform = _load(args.scenario, args.system)
    result = plan_scenario(scenario, platform, config.control_period_s)
    result.trajectory.save(args.out)
    say(f"wrote {args.out}")
    if args.plots:
        from magman_drake.analysis import plots

        os.makedirs(args.plots, exist_ok=True)
        files = plots.plot_plan(result.trajectory, platform, scenario.obstacles, args.plots,
                                rrt_path=result.rrt_path, cover=cover(result))
        say(f"wrote {len(files)} plots to {args.plots}/")
    if args.html:
        from magman_drake.visualization import draw_scene, make_meshcat, write_html

        meshcat = make_meshcat()
        draw_scene(meshcat, platform, scenario.obstacles, result.trajectory)
        write_html(meshcat, args.html)
        say(f"wrote {args.html}")
    return 0


def cmd_maps(args) -> int:
    from magman_drake.analysis.maps import plot_force_maps
    from magman_drake.config import load_system_config, resolve_system_path
    from magman_drake.model.platform import Platform

    config = load_system_config(resolve_system_path(args.system))
    files = plot_force_maps(Platform(config.platform), args.out, resolution_m=args.resolution)
    for f in files:
        say(f"wrote {f}")
    return 0


def cmd_bench(args) -> int:
    import contextlib

    from magman_drake.atomic import atomic_path
    from magman_drake.bench import runner as bench
    from magman_drake.study.parallel import EngineError, check_request

    try:  # the tracking provider reads these (bench_tracking.engine_options)
        os.environ.update(check_request(args.workers, args.cluster))
    except EngineError as e:
        raise UserError(str(e)) from None
    failed = None
    # bench.run writes --json itself: to a temporary name here, renamed when it is complete
    with (atomic_path(args.json) if args.json else contextlib.nullcontext(None)) as tmp:
        try:
            bench.run(json_path=tmp, quick=args.quick, only=args.only)
        except bench.BenchError as e:
            raise UserError(str(e)) from None
        except bench.BenchFailed as e:  # the rows of the providers that ran are written
            failed = e
    if failed is not None:
        say(f"magman: bench: {len(failed.failed)} provider(s) failed: {', '.join(failed.failed)}")
        return 1
    return 0


def cmd_run(args) -> int:
    from magman_drake.interrupts import GUARD
    from magman_drake.realtime import open_realtime_loop, run_realtime

    scenario, config, system_path, platform = _load(args.scenario, args.system)
    if config.kind == "simulation":
        raise UserError(f"{system_path}: kind is simulation; `magman run` drives hardware or emulated systems "
                        "(use `magman sim` for simulation)")
    traj, plan_result = _reference(args, scenario, platform, config.control_period_s)
    if config.kind == "emulated" and not args.home:  # (with --home the run is longer by the homing move)
        _check_disturbance_times(args, scenario, args.duration or max(scenario.duration or 0.0, traj.duration + 0.5),
                                 traj.duration)
    _check_reach(traj, config)
    meshcat = meshcat_for(args, False)
    homing = _homing(args, scenario, platform, config.control_period_s, traj) if args.home else None
    from magman_drake.realtime import collect_before_opening

    if scenario.disturbances and config.kind == "hardware":
        say(f"warning: {scenario.path}: disturbances are not applied on hardware (only simulated and emulated)")
    replanner = realtime_replanner(scenario, config, platform, system_path)
    try:
        collect_before_opening()
        loop = open_realtime_loop(config, platform, traj, homing=homing, meshcat=meshcat, config_path=system_path,
                                  disturbances=scenario.disturbances,
                                  replanner=None if replanner is None else replanner.late_start)
    except BaseException:
        if replanner is not None:
            replanner.close()
        raise
    session = loop.hardware_session
    try:  # the port is open from here: a signal or error before the run still closes it, and says so
        if replanner is not None:
            replanner.wait_ready()  # its imports must not compete with the first seconds of the run
        traj = loop.trajectory
        if meshcat is not None:
            from magman_drake.visualization import draw_scene

            draw_scene(meshcat, platform, scenario.obstacles, traj)
        duration = args.duration or (traj.duration + 0.5 if args.home else None) \
            or max(scenario.duration or 0.0, traj.duration + 0.5)
        pid = getattr(getattr(session, "emulator", None), "pid", None)
        say(f"running {scenario.name} on {system_path} ({config.kind}) for {duration:.2f} s at real-time "
             "rate 1.0" + (f" (emulator pid {pid})" if pid else ""))
    except BaseException:
        from magman_drake.realtime import close_session

        with GUARD.deferred():
            close_session(session, say)
            if replanner is not None:
                replanner.close()
        raise
    try:
        end = run_realtime(loop, duration, say=say)  # coils off and said before it returns
    finally:
        if replanner is not None:
            replanner.close()
    with GUARD.deferred():  # a signal now must not cut the log or the report short
        _run_outputs(args, loop, end, scenario, plan_result, duration, replanner)
    if end.unexpected:
        raise end.error
    status = end.exit_status
    if end.error is not None and status < 128:
        say(f"magman: error: run ended by a fault: {end.fault}")
    elif status >= 128:
        say(f"magman: interrupted by {end.fault.removeprefix('signal ')}")
    pending = GUARD.pending()
    if pending is not None and status == 0:
        say(f"magman: interrupted by {pending.name} after the run")
        status = pending.exit_status
    return status


def _run_outputs(args, loop, end, scenario, plan_result, duration: float, replanner) -> None:
    """``magman run``'s outputs after the run (coils off): the replans, the log, metrics and plots of
    a log long enough, the report (said, and written with --report)."""
    if replanner is not None:
        replanner.say_records(say)
    log = end.log
    metrics = None
    if log is not None and len(np.asarray(log.get("t", []))) > 1:
        try:
            metrics = finish_outputs(args, loop, log, scenario, plan_result)
        except Exception as e:  # a partial log may be too short for some metric
            say(f"warning: outputs of the partial log incomplete ({type(e).__name__}: {e})")
    elif log is not None and args.log:
        write_log(args.log, log)
    report = dict(end.report)
    nan = float("nan")
    if replanner is not None:
        report.update(replans=len(replanner.records),
                      replans_used=sum(r.outcome == "used" for r in replanner.records))
    report.update(tracking_rms_m=metrics["rms_error_m"] if metrics else nan,
                  final_error_m=metrics["final_error_m"] if metrics else nan,
                  left_plate=metrics["left_plate"] if metrics else [],
                  duration_s=float(duration),
                  logged_s=float(np.asarray(log["t"])[-1]) if log is not None and len(log["t"]) else 0.0)
    for k, v in report.items():
        if k != "ball_contact_list":  # in the --report file; the tracking lines above said them
            say(f"  {k}: {v}")
    if args.report:
        from magman_drake.atomic import write_text
        from magman_drake.trajectory import jsonable

        # strict JSON: a run cut short has NaN statistics, written as null
        write_text(args.report, json.dumps(jsonable(report), indent=2, default=float))
        say(f"wrote {args.report}")


def realtime_replanner(scenario, config, platform, system_path):
    """The run's replanner when ``replan.enabled`` (said), else None (said too: the run tracks its one plan)."""
    if not config.replan.enabled:
        say(f"replanning off ({system_path}: replan.enabled false): the run tracks its one plan")
        return None
    say(f"replanning on ({system_path}: replan:): a ball {config.replan.error_threshold_m * 1e3:.0f} mm off its "
        "plan asks for a new one")
    from magman_drake.live import RealtimeReplanner

    return RealtimeReplanner(scenario, platform, config.control_period_s, config.replan)


def cmd_identify(args) -> int:
    from magman_drake.analysis.identify import LOG_WHAT, PARAMETERS, fit_ranges, identify, write_identified
    from magman_drake.config import load_system_config, resolve_system_path
    from magman_drake.model.platform import Platform
    from magman_drake.npz_input import read_npz

    platform = Platform(load_system_config(resolve_system_path(args.system)).platform)
    log = read_npz(args.log, LOG_WHAT)
    result = identify(log, platform, source=args.log)  # a log it cannot use: one line naming the array
    say(f"identified from {result.samples} samples: force-model gain {result.force_gain:.4f}, "
         f"drag {result.viscous_drag_n_s_per_m:.4g} N s/m, rolling resistance {result.rolling_resistance:.4g}, "
         f"current lag {result.current_lag_s * 1e3:.1f} ms, "
         f"residual RMS {result.residual_rms_n * 1e3:.3f} mN")
    lo, hi = fit_ranges(platform)
    for k, name in enumerate(PARAMETERS):
        if name in result.outside_range:
            say(f"warning: {args.log}: {name}: the free fit gives {result.outside_range[name]:.4g}, outside "
                f"[{lo[k]:.4g}, {hi[k]:.4g}] (what a system config accepts); fitted within it: "
                f"{getattr(result, name):.4g} (not identifiable from this log)")
    write_identified(result, platform, args.out, args.log)
    say(f"wrote {args.out}")
    return 0


def cmd_play(args) -> int:
    from magman_drake.demos.xylophone import play_command

    return play_command(args)


def cmd_study(args) -> int:
    from magman_drake.study.command import study_command

    return study_command(args)


def cmd_calibrate(args) -> int:
    from magman_drake.hardware.vision import calibrate_command

    say(calibrate_command(args.image, args.out))
    return 0
