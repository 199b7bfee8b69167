"""The closed loop as a Drake diagram, built from one SystemConfig (DESIGN.md block diagram).

    trajectory source --x*, u*--> LQR tracker --desired_forces--> QP allocator --coil_currents-->
        [simulation: coil force field -> ball plant -> position sensor]
        [hardware / emulated: MagmanHardware (serial out, camera in)]
        --ball_positions--> filtered-derivative estimator --estimated_states--> LQR tracker

The simulated platform and the hardware block expose the same ports
(``coil_currents`` in, ``ball_positions`` out), so one factory builds either.
"""

import time
from dataclasses import dataclass, field

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import Adder, LogVectorOutput

from magman_drake.control.allocator import QpAllocator
from magman_drake.config import SystemConfig, apply_platform_overrides
from magman_drake.control.estimator import FilteredDerivativeEstimator, KalmanEstimator
from magman_drake.model.plant import BallPlant, CoilDriver, CoilForceField, coil_gains
from magman_drake.model.platform import Platform
from magman_drake.model.sensor import PositionSensor
from magman_drake.control.tracker import LqrTracker, MpcProblem, MpcTracker, lqr_gain
from magman_drake.trajectory import Trajectory, TrajectorySource


@dataclass
class ClosedLoop:
    """A built diagram and handles to the blocks a caller needs."""

    diagram: object
    config: SystemConfig
    platform: Platform
    trajectory: Trajectory
    systems: dict
    loggers: dict
    visualizer: object = None
    hardware_session: object = None
    gain: np.ndarray = field(default_factory=lambda: np.zeros((2, 4)))

    @property
    def num_balls(self) -> int:
        return self.trajectory.num_balls


