"""The closed loop as a Drake diagram: a station and a controller, connected.

    controller (trajectory source, estimator, tracker, allocator) --coil_currents--> station
    station (simulated physics + sensor, or the MagmanHardware block) --ball_positions--> controller

``assemble_closed_loop(config, platform, trajectory, station, controller)`` adds both
(station.make_station, controller.make_controller), connects them, and adds the
loggers and the optional Meshcat visualiser.  :func:`build_closed_loop` builds all
three from a config in one call.
"""

import time
from dataclasses import dataclass, field

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import LogVectorOutput

from magman_drake.config import SystemConfig, apply_platform_overrides
from magman_drake.controller import Controller, make_controller
from magman_drake.model.contacts import Contacts
from magman_drake.model.platform import Platform
from magman_drake.model.plant import configure_simulator, physics_stepper
from magman_drake.station import Station, make_station
from magman_drake.trajectory import Trajectory
from magman_drake.visualization import MeshcatPlatformVisualizer


@dataclass
class ClosedLoop:
    """A built closed loop and handles to the blocks a caller needs.

    Attributes:
        diagram: the root Diagram (``station`` and ``controller`` subdiagrams, loggers).
        config, platform, trajectory: what it was built from (on hardware with homing,
            the trajectory actually tracked).
        systems: leaf systems by name, of the station and the controller.
        loggers: VectorLogSinks by log name (see run_closed_loop).
        visualizer: the MeshcatPlatformVisualizer, or None.
        hardware_session: the station's HardwareSession (hardware, emulated), else None.
        gain: the LQR gain (2, 4) of one ball.
        station, controller: the two halves.
        last_log: the log of the last run_closed_loop, also a partial one when the run was
            interrupted (None before any run).
    """

    diagram: object
    config: SystemConfig
    platform: Platform
    trajectory: Trajectory
    systems: dict
    loggers: dict
    visualizer: object = None
    hardware_session: object = None
    gain: np.ndarray = field(default_factory=lambda: np.zeros((2, 4)))
    station: Station = None
    controller: Controller = None
    last_log: dict = None

    @property
    def num_balls(self) -> int:
        return self.trajectory.num_balls

    def ball_contacts(self):
        """The ball-ball contacts the physics recorded (model.contacts.BallContact.as_dict, times [s]
        from the run's start): a simulated station's contact forces, the emulated platform's
        physics (times from its first set-currents packet); None on hardware (no truth)."""
        touch = self.systems.get("contact_forces")
        if touch is not None:
            return [c.as_dict() for c in touch.ball_contacts]
        if self.station is not None and self.station.has_truth:
            return []  # a simulated station without any contact law
        emulator = getattr(self.hardware_session, "emulator", None)
        if emulator is None:
            return None
        t0 = emulator.t_first_set
        out = []
        for c in emulator.ball_contacts:
            c = dict(c)
            if t0 is not None:
                c["start_s"] -= t0
                c["end_s"] = None if c["end_s"] is None else c["end_s"] - t0
            out.append(c)
        return out


