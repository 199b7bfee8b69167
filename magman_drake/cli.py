"""The magman command: plan, simulate, run on hardware, play, study, benchmark.

Every user error (bad scenario or config, infeasible plan, missing serial
port) ends in one line ``magman: error: ...`` on stderr and exit status 2;
Ctrl+C ends with status 130 after saving what was recorded.
"""

import argparse
import json
import logging
import os
import sys
from pathlib import Path

# The matrices here are small (a few hundred rows): BLAS threads only contend for the two
# cores with the control loop and the camera thread (measured: MPC and whole runs ~5x slower).
# Set before NumPy loads; the user's own setting wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

DEFAULT_SYSTEM = "systems/simulation.yaml"
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


class UserError(ValueError):
    """An error to report as one line without a traceback."""


def _user_errors():
    """Exception types that are the user's input, reported as one line."""
    from .config import ConfigError
    from .scenario import ScenarioError

    types = [UserError, ScenarioError, ConfigError]
    for mod, name in (("planner", "PlanningError"), ("rrt", "RrtError"), ("coil_protocol", "HardwareError"),
                      ("xylophone", "XylophoneError"), ("study", "StudyError"),
                      ("identify", "IdentificationError"), ("maps", "MapError"), ("plots", "PlotError"),
                      ("visualization", "VisualizationError")):
        try:
            module = __import__(f"magman_drake.{mod}", fromlist=[name])
            types.append(getattr(module, name))
        except (ImportError, AttributeError):
            pass
    return tuple(types)


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _resolve_system_path(path: str) -> str:
    """A system config path; bare names like ``emulated`` resolve to systems/emulated.yaml."""
    p = Path(path)
    if p.exists():
        return str(p)
    for cand in (Path("systems") / path, Path("systems") / f"{path}.yaml"):
        if cand.exists():
            return str(cand)
    here = Path(__file__).resolve().parent.parent / "systems" / p.name
    if here.exists():
        return str(here)
    raise UserError(f"{path}: no such system config (see systems/)")


def _load(scenario_path: str, system_path: str):
    from .config import load_system_config
    from .diagram import scenario_platform
    from .scenario import load_scenario

    scenario = load_scenario(scenario_path)
    system_path = _resolve_system_path(system_path)
    config = load_system_config(system_path)
    platform = scenario_platform(config, scenario.platform_overrides)
    return scenario, config, system_path, platform


def _reference(args, scenario, platform, period_s):
    """The trajectory to track: --trajectory file, the planner, or the straight minimum-jerk line."""
    from .trajectory import Trajectory, minimum_jerk

    if getattr(args, "trajectory", None):
        try:
            traj = Trajectory.load(args.trajectory)
        except (OSError, ValueError, KeyError) as e:
            raise UserError(f"{args.trajectory}: cannot read trajectory ({e})") from None
        if traj.num_balls != scenario.num_balls:
            raise UserError(f"{args.trajectory}: has {traj.num_balls} balls, "
                            f"{scenario.path} has {scenario.num_balls}")
        return traj, None
    if getattr(args, "reference", "plan") == "straight":
        horizon = scenario.plan.horizon or 1.0
        return minimum_jerk(platform, scenario.start_states(), scenario.goal_states(), horizon, period_s), None
    result = _plan(scenario, platform, period_s)
    return result.trajectory, result


def _check_reach(traj, config) -> None:
    """Warn when the plan pulls with coils the allocator will not use."""
    reach = traj.coil_reach()
    radius = config.allocator.neighbourhood_radius_m
    if reach == reach and reach > radius + 1e-9:
        _say(f"warning: the plan uses coils up to {reach * 1e3:.0f} mm from a ball, beyond the allocator's "
             f"neighbourhood ({radius * 1e3:.0f} mm): tracking will fall short; raise "
             "allocator.neighbourhood_radius_m or lower plan.coil_radius_m")


