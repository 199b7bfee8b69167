"""The real (or emulated) MagMan as one Drake system, plus its camera thread and safety.

:class:`MagmanHardware` has the ports of the simulated coil force field + ball
plant + sensor: input ``coil_currents`` (K,) [A], output ``ball_positions``
(2M,) [m] as ``[x0, y0, x1, y1, ...]``.  Every control period T:

* at ``t = n T - measure_lead`` (1 ms before the tick) a discrete update stores
  the newest camera measurement in the state (faulting when it is older than
  ``camera.max_frame_age_s`` or a ball is lost).  Before the tick, not at it:
  the estimator, tracker and allocator update at ``n T`` too, and discrete
  updates at the same instant all read the state from before any of them ran,
  so a measurement stored at ``n T`` would reach the currents one period late
  (measured on the emulated xylophone: 22 ms instead of 12 ms from frame to
  command, onset errors up to 70 ms).  With a Kalman estimator that compensates
  D periods of latency the stored positions are those of ``(n - D) T``,
  interpolated between the frames around it (:func:`positions_at`): a
  measurement of constant age instead of one 4-14 ms old by chance;
* at ``t = n T + command_offset`` (a publish event) the ``coil_currents`` input,
  computed at ``n T`` from that measurement, is evaluated and sent through the
  CoilDriver (the single clipping point).

Any fault (stale frames, lost ball, serial error, watchdog, an exception in the
loop) switches the coils off; :class:`HardwareSession` (a context manager)
switches them off and stops the threads on exit, Ctrl+C or error.

The camera runs in its own thread: frames from a :class:`FrameSource`
(cv2.VideoCapture of a device index, a video file or a GStreamer pipeline;
pypylon if importable; or the emulator's frames: emulator_process.SharedFrameSource from
its process's shared memory, or an in-process frames.QueueSource) are tracked by
vision.BallTracker and converted to metres with the calibration.
"""


import atexit
import collections
import dataclasses
import threading
import time
from dataclasses import dataclass

import numpy as np
from pydrake.systems.framework import BasicVector, EventStatus, LeafSystem

from magman_drake.hardware.coil_protocol import HardwareError, open_coil_driver
from magman_drake.hardware.emulator import EmulatorProcessError, start_emulator
from magman_drake.hardware.frames import (FrameSource, OpenCVSource, PylonSource, QueueSource,  # noqa: F401
                                          open_frame_source)
from magman_drake.hardware.scheduling import CAMERA_PRIORITY, request_realtime_scheduling
from magman_drake.hardware.vision import Calibration, CalibrationError, make_tracker

HISTORY_FRAMES = 120_000  # frames the camera thread keeps (20 min at 100 frames/s, ~25 MB for one ball)
MEASURE_LEAD_S = 1e-3  # the measurement update runs this long before each tick (module docstring)

# ---------------------------------------------------------------------------
# real-time statistics
# ---------------------------------------------------------------------------


class RealtimeMonitor:
    """Loop timing of the control ticks (wall clock).

    ``tick(latency_s)`` is called once per sent command; the report holds the
    mean and standard deviation (jitter) of the intervals between commands
    [s], the number of intervals longer than ``period + margin`` (overruns),
    the mean and max camera-to-command latency [s] and the number of frames in
    which some ball was not detected.
    """

    def __init__(self, period_s: float, overrun_margin_s: float = 0.001):
        self.period = float(period_s)
        self.margin = float(overrun_margin_s)
        self.times = []
        self.latencies = []
        self.detection_failures = 0
        self.frames = 0

    def tick(self, latency_s=None, t_wall=None):
        self.times.append(time.perf_counter() if t_wall is None else float(t_wall))
        if latency_s is not None and np.isfinite(latency_s):
            self.latencies.append(float(latency_s))

    def report(self) -> dict:
        dt = np.diff(self.times) if len(self.times) > 1 else np.zeros(0)
        lat = np.asarray(self.latencies)
        return {
            "loop_period_mean_s": float(dt.mean()) if dt.size else float("nan"),
            "loop_period_jitter_s": float(dt.std()) if dt.size else float("nan"),
            "loop_period_max_s": float(dt.max()) if dt.size else float("nan"),
            "overruns": int((dt > self.period + self.margin).sum()),
            "ticks": len(self.times),
            "latency_mean_s": float(lat.mean()) if lat.size else float("nan"),
            "latency_max_s": float(lat.max()) if lat.size else float("nan"),
            "detection_failures": int(self.detection_failures),
            "frames": int(self.frames),
        }


