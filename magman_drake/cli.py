"""The magman command: plan, simulate, run on hardware, play, study, benchmark.

Every user error (bad scenario or config, infeasible plan, missing serial
port, an output path that cannot be written) ends in one line ``magman: error: ...``
on stderr and exit status 2, before any work.  SIGINT (Ctrl+C), SIGTERM and SIGHUP
end every command the same way, with status 128 + signum (130, 143, 129); a
real-time run first switches the coils off and writes its log and report
(``fault``, ``coils_off_confirmed``).  A real-time run ended by a hardware fault
exits with status 3.
"""

from magman_drake.errors import MagmanError
import argparse
import contextlib
import json
import logging
import os
import sys

# The matrices here are small (a few hundred rows): BLAS threads only contend for the two
# cores with the control loop and the camera thread (measured: MPC and whole runs ~5x slower).
# Set before NumPy loads; the user's own setting wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

DEFAULT_SYSTEM = "systems/simulation.yaml"
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130  # SIGINT; SIGTERM 143, SIGHUP 129 (interrupts.exit_status)

EPILOG = """exit status: 0 success; 1 a song with unplayed notes (play) or a failed benchmark;
2 a user error (one line: magman: error: FILE: FIELD: message), reported before any work;
3 a real-time run (run, play --system emulated/hardware) ended by a hardware fault;
128 + signum when stopped by a signal: 130 SIGINT (Ctrl+C), 143 SIGTERM, 129 SIGHUP.
A real-time run stopped by a fault or a signal switches the coils off first, says whether
the off packet was written, and still writes its --log and --report (fields fault,
coils_off_confirmed)."""


class UserError(MagmanError):
    """An error to report as one line without a traceback."""


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _load(scenario_path: str, system_path: str):
    from magman_drake.config import load_system_config, resolve_system_path
    from magman_drake.diagram import scenario_platform
    from magman_drake.model.platform import check_grid_within_plate
    from magman_drake.scenario import check_scenario_period, load_scenario

    system_path = resolve_system_path(system_path)
    config = load_system_config(system_path)  # the system config first: its errors before any work
    scenario = load_scenario(scenario_path)
    check_scenario_period(scenario, config.control_period_s, system_path)
    try:
        platform = scenario_platform(config, scenario.platform_overrides)
        check_grid_within_plate(platform)
    except (ValueError, ArithmeticError) as e:
        raise UserError(f"{scenario.path}: platform: {e} (with {system_path}'s platform)") from None
    return scenario, config, system_path, platform


DURATION_RANGE_S = (0.01, 600.0)


def _check_duration(args) -> None:
    """--duration in DURATION_RANGE_S (simulated or real-time seconds)."""
    import math

    d = getattr(args, "duration", None)
    if d is None:
        return
    lo, hi = DURATION_RANGE_S
    if not math.isfinite(d) or not lo <= d <= hi:
        raise UserError(f"--duration: must be in [{lo:g}, {hi:g}] s, got {d!r}")


def _reference(args, scenario, platform, period_s):
    """The trajectory to track: --trajectory file, the planner, or the straight minimum-jerk line."""
    from magman_drake.trajectory import Trajectory, minimum_jerk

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


