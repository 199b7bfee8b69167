"""System configs: which diagram to build, its rates, gains and noise (``systems/*.yaml``).

Loaded with ``pydrake.common.yaml.yaml_load_typed`` into :class:`SystemConfig`;
errors are re-raised as one line naming the file (:class:`ConfigError`).
"""


import dataclasses
import typing
from dataclasses import dataclass, field

import yaml

from .hardware_config import HardwareConfig
from .platform import PlatformParams


class ConfigError(ValueError):
    """A system config that cannot be used; ``str()`` is one line naming the file."""


@dataclass
class SensorConfig:
    """The simulated camera (PositionSensor): Gaussian noise [m], delay in control periods,
    and the probability that a frame is dropped (the previous measurement is repeated)."""

    noise_std_m: float = 0.0
    delay_steps: int = 0
    drop_probability: float = 0.0
    seed: int = 0


@dataclass
class PlantEffectsConfig:
    """Unmodelled effects of the real platform (thesis 6.3, 6.6), each off at 0 / false.

    rolling_resistance: coefficient mu_r; force -mu_r m g v/|v| (smoothed below 1 mm/s).
    viscous_drag_n_s_per_m: eddy-current drag b; force -b v [N s/m].
    coil_gain_std: per-coil relative gain error, drawn once (seeded): true v_n' = (1 + e_n) v_n.
    force_model_bias: relative bias of the whole force model: true c = (1 + bias) c.
    current_lag_s: first-order lag of the coil currents behind the command [s].
    current_quantum_a: the coil driver's current resolution [A] (0 = continuous).
    mass_error: relative error of the ball mass: true m = (1 + mass_error) m.
    walls: a stiff wall at the plate bounds (the ball centre cannot leave them).
    seed: for the drawn gain errors.
    """

    rolling_resistance: float = 0.0
    viscous_drag_n_s_per_m: float = 0.0
    coil_gain_std: float = 0.0
    force_model_bias: float = 0.0
    current_lag_s: float = 0.0
    current_quantum_a: float = 0.0
    mass_error: float = 0.0
    walls: bool = False
    seed: int = 0


@dataclass
class EstimatorConfig:
    """State estimator: ``filtered_derivative`` (eq. 5.7, time constant T [s]) or ``kalman``.

    The Kalman option is a steady-state filter on the 10 ms double integrator
    driven by the desired force, with a random-walk force disturbance state
    per axis (it absorbs force-model bias and resistance): measurement noise
    std [m], force process noise std per step [N], disturbance random-walk std
    per step [N].
    """

    kind: str = "filtered_derivative"
    time_constant_s: float = 0.02
    kalman_measurement_std_m: float = 1e-4
    kalman_force_std_n: float = 2e-3
    kalman_disturbance_std_n: float = 2e-4


@dataclass
class TrackerConfig:
    """LQR tracker (eq. 5.4-5.6).

    The weights are given in scaled units: one unit of position is
    ``position_unit_m`` metres, one unit of velocity ``velocity_unit_mps``
    m/s and one unit of force ``force_unit_n`` newtons.  With the thesis's
    Q = diag(2, 3, 2, 3), R = diag(2, 2) and the defaults (mm, cm/s, cN) the
    closed loop has a natural frequency of about 15 rad/s and damping ratio
    about 1.1 for the 32.9 g ball.

    kind: ``lqr`` (eq. 5.5) or ``mpc`` (a short-horizon QP over coil activations
    each period, tracker.MpcProblem) with ``mpc_horizon_steps`` control periods.
    """

    kind: str = "lqr"
    mpc_horizon_steps: int = 10
    q: list[float] = field(default_factory=lambda: [2.0, 3.0, 2.0, 3.0])
    r: list[float] = field(default_factory=lambda: [2.0, 2.0])
    position_unit_m: float = 1e-3
    velocity_unit_mps: float = 1e-2
    force_unit_n: float = 1e-2


@dataclass
class AllocatorConfig:
    """QP allocator (eq. 1.17): lambda [N^2] and the coil neighbourhood radius [m].

    The radius must cover the coils the planner uses (plan.coil_radius_m, 40 mm by
    default, plus the planner's 10 mm margin): a plan that pulls with coils the
    allocator does not use cannot be tracked (``magman sim`` warns).
    """

    regularization: float = 1e-6
    neighbourhood_radius_m: float = 0.06


@dataclass
class VisualizationConfig:
    """Meshcat: publish rate [Hz] of the animation."""

    meshcat: bool = True
    frames_per_second: float = 50.0