def _plan(scenario, platform, period_s):
    from . import planner

    _say(f"planning {scenario.name}: {scenario.num_balls} ball(s), "
         f"horizon {'min' if scenario.plan.horizon is None else f'{scenario.plan.horizon} s'}, "
         f"cost {scenario.plan.cost}, init {scenario.plan.init}, solver {scenario.plan.solver}")
    result = planner.plan(scenario, platform, period_s=period_s, progress=lambda s: _say(f"  {s}"))
    rep = result.trajectory.report
    _say(f"planned: T = {result.trajectory.duration:.3f} s, status {rep.get('status')}, "
         f"{rep.get('iterations')} iterations, {rep.get('wall_time_s', float('nan')):.2f} s, "
         f"cost {rep.get('cost', float('nan')):.6g}")
    return result


def _meshcat_for(args, want_live: bool):
    if not (getattr(args, "html", None) or want_live):
        return None
    from .visualization import make_meshcat

    return make_meshcat()


def _write_log(path: str, log: dict) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **{k: np.asarray(v) for k, v in log.items()})
    _say(f"wrote log {path}")


def _print_metrics(metrics: dict) -> None:
    mm = {k: v * 1e3 for k, v in metrics.items() if k.endswith("_m") or k.endswith("_mps")}
    _say("tracking: RMS error {rms_error_m:.3f} mm, max {max_error_m:.3f} mm, final error {final_error_m:.3f} mm, "
         "final speed {final_speed_mps:.2f} mm/s".format(**mm))
    extra = [f"settling {metrics['settling_time_s']:.2f} s after the plan",
             f"saturated allocation {100 * metrics['saturated_fraction']:.1f} % of samples"]
    if np.isfinite(metrics["min_separation_m"]):
        extra.append(f"min separation {mm['min_separation_m']:.1f} mm")
    if np.isfinite(metrics["min_clearance_m"]):
        extra.append(f"min obstacle clearance {mm['min_clearance_m']:.1f} mm")
    _say("          " + ", ".join(extra))
    if metrics["collision"]:
        _say("          COLLISION: balls touched each other or an obstacle during execution")


def _finish_outputs(args, loop, log, scenario, plan_result=None):
    from .metrics import tracking_metrics

    metrics = tracking_metrics(log, loop.trajectory, loop.platform, scenario.obstacles)
    _print_metrics(metrics)
    if getattr(args, "log", None):
        _write_log(args.log, log)
    if loop.visualizer is not None:
        loop.visualizer.finish(args.html)
        if args.html:
            _say(f"wrote HTML replay {args.html}")
    if getattr(args, "plots", None):
        from . import plots

        os.makedirs(args.plots, exist_ok=True)
        files = plots.plot_tracking(log, args.plots) + [plots.plot_currents(log, args.plots)]
        if plan_result is not None:
            files += plots.plot_plan(loop.trajectory, loop.platform, scenario.obstacles, args.plots,
                                     rrt_path=plan_result.rrt_path, cover=_cover(plan_result))
        _say(f"wrote {len(files)} plots to {args.plots}/")
    return metrics


def _cover(plan_result):
    circles = getattr(plan_result, "cover", None) or []
    return [(c.center, c.radius) for c in circles]


HOMING_SPEED_MPS = 0.05  # average speed of a homing move
HOMING_MIN_S = 0.5


def _homing(args, scenario, platform, period_s, trajectory):
    """homing(measured (M, 2)) -> a move from the measured positions to the plan's start, then the plan."""
    import dataclasses

    from .scenario import Ball
    from .trajectory import concatenate, knot_count, minimum_jerk

    def homing(measured):
        start = trajectory.x[0]
        dist = float(np.max(np.linalg.norm(measured - start[:, [0, 2]], axis=1)))
        _say(f"homing: balls found {dist * 1e3:.1f} mm (max) from the plan's start")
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
            move = _plan(home, platform, period_s).trajectory
        _say(f"homing: {horizon:.2f} s move, then the plan")
        return concatenate(move, trajectory)

    return homing