# ---------------------------------------------------------------------------
# camera thread
# ---------------------------------------------------------------------------
@dataclass
class Measurement:
    """Ball positions (M, 2) [m], which were detected in this frame, capture and done times [s], frame no."""

    positions: np.ndarray
    found: np.ndarray
    lost: bool
    t_capture: float
    t_done: float
    seq: int


class CameraThread(threading.Thread):
    """Reads frames, tracks the balls, publishes the newest Measurement (``latest()``)."""

    def __init__(self, source: FrameSource, tracker, calibration: Calibration, monitor: RealtimeMonitor):
        super().__init__(name="magman-camera", daemon=True)
        self.source = source
        self.tracker = tracker
        self.cal = calibration
        self.monitor = monitor
        self._latest = None
        self._recent = collections.deque(maxlen=4)  # the newest measurements, oldest first
        self._lock = threading.Lock()
        self._halt = threading.Event()
        self._first = threading.Event()
        self.error = None
        self.processing_s = []
        self.scheduling = ""
        # every frame's (capture time [s, time.monotonic], positions (M, 2) [m]): what the camera saw,
        # at the times it saw it, for analyses after the run (strike detection); the last
        # HISTORY_FRAMES of a long session
        self.history = collections.deque(maxlen=HISTORY_FRAMES)

    def run(self):
        seq = 0
        # below the control thread (which is pinned to one CPU), unpinned
        self.scheduling, _ = request_realtime_scheduling(CAMERA_PRIORITY, cpu=None, role="camera thread")
        try:
            while not self._halt.is_set():
                frame, t = self.source.read()
                if frame is None:
                    if isinstance(self.source, OpenCVSource) and self.source.is_file:
                        self.error = "camera: end of video file"
                        return
                    continue
                t0 = time.perf_counter()
                res = self.tracker.update(frame, t)
                pos = self.cal.pixel_to_plate(res.positions)
                self.processing_s.append(time.perf_counter() - t0)
                seq += 1
                self.monitor.frames += 1
                if not res.found.all():
                    self.monitor.detection_failures += 1
                m = Measurement(pos, res.found, res.lost, t, time.monotonic(), seq)
                with self._lock:
                    self._latest = m
                    self._recent.append(m)
                    self.history.append((t, pos))
                self._first.set()
        except Exception as e:  # reported to the control loop, which faults
            self.error = f"camera thread: {type(e).__name__}: {e}"
            self._first.set()

    def latest(self):
        with self._lock:
            return self._latest

    def recent(self) -> list:
        """The last few Measurements, oldest first."""
        with self._lock:
            return list(self._recent)

    def frame_history(self) -> list:
        """A copy of ``history``: (capture time [s, time.monotonic], positions (M, 2) [m]) per frame."""
        with self._lock:
            return list(self.history)

    def wait_first(self, timeout: float) -> bool:
        return self._first.wait(timeout)

    def stop(self):
        self._halt.set()
        if self.is_alive() and self is not threading.current_thread():
            self.join(timeout=1.0)
        self.source.close()


