"""One real-time run on hardware or the emulated platform, and how it ends (``magman run``, ``magman play``).

:func:`run_realtime` runs the closed loop at real-time rate 1 and always ends the same way,
whether the run finished, faulted (HardwareError: stale frame, lost ball, serial write
failure, emulator gone, watchdog), raised an unexpected exception, or was stopped by
SIGINT / SIGTERM / SIGHUP (interrupts.Interrupted):

1. the session is closed (coils off, camera stopped, emulator child stopped and its shared
   memory unlinked) with further signals deferred (interrupts.GUARD);
2. only then is the state of the coils said on stderr: "coils off" when the off packet was
   written, otherwise a loud warning with the failed attempts and the write error;
3. the returned :class:`RealtimeEnd` holds the partial log, the session's report with
   ``fault`` ("" / the fault / "signal SIGTERM") and ``coils_off_confirmed``, and the exit
   status the command should end with (0, :data:`EXIT_FAULT`, 128 + signum, 1).

With ``between_chunks`` (``magman live``) the run goes in chunks of ``chunk_s`` of loop time and
``between_chunks(root context)`` is asked after each: a reason (a string, e.g. "Stop pressed")
ends the run there, the same way as above (the report's ``stopped_by``; fault "" and exit
status 0), None goes on.

Before the run it asks for real-time scheduling (SCHED_FIFO) of the control thread and,
when granted, pins it to one CPU; when the OS refuses it says so once (the report's
``realtime_scheduling``).  After it, a run with more than :data:`OVERRUN_WARN_FRACTION` of
its periods overrun says so (``overrun_warning`` in the report).
"""

import contextlib
import gc
import sys
import time
from dataclasses import dataclass, field

from magman_drake.analysis.metrics import contact_summary
from magman_drake.controller import make_controller
from magman_drake.diagram import assemble_closed_loop, collect_log, loop_simulator, run_closed_loop
from magman_drake.hardware.coil_protocol import HardwareError
from magman_drake.hardware.scheduling import request_realtime_scheduling
from magman_drake.interrupts import GUARD, Interrupted
from magman_drake.station import make_station

EXIT_FAULT = 3  # a real-time run ended by a hardware fault (coils off)
EXIT_ERROR = 1  # an unexpected exception in the loop (a bug: traceback after the report)
OVERRUN_WARN_FRACTION = 0.05


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


@dataclass
class RealtimeEnd:
    """How a real-time run ended (module docstring)."""

    log: dict = None
    error: BaseException = None
    fault: str = ""
    exit_status: int = 0
    coils_off_confirmed: bool = None
    report: dict = field(default_factory=dict)
    stopped_by: str = ""

    @property
    def unexpected(self) -> bool:
        """The run ended by an exception that is neither a fault nor a signal (re-raise it)."""
        return self.exit_status == EXIT_ERROR


def _fault_types():
    types = [HardwareError]
    try:
        from magman_drake.hardware.emulator import EmulatorProcessError

        types.append(EmulatorProcessError)
    except ImportError:  # pragma: no cover
        pass
    try:
        from magman_drake.hardware.vision import CalibrationError

        types.append(CalibrationError)
    except ImportError:  # pragma: no cover
        pass
    return tuple(types)


def _classify(e, session):
    """(fault, exit status) of what ended the run (None: it finished)."""
    if e is None:
        return "", 0
    if isinstance(e, Interrupted):
        return e.fault, e.exit_status
    if isinstance(e, KeyboardInterrupt):
        return "signal SIGINT", 130
    if isinstance(e, _fault_types()):
        latched = getattr(session, "fault", None) if session is not None else None
        return latched or str(e), EXIT_FAULT
    return f"{type(e).__name__}: {e}", EXIT_ERROR