def cmd_sim(args) -> int:
    from .diagram import build_closed_loop, run_closed_loop

    scenario, config, system_path, platform = _load(args.scenario, args.system)
    if config.kind != "simulation":
        raise UserError(f"{system_path}: kind is {config.kind!r}; use `magman run` for hardware and emulated systems")
    traj, plan_result = _reference(args, scenario, platform, config.control_period_s)
    _check_reach(traj, config)
    meshcat = _meshcat_for(args, args.wait)
    if meshcat is not None:
        from .visualization import draw_scene

        draw_scene(meshcat, platform, scenario.obstacles, traj)
    loop = build_closed_loop(config, platform, traj, meshcat=meshcat, config_path=system_path)
    duration = args.duration or scenario.duration or (traj.duration + 0.5)
    _say(f"simulating {duration:.2f} s of {scenario.name} with {system_path}")
    try:
        log = run_closed_loop(loop, duration, progress=_say if args.verbose else None)
    except KeyboardInterrupt:
        log = getattr(loop, "last_log", None)
        if log is not None and args.log:
            _write_log(args.log, log)
        raise
    _say(f"simulated {duration:.2f} s in {float(log['wall_time_s']):.2f} s wall "
         f"({duration / max(float(log['wall_time_s']), 1e-9):.1f}x real time)")
    metrics = _finish_outputs(args, loop, log, scenario, plan_result)
    if args.metrics:
        Path(args.metrics).parent.mkdir(parents=True, exist_ok=True)
        Path(args.metrics).write_text(json.dumps(metrics, indent=2))
    if args.wait and meshcat is not None:
        _say(f"Meshcat at {meshcat.web_url()}; press Ctrl+C to quit")
        import time

        while True:
            time.sleep(1.0)
    return 0


def cmd_plan(args) -> int:
    scenario, config, system_path, platform = _load(args.scenario, args.system)
    result = _plan(scenario, platform, config.control_period_s)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    result.trajectory.save(args.out)
    _say(f"wrote {args.out}")
    if args.plots:
        from . import plots

        os.makedirs(args.plots, exist_ok=True)
        files = plots.plot_plan(result.trajectory, platform, scenario.obstacles, args.plots,
                                rrt_path=result.rrt_path, cover=_cover(result))
        _say(f"wrote {len(files)} plots to {args.plots}/")
    if args.html:
        from .visualization import draw_scene, make_meshcat, write_html

        meshcat = make_meshcat()
        draw_scene(meshcat, platform, scenario.obstacles, result.trajectory)
        write_html(meshcat, args.html)
        _say(f"wrote {args.html}")
    return 0


def cmd_maps(args) -> int:
    from .config import load_system_config
    from .maps import plot_force_maps
    from .platform import Platform

    config = load_system_config(_resolve_system_path(args.system))
    files = plot_force_maps(Platform(config.platform), args.out, resolution_m=args.resolution)
    for f in files:
        _say(f"wrote {f}")
    return 0


def cmd_bench(args) -> int:
    from . import bench

    try:
        bench.run(json_path=args.json, quick=args.quick, only=args.only)
    except bench.BenchError as e:
        raise UserError(str(e)) from None
    except bench.BenchFailed as e:
        _say(f"magman: bench: {len(e.failed)} provider(s) failed: {', '.join(e.failed)}")
        return 1
    return 0