def _plan(scenario, platform, period_s, interruptible: bool = True):
    from magman_drake.planning import planner

    _say(f"planning {scenario.name}: {scenario.num_balls} ball(s), "
         f"horizon {'min' if scenario.plan.horizon is None else f'{scenario.plan.horizon} s'}, "
         f"cost {scenario.plan.cost}, init {scenario.plan.init}, solver {scenario.plan.solver}")

    def work():
        try:
            with _planning_progress():
                return planner.plan(scenario, platform, period_s=period_s)
        except RuntimeError as e:  # IPOPT/SNOPT refuse an option name or value they do not know
            if scenario.plan.solver in ("ipopt", "snopt") and "option" in str(e).lower():
                raise UserError(f"{scenario.path}: plan.solver_options: {' '.join(str(e).split())}") from None
            raise

    try:
        result = _in_planning_process(work) if interruptible and _can_fork() else work()
    except planner.PlanningError as e:  # the planner names the scenario by name: the user needs the file
        msg = str(e)
        if scenario.path and msg.startswith(f"{scenario.name}: ") and scenario.name != scenario.path:
            raise planner.PlanningError(f"{scenario.path}: {msg[len(scenario.name) + 2:]}", e.report) from None
        raise
    rep = result.trajectory.report
    _say(f"planned: T = {result.trajectory.duration:.3f} s, status {rep.get('status')}, "
         f"{rep.get('iterations')} iterations, {rep.get('wall_time_s', float('nan')):.2f} s, "
         f"cost {rep.get('cost', float('nan')):.6g}")
    return result


class _StderrLines(logging.Handler):
    """Each record as one line on the current sys.stderr, like _say."""

    def emit(self, record):
        _say(self.format(record))


@contextlib.contextmanager
def _planning_progress():
    """The planner's progress (its INFO log lines) on stderr, indented, while planning."""
    logger = logging.getLogger("magman_drake.planning")
    handler = _StderrLines()
    handler.setFormatter(logging.Formatter("  %(message)s"))
    saved = logger.level, logger.propagate
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    logger.propagate = False
    try:
        yield
    finally:
        logger.removeHandler(handler)
        logger.setLevel(saved[0])
        logger.propagate = saved[1]


class PlanningInterrupted(KeyboardInterrupt):
    """A signal stopped the planning process; the message is already printed."""

    def __init__(self, signum: int):
        from magman_drake.interrupts import exit_status

        super().__init__(signum)
        self.exit_status = exit_status(signum)


def _can_fork() -> bool:
    """Planning runs in a child process when this is the main thread of a command whose stderr
    is the real file descriptor 2 (not a test's in-memory capture); MAGMAN_PLAN_IN_PROCESS=1 keeps
    it in this process."""
    import threading

    if not hasattr(os, "fork") or os.environ.get("MAGMAN_PLAN_IN_PROCESS"):
        return False
    if threading.current_thread() is not threading.main_thread():
        return False
    try:
        return sys.stderr.fileno() == 2
    except (AttributeError, OSError, ValueError):
        return False


def _in_planning_process(work):
    """``work()`` in a forked child; its result (or exception) comes back pickled through a pipe.

    The planner spends most of its time in C++ (Clarabel, IPOPT) holding the GIL, where no Python
    signal handler can run for many seconds; here this process only waits on the pipe, so
    SIGINT/SIGTERM/SIGHUP are handled at once: the child is killed, one line is printed and the
    command exits with 128 + signum (PlanningInterrupted).
    """
    import pickle
    import select
    import signal
    import traceback

    from magman_drake.interrupts import SIGNALS, Interrupted, signal_name

    sys.stdout.flush()
    sys.stderr.flush()
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the planning process
        code = 0
        try:
            os.close(r)
            for s in SIGNALS:  # Ctrl+C reaches the whole process group: the child just dies
                signal.signal(s, signal.SIG_DFL)
            try:
                import ctypes

                ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG: die with the command
            except Exception:
                pass
            try:
                msg = ("ok", work())
            except BaseException as e:  # noqa: BLE001 - everything goes back to the command
                msg = ("error", e, traceback.format_exc())
            try:
                data = pickle.dumps(msg)
            except Exception:
                data = pickle.dumps(("crash", None, msg[2] if len(msg) > 2 else traceback.format_exc()))
            view = memoryview(data)
            while view:
                n = os.write(w, view)
                view = view[n:]
        except BaseException:
            code = 1
        finally:
            try:
                sys.stdout.flush()
                sys.stderr.flush()
            finally:
                os._exit(code)
    os.close(w)
    chunks = []
    try:
        while True:
            ready, _, _ = select.select([r], [], [], 0.2)  # a signal interrupts this wait at once
            if ready:
                b = os.read(r, 1 << 20)
                if not b:
                    break
                chunks.append(b)
    except BaseException as e:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        os.waitpid(pid, 0)
        os.close(r)
        if isinstance(e, Interrupted) or isinstance(e, KeyboardInterrupt):
            signum = getattr(e, "signum", signal.SIGINT)
            extra = "" if signum == signal.SIGINT else f" ({signal_name(signum)})"
            _say(f"magman: interrupted while planning{extra}")
            raise PlanningInterrupted(signum) from None
        raise
    os.close(r)
    _, status = os.waitpid(pid, 0)
    if not chunks:
        how = (f"signal {signal_name(-os.waitstatus_to_exitcode(status))}"
               if os.WIFSIGNALED(status) else f"status {os.waitstatus_to_exitcode(status)}")
        raise RuntimeError(f"the planning process ended with {how} without a result")
    kind, *rest = pickle.loads(b"".join(chunks))
    if kind == "ok":
        return rest[0]
    if kind == "error" and isinstance(rest[0], Exception):
        if not isinstance(rest[0], MagmanError):
            _say(rest[1].rstrip())  # a bug: the planning process's traceback
        raise rest[0]
    _say(rest[1].rstrip())
    raise RuntimeError("planning failed in the planning process (traceback above)")