def close_session(session, say=_say):
    """Close the session (coils off first); say the coils' state after the fact; returns confirmed."""
    if session is None:
        return None
    try:
        confirmed = session.close()
    except Exception as e:  # closing must not hide the run's own outcome
        say(f"magman: error while closing the hardware session: {type(e).__name__}: {e}")
        confirmed = False
    driver = getattr(session, "driver", None)
    port = getattr(driver, "port_name", "the serial port")
    failed = int(getattr(driver, "off_failed", 0) or 0)
    errors = list(getattr(driver, "write_errors", []) or [])
    if confirmed:
        say(f"coils off: off packet written to {port}"
            + (f" ({failed} earlier off attempt(s) failed)" if failed else ""))
    else:
        say("magman: WARNING: COILS MAY STILL BE ON: the off packet could not be written to "
            f"{port} ({failed} failed off attempt(s){': ' + errors[-1] if errors else ''}); "
            "switch the coil power supply off")
    return bool(confirmed)


def collect_before_opening() -> None:
    """A full garbage collection after planning, before the hardware opens (see run_realtime)."""
    gc.collect()


def open_realtime_loop(config, platform, trajectory, *, homing=None, meshcat=None, contacts=None,
                       config_path: str = "<system config>", replanner=None, disturbances=()):
    """The closed loop of a hardware or emulated ``config`` with its station open.

    Without ``homing`` the controller is built first and the hardware opened last (the first
    tick then follows the first frame closely).  With ``homing(measured (M, 2)) -> Trajectory``
    (``magman run --home``) the station opens first, finds the balls anywhere on the plate,
    and the controller tracks ``homing(station.initial_positions)``: a move from where the
    balls are to the start of ``trajectory``, then ``trajectory`` (``loop.trajectory``).
    ``replanner``: a planning.replan.Replanner (``blocking=False`` in real time) the controller's
    trajectory source takes new plans from; ``disturbances``: the scenario's pushes and holds,
    applied by the emulated platform (times from its first set packet; station.make_station).
    The session is closed if anything after its opening fails.
    """
    controller = None if homing is not None else make_controller(config, platform, trajectory, replanner=replanner)
    station = make_station(config, platform, trajectory.x[0], contacts=contacts, config_path=config_path,
                           search_anywhere=homing is not None, disturbances=disturbances)
    try:
        if controller is None:
            trajectory = homing(station.initial_positions)
            controller = make_controller(config, platform, trajectory, replanner=replanner)
        return assemble_closed_loop(config, platform, trajectory, station, controller, meshcat=meshcat)
    except BaseException:
        if station.hardware_session is not None:
            station.hardware_session.close()
        raise


@contextlib.contextmanager
def realtime_process(say=_say):
    """The process settings of a real-time run: one OpenCV thread, a 0.5 ms GIL switch interval,
    SCHED_FIFO (and CPU pinning) when the OS grants it, and a frozen GC.  Yields the scheduling
    obtained (:func:`request_realtime_scheduling`; said when it is not SCHED_FIFO).  On exit all but
    the OpenCV thread count are restored: reading the count first (cv2.getNumThreads) made the
    emulated camera's frames several times later (latency mean ~0.5 s instead of ~0.1 s)."""
    switch = sys.getswitchinterval()
    restore = None
    try:
        import cv2

        cv2.setNumThreads(1)  # the camera thread must not compete with the control loop for both cores
        # The loop, the camera thread (and the emulator's) share the GIL: hand it over every 0.5 ms
        # instead of Python's default 5 ms, or a busy thread delays the 10 ms tick by up to 5 ms.
        sys.setswitchinterval(5e-4)
        sched, restore = request_realtime_scheduling()
        if not sched.startswith("SCHED_FIFO"):
            say(f"real-time scheduling {sched}")
        # what planning and set-up allocated is never scanned again: no long GC pause mid-run.  The full
        # collection before it belongs before the port and camera open (collect_before_opening): it
        # holds the GIL for ~70 ms on a loaded machine, the camera thread stalls, and the first
        # tick's frame can already be older than camera.max_frame_age_s
        gc.freeze()
        yield sched
    finally:
        if restore is not None:
            restore()
        gc.unfreeze()
        sys.setswitchinterval(switch)