def cmd_run(args) -> int:
    from .diagram import build_closed_loop, run_closed_loop

    scenario, config, system_path, platform = _load(args.scenario, args.system)
    if config.kind == "simulation":
        raise UserError(f"{system_path}: kind is simulation; `magman run` drives hardware or emulated systems "
                        "(use `magman sim` for simulation)")
    import cv2

    cv2.setNumThreads(1)  # the camera thread must not compete with the control loop for both cores
    # The loop, the camera thread (and the emulator's) share the GIL: hand it over every 0.5 ms
    # instead of Python's default 5 ms, or a busy thread delays the 10 ms tick by up to 5 ms.
    sys.setswitchinterval(5e-4)
    traj, plan_result = _reference(args, scenario, platform, config.control_period_s)
    _check_reach(traj, config)
    meshcat = _meshcat_for(args, False)
    homing = _homing(args, scenario, platform, config.control_period_s, traj) if args.home else None
    loop = build_closed_loop(config, platform, traj, meshcat=meshcat, config_path=system_path, homing=homing)
    traj = loop.trajectory
    if meshcat is not None:
        from .visualization import draw_scene

        draw_scene(meshcat, platform, scenario.obstacles, traj)
    duration = args.duration or (traj.duration + 0.5 if args.home else None) or scenario.duration \
        or (traj.duration + 0.5)
    session = loop.hardware_session
    rate = 1.0
    _say(f"running {scenario.name} on {system_path} ({config.kind}) for {duration:.2f} s at real-time rate {rate}")
    log = None
    import gc

    gc.collect()
    gc.freeze()  # what planning and set-up allocated is never scanned again: no long GC pause mid-run
    try:
        log = run_closed_loop(loop, duration, realtime_rate=rate)
    except KeyboardInterrupt:
        log = getattr(loop, "last_log", None)
        _say("interrupted: coils off")
        raise
    finally:
        if session is not None:
            session.close()
        if log is None:
            log = getattr(loop, "last_log", None)
        if log is not None and args.log:
            _write_log(args.log, log)
    metrics = _finish_outputs(args, loop, log, scenario, plan_result)
    report = dict(session.report() if session is not None and hasattr(session, "report") else {})
    report.update(tracking_rms_m=metrics["rms_error_m"], final_error_m=metrics["final_error_m"])
    for k, v in report.items():
        _say(f"  {k}: {v}")
    if args.report:
        Path(args.report).parent.mkdir(parents=True, exist_ok=True)
        Path(args.report).write_text(json.dumps(report, indent=2, default=float))
        _say(f"wrote {args.report}")
    return 0


def cmd_identify(args) -> int:
    import numpy as np

    from .config import load_system_config
    from .identify import identify, write_identified
    from .platform import Platform

    try:
        with np.load(args.log) as data:
            log = {k: data[k] for k in data.files}
    except (OSError, ValueError) as e:
        raise UserError(f"{args.log}: cannot read log ({e})") from None
    platform = Platform(load_system_config(_resolve_system_path(args.system)).platform)
    try:
        result = identify(log, platform)
    except ValueError as e:
        raise UserError(f"{args.log}: {e}") from None
    _say(f"identified from {result.samples} samples: force-model gain {result.force_gain:.4f}, "
         f"drag {result.viscous_drag_n_s_per_m:.4g} N s/m, rolling resistance {result.rolling_resistance:.4g}, "
         f"current lag {result.current_lag_s * 1e3:.1f} ms, "
         f"residual RMS {result.residual_rms_n * 1e3:.3f} mN")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    write_identified(result, platform, args.out, args.log)
    _say(f"wrote {args.out}")
    return 0


def cmd_play(args) -> int:
    from .xylophone import play_command

    return play_command(args)


def cmd_study(args) -> int:
    from .study import study_command

    return study_command(args)


