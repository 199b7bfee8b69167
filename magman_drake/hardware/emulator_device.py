"""The emulated MagMan device in this process: serial protocol over a pseudo-terminal, the ball
physics, camera frames.

:class:`Emulator` opens a pty pair (``os.openpty``); the coil driver opens the slave end
(``port_name``) as if it were the RS-485 adapter.  One thread

* reads the master end and decodes the packets (coil_protocol stream decoder);
  a "set" packet sets its module's 4 currents, an "off" packet all currents;
  with no packet for ``emulator.device_timeout_s`` the device switches its
  coils off by itself;
* advances the balls in wall-clock time (:class:`EmulatorPhysics`: the simulated
  station's physics, the same ``plant:`` effects and contacts): before a packet
  acts, the physics is advanced to the time it is read with the old currents.
  The packets of one command arrive over a few reads: those read within
  ``PACKET_COALESCE_S`` of the physics' present time act from that time, so one
  command costs one advance, not one per read; without packets (or frames) the
  physics is still advanced every few milliseconds;

a second thread renders a frame (camera.SyntheticCamera) of the state every
``1 / emulator.frame_rate_hz`` (after advancing the physics to that instant) and puts
it, stamped with the capture time, in its ``frame_source`` (an in-process
frames.QueueSource, or the shared-memory ring of emulator_process).

The scenario's disturbances (pushes, holds) act on the emulated balls with their times
counted from the first set-currents packet the device decodes, on its wall clock: the loop
sends that packet at loop time 0.5 ms (the command offset of its first tick), so a push at
``time_s`` lands at loop time ``time_s`` plus the serial latency (about a millisecond) while
the loop keeps real time; a loop that falls behind real time sees it earlier in loop time.

The emulated camera is "calibrated" by running vision.calibrate on a frame
without balls, i.e. through the same code path as the real set-up.
"""

import collections
import os
import select
import threading
import time
import tty

import numpy as np

from magman_drake.atomic import write_json
from magman_drake.hardware.camera import SyntheticCamera
from magman_drake.hardware.coil_protocol import BROADCAST_ADDRESS, CMD_OFF, CMD_SET, make_codec
from magman_drake.hardware.emulator_physics import EmulatorPhysics
from magman_drake.hardware.frames import QueueSource

PACKET_COALESCE_S = 1e-3  # packets read this soon after the physics' present time act from it [s]