# ---------------------------------------------------------------------------
# session
# ---------------------------------------------------------------------------
class HardwareSession:
    """Owns the coil driver, the camera thread and (if emulated) the emulator.

    ``close()`` switches the coils off and stops the threads; idempotent, also
    run at interpreter exit and by ``with session:``; it returns (and keeps in
    ``coils_off_confirmed``) whether the last packet written was the off packet.
    ``stats()`` / ``report()`` give the real-time numbers (RealtimeMonitor.report
    plus vision processing time, ``fault``, ``coils_off_confirmed``, the off packets
    sent and failed, the first write errors, and the emulator's pid, shared memory and
    median physics and rendering time per frame).

    Timing of the loop it serves: ``measure_lead_s`` (the hardware block measures this long
    before each tick, so a log sample at t holds the measurement of t - lead) [s],
    ``max_frame_age_s`` (an older newest frame faults) [s], ``startup_timeout_s`` [s];
    ``initial_positions`` (M, 2) [m]: the first measurement (None until there is one).
    """

    def __init__(self, driver, camera: CameraThread, monitor: RealtimeMonitor, emulator=None,
                 calibration=None, measure_lead_s: float = 1e-3, max_frame_age_s: float = 0.05,
                 startup_timeout_s: float = 5.0):
        self.driver = driver
        self.camera = camera
        self.monitor = monitor
        self.emulator = emulator
        self.calibration = calibration
        self.measure_lead_s = float(measure_lead_s)
        self.max_frame_age_s = float(max_frame_age_s)
        self.startup_timeout_s = float(startup_timeout_s)
        self.initial_positions = None
        self.fault = None
        self.frame_ages = []  # (loop time [s], age [s] of the frame behind each measurement update)
        self.update_clock = []  # (loop time [s], time.monotonic [s]) of each measurement update
        self.coils_off_confirmed = None  # set by close(): the last packet written was the off packet
        self._closed = False
        atexit.register(self.close)

    def wait_fresh_frame(self, timeout_s: float = 5.0) -> float:
        """Before the first tick: wait (at most ``timeout_s``) until the newest measurement is younger
        than half of ``max_frame_age_s``; returns its age [s] (inf without one).

        The set-up between the first frame and the first tick (the diagram, a loaded machine, the
        emulator child still warming up) can leave only an old frame, and the first tick would
        fault on it although the camera is fine.
        """
        limit = 0.5 * self.max_frame_age_s
        deadline = time.monotonic() + timeout_s
        age = float("inf")
        while True:
            m = self.camera.latest() if self.camera is not None else None
            age = time.monotonic() - m.t_capture if m is not None else float("inf")
            if age < limit or self.camera is None or self.camera.error or time.monotonic() > deadline:
                return age
            time.sleep(0.002)

    def loop_clock_offset_s(self) -> float:
        """time.monotonic minus loop time [s]: the smallest over the measurement updates (an update
        runs at its loop time or late, never early); NaN before the first."""
        if not self.update_clock:
            return float("nan")
        c = np.asarray(self.update_clock, float)
        return float(np.min(c[:, 1] - c[:, 0]))

    def camera_history(self):
        """``(t, positions)``: every frame's capture time on the loop's clock (S,) [s] and the
        ball positions the vision measured in it (S, M, 2) [m]; None without frames."""
        cam = self.camera
        hist = cam.frame_history() if hasattr(cam, "frame_history") else list(getattr(cam, "history", []) or [])
        offset = self.loop_clock_offset_s()
        if not hist or offset != offset:
            return None
        t = np.array([h[0] for h in hist], float) - offset
        return t, np.stack([np.asarray(h[1], float).reshape(-1, 2) for h in hist])

    def trip(self, reason: str):
        """Latch a fault (first reason kept) and switch the coils off."""
        if self.fault is None:
            self.fault = reason
        self.driver.trip(reason)

    def close(self) -> bool:
        """Coils off, camera and emulator stopped; returns ``coils_off_confirmed`` (idempotent)."""
        if self._closed:
            return bool(self.coils_off_confirmed)
        self._closed = True
        try:
            self.coils_off_confirmed = bool(self.driver.close())
        finally:
            try:
                if self.camera is not None:
                    self.camera.stop()
            finally:
                if self.emulator is not None:  # after the coils-off packet: the emulator drains it
                    self.emulator.stop()
                try:
                    atexit.unregister(self.close)
                except Exception:
                    pass
        return self.coils_off_confirmed

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def report(self) -> dict:
        r = self.monitor.report()
        proc = np.asarray(self.camera.processing_s) if self.camera is not None else np.zeros(0)
        r["vision_time_median_s"] = float(np.median(proc)) if proc.size else float("nan")
        r["camera_scheduling"] = getattr(self.camera, "scheduling", "") if self.camera is not None else ""
        r["fault"] = self.fault or self.driver.fault or ""
        r["coils_off_confirmed"] = self.coils_off_confirmed if self._closed else bool(self.driver.off_confirmed)
        r["off_packets_sent"] = int(getattr(self.driver, "off_sent", 0))
        r["off_packets_failed"] = int(getattr(self.driver, "off_failed", 0))
        r["write_errors"] = list(getattr(self.driver, "write_errors", []))
        if self.emulator is not None:
            r["emulator_pid"] = getattr(self.emulator, "pid", None)
            ring = getattr(self.emulator, "ring", None)
            r["emulator_shm"] = getattr(ring, "name", None)
            try:  # the emulator's own cost per camera frame [s]: its physics and its rendering
                for name in ("physics_s", "physics_cpu_s", "render_s"):
                    cost = np.asarray(getattr(self.emulator, name, []), float)
                    r[f"emulator_{name[:-2]}_median_s"] = float(np.median(cost)) if cost.size else float("nan")
                r["emulator_scheduling"] = str(getattr(self.emulator, "scheduling", ""))
            except Exception:  # a dead child has no statistics
                pass
            process = getattr(self.emulator, "process", None)
            code = getattr(process, "exitcode", None)
            if code not in (None, 0):  # the child died (a negative code: killed by that signal)
                r["emulator_exit_code"] = int(code)
        return r

    stats = report


