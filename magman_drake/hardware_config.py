"""Configuration of the hardware I/O (camera, serial coil driver), part of SystemConfig.

Loaded from the ``hardware:`` section of ``systems/hardware.yaml`` and
``systems/emulated.yaml`` through :mod:`magman_drake.typed_config` (hence no
``from __future__ import annotations`` here and only simple field types); the ranges of
every field are registered at the end of this module.
"""


from dataclasses import dataclass, field

from magman_drake.typed_config import Check, register


@dataclass
class CameraConfig:
    """Frame source.

    ``backend``: ``opencv`` (cv2.VideoCapture of ``source``: a device index
    such as ``"0"``, a video file, or a GStreamer pipeline containing ``!``),
    ``pypylon`` (Basler camera, only if pypylon is installed; ``source`` is the
    serial number or empty for the first camera) or ``emulator`` (frames from the
    emulated platform, through shared memory from its process or an in-process queue).
    ``max_frame_age_s``: the loop faults (coils off) when the newest detection
    is older than this [s].  ``fps`` throttles video files [frames/s].
    """

    backend: str = "opencv"
    source: str = "0"
    width: int = 1280
    height: int = 1024
    fps: float = 200.0
    max_frame_age_s: float = 0.05
    startup_timeout_s: float = 5.0


@dataclass
class VisionConfig:
    """Ball detector and tracker (vision.py).

    ``ball_colors``: comma-separated colour name of each ball (``steel``,
    ``red``, ``orange``, ``yellow``, ``green``, ``cyan``, ``blue``, ``purple``,
    ``magenta``), cycled if shorter than the number of balls.  ``downscale``: factor of the
    coarse search image.  ``max_missed_frames``: consecutive frames a ball may
    be missing before it counts as lost (coils off).  ``gate_m``: largest
    distance [m] between a prediction and its detection.
    """

    ball_colors: str = "steel"
    downscale: int = 4
    max_missed_frames: int = 5
    gate_m: float = 0.02
    full_search_every: int = 0

    def colors(self) -> list:
        """The ball colour names as a list."""
        return [c.strip() for c in self.ball_colors.split(",") if c.strip()] or ["steel"]


@dataclass
class EmulatorConfig:
    """The emulated platform (hardware/emulator.py): camera frame rate [Hz], rendering noise
    [grey levels] and blur [pixels], the device's packet timeout [s].  Its physics is the
    simulated station's (the system config's ``plant:`` effects and walls), see
    :data:`REMOVED_EMULATOR_FIELDS`.

    ``separate_process``: run the emulator (physics and rendering) in a child
    process with frames in shared memory (emulator.EmulatorProcess), so it does
    not compete with the control loop for this process's GIL; false: threads in
    this process (emulator.Emulator).
    """

    frame_rate_hz: float = 100.0
    pixel_noise_std: float = 2.0
    blur_sigma_px: float = 0.8
    device_timeout_s: float = 0.25
    seed: int = 0
    separate_process: bool = True
    # the emulated balls start this far [m] from the scenario's start (to exercise `magman run --home`)
    initial_offset_m: list[float] = field(default_factory=lambda: [0.0, 0.0])
    # if set, the emulator writes the last packet it received and its counters here (JSON) when it
    # stops: what the coils were last told, for tests of the shutdown paths
    record_file: str = ""


@dataclass
class HardwareConfig:
    """Serial coil driver and camera of the real (or emulated) platform.

    Serial: ``serial_port``, ``baud_rate``; modules are addressed
    ``first_module_address + m`` unless ``module_addresses`` lists all 16;
    ``current_lsb_a`` is the protocol's current unit [A].  The driver's
    watchdog switches the coils off when no command came for
    ``watchdog_timeout_s`` [s].  ``calibration_file`` is the pixel -> plate
    homography written by ``magman calibrate`` (relative paths are relative to
    the working directory).  ``overrun_margin_s``: a control period longer
    than the nominal one by more than this counts as an overrun.
    """

    serial_port: str = "/dev/ttyUSB0"
    baud_rate: int = 921600
    serial_timeout_s: float = 0.05
    first_module_address: int = 1
    module_addresses: list[int] = field(default_factory=list)
    current_lsb_a: float = 1e-4
    watchdog_timeout_s: float = 0.1
    calibration_file: str = "systems/calibration.yaml"
    overrun_margin_s: float = 0.001
    camera: CameraConfig = field(default_factory=CameraConfig)
    vision: VisionConfig = field(default_factory=VisionConfig)
    emulator: EmulatorConfig = field(default_factory=EmulatorConfig)


