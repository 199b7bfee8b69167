"""``magman live``: the closed loop in real time with the Meshcat page as its control panel.

The page gets a ``ball`` slider (which ball), ``goal x [m]`` and ``goal y [m]`` sliders, a
``Move goal`` button and a ``Stop`` button.  ``Move goal`` hands the chosen goal to the
:class:`~magman_drake.planning.replan.Replanner`, which plans from the measured state in its
worker while the loop keeps tracking the old plan; the trajectory source switches to the new
plan at a control tick once it is verified, and the page draws it.  ``Stop`` (or Ctrl+C, or the
duration) ends the session.  Simulated systems only: the loop runs at real-time rate.

:class:`LiveSession` is the session without the page loop, so tests (and other front ends) can
drive it: :meth:`LiveSession.move_goal` is what the button does.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
from pydrake.systems.analysis import Simulator

from magman_drake.config import ReplanConfig
from magman_drake.diagram import build_closed_loop, collect_log
from magman_drake.model.plant import configure_simulator, physics_stepper
from magman_drake.planning.replan import Replanner
from magman_drake.visualization import draw_reference, draw_scene

BALL, GOAL_X, GOAL_Y = "ball", "goal x [m]", "goal y [m]"
MOVE, STOP = "Move goal", "Stop"
CHUNK_S = 0.05  # simulated seconds between looks at the page


class LiveSession:
    """One live closed loop on a simulated system.

    Args:
        scenario, config, platform: the task, the system config (``kind: simulation``) and the
            platform model.
        trajectory: the first plan.
        meshcat: the Meshcat instance the page shows (None: no page; tests).
        realtime_rate: 1.0 runs at wall-clock speed; 0 as fast as it goes (tests).
    """

    def __init__(self, scenario, config, platform, trajectory, meshcat=None, realtime_rate: float = 1.0):
        settings = config.replan if config.replan.enabled else dataclasses.replace(ReplanConfig(), enabled=True)
        self.scenario, self.config, self.platform, self.meshcat = scenario, config, platform, meshcat
        self.replanner = Replanner(scenario, platform, config.control_period_s, settings,
                                   blocking=realtime_rate == 0.0)
        self.loop = build_closed_loop(config, platform, trajectory, meshcat=meshcat,
                                      disturbances=scenario.disturbances, replanner=self.replanner)
        self.source = self.loop.systems["trajectory_source"]
        self.simulator = Simulator(self.loop.diagram)
        self.simulator.set_target_realtime_rate(realtime_rate)
        configure_simulator(self.simulator, config)
        self.simulator.Initialize()
        self._advance = physics_stepper(self.loop.systems, platform, config.plant)
        self._shown = 0
        if meshcat is not None:
            draw_scene(meshcat, platform, scenario.obstacles, trajectory)
            self._add_controls()

    def _add_controls(self) -> None:
        m = self.meshcat
        lo, hi = self.platform.plate_min, self.platform.plate_max
        rb = self.platform.ball_radius
        goal = self.replanner.goals[0]
        m.AddSlider(BALL, 0, max(self.scenario.num_balls - 1, 0), 1, 0)
        m.AddSlider(GOAL_X, float(lo[0] + rb), float(hi[0] - rb), 0.0025, float(goal[0]))
        m.AddSlider(GOAL_Y, float(lo[1] + rb), float(hi[1] - rb), 0.0025, float(goal[1]))
        m.AddButton(MOVE)
        m.AddButton(STOP)
        self._clicks = {MOVE: 0, STOP: 0}

    @property
    def time_s(self) -> float:
        return float(self.simulator.get_context().get_time())

    def move_goal(self, ball: int, goal_m) -> None:
        """Give ball ``ball`` the goal ``goal_m`` (2,) [m]: the next control tick replans."""
        self.replanner.set_goal(int(ball), np.asarray(goal_m, float))

    def step(self, duration_s: float = CHUNK_S) -> None:
        """Run the loop ``duration_s`` [s] further and draw a plan it switched to."""
        self._advance(self.simulator, self.time_s + duration_s)
        active = self.source.active(self.source.GetMyContextFromRoot(self.simulator.get_context()))
        if self.meshcat is not None and len(active.switches) != self._shown:
            self._shown = len(active.switches)
            draw_reference(self.meshcat, active.trajectory)

    def poll_page(self) -> bool:
        """Act on the page's buttons; False once Stop was pressed."""
        m = self.meshcat
        if m is None:
            return True
        if m.GetButtonClicks(MOVE) > self._clicks[MOVE]:
            self._clicks[MOVE] = m.GetButtonClicks(MOVE)
            self.move_goal(round(m.GetSliderValue(BALL)), [m.GetSliderValue(GOAL_X), m.GetSliderValue(GOAL_Y)])
        return m.GetButtonClicks(STOP) == 0

    def run(self, duration_s: float, say=print) -> dict:
        """Run until Stop, ``duration_s`` [s] of loop time, or Ctrl+C; the log of the session."""
        t_end = self.time_s + duration_s
        try:
            while self.time_s < t_end - 1e-9 and self.poll_page():
                self.step(min(CHUNK_S, t_end - self.time_s))
        except KeyboardInterrupt:
            say("magman: live session interrupted")
        finally:
            self.replanner.close()
        for r in self.replanner.records:
            say(f"replan at {r.requested_s:.2f} s ({r.reason}): {r.outcome}")
        return collect_log(self.loop, self.simulator.get_context())

    def final_errors_m(self) -> np.ndarray:
        """Per-ball distance [m] of the true position from its (possibly moved) goal."""
        plant = self.loop.systems["ball_plant"]
        x = plant.GetOutputPort("ball_states").Eval(plant.GetMyContextFromRoot(self.simulator.get_context()))
        s = np.asarray(x).reshape(-1, 4)
        return np.hypot(s[:, 0] - self.replanner.goals[:, 0], s[:, 2] - self.replanner.goals[:, 1])


def wait_for_page(meshcat, say=print, poll_s: float = 0.1, timeout_s: float = 3600.0) -> None:
    """Block until a browser has the page open (or ``timeout_s`` [s])."""
    t0 = time.monotonic()
    while meshcat.GetNumActiveConnections() == 0 and time.monotonic() - t0 < timeout_s:
        time.sleep(poll_s)
