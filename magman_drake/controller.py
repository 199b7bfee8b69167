"""The MagMan controller as one Drake diagram: trajectory source, estimator, tracker, allocator.

    ball_positions --> estimator --x_hat--> tracker (LQR or MPC) --desired_forces--> QP allocator
    trajectory source --x*, u*--> tracker                                 --> coil_currents

``make_controller(config, platform, trajectory)`` builds it from the config's
``estimator:``, ``tracker:`` and ``allocator:`` sections.  Ports: input
``ball_positions`` (2M) [m]; outputs ``coil_currents`` (K) [A] and, for logging,
``reference_states`` (4M), ``estimated_states`` (4M) [m, m/s] and ``desired_forces`` (2M) [N].
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydrake.systems.framework import Diagram, DiagramBuilder

from magman_drake.config import ConfigError, SystemConfig
from magman_drake.control.allocator import QpAllocator
from magman_drake.control.replanning_source import ReplanningTrajectorySource
from magman_drake.control.estimator import FilteredDerivativeEstimator, KalmanEstimator
from magman_drake.control.tracker import LqrTracker, MpcProblem, MpcTracker, lqr_gain
from magman_drake.model.platform import Platform
from magman_drake.trajectory import Trajectory, TrajectorySource

CONTROLLER_OUTPUTS = ("coil_currents", "reference_states", "estimated_states", "desired_forces")


@dataclass
class Controller:
    """A built controller (module docstring).

    Attributes:
        diagram: its Diagram.
        systems: ``trajectory_source``, ``estimator``, ``tracker``, ``qp_allocator``.
        gain: the LQR gain (2, 4) of one ball, in SI units (also behind the MPC's terminal cost).
    """

    diagram: Diagram
    systems: dict
    gain: np.ndarray = field(default_factory=lambda: np.zeros((2, 4)))


def _tracker(config: SystemConfig, platform: Platform, trajectory: Trajectory, gain: np.ndarray):
    ts = config.control_period_s
    if config.tracker.kind == "mpc":
        problem = MpcProblem(platform, ts, config.tracker, config.tracker.mpc_horizon_steps,
                             neighbourhood_radius_m=config.allocator.neighbourhood_radius_m,
                             regularization=config.allocator.regularization)
        return MpcTracker(problem, trajectory, ts)
    return LqrTracker(gain, trajectory.num_balls)


def _estimator(config: SystemConfig, platform: Platform, m: int, p0: np.ndarray):
    ts = config.control_period_s
    est = config.estimator
    if est.kind == "kalman":
        return KalmanEstimator(m, platform.m_eff, period_s=ts, measurement_std_m=est.kalman_measurement_std_m,
                               force_std_n=est.kalman_force_std_n, disturbance_std_n=est.kalman_disturbance_std_n,
                               initial_positions=p0, delay_steps=est.kalman_delay_steps)
    return FilteredDerivativeEstimator(m, period_s=ts, time_constant_s=est.time_constant_s, initial_positions=p0)


def make_controller(config: SystemConfig, platform: Platform, trajectory: Trajectory,
                    initial_positions=None, replanner=None) -> Controller:
    """Build the controller tracking ``trajectory`` (module docstring).

    Args:
        config: the system config.
        platform: the platform model the controller uses.
        trajectory: the reference (x*, u*); x*[0] is the initial state.
        initial_positions: (M, 2) [m], the estimator's initial positions; default x*[0]'s.
        replanner: a :class:`~magman_drake.planning.replan.Replanner` (or any object with its
            ``poll``/``consider``): the trajectory source then switches to the plans it makes
            from the estimated states (LQR tracker only).
    """
    if replanner is not None and config.tracker.kind != "lqr":
        raise ConfigError(f"replan: the {config.tracker.kind} tracker follows one plan; replanning needs "
                          "tracker.kind lqr")
    m = trajectory.num_balls
    ts = config.control_period_s
    p0 = trajectory.x[0][:, [0, 2]] if initial_positions is None else np.asarray(initial_positions, float)
    builder = DiagramBuilder()
    source = builder.AddNamedSystem("trajectory_source", TrajectorySource(trajectory) if replanner is None
                                    else ReplanningTrajectorySource(trajectory, replanner, ts))
    gain = lqr_gain(platform, ts, config.tracker)
    tracker = builder.AddNamedSystem("tracker", _tracker(config, platform, trajectory, gain))
    allocator = builder.AddNamedSystem("qp_allocator", QpAllocator(
        platform, m, period_s=ts, regularization=config.allocator.regularization,
        neighbourhood_radius_m=config.allocator.neighbourhood_radius_m))
    estimator = builder.AddNamedSystem("estimator", _estimator(config, platform, m, p0))

    measured = builder.ExportInput(estimator.GetInputPort("ball_positions"), "ball_positions")
    builder.ConnectInput(measured, allocator.GetInputPort("ball_positions"))
    builder.Connect(estimator.GetOutputPort("estimated_states"), tracker.GetInputPort("estimated_states"))
    builder.Connect(source.GetOutputPort("reference_states"), tracker.GetInputPort("reference_states"))
    builder.Connect(source.GetOutputPort("reference_forces"), tracker.GetInputPort("reference_forces"))
    builder.Connect(tracker.GetOutputPort("desired_forces"), allocator.GetInputPort("desired_forces"))
    if replanner is not None:
        builder.Connect(estimator.GetOutputPort("estimated_states"), source.GetInputPort("estimated_states"))
    if config.estimator.kind == "kalman":
        builder.Connect(tracker.GetOutputPort("desired_forces"), estimator.GetInputPort("applied_forces"))

    builder.ExportOutput(allocator.GetOutputPort("coil_currents"), "coil_currents")
    builder.ExportOutput(source.GetOutputPort("reference_states"), "reference_states")
    builder.ExportOutput(estimator.GetOutputPort("estimated_states"), "estimated_states")
    builder.ExportOutput(tracker.GetOutputPort("desired_forces"), "desired_forces")
    diagram = builder.Build()
    diagram.set_name("controller")
    return Controller(diagram=diagram, gain=gain, systems=dict(
        trajectory_source=source, tracker=tracker, qp_allocator=allocator, estimator=estimator))
