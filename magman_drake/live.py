"""``magman live``: the closed loop in real time with the Meshcat page as its control panel.

The page (:class:`~magman_drake.live_page.StatusPage`: Drake's Meshcat page with a status
panel) gets a ``ball`` slider (which ball), ``goal x [mm]`` and ``goal y [mm]`` sliders (set to
the chosen ball's goal when the ball slider moves), a ``Move goal`` button,
``obst. x [mm]``, ``obst. y [mm]`` and ``obst. r [mm]`` sliders with ``Add obstacle`` and
``Remove obstacle`` buttons (a circle there; the obstacle under that point) and a ``Stop``
button.  As the sliders move, the page draws where the goal and the obstacle would go (red
where the request would be refused); every ball's goal is a ring in its colour, the balls carry
their numbers and the plate has scales in mm.

Every request is judged and followed by :class:`~magman_drake.live_requests.RequestDesk`: a
goal or an obstacle the planner would refuse is refused at once with the reason; otherwise the
:class:`~magman_drake.planning.replan.Replanner` plans from the measured state in its worker
while the loop keeps tracking the old plan (or holds the balls where they are, when that plan
would cross an added obstacle soon), the trajectory source switches to the new plan at a control
tick once it is verified, and the page draws it.  A failed plan gives a moved goal back, and
holds the balls where they are when the plan they follow crosses an obstacle.  Each request's
state (``planning...``, ``used``, ``refused``, ``failed``, ``holding``) and why is said in the
terminal and in the page's status panel.

Systems of every kind:

* ``simulation``: the simulated closed loop at real-time rate (``realtime_rate``);
* ``emulated`` and ``hardware``: the hardware diagram (realtime.open_realtime_loop) run by
  realtime.run_realtime, the replanner never waiting for a plan (``blocking=False``) and
  planning in a :class:`PlanningProcess` (in a thread of this process the planner held the GIL
  long enough to stall the 100 Hz loop by up to 0.3 s); a plan that arrives after its start time
  while the balls still wait at its start begins when it arrives (:class:`LateStart`); the page
  is polled every
  :data:`CHUNK_S` of loop time, and the run ends as every real-time run does (coils off and
  confirmed, then the report: ``fault``, ``coils_off_confirmed``, ``exit_status``,
  ``stopped_by``).

The session ends (on a real-time system: the coils off) when ``Stop`` is pressed, when the page
is closed (:class:`PageWatch`: the page had a browser and has had none for
:data:`PAGE_GRACE_S`; a reload comes back within it), on the duration, on Ctrl+C / SIGTERM /
SIGHUP, and (real time) on a hardware fault; the page then says that it has ended.

:class:`LiveSession` is the session without the page loop, so tests (and other front ends) can
drive it: :meth:`LiveSession.move_goal` is what the button does.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import threading
import time

import numpy as np

from magman_drake.config import ReplanConfig
from magman_drake.diagram import build_closed_loop, collect_log
from magman_drake.interrupts import SIGNALS, signals_blocked_for_children, spawn_without_main
from magman_drake.live_requests import RequestDesk
from magman_drake.model.obstacles import Circle
from magman_drake.model.plant import configure_simulator, physics_stepper
from magman_drake.planning.replan import Replanner
from magman_drake.realtime import collect_before_opening, open_realtime_loop, run_realtime
from magman_drake.visualization import (ROOT, draw_goals, draw_obstacles, draw_preview_goal, draw_preview_obstacle,
                                        draw_reference, draw_scene)

BALL, GOAL_X, GOAL_Y = "ball", "goal x [mm]", "goal y [mm]"
MOVE, STOP = "Move goal", "Stop"
OBSTACLE_X, OBSTACLE_Y, OBSTACLE_R = "obst. x [mm]", "obst. y [mm]", "obst. r [mm]"
ADD_OBSTACLE, REMOVE_OBSTACLE = "Add obstacle", "Remove obstacle"
SLIDER_STEP_MM = 0.5  # the position and radius sliders' step [mm] (the page shows millimetres)
OBSTACLE_RADIUS_M = (0.005, 0.04, 0.015)  # the radius slider's range and start value [m]
CHUNK_S = 0.05  # loop seconds between looks at the page
PAGE_GRACE_S = 3.0  # the page counts as closed after this long [s, wall] with no browser (a reload is shorter)
STOP_PRESSED, PAGE_CLOSED = "Stop pressed", "page closed"
PAGE_HELP = ("Choose a ball and its goal, press Move goal; Add / Remove obstacle at the obstacle sliders' point. "
             "Rings: the goals; the crossed ring and the orange cylinder: where the sliders point (red: that "
             "request would be refused). Scales in mm.")
# replan.error_threshold_m of a real-time session whose system config has no enabled replan:
# section: the emulated camera's 30-90 ms latency alone puts a ball following a 0.16 m/s plan
# about 5 mm behind it, over ReplanConfig's 4 mm [m]
REALTIME_ERROR_THRESHOLD_M = 0.01


class PageWatch:
    """The page-closed rule: closed once ``GetNumActiveConnections()`` has been 0 for ``grace_s``
    [s, wall clock] after having been > 0 (a reload reconnects within it)."""

    def __init__(self, meshcat, grace_s: float = PAGE_GRACE_S, clock=time.monotonic):
        self.meshcat, self.grace_s, self.clock = meshcat, float(grace_s), clock
        self.seen = False  # a browser has had the page open
        self._gone_since = None  # when the last browser left [s, clock]

    def closed(self) -> bool:
        if self.meshcat is None:
            return False
        if self.meshcat.GetNumActiveConnections() > 0:
            self.seen, self._gone_since = True, None
            return False
        if not self.seen:
            return False
        if self._gone_since is None:
            self._gone_since = self.clock()
        return self.clock() - self._gone_since >= self.grace_s


def _planning_child(conn) -> None:
    """The planning process: run ``(key, fn, args, kwargs)`` requests, send ``(key, ok, value)`` back."""
    import os
    import pickle
    import signal


    for sig in SIGNALS:  # the parent handles Ctrl+C and the like, and ends this process
        signal.signal(sig, signal.SIG_IGN)
    try:
        import ctypes

        ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG: die with the session
    except Exception:
        pass
    try:  # never at real-time priority, whatever thread started it (SCHED_FIFO is inherited)
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass
    os.nice(10)  # the emulator's frames and the camera thread come first
    conn.send("ready")  # imported (the planner with this module): the first plan does not pay for it
    while True:
        try:
            key, fn, args, kwargs = conn.recv()
        except (EOFError, OSError):
            return
        try:
            out = (key, True, fn(*args, **kwargs))
        except Exception as e:  # noqa: BLE001 - the replanner records why
            out = (key, False, e)
        try:
            pickle.dumps(out[2])
        except Exception:
            out = (key, False, RuntimeError(f"{type(out[2]).__name__}: {out[2]}"))
        conn.send(out)


class PlanningProcess:
    """A one-worker executor (``submit`` -> concurrent.futures.Future) in a child process (spawn).

    The replanner of a real-time session plans here: the loop's process keeps its GIL.  The
    child ignores SIGINT / SIGTERM / SIGHUP (the session ends it: :meth:`shutdown`) and dies with
    its parent.  Requests run one at a time, in order; a plan still running at shutdown is
    abandoned (its future fails).
    """

    def __init__(self):
        import multiprocessing as mp


        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe(duplex=True)
        self._futures: dict[int, concurrent.futures.Future] = {}
        self._lock = threading.Lock()
        self._next = 0
        self.process = ctx.Process(target=_planning_child, args=(child,), name="magman-planner", daemon=True)
        with signals_blocked_for_children(), spawn_without_main():
            self.process.start()
        child.close()
        self._ready = threading.Event()
        self._reader = threading.Thread(target=self._read, name="magman-planner-results", daemon=True)
        self._reader.start()

    def wait_ready(self, timeout_s: float = 60.0) -> bool:
        """Wait (at most ``timeout_s`` [s]) until the child has imported the planner; whether it has."""
        return self._ready.wait(timeout_s)

    def submit(self, fn, *args, **kwargs) -> concurrent.futures.Future:
        future = concurrent.futures.Future()
        future.set_running_or_notify_cancel()
        with self._lock:
            key, self._next = self._next, self._next + 1
            self._futures[key] = future
            try:
                self._conn.send((key, fn, args, kwargs))
            except (OSError, ValueError) as e:
                self._futures.pop(key)
                future.set_exception(RuntimeError(f"planning process: {e}"))
        return future

    def _read(self) -> None:
        while True:
            try:
                msg = self._conn.recv()
            except (EOFError, OSError, TypeError):
                break
            if msg == "ready":
                self._ready.set()
                continue
            key, ok, value = msg
            with self._lock:
                future = self._futures.pop(key, None)
            if future is not None:
                future.set_result(value) if ok else future.set_exception(value)
        with self._lock:
            left, self._futures = list(self._futures.values()), {}
        for future in left:
            future.set_exception(RuntimeError("planning process ended"))

    def shutdown(self, wait: bool = False, cancel_futures: bool = True) -> None:
        """End the child (idempotent); pending plans fail."""
        if self.process.is_alive():
            self.process.kill()
        self.process.join(timeout=2.0)
        self._conn.close()
        self._reader.join(timeout=2.0)


class LateStart:
    """The replanner as a real-time loop's trajectory source asks it (``poll``, ``consider``).

    A non-blocking replan often arrives after the start time it was planned for (planning takes
    seconds on a loaded machine; ``replan.lead_s`` is 0.1 s).  Handed over as it is, its reference
    is already part-way (or at its end): the tracker would pull the balls there in a jump, and
    the error would trigger one more replan.  When every ball is still within
    ``replan.error_threshold_m`` of the plan's start (a goal moved while the balls rest), the plan
    is shifted to begin at the tick it arrives; otherwise it is handed over unchanged.
    """

    def __init__(self, replanner):
        self.replanner = replanner
        self.shifted = []  # (tick [s], shift [s]) of every plan started late
        self._states = None

    def poll(self, t: float):
        traj = self.replanner.poll(t)
        if traj is None or self._states is None or t <= float(traj.t[0]) + 1e-9:
            return traj
        start = np.asarray(traj.x[0])[:, [0, 2]]
        off = np.hypot(*(self._states[:, [0, 2]] - start).T)
        if np.max(off) > self.replanner.settings.error_threshold_m:
            return traj
        shift = t - float(traj.t[0])
        self.shifted.append((t, shift))
        return dataclasses.replace(traj, t=np.asarray(traj.t) + shift)

    def consider(self, t: float, states, active) -> None:
        self._states = np.array(states, float).reshape(-1, 4)
        self.replanner.consider(t, states, active)


class RealtimeReplanner:
    """The replanning of a real-time loop that has no page (``magman run`` with the config's
    ``replan:`` enabled), as a real-time :class:`LiveSession` replans: a Replanner that never waits
    for a plan, planning in a :class:`PlanningProcess`, handed to the loop through
    :class:`LateStart` (:attr:`late_start`, the ``replanner`` of realtime.open_realtime_loop).

    Args: the scenario, the platform model, the control period [s] and the ``replan:`` settings.
    """

    def __init__(self, scenario, platform, period_s: float, settings: ReplanConfig):
        self.process = PlanningProcess()
        try:
            self.replanner = Replanner(scenario, platform, period_s, settings, blocking=False,
                                       executor=self.process)
        except BaseException:
            self.process.shutdown()
            raise
        self.late_start = LateStart(self.replanner)
        self._closed = False

    @property
    def records(self) -> list:
        """The replanner's ReplanRecords."""
        return list(self.replanner.records)

    def wait_ready(self, timeout_s: float = 60.0) -> bool:
        """Wait until the planning process has imported the planner (:meth:`PlanningProcess.wait_ready`)."""
        return self.process.wait_ready(timeout_s)

    def close(self) -> None:
        """Stop the replanner and end its planning process (idempotent)."""
        if not self._closed:
            self._closed = True
            self.replanner.close()
            self.process.shutdown()

    def say_records(self, say) -> None:
        """One line per replan (when, why, outcome, planning time, horizon, margin) and per plan started late."""
        for r in self.replanner.records:
            say(f"replan at {r.requested_s:.2f} s ({r.reason}): {r.outcome}, {1e3 * r.wall_time_s:.0f} ms, "
                f"horizon {r.horizon_s:.2f} s, margin {r.safety_margin_m * 1e3:.1f} mm")
        for t, shift in self.late_start.shifted:
            say(f"replan arrived {shift:.2f} s after its start: begun at {t:.2f} s")


