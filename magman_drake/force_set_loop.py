"""The closed loop of a :class:`~magman_drake.model.force_set_platform.ForceSetPlatform` (DEPMan,
AcouMan) as a Drake diagram, through the platform's interface alone:

    controller: trajectory source, delayed Kalman estimator, LQR tracker (force clipped to the
        disc |u| <= max_lateral_force_n), the platform's allocator --inputs, input_detail--> station
    station: the objects (ForceSetPlant: the inputs' force held over each period, exact dynamics)
        and the position sensor (noise, the platform's measurement delay) --ball_positions--> controller

``build_force_set_loop(platform, trajectory, config, meshcat=None)`` builds it;
``run_force_set_loop(loop, duration_s)`` simulates it and returns the log, with the keys of
MagMan's ``diagram.run_closed_loop`` (so that ``analysis.metrics.tracking_metrics`` reads it)
and the platform's inputs.  SI units inside; the tracker's weights are in the platform's own
units (:class:`ForceSetLoopConfig`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import LogVectorOutput

from magman_drake.config import ForceSetSystemConfig
from magman_drake.control.estimator import DelayedKalmanEstimator
from magman_drake.control.force_set_allocator import ForceSetAllocator
from magman_drake.control.tracker import LqrTracker, dynamics_lqr_gain
from magman_drake.diagram import advance_with_progress
from magman_drake.errors import MagmanError
from magman_drake.force_set_visualization import ForceSetVisualizer
from magman_drake.model.force_set_plant import ForceSetPlant
from magman_drake.model.sensor import PositionSensor
from magman_drake.trajectory import Trajectory, TrajectorySource


class ForceSetLoopError(MagmanError):
    """A loop that cannot be built from its config and trajectory (one line naming the field)."""


@dataclass
class ForceSetLoopConfig:
    """What a force-set platform's closed loop is built with (the platform gives the rest).

    control_period_s: [s] the controller's and the plant's period; None: the platform's
        (DEPMan 40 ms, AcouMan 20 ms).
    measurement_delay_s: [s] how late the sensor reports a position, a whole number of periods;
        None: the platform's (DEPMan 0, AcouMan 80 ms).  The estimator compensates it.
    noise_std_m: [m] the sensor's white Gaussian noise per axis (a camera: DEPMan ~1e-6,
        AcouMan ~2e-4).
    seed: the sensor noise's seed.
    q_position: the LQR's weight on a position error of one display unit (platform.display_unit:
        1 um on DEPMan, 1 mm on AcouMan), per axis and period.
    q_velocity: the weight on a velocity error of one display unit per second (second-order
        dynamics only).
    r_force: the weight on a force of ``max_lateral_force_n`` (the disc's radius), per axis.
    kalman_measurement_std_m: [m] the estimator's measurement noise; None: ``noise_std_m``, or
        1 % of the display unit if that is 0.
    kalman_force_std: the estimator's process noise, an unknown force held over a period, as a
        fraction of max_lateral_force_n.
    kalman_disturbance_std: the random walk per period of the estimated force disturbance, as a
        fraction of max_lateral_force_n.
    substeps: force evaluations per period in the plant (the force of held inputs changes as the
        objects move; 1: the force at the period's start held over the period).
    allocator_seed: the allocator's random starts.
    frames_per_second: [Hz] the Meshcat replay's frame rate.
    """

    control_period_s: float | None = None
    measurement_delay_s: float | None = None
    noise_std_m: float = 0.0
    seed: int = 0
    q_position: float = 1.0
    q_velocity: float = 1.0
    r_force: float = 100.0
    kalman_measurement_std_m: float | None = None
    kalman_force_std: float = 0.05
    kalman_disturbance_std: float = 0.01
    substeps: int = 4
    allocator_seed: int = 0
    frames_per_second: float = 25.0

    @classmethod
    def from_system(cls, config: ForceSetSystemConfig) -> "ForceSetLoopConfig":
        """The loop a system config (systems/depman.yaml, acouman.yaml) describes."""
        return cls(control_period_s=config.control_period_s, measurement_delay_s=config.sensor.measurement_delay_s,
                   noise_std_m=config.sensor.noise_std_m, seed=config.sensor.seed,
                   q_position=config.tracker.q_position, q_velocity=config.tracker.q_velocity,
                   r_force=config.tracker.r_force, kalman_measurement_std_m=config.estimator.measurement_std_m,
                   kalman_force_std=config.estimator.force_std, kalman_disturbance_std=config.estimator.disturbance_std,
                   substeps=config.substeps, allocator_seed=config.sensor.seed,
                   frames_per_second=config.visualization.frames_per_second)

    def period_s(self, platform) -> float:
        return float(self.control_period_s if self.control_period_s is not None else platform.control_period_s)

    def delay_s(self, platform) -> float:
        return float(self.measurement_delay_s if self.measurement_delay_s is not None
                     else platform.measurement_delay_s)

    def delay_steps(self, platform) -> int:
        """The measurement delay in whole control periods (ForceSetLoopError if it is not one)."""
        h, d = self.period_s(platform), self.delay_s(platform)
        n = int(round(d / h))
        if d < 0 or abs(n * h - d) > 1e-9 * max(1.0, d):
            raise ForceSetLoopError(f"measurement_delay_s: {d:g} s is not a whole number of control periods ({h:g} s)")
        return n

    def estimator_measurement_std_m(self, platform) -> float:
        if self.kalman_measurement_std_m is not None:
            return float(self.kalman_measurement_std_m)
        return float(self.noise_std_m) if self.noise_std_m > 0 else 0.01 * float(platform.display_unit[0])

    def check(self) -> None:
        """ForceSetLoopError naming the first field out of range."""
        checks = [
            ("control_period_s", self.control_period_s is None or self.control_period_s > 0, "must be > 0"),
            ("measurement_delay_s", self.measurement_delay_s is None or self.measurement_delay_s >= 0, "must be >= 0"),
            ("noise_std_m", self.noise_std_m >= 0, "must be >= 0"),
            ("q_position", self.q_position > 0, "must be > 0"),
            ("q_velocity", self.q_velocity >= 0, "must be >= 0"),
            ("r_force", self.r_force > 0, "must be > 0"),
            ("kalman_measurement_std_m", self.kalman_measurement_std_m is None or self.kalman_measurement_std_m > 0,
             "must be > 0"),
            ("kalman_force_std", self.kalman_force_std > 0, "must be > 0"),
            ("kalman_disturbance_std", self.kalman_disturbance_std >= 0, "must be >= 0"),
            ("substeps", isinstance(self.substeps, int) and self.substeps >= 1, "must be an integer >= 1"),
            ("frames_per_second", self.frames_per_second > 0, "must be > 0"),
        ]
        for name, ok, what in checks:
            if not ok:
                raise ForceSetLoopError(f"{name}: {what}, got {getattr(self, name)!r}")


@dataclass
class ForceSetLoop:
    """A built closed loop of a force-set platform and handles to its blocks.

    Attributes:
        diagram: the root Diagram (``station`` and ``controller`` subdiagrams, the loggers and the
            optional ``meshcat_visualizer``).
        platform, trajectory, config: what it was built from.
        systems: the leaf systems by name: ``plant``, ``position_sensor`` (station),
            ``trajectory_source``, ``estimator``, ``tracker``, ``allocator`` (controller).
        loggers: VectorLogSinks by log name (run_force_set_loop).
        gain: the LQR gain (2, w) of one object, SI.
        visualizer: the ForceSetVisualizer, or None.
        last_log: the log of the last run (also a partial one of an interrupted run).
    """

    diagram: Diagram
    platform: object
    trajectory: Trajectory
    config: ForceSetLoopConfig
    systems: dict
    loggers: dict
    gain: np.ndarray
    visualizer: object = None
    last_log: dict = None

    @property
    def num_objects(self) -> int:
        return self.trajectory.num_balls

    @property
    def period_s(self) -> float:
        return self.config.period_s(self.platform)

    def ball_contacts(self):
        """None: the objects' physics has no contact model (metrics.contact_summary's "unknown";
        a collision is then judged from the logged centres alone)."""
        return None


def force_set_gain(platform, config: ForceSetLoopConfig) -> np.ndarray:
    """The LQR gain (2, w) [SI] of one of ``platform``'s objects with ``config``'s weights."""
    return dynamics_lqr_gain(platform.dynamics, config.period_s(platform), float(platform.display_unit[0]),
                             float(platform.max_lateral_force_n), config.q_position, config.q_velocity, config.r_force)


def make_force_set_controller(platform, trajectory: Trajectory, config: ForceSetLoopConfig):
    """(diagram, systems, gain): the controller (module docstring).  Ports: input
    ``ball_positions`` (2M) [m]; outputs ``inputs`` (K), ``input_detail`` (D),
    ``reference_states``, ``estimated_states`` (w M), ``desired_forces``, ``allocated_forces`` (2M)
    [N], ``allocation_status`` (2)."""
    m, h, dyn = trajectory.num_balls, config.period_s(platform), platform.dynamics
    fmax = float(platform.max_lateral_force_n)
    gain = force_set_gain(platform, config)
    warm = trajectory.inputs[0] if trajectory.inputs is not None and trajectory.inputs.shape[1] == \
        platform.actuator_positions.shape[0] else None
    builder = DiagramBuilder()
    source = builder.AddNamedSystem("trajectory_source", TrajectorySource(trajectory))
    estimator = builder.AddNamedSystem("estimator", DelayedKalmanEstimator(
        dyn, m, h, measurement_std_m=config.estimator_measurement_std_m(platform),
        force_std_n=config.kalman_force_std * fmax, disturbance_std_n=config.kalman_disturbance_std * fmax,
        delay_steps=config.delay_steps(platform), initial_states=trajectory.x[0]))
    tracker = builder.AddNamedSystem("tracker", LqrTracker(gain, m, max_force_n=fmax))
    allocator = builder.AddNamedSystem("allocator", ForceSetAllocator(
        platform, m, h, trajectory.positions()[0], trajectory.u[0], warm_start=warm, seed=config.allocator_seed))
    builder.ExportInput(estimator.GetInputPort("ball_positions"), "ball_positions")
    builder.Connect(allocator.GetOutputPort("allocated_forces"), estimator.GetInputPort("applied_forces"))
    builder.Connect(estimator.GetOutputPort("estimated_states"), tracker.GetInputPort("estimated_states"))
    builder.Connect(source.GetOutputPort("reference_states"), tracker.GetInputPort("reference_states"))
    builder.Connect(source.GetOutputPort("reference_forces"), tracker.GetInputPort("reference_forces"))
    builder.Connect(tracker.GetOutputPort("desired_forces"), allocator.GetInputPort("desired_forces"))
    builder.Connect(estimator.GetOutputPort("estimated_states"), allocator.GetInputPort("estimated_states"))
    for name in ("inputs", "input_detail", "allocated_forces", "allocation_status"):
        builder.ExportOutput(allocator.GetOutputPort(name), name)
    builder.ExportOutput(source.GetOutputPort("reference_states"), "reference_states")
    builder.ExportOutput(estimator.GetOutputPort("estimated_states"), "estimated_states")
    builder.ExportOutput(tracker.GetOutputPort("desired_forces"), "desired_forces")
    diagram = builder.Build()
    diagram.set_name("controller")
    return diagram, dict(trajectory_source=source, estimator=estimator, tracker=tracker, allocator=allocator), gain


def make_force_set_station(platform, initial_states, config: ForceSetLoopConfig, detail_layout):
    """(diagram, systems): the simulated station.  Ports: inputs ``inputs`` (K), ``input_detail``
    (D); outputs ``ball_positions`` (2M) [m] (measured: noisy, delayed), ``ball_states`` (w M)
    (true), ``forces`` (2M) [N] (true, acting now)."""
    dyn = platform.dynamics
    x0 = np.asarray(initial_states, dtype=float).reshape(-1, dyn.state_width)
    m, h = x0.shape[0], config.period_s(platform)
    builder = DiagramBuilder()
    plant = builder.AddNamedSystem("plant", ForceSetPlant(platform, m, x0, h, config.substeps, detail_layout))
    sensor = builder.AddNamedSystem("position_sensor", PositionSensor(
        m, period_s=h, noise_std_m=config.noise_std_m, delay_steps=config.delay_steps(platform), seed=config.seed,
        initial_positions=dyn.positions(x0)))
    builder.Connect(plant.GetOutputPort("ball_positions"), sensor.GetInputPort("true_positions"))
    builder.ExportInput(plant.GetInputPort("inputs"), "inputs")
    builder.ExportInput(plant.GetInputPort("input_detail"), "input_detail")
    builder.ExportOutput(sensor.GetOutputPort("ball_positions"), "ball_positions")
    builder.ExportOutput(plant.GetOutputPort("ball_states"), "ball_states")
    builder.ExportOutput(plant.GetOutputPort("forces"), "forces")
    diagram = builder.Build()
    diagram.set_name("station")
    return diagram, dict(plant=plant, position_sensor=sensor)


def check_trajectory(platform, trajectory: Trajectory) -> None:
    """ForceSetLoopError if ``trajectory``'s states are not ``platform``'s (their width)."""
    w = platform.dynamics.state_width
    if trajectory.state_width != w:
        layout = "[x, y]" if w == 2 else "[x, xd, y, yd]"
        raise ForceSetLoopError(f"trajectory: x: {platform.name}'s states are {layout} ({w} per object), the "
                                f"trajectory's have {trajectory.state_width}")


def build_force_set_loop(platform, trajectory: Trajectory, config: ForceSetLoopConfig | None = None,
                         meshcat=None, obstacles=()) -> ForceSetLoop:
    """The closed loop tracking ``trajectory`` on ``platform`` (module docstring).

    Args:
        platform: a ForceSetPlatform.
        trajectory: the reference; x*[0] is the objects' true initial state (and the
            estimator's), its ``inputs[0]`` (if any) the allocator's first warm start.
        config: ForceSetLoopConfig (None: its defaults).
        meshcat: a Meshcat to draw the platform in and record the replay into (the scene at the
            platform's scale, force_set_visualization); None: no replay.
        obstacles: scenario Circles / Rectangles [m], drawn in the replay.
    """
    config = config if config is not None else ForceSetLoopConfig()
    config.check()
    check_trajectory(platform, trajectory)
    h = config.period_s(platform)
    ctrl_diagram, ctrl_systems, gain = make_force_set_controller(platform, trajectory, config)
    layout = ctrl_systems["allocator"].detail_layout
    station_diagram, station_systems = make_force_set_station(platform, trajectory.x[0], config, layout)
    builder = DiagramBuilder()
    station = builder.AddNamedSystem("station", station_diagram)
    ctrl = builder.AddNamedSystem("controller", ctrl_diagram)
    for name in ("inputs", "input_detail"):
        builder.Connect(ctrl.GetOutputPort(name), station.GetInputPort(name))
    builder.Connect(station.GetOutputPort("ball_positions"), ctrl.GetInputPort("ball_positions"))
    loggers = {name: LogVectorOutput(ctrl.GetOutputPort(port), builder, h) for name, port in (
        ("x_ref", "reference_states"), ("x_hat", "estimated_states"), ("forces_desired", "desired_forces"),
        ("inputs", "inputs"), ("forces_allocated", "allocated_forces"), ("allocation_status", "allocation_status"))}
    if layout.size:
        loggers["input_detail"] = LogVectorOutput(ctrl.GetOutputPort("input_detail"), builder, h)
    for name, port in (("measured", "ball_positions"), ("x", "ball_states"), ("forces", "forces")):
        loggers[name] = LogVectorOutput(station.GetOutputPort(port), builder, h)
    visualizer = None
    if meshcat is not None:
        visualizer = builder.AddNamedSystem("meshcat_visualizer", ForceSetVisualizer(
            meshcat, platform, trajectory, layout, frames_per_second=config.frames_per_second, obstacles=obstacles))
        builder.Connect(station.GetOutputPort("ball_states"), visualizer.GetInputPort("ball_states"))
        builder.Connect(ctrl.GetOutputPort("inputs"), visualizer.GetInputPort("inputs"))
        builder.Connect(ctrl.GetOutputPort("input_detail"), visualizer.GetInputPort("input_detail"))
    diagram = builder.Build()
    diagram.set_name(f"{platform.name.lower()}_closed_loop")
    return ForceSetLoop(diagram=diagram, platform=platform, trajectory=trajectory, config=config,
                        systems={**station_systems, **ctrl_systems}, loggers=loggers, gain=gain, visualizer=visualizer)


def run_force_set_loop(loop: ForceSetLoop, duration_s: float, *, realtime_rate: float = 0.0, progress=None,
                       progress_every_s: float = 0.5) -> dict:
    """Simulate ``loop`` for ``duration_s`` [s] at ``realtime_rate`` (0: as fast as it goes) and
    return its log (also in ``loop.last_log``; an interrupted run stores its partial log there
    with ``interrupted`` True and re-raises).  ``progress`` (a callable taking one line) is told
    every ``progress_every_s`` simulated seconds.  With a replay, its recording is published to
    the Meshcat at the end (also of an interrupted run); write the page with
    ``loop.visualizer.finish(html_path)`` or force_set_visualization.write_replay_html.

    The log samples every control period (SI units; w = the state width, 2 or 4):
    ``t`` (S,); ``x`` (S, M, w) the true states, ``x_ref``, ``x_hat`` (S, M, w); ``measured``
    (S, M, 2) what the sensor reported (delayed); ``forces_desired`` (S, M, 2) the tracker's
    request at t (acting over [t, t + period)); ``forces`` (S, M, 2) the true force acting at t
    (of the inputs held over the period ending at t); ``forces_allocated`` (S, M, 2) what the
    allocator's model said those inputs give; ``inputs`` (S, K) the inputs held over the period
    ending at t; ``actuators`` (K, 2) [m]; each array of the allocation's detail by its name
    (S, ...) (AcouMan: ``pressure_points`` (S, M, 3)); ``allocation_time_s`` (S,) the wall time
    of the allocation of those inputs (sample 0: the one done when the loop was built);
    ``allocation_success`` (S,) bool; ``allocation_failures`` the number of ticks that missed;
    ``wall_time_s``; ``interrupted``.
    """
    simulator = Simulator(loop.diagram)
    simulator.set_target_realtime_rate(realtime_rate)
    simulator.Initialize()
    wall, interrupted = advance_with_progress(simulator, lambda sim, t: sim.AdvanceTo(t), duration_s, progress,
                                              progress_every_s)
    log = collect_force_set_log(loop, simulator.get_context())
    log["wall_time_s"] = np.array(wall)
    log["interrupted"] = np.array(interrupted is not None)
    if loop.visualizer is not None:
        loop.visualizer.finish()  # publishes the recording (once)
    loop.last_log = log
    if interrupted is not None:
        raise interrupted
    return log


def collect_force_set_log(loop: ForceSetLoop, root_context) -> dict:
    """The recorded signals as arrays (run_force_set_loop)."""
    m, w = loop.num_objects, loop.platform.dynamics.state_width
    raw, times = {}, {}
    for name, logger in loop.loggers.items():
        data = logger.FindLog(root_context)
        raw[name], times[name] = data.data().T.copy(), data.sample_times().copy()
    s = min(t.shape[0] for t in times.values())  # a logger firing at the final time may hold one more
    raw = {k: v[:s] for k, v in raw.items()}
    out = {"t": next(iter(times.values()))[:s]}
    for name in ("x", "x_ref", "x_hat"):
        out[name] = raw[name].reshape(s, m, w)
    for name in ("measured", "forces_desired", "forces", "forces_allocated"):
        out[name] = raw[name].reshape(s, m, 2)
    out["inputs"] = raw["inputs"]
    out["actuators"] = np.asarray(loop.platform.actuator_positions, dtype=float).copy()
    layout = loop.systems["allocator"].detail_layout
    if layout.size:
        for k, shape in layout.fields:
            out[k] = np.stack([layout.unflatten(row)[k] for row in raw["input_detail"]]) if s else np.zeros((0,) + shape)
    status = raw["allocation_status"]
    out["allocation_time_s"] = status[:, 0].copy()
    out["allocation_success"] = status[:, 1] > 0.5
    out["allocation_failures"] = int(np.sum(~out["allocation_success"][1:]))
    return out


def default_duration_s(trajectory: Trajectory, settle_s: float = 1.0) -> float:
    """[s] the plan's duration and ``settle_s`` after it, rounded up to a whole 0.1 s."""
    return math.ceil((trajectory.duration + settle_s) * 10.0 - 1e-9) / 10.0