def _meshcat_for(args, want_live: bool):
    if not (getattr(args, "html", None) or want_live):
        return None
    from magman_drake.visualization import make_meshcat

    return make_meshcat()


def _write_log(path: str, log: dict) -> None:
    from magman_drake.atomic import save_npz

    save_npz(path, **{k: np.asarray(v) for k, v in log.items()})
    _say(f"wrote log {path}")


# output options of each command: option -> (attribute, allowed suffixes or "dir")
_OUTPUTS = {
    "sim": {"--html": ("html", (".html", ".htm")), "--plots": ("plots", "dir"), "--log": ("log", (".npz",)),
            "--metrics": ("metrics", (".json",))},
    "plan": {"--out": ("out", (".npz",)), "--plots": ("plots", "dir"), "--html": ("html", (".html", ".htm"))},
    "run": {"--html": ("html", (".html", ".htm")), "--plots": ("plots", "dir"), "--log": ("log", (".npz",)),
            "--report": ("report", (".json",))},
    "play": {"--html": ("html", (".html", ".htm")), "--wav": ("wav", (".wav",)),
             "--report": ("report", (".json",)), "--plots": ("plots", "dir")},
    "identify": {"--out": ("out", (".yaml", ".yml"))},
    "calibrate": {"--out": ("out", (".yaml", ".yml", ".json"))},
    "maps": {"--out": ("out", "dir")},
    "study": {"--out": ("out", "dir"), "--json": ("json", (".json",))},
    "bench": {"--json": ("json", (".json",))},
}


def check_outputs(args) -> None:
    """Every output path of the command checked before any work (atomic.check_output); OutputError."""
    from magman_drake.atomic import check_output

    inputs = {}
    for attr in ("scenario", "trajectory", "system", "image") + (("log",) if args.command == "identify" else ()):
        value = getattr(args, attr, None)
        if isinstance(value, str) and value and os.path.exists(value):
            inputs[os.path.abspath(value)] = attr
    seen = {}
    for option, (attr, kind) in _OUTPUTS.get(args.command, {}).items():
        path = getattr(args, attr, None)
        if path is None:
            continue
        if kind == "dir":
            check_output(path, option, directory=True)
        else:
            check_output(path, option, suffixes=kind)
        key = os.path.abspath(path)
        if key in inputs:
            raise UserError(f"{path}: {option}: is also the {inputs[key]} input; refusing to overwrite it")
        if key in seen:
            raise UserError(f"{path}: {option}: also given to {seen[key]}")
        seen[key] = option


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
    from magman_drake.analysis.metrics import tracking_metrics

    if getattr(args, "log", None):
        _write_log(args.log, log)
    metrics = tracking_metrics(log, loop.trajectory, loop.platform, scenario.obstacles)
    _print_metrics(metrics)
    if loop.visualizer is not None:
        loop.visualizer.finish(args.html)
        if args.html:
            _say(f"wrote HTML replay {args.html}")
    if getattr(args, "plots", None):
        from magman_drake.analysis import plots

        os.makedirs(args.plots, exist_ok=True)
        files = plots.plot_tracking(log, args.plots) + [plots.plot_currents(log, args.plots)]
        if plan_result is not None:
            files += plots.plot_plan(loop.trajectory, loop.platform, scenario.obstacles, args.plots,
                                     rrt_path=plan_result.rrt_path, cover=_cover(plan_result))
        _say(f"wrote {len(files)} plots to {args.plots}/")
    return metrics