def build_closed_loop(config: SystemConfig, platform: Platform, trajectory: Trajectory, *,
                      meshcat=None, config_path: str = "<system config>", extra_forces=(),
                      homing=None, emulator_bars=None) -> ClosedLoop:
    """Build the closed loop tracking ``trajectory`` on the platform described by ``config``.

    Args:
        config: the system config (``kind`` simulation, hardware or emulated).
        platform: the platform model (the config's platform with scenario overrides).
        trajectory: the reference (x*, u*) to track; x*[0] is the initial state.
        meshcat: a Meshcat instance to animate into, or None.
        config_path: used in error messages naming the config file.
        extra_forces: simulation only: LeafSystems with an input port ``ball_states``
            (4M) and an output port ``forces`` (2M) [N] (e.g. contact with obstacles);
            their forces are added to the coil field's on the plant's input.
        homing: hardware and emulated only: ``homing(measured (M, 2)) -> Trajectory``
            gives the trajectory to track from the balls' measured positions (found
            anywhere on the plate), e.g. a homing move followed by ``trajectory``.
    """
    m = trajectory.num_balls
    ts = config.control_period_s
    builder = DiagramBuilder()
    systems = {}
    hardware_session = None

    def open_hardware():
        from magman_drake.hardware.block import make_hardware_system

        return make_hardware_system(config, platform, m, trajectory.x[0][:, [0, 2]], config_path=config_path,
                                    search_anywhere=homing is not None, emulator_bars=emulator_bars)

    if config.kind != "simulation" and homing is not None:
        # The balls are found first; the move home is planned while the coils are off.
        hw, hardware_session = open_hardware()
        try:
            trajectory = homing(hardware_session.initial_positions)
        except BaseException:
            hardware_session.close()
            raise
    x0 = trajectory.x[0]
    p0 = x0[:, [0, 2]]

    source = builder.AddNamedSystem("trajectory_source", TrajectorySource(trajectory))
    gain = lqr_gain(platform, ts, config.tracker)
    if config.tracker.kind == "mpc":
        problem = MpcProblem(platform, ts, config.tracker, config.tracker.mpc_horizon_steps,
                             neighbourhood_radius_m=config.allocator.neighbourhood_radius_m,
                             regularization=config.allocator.regularization)
        tracker = builder.AddNamedSystem("tracker", MpcTracker(problem, trajectory, ts))
    else:
        tracker = builder.AddNamedSystem("tracker", LqrTracker(gain, m))
    allocator = builder.AddNamedSystem("qp_allocator", QpAllocator(
        platform, m, period_s=ts, regularization=config.allocator.regularization,
        neighbourhood_radius_m=config.allocator.neighbourhood_radius_m))
    est = config.estimator
    if est.kind == "kalman":
        estimator = builder.AddNamedSystem("estimator", KalmanEstimator(
            m, platform.m_eff, period_s=ts, measurement_std_m=est.kalman_measurement_std_m,
            force_std_n=est.kalman_force_std_n, disturbance_std_n=est.kalman_disturbance_std_n,
            initial_positions=p0))
    else:
        estimator = builder.AddNamedSystem("estimator", FilteredDerivativeEstimator(
            m, period_s=ts, time_constant_s=est.time_constant_s, initial_positions=p0))
    systems.update(trajectory_source=source, tracker=tracker, qp_allocator=allocator, estimator=estimator)

    if config.kind == "simulation":
        fx = config.plant
        field_ = builder.AddNamedSystem("coil_force_field", CoilForceField(
            platform, m, gains=coil_gains(platform.num_coils, fx) if fx.coil_gain_std else None,
            bias=fx.force_model_bias))
        plant = builder.AddNamedSystem("ball_plant", BallPlant(platform, m, initial_states=x0.ravel(), effects=fx))
        sensor = builder.AddNamedSystem("position_sensor", PositionSensor(
            m, period_s=ts, noise_std_m=config.sensor.noise_std_m, delay_steps=config.sensor.delay_steps,
            seed=config.sensor.seed, initial_positions=p0, drop_probability=config.sensor.drop_probability))
        currents_out = allocator.GetOutputPort("coil_currents")
        if fx.current_lag_s > 0 or fx.current_quantum_a > 0:
            driver = builder.AddNamedSystem("coil_driver", CoilDriver(
                platform.num_coils, lag_s=fx.current_lag_s, quantum_a=fx.current_quantum_a))
            builder.Connect(currents_out, driver.GetInputPort("commanded_currents"))
            currents_out = driver.GetOutputPort("coil_currents")
            systems["coil_driver"] = driver
        builder.Connect(currents_out, field_.GetInputPort("coil_currents"))
        builder.Connect(plant.GetOutputPort("ball_positions"), field_.GetInputPort("ball_positions"))
        if extra_forces:
            adder = builder.AddNamedSystem("force_sum", Adder(1 + len(extra_forces), 2 * m))
            builder.Connect(field_.GetOutputPort("forces"), adder.get_input_port(0))
            for j, extra in enumerate(extra_forces):
                extra = builder.AddSystem(extra)
                builder.Connect(plant.GetOutputPort("ball_states"), extra.GetInputPort("ball_states"))
                builder.Connect(extra.GetOutputPort("forces"), adder.get_input_port(1 + j))
                systems[extra.get_name()] = extra
            builder.Connect(adder.get_output_port(), plant.GetInputPort("forces"))
        else:
            builder.Connect(field_.GetOutputPort("forces"), plant.GetInputPort("forces"))
        builder.Connect(plant.GetOutputPort("ball_positions"), sensor.GetInputPort("true_positions"))
        measured = sensor.GetOutputPort("ball_positions")
        true_states = plant.GetOutputPort("ball_states")
        forces = field_.GetOutputPort("forces")
        systems.update(coil_force_field=field_, ball_plant=plant, position_sensor=sensor)
    else:
        if hardware_session is None:  # opened last, so the first tick follows the first frame closely
            hw, hardware_session = open_hardware()
        hw = builder.AddNamedSystem("magman_hardware", hw)
        builder.Connect(allocator.GetOutputPort("coil_currents"), hw.GetInputPort("coil_currents"))
        measured = hw.GetOutputPort("ball_positions")
        true_states = None  # only the estimate is known on hardware
        forces = None
        systems.update(magman_hardware=hw)

    builder.Connect(measured, estimator.GetInputPort("ball_positions"))
    builder.Connect(measured, allocator.GetInputPort("ball_positions"))
    builder.Connect(estimator.GetOutputPort("estimated_states"), tracker.GetInputPort("estimated_states"))
    builder.Connect(source.GetOutputPort("reference_states"), tracker.GetInputPort("reference_states"))
    builder.Connect(source.GetOutputPort("reference_forces"), tracker.GetInputPort("reference_forces"))
    builder.Connect(tracker.GetOutputPort("desired_forces"), allocator.GetInputPort("desired_forces"))
    if est.kind == "kalman":
        builder.Connect(tracker.GetOutputPort("desired_forces"), estimator.GetInputPort("applied_forces"))

    loggers = {
        "x_ref": LogVectorOutput(source.GetOutputPort("reference_states"), builder, ts),
        "x_hat": LogVectorOutput(estimator.GetOutputPort("estimated_states"), builder, ts),
        "forces_desired": LogVectorOutput(tracker.GetOutputPort("desired_forces"), builder, ts),
        "currents": LogVectorOutput(allocator.GetOutputPort("coil_currents"), builder, ts),
        "measured": LogVectorOutput(measured, builder, ts),
    }
    if true_states is not None:
        loggers["x"] = LogVectorOutput(true_states, builder, ts)
        loggers["forces"] = LogVectorOutput(forces, builder, ts)

    visualizer = None
    if meshcat is not None:
        from magman_drake.visualization import MeshcatPlatformVisualizer

        visualizer = builder.AddNamedSystem("meshcat_visualizer", MeshcatPlatformVisualizer(
            meshcat, platform, m, frames_per_second=config.visualization.frames_per_second))
        shown = true_states if true_states is not None else estimator.GetOutputPort("estimated_states")
        builder.Connect(shown, visualizer.GetInputPort("ball_states"))
        builder.Connect(allocator.GetOutputPort("coil_currents"), visualizer.GetInputPort("coil_currents"))

    diagram = builder.Build()
    diagram.set_name("magman_closed_loop")
    return ClosedLoop(diagram=diagram, config=config, platform=platform, trajectory=trajectory,
                      systems=systems, loggers=loggers, visualizer=visualizer,
                      hardware_session=hardware_session, gain=gain)