def cmd_calibrate(args) -> int:
    from .vision import calibrate_command

    _say(calibrate_command(args.image, args.out))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="magman", description=__doc__.splitlines()[0])
    p.add_argument("-v", "--verbose", action="store_true", help="progress while simulating")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("sim", help="plan (or load) a trajectory and track it in the simulated closed loop")
    s.add_argument("scenario")
    s.add_argument("--system", default=DEFAULT_SYSTEM, help="system config YAML (default %(default)s)")
    s.add_argument("--trajectory", help="track this planned .npz instead of planning")
    s.add_argument("--reference", choices=("plan", "straight"), default="plan",
                   help="plan with the planner, or track the straight minimum-jerk line")
    s.add_argument("--html", help="write a self-contained Meshcat replay here")
    s.add_argument("--plots", help="write PNG plots into this directory")
    s.add_argument("--log", help="write the 10 ms log (.npz) here")
    s.add_argument("--metrics", help="write tracking metrics (.json) here")
    s.add_argument("--duration", type=float, help="simulated seconds (default: scenario duration or plan + 0.5 s)")
    s.add_argument("--wait", action="store_true", help="keep the live Meshcat server open at the end")
    s.set_defaults(func=cmd_sim)

    s = sub.add_parser("plan", help="plan a trajectory (RRT* + NLP) and write it as .npz")
    s.add_argument("scenario")
    s.add_argument("--out", required=True, help="output .npz")
    s.add_argument("--system", default=DEFAULT_SYSTEM)
    s.add_argument("--plots", help="write PNG plots into this directory")
    s.add_argument("--html", help="write a Meshcat scene with the planned paths")
    s.set_defaults(func=cmd_plan)

    s = sub.add_parser("run", help="run the closed loop in real time on hardware or the emulated platform")
    s.add_argument("scenario")
    s.add_argument("--system", default="systems/hardware.yaml")
    s.add_argument("--trajectory")
    s.add_argument("--reference", choices=("plan", "straight"), default="plan")
    s.add_argument("--html")
    s.add_argument("--plots")
    s.add_argument("--log")
    s.add_argument("--report", help="write the real-time report (.json) here")
    s.add_argument("--home", action="store_true",
                   help="find the balls anywhere on the plate and move them to the plan's start first")
    s.add_argument("--duration", type=float)
    s.set_defaults(func=cmd_run)

    s = sub.add_parser("play", help="plan and play a song on the xylophone in the closed loop")
    s.add_argument("scenario")
    s.add_argument("--system", default=DEFAULT_SYSTEM)
    s.add_argument("--html", help="write the Meshcat replay here")
    s.add_argument("--wav", help="write the rendered strikes as a WAV file here")
    s.add_argument("--report", help="write the per-note timing report (.json) here")
    s.add_argument("--plots", help="write PNG plots into this directory")
    s.set_defaults(func=cmd_play)

    s = sub.add_parser("study", help="reproduce the thesis's tracking findings on the realistic plant, with fixes")
    s.add_argument("--out", default="out/study")
    s.add_argument("--seeds", type=int, default=5)
    s.add_argument("--quick", action="store_true")
    s.add_argument("--json", help="write the table rows here")
    s.set_defaults(func=cmd_study)

    s = sub.add_parser("maps", help="write the force maps of thesis fig. 4.1 / 6.2 as PNG")
    s.add_argument("--out", default="out/maps")
    s.add_argument("--resolution", type=float, default=0.0025, help="grid spacing [m]")
    s.add_argument("--system", default=DEFAULT_SYSTEM)
    s.set_defaults(func=cmd_maps)

    s = sub.add_parser("bench", help="benchmarks: allocator, simulation speed, planner, vision")
    s.add_argument("--json", help="write rows {case, metric, value, unit} here")
    s.add_argument("--quick", action="store_true", help="fewer repetitions")
    s.add_argument("--only", nargs="*", help="providers to run (allocator sim planner vision tracking)")
    s.set_defaults(func=cmd_bench)

    s = sub.add_parser("identify", help="fit force gain, drag and rolling resistance to a logged run")
    s.add_argument("log", help="a log .npz from `magman sim --log` or `magman run --log`")
    s.add_argument("--out", default="out/identified.yaml")
    s.add_argument("--system", default=DEFAULT_SYSTEM, help="the platform model the log is compared with")
    s.set_defaults(func=cmd_identify)

    s = sub.add_parser("calibrate", help="camera calibration (pixels -> plate metres) from an image")
    s.add_argument("image")
    s.add_argument("--out", default="systems/calibration.yaml")
    s.set_defaults(func=cmd_calibrate)
    return p


def main(argv=None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    args = build_parser().parse_args(argv)
    try:
        import pydrake.common  # noqa: F401 - sets the "drake" logger's level on import
        # Drake reports each SCP QP that Clarabel cannot solve at INFO; the SCP handles
        # those itself (smaller trust region), so they are not the user's business.
        logging.getLogger("drake").setLevel(logging.WARNING)
    except ImportError:  # pragma: no cover
        pass
    try:
        errors = _user_errors()
    except Exception:  # pragma: no cover - import problems surface below
        errors = (UserError,)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        _say("magman: interrupted")
        return EXIT_INTERRUPTED
    except errors as e:
        _say(f"magman: error: {e}")
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