def assemble_closed_loop(config: SystemConfig, platform: Platform, trajectory: Trajectory, station: Station,
                         controller: Controller, *, meshcat=None, monitors=()) -> ClosedLoop:
    """Connect ``controller`` and ``station`` into the closed loop, with loggers and a visualiser.

    Args:
        config: the system config both were built from.
        platform: the platform model (used by the logs and the visualiser).
        trajectory: the trajectory the controller tracks.
        station: from station.make_station.
        controller: from controller.make_controller.
        meshcat: a Meshcat instance to animate into, or None.
        monitors: systems with an input ``ball_states`` (4M) that watch the station's true
            states (simulation only), e.g. bars.XylophoneBars recording strikes.
    """
    ts = config.control_period_s
    builder = DiagramBuilder()
    plant = builder.AddNamedSystem("station", station.diagram)
    ctrl = builder.AddNamedSystem("controller", controller.diagram)
    builder.Connect(ctrl.GetOutputPort("coil_currents"), plant.GetInputPort("coil_currents"))
    builder.Connect(plant.GetOutputPort("ball_positions"), ctrl.GetInputPort("ball_positions"))
    watched = {}
    for monitor in monitors:
        if not station.has_truth:
            raise ValueError(f"monitor {monitor.get_name()}: the {station.kind} station has no true ball_states")
        builder.AddSystem(monitor)
        builder.Connect(plant.GetOutputPort("ball_states"), monitor.GetInputPort("ball_states"))
        watched[monitor.get_name()] = monitor

    loggers = {
        "x_ref": LogVectorOutput(ctrl.GetOutputPort("reference_states"), builder, ts),
        "x_hat": LogVectorOutput(ctrl.GetOutputPort("estimated_states"), builder, ts),
        "forces_desired": LogVectorOutput(ctrl.GetOutputPort("desired_forces"), builder, ts),
        "currents": LogVectorOutput(ctrl.GetOutputPort("coil_currents"), builder, ts),
        "measured": LogVectorOutput(plant.GetOutputPort("ball_positions"), builder, ts),
    }
    if station.has_truth:
        loggers["x"] = LogVectorOutput(plant.GetOutputPort("ball_states"), builder, ts)
        loggers["forces"] = LogVectorOutput(plant.GetOutputPort("forces"), builder, ts)

    visualizer = None
    if meshcat is not None:
        visualizer = builder.AddNamedSystem("meshcat_visualizer", MeshcatPlatformVisualizer(
            meshcat, platform, trajectory.num_balls, frames_per_second=config.visualization.frames_per_second))
        shown = plant.GetOutputPort("ball_states") if station.has_truth else ctrl.GetOutputPort("estimated_states")
        builder.Connect(shown, visualizer.GetInputPort("ball_states"))
        builder.Connect(ctrl.GetOutputPort("coil_currents"), visualizer.GetInputPort("coil_currents"))

    diagram = builder.Build()
    diagram.set_name("magman_closed_loop")
    return ClosedLoop(diagram=diagram, config=config, platform=platform, trajectory=trajectory,
                      systems={**station.systems, **controller.systems, **watched}, loggers=loggers, visualizer=visualizer,
                      hardware_session=station.hardware_session, gain=controller.gain, station=station,
                      controller=controller)


def build_closed_loop(config: SystemConfig, platform: Platform, trajectory: Trajectory, *,
                      meshcat=None, config_path: str = "<system config>", contacts: Contacts | None = None,
                      disturbances=(), replanner=None) -> ClosedLoop:
    """The controller, the station and the closed loop of ``config`` in one call.

    Args:
        config: the system config (``kind`` simulation, hardware or emulated).
        platform: the platform model (the config's platform with scenario overrides).
        trajectory: the reference (x*, u*) to track; x*[0] is the initial state.
        meshcat: a Meshcat instance to animate into, or None.
        config_path: used in error messages naming the config file.
        contacts: the station's contacts; default ``Contacts.from_config(config)``.
        disturbances: pushes and holds the simulated station applies (model.disturbances).
        replanner: a planning.replan.Replanner for the controller, or None.
    """
    controller = make_controller(config, platform, trajectory, replanner=replanner)
    # hardware opened last, so the first tick follows the first frame closely
    station = make_station(config, platform, trajectory.x[0], contacts=contacts, config_path=config_path,
                           disturbances=disturbances)
    try:
        return assemble_closed_loop(config, platform, trajectory, station, controller, meshcat=meshcat)
    except BaseException:
        if station.hardware_session is not None:
            station.hardware_session.close()
        raise


def loop_simulator(loop: ClosedLoop, realtime_rate: float = 0.0):
    """(simulator, advance): an initialised Simulator of the loop's diagram with the physics'
    integrator settings and the real-time rate ``realtime_rate`` (0: as fast as it goes), and
    ``advance(simulator, t)``, which steps it to ``t`` [s] applying the disturbances at their times."""
    simulator = Simulator(loop.diagram)
    simulator.set_target_realtime_rate(realtime_rate)
    configure_simulator(simulator, loop.config)
    simulator.Initialize()
    return simulator, physics_stepper(loop.systems, loop.platform, loop.config.plant)