def _cover(plan_result):
    """The obstacle cover the planner used: [(center (2,) [m], radius [m])]."""
    return [(c.center, c.radius) for c in (plan_result.circles or [])]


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
            move = _plan(home, platform, period_s, interruptible=False).trajectory
        _say(f"homing: {horizon:.2f} s move, then the plan")
        return concatenate(move, trajectory)

    return homing


def cmd_sim(args) -> int:
    from magman_drake.controller import make_controller
    from magman_drake.diagram import assemble_closed_loop, run_closed_loop
    from magman_drake.station import make_station

    scenario, config, system_path, platform = _load(args.scenario, args.system)
    if config.kind != "simulation":
        raise UserError(f"{system_path}: kind is {config.kind!r}; use `magman run` for hardware and emulated systems")
    traj, plan_result = _reference(args, scenario, platform, config.control_period_s)
    _check_reach(traj, config)
    meshcat = _meshcat_for(args, args.wait)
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
    duration = args.duration or scenario.duration or (traj.duration + 0.5)
    _say(f"simulating {duration:.2f} s of {scenario.name} with {system_path}")
    try:
        log = run_closed_loop(loop, duration, progress=_say if args.verbose else None)
    except KeyboardInterrupt:
        log = loop.last_log
        if log is not None and args.log:
            _write_log(args.log, log)
        raise
    _say(f"simulated {duration:.2f} s in {float(log['wall_time_s']):.2f} s wall "
         f"({duration / max(float(log['wall_time_s']), 1e-9):.1f}x real time)")
    if replanner is not None:
        replanner.close()
        for r in replanner.records:
            _say(f"replan at {r.requested_s:.2f} s ({r.reason}): {r.outcome}, "
                 f"{1e3 * r.wall_time_s:.0f} ms to a verified plan")
    metrics = _finish_outputs(args, loop, log, scenario, plan_result)
    if args.metrics:
        from magman_drake.atomic import write_json

        write_json(args.metrics, metrics)
    if args.wait and meshcat is not None:
        _say(f"Meshcat at {meshcat.web_url()}; press Ctrl+C to quit")
        import time

        while True:
            time.sleep(1.0)
    return 0


def cmd_plan(args) -> int:
    scenario, config, system_path, platform = _load(args.scenario, args.system)
    result = _plan(scenario, platform, config.control_period_s)
    result.trajectory.save(args.out)
    _say(f"wrote {args.out}")
    if args.plots:
        from magman_drake.analysis import plots

        os.makedirs(args.plots, exist_ok=True)
        files = plots.plot_plan(result.trajectory, platform, scenario.obstacles, args.plots,
                                rrt_path=result.rrt_path, cover=_cover(result))
        _say(f"wrote {len(files)} plots to {args.plots}/")
    if args.html:
        from magman_drake.visualization import draw_scene, make_meshcat, write_html

        meshcat = make_meshcat()
        draw_scene(meshcat, platform, scenario.obstacles, result.trajectory)
        write_html(meshcat, args.html)
        _say(f"wrote {args.html}")
    return 0