class LiveSession:
    """One live closed loop (module docstring).

    Args:
        scenario, config, platform: the task, the system config (any ``kind``) and the platform model.
        trajectory: the first plan.
        meshcat: the Meshcat instance the page shows (None: no page; tests).
        realtime_rate: simulation only: 1.0 runs at wall-clock speed; 0 as fast as it goes, the
            replanner then awaiting each plan (tests).  Real-time systems always run at rate 1.
            The replanner's settings are the config's ``replan:`` section when enabled, else
            ReplanConfig's defaults (on real-time systems with ``error_threshold_m``
            :data:`REALTIME_ERROR_THRESHOLD_M`).
        config_path: the system config's file, for error messages.
        page: the :class:`~magman_drake.live_page.StatusPage` that shows the status lines (or None).
        page_grace_s: how long [s, wall] the page may have no browser before it counts as closed.

    On ``emulated`` and ``hardware`` systems the platform is open from construction on (the
    coils stay off until :meth:`run`); :meth:`run` (or :meth:`close`) closes it.
    """

    def __init__(self, scenario, config, platform, trajectory, meshcat=None, realtime_rate: float = 1.0,
                 config_path: str = "<system config>", page=None, page_grace_s: float = PAGE_GRACE_S):
        self.realtime = config.kind != "simulation"
        settings = config.replan if config.replan.enabled else dataclasses.replace(
            ReplanConfig(), enabled=True, error_threshold_m=REALTIME_ERROR_THRESHOLD_M if self.realtime
            else ReplanConfig.error_threshold_m)
        self.scenario, self.config, self.platform, self.meshcat = scenario, config, platform, meshcat
        self.page = page
        self.planner_process = PlanningProcess() if self.realtime else None
        self.replanner = Replanner(scenario, platform, config.control_period_s, settings,
                                   blocking=not self.realtime and realtime_rate == 0.0,
                                   executor=self.planner_process)
        # a plan that does not wait (real time, or a simulation at a real-time rate) often arrives after
        # its start: LateStart begins it when it arrives if the balls still wait at its start
        self.late_start = LateStart(self.replanner) if not self.replanner.blocking else None
        self.desk = RequestDesk(self.replanner, self.late_start or self.replanner, platform,
                                config.control_period_s, say=self._status)
        self.simulator = self.end = None
        self.stopped_by = ""
        self.say = print  # where the status lines go (run's ``say``)
        self.status_lines: list[str] = []  # every status line said, with its loop time
        self._context = None
        if self.realtime:
            self._open_realtime(trajectory, config_path)
        else:
            self._open_simulation(trajectory, realtime_rate)
        self.source = self.loop.systems["trajectory_source"]
        self.watch = PageWatch(meshcat, page_grace_s)
        self._shown = 0
        self._drawn = None  # (goals, obstacles) last drawn
        self._preview = None  # the sliders' values last previewed
        self._ball = None  # the ball slider's last value
        if meshcat is not None:
            try:
                draw_scene(meshcat, platform, scenario.obstacles, trajectory)
                self._add_controls()
                self._draw_page()
            except BaseException:
                self.close()
                raise

    def _open_simulation(self, trajectory, realtime_rate: float) -> None:
        from pydrake.systems.analysis import Simulator


        self.loop = build_closed_loop(self.config, self.platform, trajectory, meshcat=self.meshcat,
                                      disturbances=self.scenario.disturbances, replanner=self.desk)
        self.simulator = Simulator(self.loop.diagram)
        self.simulator.set_target_realtime_rate(realtime_rate)
        configure_simulator(self.simulator, self.config)
        self.simulator.Initialize()
        self._context = self.simulator.get_context()
        self._advance = physics_stepper(self.loop.systems, self.platform, self.config.plant)

    def _open_realtime(self, trajectory, config_path: str) -> None:
        collect_before_opening()
        try:
            self.loop = open_realtime_loop(self.config, self.platform, trajectory, meshcat=self.meshcat,
                                           config_path=config_path, replanner=self.desk,
                                           disturbances=self.scenario.disturbances)
        except BaseException:
            self._close_planner()
            raise
        self.planner_process.wait_ready()  # its imports must not compete with the first seconds of the run

    def _close_planner(self) -> None:
        self.replanner.close()
        if self.planner_process is not None:
            self.planner_process.shutdown()

    def _status(self, text: str) -> None:
        """A status line: to the terminal (``say``) and the page, with the loop time."""
        line = f"{self.desk.now_s:.2f} s  {text}"
        self.status_lines.append(line)
        self.say(line)
        if self.page is not None:
            self.page.post(line)

    def _add_controls(self) -> None:
        m = self.meshcat
        lo, hi = self.platform.plate_min, self.platform.plate_max
        rb = self.platform.ball_radius
        goal = self.replanner.goals[0]
        step = SLIDER_STEP_MM
        m.AddSlider(BALL, 0, max(self.scenario.num_balls - 1, 0), 1, 0)
        m.AddSlider(GOAL_X, _mm(lo[0] + rb), _mm(hi[0] - rb), step, _mm(goal[0]))
        m.AddSlider(GOAL_Y, _mm(lo[1] + rb), _mm(hi[1] - rb), step, _mm(goal[1]))
        m.AddButton(MOVE)
        centre = 0.5 * (lo + hi)
        m.AddSlider(OBSTACLE_X, _mm(lo[0]), _mm(hi[0]), step, _mm(centre[0]))
        m.AddSlider(OBSTACLE_Y, _mm(lo[1]), _mm(hi[1]), step, _mm(centre[1]))
        r_lo, r_hi, r0 = OBSTACLE_RADIUS_M
        m.AddSlider(OBSTACLE_R, _mm(r_lo), _mm(r_hi), step, _mm(r0))
        m.AddButton(ADD_OBSTACLE)
        m.AddButton(REMOVE_OBSTACLE)
        m.AddButton(STOP)
        self._clicks = {b: m.GetButtonClicks(b) for b in (MOVE, ADD_OBSTACLE, REMOVE_OBSTACLE, STOP)}
        self._ball = 0

    @property
    def time_s(self) -> float:
        """Loop time [s] (of the last chunk on a real-time system)."""
        return float(self._context.get_time()) if self._context is not None else 0.0

    def move_goal(self, ball: int, goal_m) -> str:
        """Give ball ``ball`` the goal ``goal_m`` (2,) [m] (RequestDesk.move_goal: refused at once, or
        the next control tick replans); the status line said."""
        return self.desk.move_goal(int(ball), np.asarray(goal_m, float)).said[-1]

    def add_obstacle(self, centre_m, radius_m: float) -> str:
        """Add a circular obstacle (centre (2,) [m], radius [m]) to those the replanner plans around
        (RequestDesk.add_obstacle: refused when it would cover a ball or a goal); the status line."""
        out = self.desk.add_obstacle(centre_m, radius_m).said[-1]
        self._draw_page()
        return out

    def remove_obstacle(self, near_m) -> str:
        """Remove the obstacle under ``near_m`` (2,) [m] (RequestDesk.remove_obstacle; none there:
        the status line says so); the status line."""
        out = self.desk.remove_obstacle(near_m).said[-1]
        self._draw_page()
        return out

    @property
    def switches(self) -> list:
        """``(loop time [s], reason)`` of every switch to a new plan so far."""
        if self._context is None:
            return []
        return list(self.source.active(self.source.GetMyContextFromRoot(self._context)).switches)

    def _draw_switches(self) -> None:
        active = self.source.active(self.source.GetMyContextFromRoot(self._context))
        if self.meshcat is not None and len(active.switches) != self._shown:
            self._shown = len(active.switches)
            draw_reference(self.meshcat, active.trajectory)

    def _draw_page(self, ball: int | None = None, goal_m=None, obstacle=None) -> None:
        """Draw the goals and obstacles where they changed, and the sliders' previews where they moved."""
        m = self.meshcat
        if m is None:
            return
        goals, obstacles = np.array(self.replanner.goals), self.replanner.obstacles
        drawn = (goals.round(6).tolist(), [repr(o) for o in obstacles])
        if drawn != self._drawn:
            self._drawn = drawn
            draw_goals(m, self.platform, goals)
            draw_obstacles(m, obstacles)
        if ball is None:
            return
        preview = (ball, np.round(goal_m, 6).tolist(), np.round(obstacle[0], 6).tolist(), round(obstacle[1], 6),
                   drawn)
        if preview != self._preview:
            self._preview = preview
            if 0 <= ball < len(goals):
                draw_preview_goal(m, self.platform, ball, goal_m, self.desk.judge_goal(ball, goal_m) is not None)
            circle = Circle(np.asarray(obstacle[0], float), float(obstacle[1]))
            draw_preview_obstacle(m, circle.center, circle.radius, self.desk.judge_obstacle(circle) is not None)

    def step(self, duration_s: float = CHUNK_S) -> None:
        """Simulation: run the loop ``duration_s`` [s] further and draw a plan it switched to."""
        if self.realtime:
            raise RuntimeError("LiveSession.step: a real-time session runs with run()")
        self._advance(self.simulator, self.time_s + duration_s)
        self._draw_switches()

    def _sliders_m(self, *names) -> np.ndarray:
        return np.array([1e-3 * self.meshcat.GetSliderValue(n) for n in names])

    def _clicked(self, button: str) -> bool:
        n = self.meshcat.GetButtonClicks(button)
        if n > self._clicks.get(button, 0):
            self._clicks[button] = n
            return True
        return False

    def poll_page(self) -> bool:
        """Act on the page: the goal sliders follow the ball slider, the buttons' requests go to
        the desk, the previews follow the sliders; False (and ``stopped_by`` set) once Stop was
        pressed or the page was closed."""
        m = self.meshcat
        if m is None or self.stopped_by:
            return not self.stopped_by
        ball = int(round(m.GetSliderValue(BALL)))
        if ball != self._ball:
            self._ball = ball
            if 0 <= ball < len(self.replanner.goals):
                g = self.replanner.goals[ball]
                m.SetSliderValue(GOAL_X, _mm(g[0]))
                m.SetSliderValue(GOAL_Y, _mm(g[1]))
        clicked = {b: self._clicked(b) for b in (MOVE, ADD_OBSTACLE, REMOVE_OBSTACLE)}  # then the sliders' values
        goal = self._sliders_m(GOAL_X, GOAL_Y)
        centre, radius = self._sliders_m(OBSTACLE_X, OBSTACLE_Y), float(self._sliders_m(OBSTACLE_R)[0])
        if clicked[MOVE]:
            self.move_goal(ball, goal)
        if clicked[ADD_OBSTACLE]:
            self.add_obstacle(centre, radius)
        if clicked[REMOVE_OBSTACLE]:
            self.remove_obstacle(centre)
        self._draw_page(ball, goal, (centre, radius))
        if self._clicked(STOP):
            self.stopped_by = STOP_PRESSED
        elif self.watch.closed():
            self.stopped_by = PAGE_CLOSED
        return not self.stopped_by

    def stop(self) -> None:
        """What the Stop button does: the session ends at its next look at the page."""
        self.stopped_by = self.stopped_by or STOP_PRESSED

    def _between_chunks(self, context):
        """run_realtime's hook: draw a new plan, act on the page; the reason to end, or None."""
        self._context = context
        self._draw_switches()
        return None if self.poll_page() else self.stopped_by

    def run(self, duration_s: float, say=print) -> dict:
        """Run until Stop, the page closed, ``duration_s`` [s] of loop time, a signal or (real time)
        a fault; the log of the session (real time: also ``self.end``, realtime.RealtimeEnd).  The
        page then says that the session has ended, and why."""
        self.say = say
        if self.page is not None:
            self.page.set_state(f"running ({self.config.kind}, at most {duration_s:g} s)")
        ended = "the session has ended"
        try:
            if self.realtime:
                self.end = run_realtime(self.loop, duration_s, say=say, between_chunks=self._between_chunks,
                                        chunk_s=CHUNK_S)
                log = self.end.log
                ended += f": {self.end.fault or self.stopped_by or 'its duration is over'}"
            else:
                log = self._run_simulation(duration_s, say)
                ended += f": {self.stopped_by or 'its duration is over'}"
        except BaseException as e:
            ended += f": {type(e).__name__} {e}".rstrip()
            raise
        finally:
            self._close_planner()
            if self.page is not None:
                self.page.end(ended)
            if self.meshcat is not None:
                self.meshcat.DeleteAddedControls()
                self.meshcat.Delete(f"{ROOT}/preview")
        for r in self.replanner.records:
            say(f"replan at {r.requested_s:.2f} s ({r.reason}): {r.outcome}")
        say(ended)
        return log

    def _run_simulation(self, duration_s: float, say) -> dict:
        t_end = self.time_s + duration_s
        try:
            while self.time_s < t_end - 1e-9 and self.poll_page():
                self.step(min(CHUNK_S, t_end - self.time_s))
        except KeyboardInterrupt:
            self.stopped_by = "interrupted (Ctrl+C)"
            say("magman: live session interrupted")
        return collect_log(self.loop, self.simulator.get_context())

    def report(self) -> dict:
        """What the session did (any system): how it ended, the goals and the final distances to
        them [m], the obstacles, the requests and the replans; on a real-time system also the run's
        report (realtime.RealtimeEnd.report: fault, coils_off_confirmed, exit_status, ...)."""
        errors = self.final_errors_m()
        out = {"scenario": self.scenario.name, "system_kind": self.config.kind, "duration_s": self.time_s,
               "stopped_by": self.stopped_by, "goals_m": np.asarray(self.replanner.goals).tolist(),
               "final_errors_m": [float(e) for e in errors],
               "obstacles": [_obstacle_json(o) for o in self.replanner.obstacles],
               "requests": [{"asked_s": r.asked_s, "request": r.text, "state": r.state, "reason": r.reason}
                            for r in self.desk.requests],
               "replans": [{"requested_s": r.requested_s, "reason": r.reason, "outcome": r.outcome,
                            "wall_time_s": r.wall_time_s, "horizon_s": r.horizon_s}
                           for r in self.replanner.records],
               "status_lines": list(self.status_lines)}
        if self.end is not None:
            out.update(self.end.report)
        return out

    def close(self) -> None:
        """Stop the replanner and (real time) close the platform, coils off (idempotent)."""
        self._close_planner()
        session = getattr(self.loop, "hardware_session", None) if hasattr(self, "loop") else None
        if session is not None:
            session.close()

    def final_errors_m(self) -> np.ndarray:
        """Per-ball distance [m] from its (possibly moved) goal: of the true position in
        simulation, of the last measured position on a real-time system."""
        if self.realtime:
            log = self.end.log if self.end is not None else None
            if log is None or not len(log["t"]):
                return np.full(len(self.replanner.goals), np.nan)
            p = np.asarray(log["measured"])[-1]
            return np.hypot(p[:, 0] - self.replanner.goals[:, 0], p[:, 1] - self.replanner.goals[:, 1])
        plant = self.loop.systems["ball_plant"]
        x = plant.GetOutputPort("ball_states").Eval(plant.GetMyContextFromRoot(self.simulator.get_context()))
        s = np.asarray(x).reshape(-1, 4)
        return np.hypot(s[:, 0] - self.replanner.goals[:, 0], s[:, 2] - self.replanner.goals[:, 1])


def _obstacle_json(obstacle) -> dict:
    """An obstacle for the report: ``{"circle": {"center_m", "radius_m"}}`` or ``{"rectangle": {"min_m", "max_m"}}``."""
    if isinstance(obstacle, Circle):
        return {"circle": {"center_m": np.asarray(obstacle.center).tolist(), "radius_m": float(obstacle.radius)}}
    return {"rectangle": {"min_m": np.asarray(obstacle.min).tolist(), "max_m": np.asarray(obstacle.max).tolist()}}


def _mm(v_m: float) -> float:
    """A length [m] in mm for a slider, on its step (no float noise in the page's value boxes)."""
    return round(float(v_m) * 1e3 / SLIDER_STEP_MM) * SLIDER_STEP_MM


def wait_for_page(meshcat, say=print, poll_s: float = 0.1, timeout_s: float = 3600.0) -> None:
    """Block until a browser has the page open (or ``timeout_s`` [s])."""
    t0 = time.monotonic()
    while meshcat.GetNumActiveConnections() == 0 and time.monotonic() - t0 < timeout_s:
        time.sleep(poll_s)