def run_in_chunks(loop, duration_s: float, between_chunks, chunk_s: float = 0.05, realtime_rate: float = 1.0):
    """diagram.run_closed_loop in chunks of ``chunk_s`` [s] of loop time, asking ``between_chunks(root
    context)`` after each; returns ``(log, reason)``: the log (also ``loop.last_log``, a partial one
    with ``interrupted`` when an exception ends the run, which is re-raised) and the reason
    ``between_chunks`` gave to end the run early ("" when it ran ``duration_s``)."""
    import numpy as np


    simulator, advance = loop_simulator(loop, realtime_rate)
    t_start = time.perf_counter()
    reason, error = None, None
    try:
        t = 0.0
        while t < duration_s - 1e-12 and not reason:
            t = min(duration_s, t + chunk_s)
            advance(simulator, t)
            reason = between_chunks(simulator.get_context())
    except BaseException as e:  # noqa: B036 - keep what was recorded, then re-raise
        error = e
    log = collect_log(loop, simulator.get_context())
    log["wall_time_s"] = np.array(time.perf_counter() - t_start)
    log["interrupted"] = np.array(error is not None)
    loop.last_log = log
    if error is not None:
        raise error
    return log, str(reason or "")


def run_realtime(loop, duration_s: float, say=_say, between_chunks=None, chunk_s: float = 0.05) -> RealtimeEnd:
    """Run ``loop`` (a hardware or emulated ClosedLoop) for ``duration_s`` in real time (module docstring);
    ``between_chunks(root context) -> reason or None``, asked every ``chunk_s`` [s] of loop time, may
    end it early."""
    session = loop.hardware_session
    end = RealtimeEnd()
    process = contextlib.ExitStack()  # closed (settings restored) once the coils are off
    sched = ""
    try:
        sched = process.enter_context(realtime_process(say))
        if session is not None and hasattr(session, "wait_fresh_frame"):
            session.wait_fresh_frame(getattr(session, "startup_timeout_s", 5.0))
        if between_chunks is None:
            end.log = run_closed_loop(loop, duration_s, realtime_rate=1.0)
        else:
            end.log, end.stopped_by = run_in_chunks(loop, duration_s, between_chunks, chunk_s)
    except BaseException as e:  # noqa: B036 - every ending is handled the same way below
        end.error = e
    with GUARD.deferred():
        try:
            end.fault, end.exit_status = _classify(end.error, session)
            if end.error is not None or end.stopped_by:  # the cause first; the coils' state once it is known
                say(f"run ended: {end.fault or end.stopped_by}")
            end.coils_off_confirmed = close_session(session, say)  # first of all: coils off
        finally:
            process.close()
        if end.log is None:
            end.log = getattr(loop, "last_log", None)
        report = {}
        if session is not None and hasattr(session, "report"):
            try:
                report = dict(session.report())
            except Exception as err:  # pragma: no cover - the report must still be written
                report = {"report_error": f"{type(err).__name__}: {err}"}
        if end.fault and report.get("fault") and report["fault"] != end.fault:
            report["fault_detail"] = report["fault"]
        report["fault"] = end.fault
        try:  # the emulated platform's record of ball-ball contacts (None on hardware: no truth)
            report.update(contact_summary(loop.ball_contacts()))
        except Exception as err:  # pragma: no cover - the report must still be written
            report["ball_contacts_error"] = f"{type(err).__name__}: {err}"
        report["coils_off_confirmed"] = end.coils_off_confirmed
        report["realtime_scheduling"] = sched
        report["exit_status"] = end.exit_status
        report["stopped_by"] = end.stopped_by
        ticks = int(report.get("ticks", 0) or 0)
        over = int(report.get("overruns", 0) or 0)
        report["overrun_fraction"] = over / max(ticks - 1, 1) if ticks > 1 else 0.0
        if ticks > 1 and report["overrun_fraction"] > OVERRUN_WARN_FRACTION:
            report["overrun_warning"] = (f"{over} of {ticks - 1} control periods overran "
                                         f"(> {100 * OVERRUN_WARN_FRACTION:.0f} %); worst period "
                                         f"{1e3 * float(report.get('loop_period_max_s', float('nan'))):.1f} ms")
            say(f"warning: {report['overrun_warning']}: the machine is too loaded for the 100 Hz loop")
        end.report = report
    return end