class Emulator:
    """The emulated platform (see module docstring); ``start()`` / ``stop()``.

    Args:
        config: the SystemConfig (``hardware:`` for the protocol, camera and emulator
            settings; ``plant:`` and ``control_period_s`` for the physics).
        platform: the platform model.
        initial_positions: (M, 2) [m], the balls start at rest there.
        colors: ball colours for the rendering (default ``hardware.vision.ball_colors``).
        camera: a SyntheticCamera (default from ``hardware.camera`` and ``hardware.emulator``).
        frame_source: where frames go (any object with ``put(frame, t)``; default a QueueSource).
        contacts: the physics' model.contacts.Contacts (default from the config).
        disturbances: pushes and holds (model.disturbances) applied to the balls, their times
            [s] from the first set-currents packet (module docstring).

    Attributes (read under ``lock``): ``physics`` (EmulatorPhysics, physics time 0 at
    ``t_start``), ``r``, ``v`` (M, 2) true state, ``currents`` (K,) applied [A],
    ``max_abs_current`` largest current ever received [A], ``packets``, ``off_commands``,
    ``crc_errors``, ``t_first_set`` (the time, on the time.monotonic clock, from which the
    first set packet acted), ``history`` of (t, r) per frame, ``render_s`` wall time of each
    frame's rendering [s], ``physics_s`` and ``physics_cpu_s`` wall and CPU time of the physics
    per frame period [s] (all advances since the previous frame), ``max_advance_s`` the longest stretch of time one
    advance integrated (about 5 ms, the serial poll, when the device keeps up), and
    ``bar_strikes``: ball-bar contact onsets ``(t [s, time.monotonic], ball, bar, approach
    speed [m/s])`` (the emulator's truth, for cross-checks); ``ball_contacts``: the ball-ball
    contacts (model.contacts.BallContact.as_dict, times [s, time.monotonic]).
    """

    def __init__(self, config, platform, initial_positions, colors=None, camera: SyntheticCamera = None,
                 frame_source=None, contacts=None, disturbances=()):
        self.platform = platform
        ecfg = config.hardware.emulator
        r0 = np.array(initial_positions, dtype=float).reshape(-1, 2)
        self.physics = EmulatorPhysics(config, platform, r0, contacts, disturbances)
        self.frame_period = 1.0 / ecfg.frame_rate_hz if ecfg.frame_rate_hz > 0 else 0.0
        self.device_timeout = float(ecfg.device_timeout_s)
        # without packets the serial thread keeps the physics this close to now [s] (the camera
        # thread advances it every frame)
        self._idle_advance_s = 2.0 * self.frame_period if self.frame_period else 0.005
        self.currents = np.zeros(platform.num_coils)
        self.max_abs_current = 0.0
        self.packets = 0
        self.off_commands = 0
        # (address, command, currents (4,) [A], time decoded [s, time.monotonic]) of the last packet
        self.last_packet = None
        self.record_file = str(getattr(ecfg, "record_file", "") or "")
        self.frames = 0
        self.t_first_set = None  # time.monotonic() from which the first set-currents packet acted
        self.history = collections.deque(maxlen=2000)  # (t, r (M, 2)) of every rendered frame
        self.render_s = collections.deque(maxlen=2000)
        self.physics_s = collections.deque(maxlen=2000)
        self.physics_cpu_s = collections.deque(maxlen=2000)
        self._physics_mark = (0.0, 0.0)
        self.max_advance_s = 0.0
        self.codec = make_codec(config.hardware, platform)
        self.decoder = self.codec.stream_decoder()
        cols = colors if colors is not None else config.hardware.vision.colors()
        self.colors = [cols[k % len(cols)] for k in range(r0.shape[0])]
        cam = config.hardware.camera
        self.camera = camera if camera is not None else SyntheticCamera(
            cam.width, cam.height, ball_radius_m=platform.ball_radius, noise_std=ecfg.pixel_noise_std,
            blur_sigma_px=ecfg.blur_sigma_px, seed=ecfg.seed)
        self.frame_source = frame_source if frame_source is not None else QueueSource(maxsize=2)
        self.lock = threading.Lock()
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.port_name = os.ttyname(self.slave)
        self._stop = threading.Event()
        self.t_start = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="magman-emulator", daemon=True)
        self._render_thread = threading.Thread(target=self._render_loop, name="magman-emulator-camera",
                                               daemon=True)
        self.error = None
        self._stopped = False

    @property
    def t_sim(self) -> float:
        """The physics' present time on the time.monotonic clock [s]."""
        return self.t_start + self.physics.t

    @property
    def r(self) -> np.ndarray:
        """True ball positions (M, 2) [m]."""
        return self.physics.positions()

    @property
    def v(self) -> np.ndarray:
        """True ball velocities (M, 2) [m/s]."""
        return self.physics.velocities()

    @property
    def bar_strikes(self) -> list:
        """Ball-bar contact onsets ``(t [s, time.monotonic], ball, bar, approach speed [m/s])``."""
        return [(self.t_start + t, k, j, speed) for t, k, j, speed in self.physics.strikes]

    @property
    def ball_contacts(self) -> list:
        """The ball-ball contacts (model.contacts.BallContact.as_dict) with their times [s] on the
        time.monotonic clock (the emulator's truth)."""
        out = []
        for c in self.physics.ball_contacts:
            d = c.as_dict()
            d["start_s"] += self.t_start
            if d["end_s"] is not None:
                d["end_s"] += self.t_start
            out.append(d)
        return out

    def calibration(self):
        """vision.Calibration from a ball-free rendered frame (the real calibration code path)."""
        from magman_drake.hardware.vision import calibrate

        return calibrate(self.camera.render(np.zeros((0, 2))), source="emulator")

    def start(self):
        self.t_start = time.monotonic() - self.physics.t
        self._thread.start()
        if self.frame_period:
            self._render_thread.start()
        return self

    def _apply(self, packets):
        idx = self.codec.map.index_of_address
        for addr, cmd, cur in packets:
            self.packets += 1
            self.last_packet = (int(addr), int(cmd), np.asarray(cur, float).copy(), time.monotonic())
            if cmd == CMD_OFF and addr == BROADCAST_ADDRESS:
                self.currents[:] = 0.0
                self.off_commands += 1
            elif cmd == CMD_SET and addr in idx:
                if self.t_first_set is None:
                    self._start_run()
                self.currents[self.codec.map.coils[idx[addr]]] = cur
                self.max_abs_current = max(self.max_abs_current, float(np.max(np.abs(cur))))
        self.physics.set_currents(self.currents)

    def _start_run(self):
        """The first set packet: the run (and the disturbances' clock) starts at the physics' present."""
        self.t_first_set = now = self.t_sim
        self.physics.start_run()
        self.t_start = now - self.physics.t  # t_sim stays continuous

    def _advance(self, now):
        """Integrate (under the lock) from the physics' present time to ``now`` [s, time.monotonic]
        with the applied currents."""
        span = now - self.t_sim
        if span > self.max_advance_s:
            self.max_advance_s = span
        self.physics.advance_to(now - self.t_start)

    def _run(self):
        """Serial thread: packets take effect at the physics time they are read (module docstring)."""
        try:
            t_packet = self.t_sim
            while not self._stop.is_set():
                # block until bytes arrive (the physics is advanced lazily, when a packet or a frame
                # needs it), waking at least every 5 ms for the device timeout
                rl, _, _ = select.select([self.master], [], [], 0.005)
                data = b""
                if rl:
                    try:
                        data = os.read(self.master, 4096)
                    except OSError:
                        data = b""
                now = time.monotonic()
                with self.lock:
                    pk = self.decoder.feed(data) if data else None
                    if pk:
                        if now - self.t_sim > PACKET_COALESCE_S:
                            self._advance(now)  # up to now with the old currents
                        self._apply(pk)
                        t_packet = now
                    elif now - self.t_sim > self._idle_advance_s:  # no frame advanced it lately
                        self._advance(now)
                    if now - t_packet > self.device_timeout and self.currents.any():
                        self._advance(now)
                        self.currents[:] = 0.0
                        self.physics.set_currents(self.currents)
        except Exception as e:
            self.error = f"emulator: {type(e).__name__}: {e}"

    def _render_loop(self):
        """Camera thread: a frame of the physics state every frame period, stamped with its time."""
        try:
            next_frame = time.monotonic()
            while not self._stop.is_set():
                delay = next_frame - time.monotonic()
                if delay > 0:
                    self._stop.wait(delay)
                    continue
                with self.lock:
                    self._advance(time.monotonic())
                    r_frame, t_frame = self.r, self.t_sim
                    wall, cpu = self.physics.advance_s, self.physics.advance_cpu_s
                    self.physics_s.append(wall - self._physics_mark[0])
                    self.physics_cpu_s.append(cpu - self._physics_mark[1])
                    self._physics_mark = (wall, cpu)
                t0 = time.perf_counter()
                frame = self.camera.render(r_frame, self.colors)
                self.render_s.append(time.perf_counter() - t0)
                self.frames += 1
                self.history.append((t_frame, r_frame))
                self.frame_source.put(frame, t_frame)
                next_frame = max(next_frame + self.frame_period, time.monotonic() - self.frame_period)
        except Exception as e:
            self.error = f"emulator camera: {type(e).__name__}: {e}"

    @property
    def crc_errors(self) -> int:
        return self.decoder.errors

    def state(self):
        """Copies of (r, v, currents)."""
        with self.lock:
            return self.r, self.v, self.currents.copy()

    def stop(self):
        if self._stopped:
            return
        self._stopped = True
        self._stop.set()
        for th in (self._thread, self._render_thread):
            if th.is_alive():
                th.join(timeout=2.0)
        # the last bytes sent before stop (typically the coils-off packet) still reach the device
        try:
            while select.select([self.master], [], [], 0.01)[0]:
                data = os.read(self.master, 4096)
                if not data:
                    break
                with self.lock:
                    self._apply(self.decoder.feed(data))
        except OSError:
            pass
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass
        if self.record_file:
            self._write_record()

    def record(self) -> dict:
        """The last packet received and the counters (JSON-able; ``record_file``)."""
        with self.lock:
            last = self.last_packet
            return {
                "packets": int(self.packets), "off_commands": int(self.off_commands),
                "crc_errors": int(self.decoder.errors),
                "last_packet": None if last is None else {
                    "address": last[0], "command": last[1],
                    "kind": "off" if last[1] == CMD_OFF else "set" if last[1] == CMD_SET else "other",
                    "currents_a": [float(c) for c in last[2]],
                    "t_s": last[3]},  # when it was decoded [s, time.monotonic, system-wide]
                "currents_max_abs_a": float(np.max(np.abs(self.currents))) if self.currents.size else 0.0,
                "max_abs_current_a": float(self.max_abs_current),
                "pid": os.getpid(),
            }

    def _write_record(self):
        try:
            write_json(self.record_file, self.record())
        except OSError as e:
            self.error = f"emulator: cannot write {self.record_file} ({e})"
