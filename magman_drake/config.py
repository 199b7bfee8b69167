"""System configs: which diagram to build, its rates, gains and noise (``systems/*.yaml``).

Loaded with ``pydrake.common.yaml.yaml_load_typed`` into :class:`SystemConfig`;
errors are re-raised as one line naming the file (:class:`ConfigError`).
"""


from magman_drake.errors import MagmanError
import dataclasses
import math
import typing
from dataclasses import dataclass, field

import yaml

from magman_drake.hardware.config import HardwareConfig
from magman_drake.model.platform import PlatformParams


class ConfigError(MagmanError):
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


SEED_MAX = 2 ** 32 - 1
# Every number of a system config: dotted field -> (lo, hi, why); ``open`` fields exclude the
# bound marked: "lo" (lo < x) or "hi" (x < hi).  The platform: section uses scenario.PLATFORM_RANGES.
RANGES = {
    "control_period_s": (1e-3, 0.1, "seconds; the loop runs at 100 Hz (0.01 s)"),
    "sensor.noise_std_m": (0.0, 0.01, "metres"),
    "sensor.delay_steps": (0, 100, "control periods"),
    "sensor.drop_probability": (0.0, 1.0, "a probability; 1 would drop every frame", "hi"),
    "sensor.seed": (0, SEED_MAX, "a 32-bit seed"),
    "plant.rolling_resistance": (0.0, 1.0, "coefficient mu_r"),
    "plant.viscous_drag_n_s_per_m": (0.0, 10.0, "N s/m"),
    "plant.coil_gain_std": (0.0, 0.5, "relative"),
    "plant.force_model_bias": (-0.9, 2.0, "relative"),
    "plant.current_lag_s": (0.0, 1.0, "seconds"),
    "plant.current_quantum_a": (0.0, 0.1, "amperes"),
    "plant.mass_error": (-0.9, 2.0, "relative"),
    "plant.seed": (0, SEED_MAX, "a 32-bit seed"),
    "estimator.time_constant_s": (0.0, 1.0, "seconds", "lo"),
    "estimator.kalman_measurement_std_m": (0.0, 0.01, "metres", "lo"),
    "estimator.kalman_force_std_n": (0.0, 1.0, "newtons", "lo"),
    "estimator.kalman_disturbance_std_n": (0.0, 1.0, "newtons", "lo"),
    "tracker.mpc_horizon_steps": (1, 200, "control periods"),
    "tracker.q": (0.0, 1e6, "LQR state weights", "lo"),
    "tracker.r": (0.0, 1e6, "LQR force weights", "lo"),
    "tracker.position_unit_m": (0.0, 1.0, "metres", "lo"),
    "tracker.velocity_unit_mps": (0.0, 10.0, "m/s", "lo"),
    "tracker.force_unit_n": (0.0, 10.0, "newtons", "lo"),
    "allocator.regularization": (0.0, 1e3, "N^2"),
    "allocator.neighbourhood_radius_m": (0.0, 1.0, "metres", "lo"),
    "visualization.frames_per_second": (0.0, 1000.0, "Hz", "lo"),
    "hardware.baud_rate": (300, 100_000_000, "bits/s"),
    "hardware.serial_timeout_s": (0.0, 10.0, "seconds", "lo"),
    "hardware.first_module_address": (0, 254, "255 is the broadcast address"),
    "hardware.module_addresses": (0, 254, "255 is the broadcast address"),
    "hardware.current_lsb_a": (0.0, 0.1, "amperes", "lo"),
    "hardware.watchdog_timeout_s": (0.0, 10.0, "seconds; 0 or less would disable the watchdog, more than 10 s "
                                               "would leave the coils on that long after the loop stops", "lo"),
    "hardware.overrun_margin_s": (0.0, 1.0, "seconds"),
    "hardware.camera.width": (1, 100_000, "pixels"),
    "hardware.camera.height": (1, 100_000, "pixels"),
    "hardware.camera.fps": (0.0, 10_000.0, "frames/s"),
    "hardware.camera.max_frame_age_s": (0.0, 10.0, "seconds; the loop faults on an older frame", "lo"),
    "hardware.camera.startup_timeout_s": (0.0, 600.0, "seconds", "lo"),
    "hardware.vision.downscale": (1, 64, "factor"),
    "hardware.vision.max_missed_frames": (0, 1000, "frames"),
    "hardware.vision.gate_m": (0.0, 0.5, "metres", "lo"),
    "hardware.vision.full_search_every": (0, 100_000, "frames"),
    "hardware.emulator.physics_rate_hz": (1000.0, 100_000.0, "Hz"),
    "hardware.emulator.frame_rate_hz": (0.0, 1000.0, "Hz", "lo"),
    "hardware.emulator.pixel_noise_std": (0.0, 255.0, "grey levels"),
    "hardware.emulator.blur_sigma_px": (0.0, 50.0, "pixels"),
    "hardware.emulator.rolling_damping_per_s": (0.0, 100.0, "1/s"),
    "hardware.emulator.restitution": (0.0, 1.0, "a coefficient of restitution"),
    "hardware.emulator.device_timeout_s": (0.0, 10.0, "seconds", "lo"),
    "hardware.emulator.seed": (0, SEED_MAX, "a 32-bit seed"),
    "hardware.emulator.initial_offset_m": (-0.5, 0.5, "metres"),
}
LIST_LENGTHS = {"tracker.q": (4, "[x, xd, y, yd]"), "tracker.r": (2, "[fx, fy]"),
                "hardware.emulator.initial_offset_m": (2, "[x, y] (metres)")}