# ---------------------------------------------------------------------------
# the Drake system
# ---------------------------------------------------------------------------
MAX_EXTRAPOLATION_S = 0.01  # positions_at carries the newest frame at most this far forward


def positions_at(measurements, t: float):
    """Ball positions (M, 2) [m] at time ``t`` [s] from ``measurements`` (oldest first, by capture
    time) and the time they hold: linear between the two frames around ``t``; at or before the
    first (or with one frame), the first frame's; after the newest, carried forward along the last two frames' line by at most
    :data:`MAX_EXTRAPOLATION_S` (returned time: ``t`` or where it stopped)."""
    ms = list(measurements)
    if len(ms) == 1 or t <= ms[0].t_capture:
        return ms[0].positions, ms[0].t_capture
    for a, b in zip(ms[:-1], ms[1:]):
        if a.t_capture <= t <= b.t_capture:
            w = (t - a.t_capture) / (b.t_capture - a.t_capture) if b.t_capture > a.t_capture else 1.0
            return (1.0 - w) * a.positions + w * b.positions, t
    a, b = ms[-2], ms[-1]
    t_held = min(t, b.t_capture + MAX_EXTRAPOLATION_S)
    if b.t_capture <= a.t_capture:
        return b.positions, b.t_capture
    w = (t_held - a.t_capture) / (b.t_capture - a.t_capture)
    return (1.0 - w) * a.positions + w * b.positions, t_held