def advance_with_progress(simulator, advance, duration_s: float, progress=None, every_s: float = 0.5):
    """Advance ``simulator`` to ``duration_s`` [s] in steps of ``every_s`` simulated seconds with
    ``advance(simulator, t)``, telling ``progress`` (a callable taking one line) after each step.
    Returns (wall time [s], the exception that stopped it, or None): the caller keeps what was
    recorded in either case and re-raises."""
    t_start = time.perf_counter()
    try:
        t = 0.0
        while t < duration_s - 1e-12:
            t = min(duration_s, t + every_s)
            advance(simulator, t)
            if progress is not None:
                progress(f"t = {t:5.2f} / {duration_s:.2f} s simulated, "
                         f"{time.perf_counter() - t_start:6.2f} s wall")
    except BaseException as e:  # keep what was recorded, then re-raise
        return time.perf_counter() - t_start, e
    return time.perf_counter() - t_start, None


def run_closed_loop(loop: ClosedLoop, duration_s: float, *, realtime_rate: float = 0.0,
                    progress=None, progress_every_s: float = 0.5) -> dict:
    """Simulate (or run on hardware) for ``duration_s`` and return the log.

    The log samples every control period, SI units: ``t`` (S,), ``x`` (S, M, 4)
    true state (simulation only; on hardware the estimate), ``x_ref``, ``x_hat``
    (S, M, 4), ``forces_desired`` (S, M, 2), ``forces`` (S, M, 2) the force acting
    on each ball (on hardware: the model force at the measured position),
    ``currents`` (S, K) [A] held over the period ending at ``t``, ``coils`` (K, 2),
    and ``wall_time_s``.  The log is also stored in ``loop.last_log``; if the run is
    interrupted, the partial log is stored there with ``interrupted`` True and the
    exception is re-raised.
    """
    simulator, advance = loop_simulator(loop, realtime_rate)
    wall, interrupted = advance_with_progress(simulator, advance, duration_s, progress, progress_every_s)
    log = collect_log(loop, simulator.get_context())
    log["wall_time_s"] = np.array(wall)
    log["interrupted"] = np.array(interrupted is not None)
    loop.last_log = log
    if interrupted is not None:
        raise interrupted
    return log


def collect_log(loop: ClosedLoop, root_context) -> dict:
    """The recorded signals as arrays (see run_closed_loop)."""
    m = loop.num_balls
    out = {}
    times = {}
    for name, logger in loop.loggers.items():
        data = logger.FindLog(root_context)
        out[name] = data.data().T.copy()
        times[name] = data.sample_times().copy()
    # The loggers publish on the same 10 ms grid, but one that fires at the final
    # time can hold one sample more than another: keep the common samples.
    s = min(t.shape[0] for t in times.values())
    for name in times:
        out[name] = out[name][:s]
    out["t"] = next(iter(times.values()))[:s]
    for name in ("x_ref", "x_hat"):
        out[name] = out[name].reshape(s, m, 4)
    out["forces_desired"] = out["forces_desired"].reshape(s, m, 2)
    measured = out.pop("measured").reshape(s, m, 2)
    if "x" in out:
        out["x"] = out["x"].reshape(s, m, 4)
        out["forces"] = out["forces"].reshape(s, m, 2)
    else:
        out["x"] = out["x_hat"].copy()
        out["forces"] = np.stack([loop.platform.forces(measured[k], out["currents"][k]) for k in range(s)]) \
            if s else np.zeros((0, m, 2))
    out["measured"] = measured
    out["coils"] = loop.platform.coil_positions.copy()
    return out


def scenario_platform(config: SystemConfig, overrides: dict) -> Platform:
    """The Platform of ``config`` with a scenario's platform overrides applied."""
    return Platform(apply_platform_overrides(config.platform, overrides))