def cmd_maps(args) -> int:
    from magman_drake.config import load_system_config, resolve_system_path
    from magman_drake.analysis.maps import plot_force_maps
    from magman_drake.model.platform import Platform

    config = load_system_config(resolve_system_path(args.system))
    files = plot_force_maps(Platform(config.platform), args.out, resolution_m=args.resolution)
    for f in files:
        _say(f"wrote {f}")
    return 0


def cmd_bench(args) -> int:
    import contextlib

    from magman_drake.bench import runner as bench
    from magman_drake.atomic import atomic_path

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
        _say(f"magman: bench: {len(failed.failed)} provider(s) failed: {', '.join(failed.failed)}")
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
    _check_reach(traj, config)
    meshcat = _meshcat_for(args, False)
    homing = _homing(args, scenario, platform, config.control_period_s, traj) if args.home else None
    from magman_drake.realtime import collect_before_opening

    collect_before_opening()
    loop = open_realtime_loop(config, platform, traj, homing=homing, meshcat=meshcat, config_path=system_path)
    session = loop.hardware_session
    try:  # the port is open from here: a signal or error before the run still closes it, and says so
        traj = loop.trajectory
        if meshcat is not None:
            from magman_drake.visualization import draw_scene

            draw_scene(meshcat, platform, scenario.obstacles, traj)
        duration = args.duration or (traj.duration + 0.5 if args.home else None) or scenario.duration \
            or (traj.duration + 0.5)
        pid = getattr(getattr(session, "emulator", None), "pid", None)
        _say(f"running {scenario.name} on {system_path} ({config.kind}) for {duration:.2f} s at real-time "
             "rate 1.0" + (f" (emulator pid {pid})" if pid else ""))
    except BaseException:
        from magman_drake.realtime import close_session

        with GUARD.deferred():
            close_session(session, _say)
        raise
    end = run_realtime(loop, duration, say=_say)  # coils off and said before it returns
    with GUARD.deferred():  # a signal now must not cut the log or the report short
        log = end.log
        metrics = None
        if log is not None and len(np.asarray(log.get("t", []))) > 1:
            try:
                metrics = _finish_outputs(args, loop, log, scenario, plan_result)
            except Exception as e:  # a partial log may be too short for some metric
                _say(f"warning: outputs of the partial log incomplete ({type(e).__name__}: {e})")
        elif log is not None and args.log:
            _write_log(args.log, log)
        report = dict(end.report)
        nan = float("nan")
        report.update(tracking_rms_m=metrics["rms_error_m"] if metrics else nan,
                      final_error_m=metrics["final_error_m"] if metrics else nan,
                      duration_s=float(duration),
                      logged_s=float(np.asarray(log["t"])[-1]) if log is not None and len(log["t"]) else 0.0)
        for k, v in report.items():
            _say(f"  {k}: {v}")
        if args.report:
            from magman_drake.atomic import write_text
            from magman_drake.trajectory import jsonable

            # strict JSON: a run cut short has NaN statistics, written as null
            write_text(args.report, json.dumps(jsonable(report), indent=2, default=float))
            _say(f"wrote {args.report}")
    if end.unexpected:
        raise end.error
    status = end.exit_status
    if end.error is not None and status < 128:
        _say(f"magman: error: run ended by a fault: {end.fault}")
    elif status >= 128:
        _say(f"magman: interrupted by {end.fault.removeprefix('signal ')}")
    pending = GUARD.pending()
    if pending is not None and status == 0:
        _say(f"magman: interrupted by {pending.name} after the run")
        status = pending.exit_status
    return status