class MagmanHardware(LeafSystem):
    """The platform as a Drake block: ``coil_currents`` (K,) [A] in, ``ball_positions`` (2M,) [m] out.

    Args:
        session: the HardwareSession (driver, camera thread).
        num_coils: K.
        initial_positions: (M, 2) [m], the initial output (the first measurement).
        period_s: control period T [s].
        command_offset_s: delay of the command after the tick [s], 0 < offset < T.
        max_frame_age_s: a measurement older than this at an update faults [s].
        measure_lead_s: the measurement update runs this long before each tick [s]
            (module docstring), 0 < lead < T - command_offset.
        sample_age_s: 0: each update stores the newest frame's positions, whatever their age;
            > 0: the positions at ``sample_age_s`` [s] before the update, interpolated between
            the frames around that time (:func:`positions_at`), so the estimator sees a
            measurement of constant age (estimator ``kalman_delay_steps`` D: D T - lead).
    """

    def __init__(self, session: HardwareSession, num_coils: int, initial_positions, period_s: float,
                 command_offset_s: float = 5e-4, max_frame_age_s: float = 0.05,
                 measure_lead_s: float = MEASURE_LEAD_S, sample_age_s: float = 0.0):
        super().__init__()
        r0 = np.asarray(initial_positions, dtype=float).reshape(-1, 2)
        self.session = session
        self.num_balls = r0.shape[0]
        self.period = float(period_s)
        self.max_age = float(max_frame_age_s)
        if not 0 < command_offset_s < period_s:
            raise ValueError("command_offset_s must be in (0, control_period_s)")
        if not 0 < measure_lead_s < period_s - command_offset_s:
            raise ValueError("measure_lead_s must be in (0, control_period_s - command_offset_s)")
        self.measure_lead_s = float(measure_lead_s)
        if not 0.0 <= sample_age_s < self.max_age:
            raise ValueError("sample_age_s must be in [0, max_frame_age_s)")
        self.sample_age_s = float(sample_age_s)
        self._last_t_capture = np.nan
        self._last_seq = -1
        self._u = self.DeclareVectorInputPort("coil_currents", int(num_coils))
        self._state = self.DeclareDiscreteState(BasicVector(r0.ravel()))
        self._y = self.DeclareVectorOutputPort("ball_positions", 2 * self.num_balls, self._calc_positions,
                                               prerequisites_of_calc={self.discrete_state_ticket(self._state)})
        self.DeclarePeriodicDiscreteUpdateEvent(self.period, self.period - self.measure_lead_s, self._measure)
        self.DeclarePeriodicPublishEvent(self.period, float(command_offset_s), self._command)

    def _calc_positions(self, context, output):
        output.SetFromVector(context.get_discrete_state(self._state).get_value())

    def _fail(self, reason: str):
        self.session.trip(reason)
        raise HardwareError(reason)

    def _measure(self, context, discrete_state):
        try:
            cam = self.session.camera
            if cam.error:
                self._fail(cam.error)
            m = cam.latest()
            now = time.monotonic()
            if m is None:
                self._fail("camera: no frame yet")
            age = now - m.t_capture
            if age > self.max_age:
                self._fail(f"camera: newest frame is {age * 1e3:.0f} ms old "
                           f"(hardware.camera.max_frame_age_s = {self.max_age * 1e3:.0f} ms)")
            if m.lost:
                lost = np.nonzero(~m.found)[0].tolist()
                self._fail(f"vision: ball {lost} lost (hardware.vision.max_missed_frames exceeded)")
            self._last_t_capture = m.t_capture
            positions = m.positions
            if self.sample_age_s > 0.0:
                positions, t_sample = positions_at(cam.recent(), now - self.sample_age_s)
                age = now - t_sample
            self.session.frame_ages.append((context.get_time(), age))
            self.session.update_clock.append((context.get_time(), now))
            discrete_state.get_mutable_vector(self._state).SetFromVector(np.asarray(positions).ravel())
        except HardwareError:
            raise
        except Exception as e:
            self._fail(f"hardware update: {type(e).__name__}: {e}")
        return EventStatus.Succeeded()

    def _command(self, context):
        try:
            currents = self._u.Eval(context)
            self.session.driver.send(currents)
            self.session.monitor.tick(time.monotonic() - self._last_t_capture)
        except HardwareError as e:
            self.session.trip(str(e))
            raise
        except Exception as e:
            self._fail(f"hardware command: {type(e).__name__}: {e}")
        return EventStatus.Succeeded()

    def coil_currents_input(self):
        return self._u

    def ball_positions_output(self):
        return self._y


# ---------------------------------------------------------------------------
# factory
# ---------------------------------------------------------------------------
def sample_age_for(config, measure_lead_s: float) -> float:
    """The age [s] of the positions each measurement update stores: with a Kalman estimator
    that compensates D periods of latency, D T - lead (its measurement at tick k is then the
    position at (k - D) T); otherwise 0 (the newest frame)."""
    d = int(config.estimator.kalman_delay_steps) if config.estimator.kind == "kalman" else 0
    return d * config.control_period_s - measure_lead_s if d > 0 else 0.0


def command_offset_for(period_s: float) -> float:
    """Delay [s] of the command after the tick: 0.5 ms, at most a quarter period."""
    return min(5e-4, period_s / 4)


def _open_platform(config, platform, r0, config_path: str, contacts, disturbances=()):
    """``(hardware config, frame source or None, calibration, emulator or None)`` of ``config``;
    for ``emulated`` the emulator is started (balls at ``r0`` + ``initial_offset_m``) and the
    hardware config points at its pty."""
    hw = config.hardware
    if config.kind == "emulated":
        offset = np.asarray(hw.emulator.initial_offset_m, dtype=float)
        try:  # a child process (hardware.emulator.separate_process) or threads here
            emulator = start_emulator(config, platform, r0 + offset[None, :], contacts=contacts,
                                      disturbances=disturbances)
        except EmulatorProcessError as e:
            raise HardwareError(f"{config_path}: hardware.emulator: {e}") from None
        try:
            return (dataclasses.replace(hw, serial_port=emulator.port_name), emulator.frame_source,
                    emulator.calibration(), emulator)
        except BaseException:
            emulator.stop()
            raise
    if config.kind == "hardware":
        try:
            calibration = Calibration.load(hw.calibration_file, f"{config_path}: hardware.calibration_file")
        except CalibrationError as e:
            raise HardwareError(str(e)) from None
        return hw, None, calibration, None
    raise HardwareError(f"{config_path}: kind: make_hardware_system needs hardware or emulated, "
                        f"got {config.kind!r}")