# Emulator fields that nothing reads: the emulator steps the simulated station's physics
# (hardware/emulator_physics.py, model.plant and model.contacts).  A system file that sets one
# fails with the message here (field -> message), which says what acts instead.
REMOVED_EMULATOR_FIELDS = {
    "physics_rate_hz": "removed; the emulator advances the simulated station's physics to each camera frame "
                       "and packet with Drake's error-controlled integrator, in steps of at most control_period_s",
    "rolling_damping_per_s": "removed; the emulated balls are slowed by the plant: effects, "
                             "plant.viscous_drag_n_s_per_m (force -b v; b = this damping times the ball's "
                             "effective mass) and plant.rolling_resistance",
    "restitution": "removed; the plate walls are the spring-damper of model.contacts (set plant.walls), a "
                   "xylophone bar's restitution is the scenario's xylophone.restitution, and balls do not "
                   "collide with each other",
}


def check_removed_fields(raw, fail) -> None:
    """Raise ``fail("hardware.emulator.FIELD", ...)`` if the parsed system config ``raw`` sets a
    field of :data:`REMOVED_EMULATOR_FIELDS`."""
    hardware = raw.get("hardware") if isinstance(raw, dict) else None
    emulator = hardware.get("emulator") if isinstance(hardware, dict) else None
    if isinstance(emulator, dict):
        for name, message in REMOVED_EMULATOR_FIELDS.items():
            if name in emulator:
                raise fail(f"hardware.emulator.{name}", message)


CAMERA_BACKENDS = ("opencv", "pypylon", "emulator")
SEED_MAX = 2 ** 32 - 1


def _bounds(lo, hi, why, open_lo=False, **kw) -> Check:
    """A range reported by the side that is violated (``must be > 0``, ``must be <= 10``)."""
    return Check(lo=lo, hi=hi, why=why, open_lo=open_lo, bounds_style=True, **kw)


def _positive(hi, why, **kw) -> Check:
    return _bounds(0.0, hi, why, open_lo=True, **kw)


# Safety-relevant: the watchdog timeout must be > 0 (the driver's watchdog treats 0 or less as
# "no watchdog", which a config must not be able to ask for silently) and at most 10 s, and every
# timeout and age limit is positive.
register(HardwareConfig, {
    "baud_rate": _bounds(300, 100_000_000, "bits/s"),
    "serial_timeout_s": _positive(10.0, "seconds"),
    "first_module_address": Check(lo=0, hi=254, why="255 is the broadcast address"),
    "module_addresses": Check(lo=0, hi=254, why="255 is the broadcast address"),
    "current_lsb_a": _positive(0.1, "amperes"),
    "watchdog_timeout_s": _positive(
        10.0, "seconds",
        low_msg="must be > 0 (the coils go off when no command came for this long; 0 or less would "
                "disable the watchdog)",
        high_msg="must be <= 10 s (the coils would stay on that long after the loop stops)"),
    "overrun_margin_s": _bounds(0.0, 1.0, "seconds"),
})
register(CameraConfig, {
    "backend": Check(choices=CAMERA_BACKENDS),
    "width": _bounds(0, 100_000, "pixels", open_lo=True),
    "height": _bounds(0, 100_000, "pixels", open_lo=True),
    "fps": _bounds(0.0, 10_000.0, "frames/s"),
    "max_frame_age_s": _positive(10.0, "seconds", low_msg="must be > 0 (the loop faults on an older frame)"),
    "startup_timeout_s": _positive(600.0, "seconds"),
})
register(VisionConfig, {
    "downscale": _bounds(1, 64, "factor"),
    "max_missed_frames": _bounds(0, 1000, "frames"),
    "gate_m": _positive(0.5, "metres"),
    "full_search_every": _bounds(0, 100_000, "frames"),
})
register(EmulatorConfig, {
    "frame_rate_hz": _positive(1000.0, "Hz"),
    "pixel_noise_std": _bounds(0.0, 255.0, "grey levels"),
    "blur_sigma_px": _bounds(0.0, 50.0, "pixels"),
    "device_timeout_s": _positive(10.0, "seconds"),
    "seed": Check(lo=0, hi=SEED_MAX, why="a 32-bit seed"),
    "initial_offset_m": Check(lo=-0.5, hi=0.5, why="metres", length=2, shape="[x, y] (two numbers in metres)"),
})
