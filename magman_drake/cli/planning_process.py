"""Planning for the command: in a forked child so that Ctrl+C ends it at once, progress on stderr."""

from __future__ import annotations

import contextlib
import logging
import os
import sys

from magman_drake.cli.common import UserError, say
from magman_drake.errors import MagmanError


def plan_scenario(scenario, platform, period_s, interruptible: bool = True):
    from magman_drake.planning import planner

    say(f"planning {scenario.name}: {scenario.num_balls} ball(s), "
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
    say(f"planned: T = {result.trajectory.duration:.3f} s, status {rep.get('status')}, "
         f"{rep.get('iterations')} iterations, {rep.get('wall_time_s', float('nan')):.2f} s, "
         f"cost {rep.get('cost', float('nan')):.6g}")
    return result


def run_planning(work, interruptible: bool = True):
    """``work()`` with the planner's progress on stderr, in a forked planning process when it can
    be (so that Ctrl+C stops it at once, PlanningInterrupted), else here."""
    def with_progress():
        with _planning_progress():
            return work()

    return _in_planning_process(with_progress) if interruptible and _can_fork() else with_progress()


class _StderrLines(logging.Handler):
    """Each record as one line on the current sys.stderr, like say."""

    def emit(self, record):
        say(self.format(record))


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
    sys.stdout.flush()
    sys.stderr.flush()
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(r)
        _child(work, w)  # never returns
    os.close(w)
    data, status = _wait_for_child(pid, r)
    return _unpack(data, status)


def _child(work, w: int) -> None:
    """The planning process: run ``work``, write its pickled outcome to ``w``, exit."""
    import pickle
    import signal
    import traceback

    from magman_drake.interrupts import SIGNALS

    code = 0
    try:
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


def _wait_for_child(pid: int, r: int):
    """Read the child's outcome from ``r`` until it closes; a signal meanwhile kills the child
    and ends the command (PlanningInterrupted).  Returns (bytes, wait status)."""
    import select
    import signal

    from magman_drake.interrupts import Interrupted, signal_name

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
        if isinstance(e, (Interrupted, KeyboardInterrupt)):
            signum = getattr(e, "signum", signal.SIGINT)
            extra = "" if signum == signal.SIGINT else f" ({signal_name(signum)})"
            say(f"magman: interrupted while planning{extra}")
            raise PlanningInterrupted(signum) from None
        raise
    os.close(r)
    _, status = os.waitpid(pid, 0)
    return b"".join(chunks), status


def _unpack(data: bytes, status: int):
    """The child's result, or its exception raised here (a bug's traceback printed first)."""
    import pickle

    from magman_drake.interrupts import signal_name

    if not data:
        how = (f"signal {signal_name(-os.waitstatus_to_exitcode(status))}"
               if os.WIFSIGNALED(status) else f"status {os.waitstatus_to_exitcode(status)}")
        raise RuntimeError(f"the planning process ended with {how} without a result")
    kind, *rest = pickle.loads(data)
    if kind == "ok":
        return rest[0]
    if kind == "error" and isinstance(rest[0], Exception):
        if not isinstance(rest[0], MagmanError):
            say(rest[1].rstrip())  # a bug: the planning process's traceback
        raise rest[0]
    say(rest[1].rstrip())
    raise RuntimeError("planning failed in the planning process (traceback above)")