def _first_measurement(camera, tracker, hw, config_path: str, gate_px: float) -> "Measurement":
    """Wait for the camera's first frame; every ball must be found in it."""
    if not camera.wait_first(hw.camera.startup_timeout_s) or camera.latest() is None:
        raise HardwareError(camera.error or f"{config_path}: hardware.camera: no frame within "
                            f"{hw.camera.startup_timeout_s:g} s")
    m = camera.latest()
    tracker.gate = gate_px
    if not m.found.all():
        missing = np.nonzero(~m.found)[0].tolist()
        raise HardwareError(f"vision: ball(s) {missing} not found near their initial positions "
                            f"(hardware.vision.gate_m = {hw.vision.gate_m:g} m)")
    return m


def make_hardware_system(config, platform, num_balls: int, initial_positions,
                         config_path: str = "systems/hardware.yaml", search_anywhere: bool = False,
                         contacts=None, disturbances=()):
    """Build the hardware block for a SystemConfig of kind ``hardware`` or ``emulated``.

    Opens the serial port (for ``emulated`` the emulator's pty), the camera and
    the calibration, waits for the first frame and identifies the balls near
    ``initial_positions`` (M, 2) [m] (with ``search_anywhere``, anywhere on the plate:
    the first frame's detections are assigned to the nearest initial positions, for
    homing).  ``session.initial_positions`` holds the first measurement (M, 2) [m].
    ``contacts``: for ``emulated`` only, the model.contacts.Contacts of the emulated
    physics (default from the config); ``disturbances``: for ``emulated`` only, the pushes and
    holds (model.disturbances) the emulator applies, their times from its first set packet.
    Returns ``(MagmanHardware, HardwareSession)``;
    use the session as a context manager so the coils go off on every exit.
    Raises HardwareError / CalibrationError (one line) on set-up errors.
    """
    r0 = np.asarray(initial_positions, dtype=float).reshape(-1, 2)
    if r0.shape[0] != num_balls:
        raise ValueError(f"initial_positions has {r0.shape[0]} balls, expected {num_balls}")
    emulator = driver = camera = None
    monitor = RealtimeMonitor(config.control_period_s, config.hardware.overrun_margin_s)
    try:
        hw, source, calibration, emulator = _open_platform(config, platform, r0, config_path, contacts, disturbances)
        driver = open_coil_driver(hw, platform, config_path)
        if source is None:
            source = open_frame_source(hw.camera, config_path)
        try:
            tracker = make_tracker(calibration, r0, hw.vision, platform.ball_radius,
                                   platform.plate_min, platform.plate_max)
        except ValueError as e:
            raise HardwareError(f"{config_path}: hardware.vision: {e}") from None
        gate_px = tracker.gate
        if search_anywhere:
            tracker.gate = float("inf")
        camera = CameraThread(source, tracker, calibration, monitor)
        session = HardwareSession(driver, camera, monitor, emulator, calibration, measure_lead_s=MEASURE_LEAD_S,
                                  max_frame_age_s=hw.camera.max_frame_age_s,
                                  startup_timeout_s=hw.camera.startup_timeout_s)
        camera.start()
        m = _first_measurement(camera, tracker, hw, config_path, gate_px)
        session.initial_positions = np.array(m.positions, dtype=float).reshape(-1, 2)
        system = MagmanHardware(session, platform.num_coils, m.positions, config.control_period_s,
                                command_offset_for(config.control_period_s), hw.camera.max_frame_age_s,
                                measure_lead_s=session.measure_lead_s,
                                sample_age_s=sample_age_for(config, session.measure_lead_s))
        return system, session
    except BaseException:
        if driver is not None:
            driver.close()
        if camera is not None:
            camera.stop()
        if emulator is not None:
            emulator.stop()
        raise
