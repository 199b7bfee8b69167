"""System configs: which diagram to build, its rates, gains and noise (``systems/*.yaml``).

Loaded through :mod:`magman_drake.typed_config` into :class:`SystemConfig` (with
``yaml_load_typed``, every field the file leaves out keeps its default); every problem is
one line naming the file and the field (:class:`ConfigError`).  The ranges of each field are
registered below the dataclasses; those of ``platform:`` (:data:`PLATFORM_CHECKS`) are shared
with the scenarios' ``platform:`` overrides, applied by :func:`apply_platform_overrides`.

A config may start from another, ``base: simulation.yaml`` (relative to it), merged as scenarios
are (:func:`magman_drake.typed_config.deep_merge`): mappings key by key, lists and scalars
replaced, ``KEY: null`` removes the base's KEY (its default applies), a null over a whole
section the base sets (``replan: null``) is refused.
"""

import dataclasses
from dataclasses import dataclass, field

from magman_drake import typed_config
from magman_drake.errors import MagmanError
from magman_drake.hardware_config import HardwareConfig, check_removed_fields
from magman_drake.model.effects import PlantEffectsConfig  # noqa: F401 - part of SystemConfig
from magman_drake.model.acouman import AcouManParams
from magman_drake.model.depman import DepManParams
from magman_drake.model.platform import Platform, PlatformParams
from magman_drake.model.platform_variants import FORCE_SET_PLATFORMS, PlatformVariant, force_set_platform
from magman_drake.typed_config import Check, register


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
class EstimatorConfig:
    """State estimator: ``filtered_derivative`` (eq. 5.7, time constant T [s]) or ``kalman``.

    The Kalman option is a steady-state filter on the 10 ms double integrator
    driven by the desired force, with a random-walk force disturbance state
    per axis (it absorbs force-model bias and resistance): measurement noise
    std [m], force process noise std per step [N], disturbance random-walk std
    per step [N].  ``kalman_delay_steps``: the camera's latency in control
    periods, which the filter compensates (KalmanEstimator: its estimate is
    carried forward over that many periods with the forces asked for in them).
    """

    kind: str = "filtered_derivative"
    time_constant_s: float = 0.02
    kalman_measurement_std_m: float = 1e-4
    kalman_force_std_n: float = 2e-3
    kalman_disturbance_std_n: float = 2e-4
    kalman_delay_steps: int = 0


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
    mpc_max_rounds: the pivoting rounds a period's QPs get; a ball whose QP is not solved
    in them gets the LQR law for that period (the unconstrained MPC's answer) and the
    period's time stays bounded.  0: no bound (every QP solved exactly, however long).
    """

    kind: str = "lqr"
    mpc_horizon_steps: int = 10
    mpc_max_rounds: int = 16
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
class ReplanConfig:
    """When the loop replans from the measured state (``replan:``; off unless ``enabled``).

    error_threshold_m: a ball this far from its plan [m] asks for a new plan.
    check_separation: also replan when the rest of the plan, moved to where the balls are
        measured, brings two balls closer than the planned separation.
    lead_s: a new plan starts this long after it is asked for [s]: its planning budget.
    min_interval_s: no new request sooner than this after the last one [s].
    min_horizon_s: the shortest horizon of a new plan [s].
    held_speed_mps: a ball measured slower than this [m/s] while its plan moves it at more
        than twice this, and more than ``held_error_m`` off its plan, is taken as held
        (it does not respond to the coils): at once it is planned at rest where it is (the
        others keep their plan) and a plan around it is asked for (no ``min_interval_s``;
        a plan being made is dropped); 0: off.
    held_error_m: how far off its plan [m] a ball slower than ``held_speed_mps`` is taken as held.
    held_retry_s: a ball taken as held is planned to its goal again this long [s] after.
    pushed_alone: of several balls, one that left its plan is replanned alone, the others
        keeping theirs (:mod:`~magman_drake.planning.replan.subset`; every ball is replanned
        when that fails); false: every ball, always (slower, the others' plans reconsidered).
    time_limit_s: a replan still planning this long [s, wall clock] after its planning
        started is stopped and fails ("failed: replan.time_limit_s ..."): the loop keeps the active
        plan and the next trigger asks again (the new plan's ``plan.time_limit_s``, the
        scenario's if that is shorter).
    """

    enabled: bool = False
    error_threshold_m: float = 0.004
    check_separation: bool = True
    lead_s: float = 0.1
    min_interval_s: float = 0.3
    min_horizon_s: float = 0.6
    held_speed_mps: float = 0.05
    held_error_m: float = 0.002
    held_retry_s: float = 0.3
    pushed_alone: bool = True
    time_limit_s: float = 10.0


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
    replan: ReplanConfig = field(default_factory=ReplanConfig)


@dataclass
class ForceSetSensorConfig:
    """The simulated camera of DEPMan or AcouMan: Gaussian noise on each position [m] with a fixed
    seed, positions reported ``measurement_delay_s`` late (null: the platform's, AcouMan 80 ms;
    a whole number of control periods)."""

    noise_std_m: float = 0.0
    seed: int = 0
    measurement_delay_s: float | None = None


@dataclass
class ForceSetEstimatorConfig:
    """The delayed Kalman filter (a force disturbance estimated beside each object's state, the
    delay compensated by predicting over it with the forces applied since).

    measurement_std_m: its measurement noise [m] (null: the sensor's, or 1 % of the display unit);
    force_std: an unknown force held over a period, as a fraction of the disc's radius;
    disturbance_std: the disturbance's random walk per period, as that fraction."""

    measurement_std_m: float | None = None
    force_std: float = 0.05
    disturbance_std: float = 0.01


@dataclass
class ForceSetTrackerConfig:
    """The LQR of each object on the platform's dynamics (diagonal weights per axis and period).

    q_position: weight of a position error of one display unit (1 um on DEPMan, 1 mm on AcouMan);
    q_velocity: of a velocity error of one display unit per second (second-order dynamics only);
    r_force: of a force correction as large as the disc's radius (max_lateral_force_n)."""

    q_position: float = 1.0
    q_velocity: float = 1.0
    r_force: float = 100.0


@dataclass
class ForceSetSystemConfig:
    """A simulated closed loop of a platform planned in its force set (``platform: !DepMan`` or
    ``!AcouMan``): trajectory -> LQR tracker -> input allocator (phases) -> the platform's force
    on the objects -> delayed, noisy position sensor -> delayed Kalman estimator.  Hardware for
    these platforms is out of scope (no protocol is public).

    control_period_s: null takes the platform's (DEPMan 40 ms, AcouMan 20 ms).
    substeps: the plant recomputes the force at the objects' positions this many times per period.
    """

    kind: str = "simulation"
    platform: PlatformVariant = field(default_factory=DepManParams)
    control_period_s: float | None = None
    substeps: int = 4
    sensor: ForceSetSensorConfig = field(default_factory=ForceSetSensorConfig)
    estimator: ForceSetEstimatorConfig = field(default_factory=ForceSetEstimatorConfig)
    tracker: ForceSetTrackerConfig = field(default_factory=ForceSetTrackerConfig)
    visualization: VisualizationConfig = field(default_factory=VisualizationConfig)

    def period_s(self) -> float:
        """The control period [s]: this config's, else the platform's."""
        return self.control_period_s if self.control_period_s is not None else float(self.platform.control_period_s)


SYSTEM_KINDS = ("simulation", "hardware", "emulated")
REPLAN_TIME_LIMIT_MIN_S = 0.1
SEED_MAX = 2 ** 32 - 1


def _interval(lo, hi, why, open_lo=False, open_hi=False, **kw) -> Check:
    return Check(lo=lo, hi=hi, why=why, open_lo=open_lo, open_hi=open_hi, **kw)


def _seed() -> Check:
    return _interval(0, SEED_MAX, "a 32-bit seed")


# Every PlatformParams field (system configs and the scenarios' platform: overrides).
PLATFORM_CHECKS = {
    "coil_rows": _interval(1, 64, "coils per column of the array"),
    "coil_cols": _interval(1, 64, "coils per row of the array"),
    "coil_pitch_m": _interval(1e-3, 0.5, "metres between coil centres"),
    "coil_origin_m": _interval(-10.0, 10.0, "metres", length=2, shape="[x, y] (two numbers in metres)"),
    "plate_min_m": _interval(-10.0, 10.0, "metres", length=2, shape="[x, y] (two numbers in metres)"),
    "plate_max_m": _interval(-10.0, 10.0, "metres", length=2, shape="[x, y] (two numbers in metres)"),
    "force_c": _interval(-1e-6, -1e-16, "N m^5 per unit activation; negative: the coils attract the ball"),
    "force_d_m": _interval(1e-4, 1.0, "metres"),
    "scaling_a": _interval(0.64, 10.0, "f(i) = a atan(...) must reach 1, so a > 2/pi"),
    "scaling_b_per_a": _interval(1e-6, 1e3, "1/A"),
    "scaling_e_per_a2": _interval(1e-6, 1e4, "1/A^2"),
    "current_max_a": _interval(1e-3, 10.0, "amperes"),
    "ball_radius_m": _interval(1e-3, 0.05, "metres"),
    "ball_density_kg_m3": _interval(100.0, 25000.0, "kg/m^3; steel is 7850"),
}


def _platform_cross(p: PlatformParams, where: str, fail, context) -> None:
    """The plate is non-empty and the Platform can be built from ``p``."""
    if p.plate_max_m[0] <= p.plate_min_m[0] or p.plate_max_m[1] <= p.plate_min_m[1]:
        raise fail(typed_config.dotted(where, "plate_max_m"),
                   f"{list(p.plate_max_m)} must exceed plate_min_m {list(p.plate_min_m)} in x and y")
    try:
        Platform(p)
    except (ValueError, ArithmeticError) as e:
        raise fail(where or "platform", str(e)) from None


register(PlatformParams, PLATFORM_CHECKS, _platform_cross)


def _variant_cross(p, where: str, fail, context) -> None:
    """DEPMan's or AcouMan's platform can be built from ``p`` (an array with a workspace)."""
    try:
        force_set_platform(p)
    except (ValueError, ArithmeticError) as e:
        raise fail(where or "platform", str(e)) from None


_XY = {"length": 2, "shape": "[x, y] (two numbers in metres)"}
register(DepManParams, {
    "electrode_rows": _interval(5, 64, "electrodes per column (5 leave a workspace 2 pitches inside)"),
    "electrode_cols": _interval(5, 64, "electrodes per row"),
    "electrode_pitch_m": _interval(1e-6, 1e-2, "metres between electrode centres"),
    "electrode_origin_m": _interval(-1.0, 1.0, "metres", **_XY),
    "height_m": _interval(0.0, 1e-2, "metres", open_lo=True),
    "amplitude_v": _interval(0.0, 1000.0, "volts", open_lo=True),
    "k_dep_n_m2_per_v2": _interval(0.0, 1e-10, "N m^2/V^2", open_lo=True),
    "cm_factor_real": _interval(-0.5, 1.0, "the Clausius-Mossotti factor's real part is in [-1/2, 1]"),
    "cm_factor_imag": _interval(-1.0, 1.0, ""),
    "mobility_m_per_n_s": _interval(0.0, 1e12, "m/(N s)", open_lo=True),
    "levitation_force_n": _interval(0.0, 1e-6, "newtons", open_lo=True),
    "control_period_s": _interval(1e-3, 1.0, "seconds"),
    "max_lateral_force_n": _interval(0.0, 1e-6, "newtons", open_lo=True),
    "particle_radius_m": _interval(0.0, 1e-3, "metres", open_lo=True),
    "min_separation_m": _interval(0.0, 1e-2, "metres"),
}, _variant_cross)
register(AcouManParams, {
    "transducer_rows": _interval(3, 64, "transducers per column (3 leave a workspace 1 pitch inside)"),
    "transducer_cols": _interval(3, 64, "transducers per row"),
    "transducer_pitch_m": _interval(1e-3, 0.1, "metres between transducer centres"),
    "transducer_origin_m": _interval(-1.0, 1.0, "metres", **_XY),
    "transducer_radius_m": _interval(0.0, 0.05, "metres", open_lo=True),
    "source_strength_pa_m": _interval(0.0, 1e3, "Pa m", open_lo=True),
    "frequency_hz": _interval(1e3, 1e7, "Hz"),
    "sound_speed_m_s": _interval(1.0, 1e4, "m/s"),
    "point_distance_m": _interval(0.0, 1.0, "metres", open_lo=True),
    "sin_theta_offset": _interval(0.0, 1e-3, "the package adds 1e-6 to sin(theta)"),
    "ball_radius_m": _interval(0.0, 0.05, "metres", open_lo=True),
    "push_gap_m": _interval(0.0, 0.05, "metres"),
    "pressure_per_force_pa_per_n": _interval(0.0, 1e12, "Pa/N", open_lo=True),
    "pressure_offset_pa": _interval(0.0, 1e5, "Pa"),
    "max_pressure_pa": _interval(0.0, 1e5, "Pa", open_lo=True),
    "min_point_separation_m": _interval(0.0, 1.0, "metres"),
    "drag_per_s": _interval(0.0, 1e3, "1/s"),
    "force_gain_per_kg": _interval(0.0, 1e9, "1/kg", open_lo=True),
    "control_period_s": _interval(1e-3, 1.0, "seconds"),
    "measurement_delay_s": _interval(0.0, 5.0, "seconds"),
}, _variant_cross)
def _system_cross(c: SystemConfig, where: str, fail, context) -> None:
    """On the platform (hardware, emulated) the latency the Kalman filter compensates is younger
    than the oldest frame the loop accepts (the measurement is taken that far back); replanning
    (on in the bundled systems) needs the LQR tracker (the MPC follows one plan)."""
    if c.replan.enabled and c.tracker.kind != "lqr":
        # named at the tracker: the file that asks for the MPC is where replanning is to be switched off
        raise fail(typed_config.dotted(where, "tracker.kind"),
                   f"the {c.tracker.kind} tracker follows one plan, and replanning (replan.enabled, on in the "
                   "bundled systems) needs tracker.kind lqr: set replan.enabled false to use it")
    est = c.estimator
    if c.kind in ("hardware", "emulated") and est.kind == "kalman" and est.kalman_delay_steps > 0:
        age = est.kalman_delay_steps * c.control_period_s
        limit = c.hardware.camera.max_frame_age_s
        if age >= limit:
            raise fail(typed_config.dotted(where, "estimator.kalman_delay_steps"),
                       f"{est.kalman_delay_steps} periods ({age * 1e3:g} ms) must be younger than "
                       f"hardware.camera.max_frame_age_s ({limit * 1e3:g} ms)")


register(SystemConfig, {"kind": Check(choices=SYSTEM_KINDS),
                        "control_period_s": _interval(1e-3, 0.1, "seconds; the loop runs at 100 Hz (0.01 s)")},
         _system_cross)
register(SensorConfig, {
    "noise_std_m": _interval(0.0, 0.01, "metres"),
    "delay_steps": _interval(0, 100, "control periods"),
    "drop_probability": _interval(0.0, 1.0, "a probability; 1 would drop every frame", open_hi=True),
    "seed": _seed(),
})
register(PlantEffectsConfig, {
    "rolling_resistance": _interval(0.0, 1.0, "coefficient mu_r"),
    "viscous_drag_n_s_per_m": _interval(0.0, 10.0, "N s/m"),
    "coil_gain_std": _interval(0.0, 0.5, "relative"),
    "force_model_bias": _interval(-0.9, 2.0, "relative"),
    "current_lag_s": _interval(0.0, 1.0, "seconds"),
    "current_quantum_a": _interval(0.0, 0.1, "amperes"),
    "mass_error": _interval(-0.9, 2.0, "relative"),
    "seed": _seed(),
})
register(EstimatorConfig, {
    "kind": Check(choices=("filtered_derivative", "kalman")),
    "time_constant_s": _interval(0.0, 1.0, "seconds", open_lo=True),
    "kalman_measurement_std_m": _interval(0.0, 0.01, "metres", open_lo=True),
    "kalman_force_std_n": _interval(0.0, 1.0, "newtons", open_lo=True),
    "kalman_disturbance_std_n": _interval(0.0, 1.0, "newtons", open_lo=True),
    "kalman_delay_steps": _interval(0, 10, "control periods"),
})
register(TrackerConfig, {
    "kind": Check(choices=("lqr", "mpc")),
    "mpc_horizon_steps": _interval(1, 200, "control periods"),
    "mpc_max_rounds": _interval(0, 100000, "pivoting rounds (0: no bound)"),
    "q": _interval(0.0, 1e6, "LQR state weights", open_lo=True, length=4, shape="4 weights [x, xd, y, yd]"),
    "r": _interval(0.0, 1e6, "LQR force weights", open_lo=True, length=2, shape="2 weights [fx, fy]"),
    "position_unit_m": _interval(0.0, 1.0, "metres", open_lo=True),
    "velocity_unit_mps": _interval(0.0, 10.0, "m/s", open_lo=True),
    "force_unit_n": _interval(0.0, 10.0, "newtons", open_lo=True),
})
register(AllocatorConfig, {
    "regularization": _interval(0.0, 1e3, "N^2"),
    "neighbourhood_radius_m": _interval(0.0, 1.0, "metres", open_lo=True),
})
register(VisualizationConfig, {"frames_per_second": _interval(0.0, 1000.0, "Hz", open_lo=True)})
register(ReplanConfig, {
    "error_threshold_m": _interval(0.0, 0.1, "metres", open_lo=True),
    "lead_s": _interval(0.0, 5.0, "seconds", open_lo=True),
    "min_interval_s": _interval(0.0, 60.0, "seconds"),
    "min_horizon_s": _interval(0.05, 60.0, "seconds"),
    "held_speed_mps": _interval(0.0, 1.0, "metres per second; 0: a held ball is not looked for"),
    "held_error_m": _interval(0.0, 0.1, "metres", open_lo=True),
    "held_retry_s": _interval(0.0, 60.0, "seconds", open_lo=True),
    # below the loop's default lead no replan finishes: one ball takes about 0.2 s, several 1-2 s
    "time_limit_s": _interval(REPLAN_TIME_LIMIT_MIN_S, 3600.0, "seconds of wall clock; a replan takes 0.2-2 s"),
})


def _force_set_system_cross(c: ForceSetSystemConfig, where: str, fail, context) -> None:
    if force_set_platform(c.platform) is None:
        raise fail(typed_config.dotted(where, "platform"), "a force-set system config names !DepMan or !AcouMan "
                                                           "(MagMan's systems are systems/simulation.yaml and the others)")


register(ForceSetSystemConfig, {
    "kind": Check(choices=("simulation",), why="DEPMan and AcouMan are simulated only: no hardware protocol is public"),
    "control_period_s": _interval(1e-3, 1.0, "seconds; null: the platform's"),
    "substeps": _interval(1, 100, "force evaluations per control period"),
}, _force_set_system_cross)
register(ForceSetSensorConfig, {"noise_std_m": _interval(0.0, 0.01, "metres"), "seed": _seed(),
                                "measurement_delay_s": _interval(0.0, 5.0, "seconds; null: the platform's")})
register(ForceSetEstimatorConfig, {
    "measurement_std_m": _interval(0.0, 0.01, "metres", open_lo=True),
    "force_std": _interval(0.0, 10.0, "of the disc's radius", open_lo=True),
    "disturbance_std": _interval(0.0, 10.0, "of the disc's radius"),
})
register(ForceSetTrackerConfig, {
    "q_position": _interval(0.0, 1e9, "per display unit squared", open_lo=True),
    "q_velocity": _interval(0.0, 1e9, "per (display unit per second) squared"),
    "r_force": _interval(0.0, 1e9, "per (disc radius) squared", open_lo=True),
})


FORCE_SET_PARAMS = tuple(FORCE_SET_PLATFORMS)


def is_force_set_config(raw) -> bool:
    """Whether parsed system-config data names DEPMan or AcouMan (``platform: !DepMan``)."""
    tag = getattr(raw.get("platform"), "tag", None) if isinstance(raw, dict) else None
    return tag in {typed_config.variant_tag(cls) for cls in FORCE_SET_PARAMS}


def load_force_set_system_config(path: str) -> ForceSetSystemConfig:
    """Load a DEPMan or AcouMan system config (systems/depman.yaml, acouman.yaml).  ConfigError."""
    path = str(path)
    files: list = []
    raw = typed_config.read_with_bases(path, ConfigError, sources=files,
                                       keep_null=typed_config.nulls_kept(ForceSetSystemConfig))
    sources = typed_config.FieldSources(path, files)
    if not is_force_set_config(raw):
        raise ConfigError(f"{path}: platform: a MagMan system config; a DEPMan or AcouMan scenario needs one "
                          "whose platform is !DepMan or !AcouMan (systems/depman.yaml, systems/acouman.yaml)")
    return typed_config.load_typed(ForceSetSystemConfig, raw, path, ConfigError, source=sources)


def load_any_system_config(path: str):
    """A system config of any platform: ForceSetSystemConfig where its platform is !DepMan or
    !AcouMan, else MagMan's SystemConfig.  ConfigError (one line)."""
    if is_force_set_config(typed_config.read_with_bases(str(path), ConfigError)):
        return load_force_set_system_config(path)
    return load_system_config(path)


# system configs that were variants of another, by file name: the one they were folded into
FOLDED_SYSTEMS = {"simulation_replan.yaml": "simulation.yaml", "realistic_replan.yaml": "realistic.yaml"}


def load_system_config(path: str) -> SystemConfig:
    """Load ``systems/*.yaml`` into a validated SystemConfig.  Raises ConfigError (one line)."""
    path = str(path)
    files: list = []
    raw = typed_config.read_with_bases(path, ConfigError, sources=files, keep_null=typed_config.nulls_kept(SystemConfig))
    sources = typed_config.FieldSources(path, files)  # an error names the file of the chain that holds the field
    if is_force_set_config(raw):
        raise ConfigError(f"{path}: platform: !{raw['platform'].tag} is planned and simulated with its own "
                          "scenarios (scenarios/depman_*.yaml, acouman_*.yaml); this command runs MagMan")
    check_removed_fields(raw, typed_config.failer(ConfigError, path, sources))
    try:
        return typed_config.load_typed(SystemConfig, {} if raw is None else raw, path, ConfigError, source=sources)
    except RecursionError:
        raise ConfigError(f"{path}: nested too deeply") from None


def apply_platform_overrides(base: PlatformParams | None, overrides: dict) -> PlatformParams:
    """A copy of ``base`` (or of the default PlatformParams) with a scenario's ``platform:``
    overrides (field name -> value) applied.  The one place that combines the two."""
    return dataclasses.replace(base if base is not None else PlatformParams(), **overrides)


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
    folded = FOLDED_SYSTEMS.get(p.name if p.suffix else f"{p.name}.yaml")
    if folded is not None:
        raise ConfigError(f"{path}: no such system config: it was folded into systems/{folded}, which "
                          "replans by default (its replan: section; enabled: false switches it off)")
    raise ConfigError(f"{path}: no such system config (see systems/)")


def without_replanning(config: SystemConfig) -> SystemConfig:
    """A copy of ``config`` with ``replan.enabled`` false: the thesis's open loop, which tracks its one
    plan whatever happens (the study's baselines and the benches of the thesis's behaviour)."""
    return dataclasses.replace(config, replan=dataclasses.replace(config.replan, enabled=False))
