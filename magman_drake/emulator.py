"""An emulated MagMan platform: serial protocol over a pseudo-terminal, ball physics, camera frames.

``start_emulator(config, platform, initial_positions)`` opens a pty pair
(``os.openpty``); the coil driver opens the slave end (``port_name``) as if it
were the RS-485 adapter.  One thread

* reads the master end and decodes the packets (coil_protocol stream decoder);
  a "set" packet sets its module's 4 currents, an "off" packet all currents;
  with no packet for ``emulator.device_timeout_s`` the device switches its
  coils off by itself;
* integrates the balls in wall-clock time (never skipping time; a packet acts
  from the physics time at which it is read) with a fixed step
  ``1 / emulator.physics_rate_hz`` (>= 1 kHz): ``a = F(r, i) / m_eff``
  (platform.forces, eq. 1.7-1.9) held over the step (exact for the double
  integrator), optional rolling damping, plate bounds as inelastic walls and
  ball-ball contacts (restitution ``emulator.restitution``);
* a second thread renders a frame (camera.SyntheticCamera) of the state every
  ``1 / emulator.frame_rate_hz`` and puts it, stamped with the capture time, in an in-process queue (the
  ``frame_source`` of the hardware camera thread).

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

from .camera import SyntheticCamera
from .coil_protocol import BROADCAST_ADDRESS, CMD_OFF, CMD_SET, make_codec


def step_balls(platform, r, v, currents, h, damping=0.0, restitution=0.3):
    """One fixed step of length ``h`` [s] of the balls (r, v: (M, 2) [m], [m/s]); returns new (r, v).

    The force is held over the step: ``r += v h + a h^2 / 2``, ``v += a h``.
    """
    a = platform.forces(r, currents) / platform.m_eff - damping * v
    r = r + v * h + 0.5 * a * h * h
    v = v + a * h
    lo, hi = platform.plate_min, platform.plate_max
    below, above = r < lo, r > hi
    if below.any() or above.any():
        r = np.clip(r, lo, hi)
        v = np.where(below | above, -restitution * v, v)
    m = r.shape[0]
    if m > 1:
        dmin = 2.0 * platform.ball_radius
        for i in range(m):
            for j in range(i + 1, m):
                d = r[j] - r[i]
                dist = float(np.hypot(*d))
                if 0 < dist < dmin:
                    n = d / dist
                    push = 0.5 * (dmin - dist)
                    r[i] -= push * n
                    r[j] += push * n
                    vn = float((v[j] - v[i]) @ n)
                    if vn < 0:
                        imp = 0.5 * (1.0 + restitution) * vn
                        v[i] += imp * n
                        v[j] -= imp * n
    return r, v


class Emulator:
    """The emulated platform (see module docstring); ``start()`` / ``stop()``.

    Attributes (read under ``lock``): ``r``, ``v`` (M, 2) true state,
    ``currents`` (K,) applied [A], ``max_abs_current`` largest current ever
    received [A], ``packets``, ``off_commands``, ``crc_errors``, ``t_first_set``
    (physics time, on the time.monotonic clock, from which the first set
    packet acted), ``history`` of (t, r) per frame.
    """

    def __init__(self, config, platform, initial_positions, colors=None, camera: SyntheticCamera = None):
        from .hardware import QueueSource

        self.platform = platform
        ecfg = config.hardware.emulator
        if ecfg.physics_rate_hz < 1000.0:
            raise ValueError("hardware.emulator.physics_rate_hz must be >= 1000")
        self.h = 1.0 / ecfg.physics_rate_hz
        self.frame_period = 1.0 / ecfg.frame_rate_hz if ecfg.frame_rate_hz > 0 else 0.0
        self.damping = float(ecfg.rolling_damping_per_s)
        self.restitution = float(ecfg.restitution)
        self.device_timeout = float(ecfg.device_timeout_s)
        self.r = np.array(initial_positions, dtype=float).reshape(-1, 2)
        self.v = np.zeros_like(self.r)
        self.currents = np.zeros(platform.num_coils)
        self.max_abs_current = 0.0
        self.packets = 0
        self.off_commands = 0
        self.frames = 0
        self.t_first_set = None  # time.monotonic() of the first set-currents packet
        self.history = collections.deque(maxlen=2000)  # (t, r (M, 2)) of every rendered frame
        self.codec = make_codec(config.hardware, platform)
        self.decoder = self.codec.stream_decoder()
        cols = colors if colors is not None else config.hardware.vision.colors()
        self.colors = [cols[k % len(cols)] for k in range(self.r.shape[0])]
        cam = config.hardware.camera
        self.camera = camera if camera is not None else SyntheticCamera(
            cam.width, cam.height, ball_radius_m=platform.ball_radius, noise_std=ecfg.pixel_noise_std,
            blur_sigma_px=ecfg.blur_sigma_px, seed=ecfg.seed)
        self.frame_source = QueueSource(maxsize=2)
        self.lock = threading.Lock()
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.port_name = os.ttyname(self.slave)
        self._stop = threading.Event()
        self.t_sim = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="magman-emulator", daemon=True)
        self._render_thread = threading.Thread(target=self._render_loop, name="magman-emulator-camera",
                                               daemon=True)
        self.error = None
        self._stopped = False

    def calibration(self):
        """vision.Calibration from a ball-free rendered frame (the real calibration code path)."""
        from .vision import calibrate

        return calibrate(self.camera.render(np.zeros((0, 2))), source="emulator")

    def start(self):
        self.t_sim = time.monotonic()
        self._thread.start()
        if self.frame_period:
            self._render_thread.start()
        return self

    def _apply(self, packets):
        idx = self.codec.map.index_of_address
        for addr, cmd, cur in packets:
            self.packets += 1
            if cmd == CMD_OFF and addr == BROADCAST_ADDRESS:
                self.currents[:] = 0.0
                self.off_commands += 1
            elif cmd == CMD_SET and addr in idx:
                if self.t_first_set is None:
                    self.t_first_set = self.t_sim
                self.currents[self.codec.map.coils[idx[addr]]] = cur
                self.max_abs_current = max(self.max_abs_current, float(np.max(np.abs(cur))))

    def _advance(self, now):
        """Integrate (under the lock) from the last physics time to ``now`` with the applied currents."""
        n = int((now - self.t_sim) / self.h)
        for _ in range(n):
            self.r, self.v = step_balls(self.platform, self.r, self.v, self.currents, self.h,
                                        self.damping, self.restitution)
        self.t_sim += n * self.h

    def _run(self):
        """Serial + physics thread: packets take effect at the physics time they are read."""
        try:
            t_packet = self.t_sim
            while not self._stop.is_set():
                # block until bytes arrive (physics is integrated lazily up to "now" whenever the
                # serial or camera thread needs it), waking at least every 5 ms for the device timeout
                rl, _, _ = select.select([self.master], [], [], 0.005)
                data = b""
                if rl:
                    try:
                        data = os.read(self.master, 4096)
                    except OSError:
                        data = b""
                now = time.monotonic()
                with self.lock:
                    self._advance(now)  # up to now with the old currents
                    if data:
                        pk = self.decoder.feed(data)
                        if pk:
                            self._apply(pk)
                            t_packet = now
                    if now - t_packet > self.device_timeout:
                        self.currents[:] = 0.0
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
                    r_frame, t_frame = self.r.copy(), self.t_sim
                frame = self.camera.render(r_frame, self.colors)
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
            return self.r.copy(), self.v.copy(), self.currents.copy()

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


def start_emulator(config, platform, initial_positions, colors=None) -> Emulator:
    """Create and start the emulated platform for a SystemConfig (its ``hardware:`` section)."""
    return Emulator(config, platform, initial_positions, colors).start()