def cmd_identify(args) -> int:
    import numpy as np

    from magman_drake.config import load_system_config, resolve_system_path
    from magman_drake.analysis.identify import identify, write_identified
    from magman_drake.model.platform import Platform

    try:
        with np.load(args.log) as data:
            log = {k: data[k] for k in data.files}
    except (OSError, ValueError) as e:
        raise UserError(f"{args.log}: cannot read log ({e})") from None
    platform = Platform(load_system_config(resolve_system_path(args.system)).platform)
    try:
        result = identify(log, platform)
    except ValueError as e:
        raise UserError(f"{args.log}: {e}") from None
    _say(f"identified from {result.samples} samples: force-model gain {result.force_gain:.4f}, "
         f"drag {result.viscous_drag_n_s_per_m:.4g} N s/m, rolling resistance {result.rolling_resistance:.4g}, "
         f"current lag {result.current_lag_s * 1e3:.1f} ms, "
         f"residual RMS {result.residual_rms_n * 1e3:.3f} mN")
    write_identified(result, platform, args.out, args.log)
    _say(f"wrote {args.out}")
    return 0


def cmd_play(args) -> int:
    from magman_drake.demos.xylophone import play_command

    return play_command(args)


def cmd_study(args) -> int:
    from magman_drake.study.command import study_command

    return study_command(args)


def cmd_calibrate(args) -> int:
    from magman_drake.hardware.vision import calibrate_command

    _say(calibrate_command(args.image, args.out))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="magman", description=__doc__.splitlines()[0], epilog=EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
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

    s = sub.add_parser("run", help="run the closed loop in real time on hardware or the emulated platform",
                       epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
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

    s = sub.add_parser("play", help="plan and play a song on the xylophone in the closed loop",
                       epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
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
    s.add_argument("--workers", type=int, help="local worker processes (default: the number of CPUs; 1: serial)")
    s.add_argument("--cluster", metavar="ADDRESS", help="run on this Dask scheduler (pip install -e '.[cluster]')")
    s.add_argument("--scenarios", nargs="+", help="only these scenarios (names or paths)")
    s.add_argument("--fixes", nargs="+", help="only these fixes")
    s.set_defaults(func=cmd_study)

    s = sub.add_parser("maps", help="write the force maps of thesis fig. 4.1 / 6.2 as PNG")
    s.add_argument("--out", default="out/maps")
    s.add_argument("--resolution", type=float, default=0.0025, help="grid spacing [m]")
    s.add_argument("--system", default=DEFAULT_SYSTEM)
    s.set_defaults(func=cmd_maps)

    s = sub.add_parser("bench", help="benchmarks: allocator, simulation speed, planner, vision")
    s.add_argument("--json", help="write rows {case, metric, value, unit} here")
    s.add_argument("--quick", action="store_true", help="fewer repetitions")
    s.add_argument("--only", nargs="*", help="providers to run (allocator sim planner scaling vision tracking)")
    s.add_argument("--workers", type=int, help="tracking: local worker processes (default: the number of CPUs)")
    s.add_argument("--cluster", metavar="ADDRESS", help="tracking: run on this Dask scheduler")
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
    import threading

    from magman_drake.interrupts import GUARD, Interrupted

    guard = threading.current_thread() is threading.main_thread()
    if guard:
        GUARD.install()
    try:
        check_outputs(args)
        _check_duration(args)
        rc = args.func(args)
        pending = GUARD.pending() if guard else None
        if pending is not None and rc == 0:
            _say(f"magman: interrupted by {pending.name}")
            rc = pending.exit_status
        return rc
    except PlanningInterrupted as e:  # already said
        return e.exit_status
    except Interrupted as e:
        _say(f"magman: interrupted by {e.name}")
        return e.exit_status
    except KeyboardInterrupt:
        _say("magman: interrupted")
        return EXIT_INTERRUPTED
    except MagmanError as e:
        _say(f"magman: error: {e}")
        return EXIT_USAGE
    finally:
        if guard:
            GUARD.uninstall()
            if GUARD.received is not None:
                import signal

                from magman_drake.interrupts import SIGNALS
                # The run is ending by a signal: one more (an impatient user) must not kill
                # the process between its clean-up and its exit status.
                for s in SIGNALS:
                    signal.signal(s, signal.SIG_IGN)


if __name__ == "__main__":
    sys.exit(main())