@dataclass
class SystemConfig:
    """One runnable diagram.  ``kind`` is ``simulation``, ``hardware`` or ``emulated``."""

    kind: str = "simulation"
    control_period_s: float = 0.01
    platform: PlatformParams = field(default_factory=PlatformParams)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    plant: PlantEffectsConfig = field(default_factory=PlantEffectsConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    allocator: AllocatorConfig = field(default_factory=AllocatorConfig)
    visualization: VisualizationConfig = field(default_factory=VisualizationConfig)
    hardware: HardwareConfig = field(default_factory=HardwareConfig)


SYSTEM_KINDS = ("simulation", "hardware", "emulated")


def numeric_string(value):
    """PyYAML (YAML 1.1) reads ``1e-8`` as a string; return it as a float, else the value unchanged."""
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return value
    return value


def _check_schema(schema, data, where: str, path: str) -> None:
    """Walk parsed YAML against a dataclass schema; raise ConfigError naming the first bad field.

    Numeric strings such as ``1e-8`` are converted to floats in place.
    """
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: {where or 'top level'}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(schema)
    for key, value in data.items():
        name = f"{where}.{key}" if where else str(key)
        if key not in hints:
            raise ConfigError(f"{path}: {name}: unknown key (allowed: {', '.join(hints)})")
        hint = hints[key]
        origin = typing.get_origin(hint)
        if dataclasses.is_dataclass(hint):
            _check_schema(hint, value, name, path)
        elif origin is list:
            if isinstance(value, list):
                value = data[key] = [numeric_string(x) for x in value]
            if not isinstance(value, list) or not all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) for x in value):
                raise ConfigError(f"{path}: {name}: expected a list of numbers, got {value!r}")
        elif hint is float:
            value = data[key] = numeric_string(value)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{path}: {name}: expected a number, got {value!r}")
        elif hint is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(f"{path}: {name}: expected an integer, got {value!r}")
        elif hint is bool:
            if not isinstance(value, bool):
                raise ConfigError(f"{path}: {name}: expected true or false, got {value!r}")
        elif hint is str:
            if not isinstance(value, str):
                raise ConfigError(f"{path}: {name}: expected a string, got {value!r}")


def load_system_config(path: str) -> SystemConfig:
    """Load ``systems/*.yaml`` into a SystemConfig.  Raises ConfigError (one line)."""
    from pydrake.common.yaml import yaml_load_typed

    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
    except OSError as e:
        raise ConfigError(f"{path}: {e.strerror or e}") from None
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        raise ConfigError(f"{path}: {where}invalid YAML ({getattr(e, 'problem', None) or e})") from None
    _check_schema(SystemConfig, raw if raw is not None else {}, "", path)
    try:
        cfg = yaml_load_typed(schema=SystemConfig, data=yaml.safe_dump(raw if raw is not None else {}))
    except (RuntimeError, TypeError, ValueError, AssertionError) as e:
        msg = " ".join(str(e).split())
        raise ConfigError(f"{path}: {msg}") from None
    if cfg.kind not in SYSTEM_KINDS:
        raise ConfigError(f"{path}: kind: must be one of {', '.join(SYSTEM_KINDS)}, got {cfg.kind!r}")
    if cfg.control_period_s <= 0:
        raise ConfigError(f"{path}: control_period_s: must be > 0")
    if cfg.sensor.delay_steps < 0:
        raise ConfigError(f"{path}: sensor.delay_steps: must be >= 0")
    if cfg.estimator.kind not in ("filtered_derivative", "kalman"):
        raise ConfigError(f"{path}: estimator.kind: must be filtered_derivative or kalman, got {cfg.estimator.kind!r}")
    if cfg.tracker.kind not in ("lqr", "mpc"):
        raise ConfigError(f"{path}: tracker.kind: must be lqr or mpc, got {cfg.tracker.kind!r}")
    if cfg.tracker.mpc_horizon_steps < 1:
        raise ConfigError(f"{path}: tracker.mpc_horizon_steps: must be >= 1")
    if len(cfg.tracker.q) != 4 or len(cfg.tracker.r) != 2:
        raise ConfigError(f"{path}: tracker: q needs 4 entries and r needs 2")
    return cfg


def with_platform_overrides(cfg: SystemConfig, overrides: dict) -> SystemConfig:
    """A copy of ``cfg`` whose platform has a scenario's overrides applied."""
    return dataclasses.replace(cfg, platform=dataclasses.replace(cfg.platform, **overrides))