def _check_range(path: str, name: str, value, rng) -> None:
    lo, hi, why = rng[:3]
    open_ = rng[3] if len(rng) > 3 else ""
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{path}: {name}: must be a finite number, got {value!r}")
    bad_lo = value <= lo if open_ == "lo" else value < lo
    bad_hi = value >= hi if open_ == "hi" else value > hi
    if bad_lo or bad_hi:
        if isinstance(lo, int) and isinstance(hi, int):
            rng_txt = f"in {lo}..{hi}"
        else:
            rng_txt = f"in {'(' if open_ == 'lo' else '['}{lo:g}, {hi:g}{')' if open_ == 'hi' else ']'}"
        raise ConfigError(f"{path}: {name}: must be {rng_txt} ({why}), got {value!r}")


def _check_schema(schema, data, where: str, path: str) -> None:
    """Walk parsed YAML against a dataclass schema; raise ConfigError naming the first bad field.

    Numeric strings such as ``1e-8`` are converted to floats in place; every number is checked
    against RANGES (the platform: section against scenario.PLATFORM_RANGES).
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
        if schema is PlatformParams:
            from magman_drake.scenario import check_platform_value

            def error(field_name, msg):
                return ConfigError(f"{path}: {field_name}: {msg}")

            data[key] = check_platform_value(error, name, key, value, getattr(PlatformParams(), key))
            continue
        if dataclasses.is_dataclass(hint):
            _check_schema(hint, value, name, path)
        elif origin is list:
            elem = typing.get_args(hint)[0] if typing.get_args(hint) else float
            if isinstance(value, list):
                value = data[key] = [numeric_string(x) for x in value]
                if elem is float:
                    value = data[key] = [float(x) if isinstance(x, int) and not isinstance(x, bool)
                                         and abs(x) < 2 ** 53 else x for x in value]
            if not isinstance(value, list) or not all(
                    isinstance(x, elem) and not isinstance(x, bool) for x in value):
                kind = "integers" if elem is int else "numbers"
                raise ConfigError(f"{path}: {name}: expected a list of {kind}, got {value!r}")
            if name in LIST_LENGTHS and len(value) != LIST_LENGTHS[name][0]:
                n, what = LIST_LENGTHS[name]
                raise ConfigError(f"{path}: {name}: needs {n} entries {what}, got {len(value)}")
            if name in RANGES and not name.startswith("hardware."):
                for k, x in enumerate(value):
                    _check_range(path, f"{name}[{k}]", x, RANGES[name])
        elif hint is float:
            value = data[key] = numeric_string(value)
            if isinstance(value, int) and not isinstance(value, bool):
                try:
                    value = data[key] = float(value)
                except OverflowError:
                    value = math.inf
            if isinstance(value, bool) or not isinstance(value, float):
                raise ConfigError(f"{path}: {name}: expected a number, got {value!r}")
            if name in RANGES and not name.startswith("hardware."):
                _check_range(path, name, value, RANGES[name])
            elif not math.isfinite(value):
                raise ConfigError(f"{path}: {name}: must be a finite number, got {value!r}")
        elif hint is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(f"{path}: {name}: expected an integer, got {value!r}")
            if name in RANGES and not name.startswith("hardware."):
                _check_range(path, name, value, RANGES[name])
            elif not -2 ** 63 <= value < 2 ** 31:
                raise ConfigError(f"{path}: {name}: out of range, got {value!r}")
        elif hint is bool:
            if not isinstance(value, bool):
                raise ConfigError(f"{path}: {name}: expected true or false, got {value!r}")
        elif hint is str:
            if not isinstance(value, str):
                raise ConfigError(f"{path}: {name}: expected a string, got {value!r}")


def load_system_config(path: str) -> SystemConfig:
    """Load ``systems/*.yaml`` into a SystemConfig.  Raises ConfigError (one line)."""
    from pydrake.common.yaml import yaml_load_typed

    from magman_drake.scenario import check_platform_params, read_yaml

    raw = read_yaml(path, ConfigError)
    _check_schema(SystemConfig, raw if raw is not None else {}, "", path)
    try:
        cfg = yaml_load_typed(schema=SystemConfig, data=yaml.safe_dump(raw if raw is not None else {}))
    except (RuntimeError, TypeError, ValueError, AssertionError) as e:
        msg = " ".join(str(e).split())
        raise ConfigError(f"{path}: {msg}") from None
    if cfg.kind not in SYSTEM_KINDS:
        raise ConfigError(f"{path}: kind: must be one of {', '.join(SYSTEM_KINDS)}, got {cfg.kind!r}")
    if cfg.estimator.kind not in ("filtered_derivative", "kalman"):
        raise ConfigError(f"{path}: estimator.kind: must be filtered_derivative or kalman, got {cfg.estimator.kind!r}")
    if cfg.tracker.kind not in ("lqr", "mpc"):
        raise ConfigError(f"{path}: tracker.kind: must be lqr or mpc, got {cfg.tracker.kind!r}")
    if len(cfg.tracker.q) != 4 or len(cfg.tracker.r) != 2:
        raise ConfigError(f"{path}: tracker: q needs 4 entries and r needs 2")
    _check_finite(cfg, "", path)
    check_hardware(cfg.hardware, path)  # (its messages first, then the upper bounds of RANGES)
    for name, rng in RANGES.items():  # the defaults too (and anything Drake's loader changed)
        obj = cfg
        for part in name.split("."):
            obj = getattr(obj, part)
        for k, x in enumerate(obj) if isinstance(obj, list) else [(None, obj)]:
            _check_range(path, name if k is None else f"{name}[{k}]", x, rng)
    check_platform_params(lambda f, m: ConfigError(f"{path}: {f}: {m}"), "platform", cfg.platform)
    try:
        from magman_drake.model.platform import Platform

        Platform(cfg.platform)
    except (ValueError, ArithmeticError) as e:
        raise ConfigError(f"{path}: platform: {e}") from None
    return cfg


def _check_finite(obj, where: str, path: str) -> None:
    """Every number of a loaded config is finite (NaN and inf are nonsense for every field)."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        name = f"{where}.{f.name}" if where else f.name
        if dataclasses.is_dataclass(value):
            _check_finite(value, name, path)
        elif isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"{path}: {name}: must be a finite number, got {value!r}")
        elif isinstance(value, list):
            for k, x in enumerate(value):
                if isinstance(x, float) and not math.isfinite(x):
                    raise ConfigError(f"{path}: {name}[{k}]: must be a finite number, got {x!r}")


CAMERA_BACKENDS = ("opencv", "pypylon", "emulator")


def check_hardware(hw, path: str) -> None:
    """Ranges of the ``hardware:`` section (HardwareConfig); ConfigError naming the first bad field.

    Safety-relevant: ``watchdog_timeout_s`` must be > 0 (the driver's watchdog treats 0 or less
    as "no watchdog", which a config must not be able to ask for silently), and every timeout
    and age limit positive.
    """
    def bad(field_name, msg, value):
        raise ConfigError(f"{path}: hardware.{field_name}: {msg}, got {value!r}")

    positive = {
        "watchdog_timeout_s": "must be > 0 (the coils go off when no command came for this long; "
                              "0 or less would disable the watchdog)",
        "serial_timeout_s": "must be > 0",
        "current_lsb_a": "must be > 0",
        "camera.max_frame_age_s": "must be > 0 (the loop faults on an older frame)",
        "camera.startup_timeout_s": "must be > 0",
        "vision.gate_m": "must be > 0",
        "emulator.device_timeout_s": "must be > 0",
        "emulator.frame_rate_hz": "must be > 0",
    }
    nonneg = ("overrun_margin_s", "camera.fps", "emulator.pixel_noise_std", "emulator.blur_sigma_px",
              "emulator.rolling_damping_per_s", "vision.max_missed_frames", "vision.full_search_every")

    def get(dotted):
        obj = hw
        for part in dotted.split("."):
            obj = getattr(obj, part)
        return obj

    for name, msg in positive.items():
        if not get(name) > 0:
            bad(name, msg, get(name))
    for name in nonneg:
        if not get(name) >= 0:
            bad(name, "must be >= 0", get(name))
    if hw.baud_rate <= 0:
        bad("baud_rate", "must be > 0", hw.baud_rate)
    if hw.watchdog_timeout_s > 10.0:
        bad("watchdog_timeout_s", "must be <= 10 s (the coils would stay on that long after the loop stops)",
            hw.watchdog_timeout_s)
    if not 0 <= hw.first_module_address <= 254:
        bad("first_module_address", "must be in 0..254 (255 is the broadcast address)", hw.first_module_address)
    for k, a in enumerate(hw.module_addresses):
        if a != int(a) or not 0 <= a <= 254:
            bad(f"module_addresses[{k}]", "must be an integer in 0..254", a)
    if hw.camera.backend not in CAMERA_BACKENDS:
        bad("camera.backend", f"must be one of {', '.join(CAMERA_BACKENDS)}", hw.camera.backend)
    if hw.camera.width <= 0 or hw.camera.height <= 0:
        bad("camera.width" if hw.camera.width <= 0 else "camera.height", "must be > 0",
            hw.camera.width if hw.camera.width <= 0 else hw.camera.height)
    if hw.vision.downscale < 1:
        bad("vision.downscale", "must be >= 1", hw.vision.downscale)
    if hw.emulator.physics_rate_hz < 1000.0:
        bad("emulator.physics_rate_hz", "must be >= 1000", hw.emulator.physics_rate_hz)
    if not 0.0 <= hw.emulator.restitution <= 1.0:
        bad("emulator.restitution", "must be in [0, 1]", hw.emulator.restitution)
    if len(hw.emulator.initial_offset_m) != 2:
        bad("emulator.initial_offset_m", "needs 2 entries [x, y] (metres)", hw.emulator.initial_offset_m)


def with_platform_overrides(cfg: SystemConfig, overrides: dict) -> SystemConfig:
    """A copy of ``cfg`` whose platform has a scenario's overrides applied."""
    return dataclasses.replace(cfg, platform=dataclasses.replace(cfg.platform, **overrides))


def resolve_system_path(path: str) -> str:
    """A system config path; bare names like ``emulated`` resolve to systems/emulated.yaml (in the
    working directory, else beside the package).  Raises ConfigError if there is none."""
    from pathlib import Path

    p = Path(path)
    if p.exists():
        return str(p)
    beside = Path(__file__).resolve().parent.parent / "systems"
    for cand in (Path("systems") / path, Path("systems") / f"{path}.yaml", beside / p.name, beside / f"{p.name}.yaml"):
        if cand.exists():
            return str(cand)
    raise ConfigError(f"{path}: no such system config (see systems/)")