def run_closed_loop(loop: ClosedLoop, duration_s: float, *, realtime_rate: float = 0.0,
                    progress=None, progress_every_s: float = 0.5) -> dict:
    """Simulate (or run on hardware) for ``duration_s`` and return the log.

    The log samples every control period, SI units: ``t`` (S,), ``x`` (S, M, 4)
    true state (simulation only; on hardware the estimate), ``x_ref``, ``x_hat``
    (S, M, 4), ``forces_desired`` (S, M, 2), ``forces`` (S, M, 2) the force acting
    on each ball (on hardware: the model force at the measured position),
    ``currents`` (S, K) [A] held over the period ending at ``t``, ``coils`` (K, 2),
    and ``wall_time_s``.  Partial logs are kept if the run is interrupted:
    ``interrupted`` is then True and the exception is re-raised after the log
    is stored in ``loop.last_log``.
    """
    simulator = Simulator(loop.diagram)
    simulator.set_target_realtime_rate(realtime_rate)
    integrator = simulator.get_mutable_integrator()
    integrator.set_maximum_step_size(loop.config.control_period_s)
    simulator.Initialize()
    t_start = time.perf_counter()
    interrupted = None
    try:
        t = 0.0
        while t < duration_s - 1e-12:
            t = min(duration_s, t + progress_every_s)
            simulator.AdvanceTo(t)
            if progress is not None:
                progress(f"t = {t:5.2f} / {duration_s:.2f} s simulated, "
                         f"{time.perf_counter() - t_start:6.2f} s wall")
    except BaseException as e:  # keep what was recorded, then re-raise
        interrupted = e
    wall = time.perf_counter() - t_start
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
