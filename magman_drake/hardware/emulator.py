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
  ball-ball contacts (restitution ``emulator.restitution``); optionally xylophone bars
  (rectangles beyond the plate bounds, ``bars`` of :func:`start_emulator`) that balls bounce off with
  the instrument's restitution (:func:`bar_bounce`);
* a second thread renders a frame (camera.SyntheticCamera) of the state every
  ``1 / emulator.frame_rate_hz`` and puts it, stamped with the capture time, in an in-process queue (the
  ``frame_source`` of the hardware camera thread).

The emulated camera is "calibrated" by running vision.calibrate on a frame
without balls, i.e. through the same code path as the real set-up.

:class:`Emulator` runs these threads in the calling process (unit tests).
:class:`EmulatorProcess` (the default of ``start_emulator``, switch
``hardware.emulator.separate_process``) runs the same Emulator in a child
process (multiprocessing, ``spawn``), so its physics and rendering do not
compete with the control loop and the camera thread for the parent's GIL:

* the child opens the pty pair and sends the slave's name back over a Pipe;
* frames reach the parent through a :class:`FrameRing` in
  ``multiprocessing.shared_memory`` (a few slots of H x W x 3 bytes, each with
  a sequence number and the capture time on the system-wide
  ``time.monotonic`` clock); the child sets a ``multiprocessing.Event`` after
  each frame and :class:`SharedFrameSource` (the parent's ``frame_source``)
  waits on it for a sequence newer than the last one read;
* ``state()`` and the statistics (``packets``, ``history``, ...) are requests
  over the Pipe; after ``stop()`` the final values the child sent back.

``stop()`` (idempotent, also at interpreter exit) asks the child to drain the
last serial bytes and exit, terminates it if it does not, and unlinks the
shared memory on every path.  The child ignores SIGINT: on Ctrl+C the parent
switches the coils off through the pty before it stops the child.
"""


import atexit
import collections
import contextlib
import os
import select
import signal
import sys
import threading
import time
import tty
from types import SimpleNamespace

import numpy as np

from magman_drake.hardware.camera import SyntheticCamera
from magman_drake.hardware.coil_protocol import BROADCAST_ADDRESS, CMD_OFF, CMD_SET, make_codec


def bar_rectangles(bars) -> tuple:
    """Plain (B, 2) arrays ``(bar_min, bar_max)`` [m] of bars given as objects with ``min``/``max``
    (bars.Bar), as ``[[x0, y0], [x1, y1]]`` pairs, or as a ``(bar_min, bar_max)`` pair of arrays."""
    if bars is None:
        return np.zeros((0, 2)), np.zeros((0, 2))
    if isinstance(bars, tuple) and len(bars) == 2 and np.ndim(bars[0]) == 2:
        lo, hi = np.asarray(bars[0], float), np.asarray(bars[1], float)
    else:
        rects = [(b.min, b.max) if hasattr(b, "min") and not isinstance(b, np.ndarray) else (b[0], b[1])
                 for b in bars]
        lo = np.array([r[0] for r in rects], float).reshape(-1, 2)
        hi = np.array([r[1] for r in rects], float).reshape(-1, 2)
    if lo.shape != hi.shape or np.any(hi <= lo):
        raise ValueError("emulator bars: each rectangle needs max > min (metres)")
    return lo, hi


def bar_bounce(r, v, bar_min, bar_max, ball_radius: float, restitution: float, events=None):
    """Resolve ball-bar contacts after a step: a ball whose surface is inside a bar rectangle
    (penetration ``p`` along the contact normal ``n``, bars.bar_gaps) bounces.

    An approaching ball (``v.n < 0``) gets ``v -= (1 + e)(v.n) n`` (normal velocity times -e,
    tangential kept) and is mirrored out to the gap ``e p`` (where the reflected motion takes it
    within the step); a ball already leaving is only pushed out to the face.  One bar (the deepest)
    per ball and step.

    Args:
        r, v: (M, 2) ball centres [m] and velocities [m/s] (not modified).
        bar_min, bar_max: (B, 2) rectangles [m]; ball_radius [m]; restitution: e in (0, 1].
        events: optional list; per bounce ``(ball, bar, approach speed [m/s], time since the
            contact [s])`` is appended (the time is ``p / |v.n|``).
    Returns:
        (r, v, normal_axes): new arrays and an (M, 2) bool mask of the axes a bar handled
        (the plate walls leave those alone in :func:`step_balls`).
    """
    from magman_drake.model.bars import bar_gaps  # plain NumPy (imported in the Emulator's constructor already)

    r = np.array(r, float)
    v = np.array(v, float)
    handled = np.zeros(r.shape, bool)
    if np.asarray(bar_min).size == 0 or r.shape[0] == 0:
        return r, v, handled
    gap, n = bar_gaps(r, bar_min, bar_max, ball_radius)
    for k in np.flatnonzero(gap.min(axis=1) < 0):
        j = int(np.argmin(gap[k]))
        nk, pen = n[k, j], float(-gap[k, j])
        vn = float(v[k] @ nk)
        if vn < 0:
            v[k] -= (1.0 + restitution) * vn * nk
            r[k] += (1.0 + restitution) * pen * nk
            if events is not None:
                events.append((int(k), j, -vn, pen / -vn))
        else:
            r[k] += pen * nk
        handled[k] = np.abs(nk) > 1e-9
    return r, v, handled


def step_balls(platform, r, v, currents, h, damping=0.0, restitution=0.3, bars=None, bar_restitution=1.0,
               events=None):
    """One fixed step of length ``h`` [s] of the balls (r, v: (M, 2) [m], [m/s]); returns new (r, v).

    The force is held over the step: ``r += v h + a h^2 / 2``, ``v += a h``.  Then, with ``bars``
    (a ``(bar_min, bar_max)`` pair of (B, 2) arrays [m], see :func:`bar_rectangles`), ball-bar
    bounces with ``bar_restitution`` (:func:`bar_bounce`, ``events`` as there); then the plate
    bounds as walls (restitution ``restitution``; not on the axes a bar handled); then ball-ball
    contacts.
    """
    a = platform.forces(r, currents) / platform.m_eff - damping * v
    r = r + v * h + 0.5 * a * h * h
    v = v + a * h
    handled = None
    if bars is not None and np.asarray(bars[0]).size:
        r, v, handled = bar_bounce(r, v, bars[0], bars[1], platform.ball_radius, bar_restitution, events)
    lo, hi = platform.plate_min, platform.plate_max
    below, above = r < lo, r > hi
    if handled is not None:
        below &= ~handled
        above &= ~handled
    if below.any() or above.any():
        r = np.where(below, lo, np.where(above, hi, r))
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
    packet acted), ``history`` of (t, r) per frame, ``render_s`` wall time of
    each frame's rendering [s], ``max_backlog_steps`` most physics steps one
    advance had to catch up (about 10 = the 5 ms serial poll when it keeps up).

    ``bars`` (optional, default none: the plate bounds are walls everywhere): xylophone bars as
    rectangles (see :func:`bar_rectangles`; plain data, so it survives a spawn), which balls
    bounce off with ``bar_restitution`` (:func:`bar_bounce`); every bounce is recorded in
    ``bar_strikes`` as ``(t [s, time.monotonic], ball, bar, approach speed [m/s])`` (the
    emulator's truth, for cross-checks).
    """

    def __init__(self, config, platform, initial_positions, colors=None, camera: SyntheticCamera = None,
                 frame_source=None, bars=None, bar_restitution: float = 1.0):
        self.platform = platform
        lo, hi = bar_rectangles(bars)
        self.bars = (lo, hi) if lo.shape[0] else None
        if self.bars is not None:
            from magman_drake.model import bars as _bars  # noqa: F401  (bar_gaps; imported now, not mid-run)

            if not 0.0 < float(bar_restitution) <= 1.0:
                raise ValueError(f"emulator bars: restitution must be in (0, 1], got {bar_restitution!r}")
        self.bar_restitution = float(bar_restitution)
        self.bar_strikes = []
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
        # (address, command, currents (4,) [A], time decoded [s, time.monotonic]) of the last packet
        self.last_packet = None
        self.record_file = str(getattr(ecfg, "record_file", "") or "")
        self.frames = 0
        self.t_first_set = None  # time.monotonic() of the first set-currents packet
        self.history = collections.deque(maxlen=2000)  # (t, r (M, 2)) of every rendered frame
        self.render_s = collections.deque(maxlen=2000)
        self.max_backlog_steps = 0
        self.codec = make_codec(config.hardware, platform)
        self.decoder = self.codec.stream_decoder()
        cols = colors if colors is not None else config.hardware.vision.colors()
        self.colors = [cols[k % len(cols)] for k in range(self.r.shape[0])]
        cam = config.hardware.camera
        self.camera = camera if camera is not None else SyntheticCamera(
            cam.width, cam.height, ball_radius_m=platform.ball_radius, noise_std=ecfg.pixel_noise_std,
            blur_sigma_px=ecfg.blur_sigma_px, seed=ecfg.seed)
        if frame_source is None:  # any object with put(frame, t)
            from magman_drake.hardware.block import QueueSource

            frame_source = QueueSource(maxsize=2)
        self.frame_source = frame_source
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
        from magman_drake.hardware.vision import calibrate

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
            self.last_packet = (int(addr), int(cmd), np.asarray(cur, float).copy(), time.monotonic())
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
        if n > self.max_backlog_steps:
            self.max_backlog_steps = n
        events = [] if self.bars is not None else None
        for i in range(n):
            self.r, self.v = step_balls(self.platform, self.r, self.v, self.currents, self.h,
                                        self.damping, self.restitution, self.bars, self.bar_restitution, events)
            if events:
                t_end = self.t_sim + (i + 1) * self.h
                self.bar_strikes.extend((t_end - dt, k, j, speed) for k, j, speed, dt in events)
                events.clear()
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
        from magman_drake.atomic import write_json

        try:
            write_json(self.record_file, self.record())
        except OSError as e:
            self.error = f"emulator: cannot write {self.record_file} ({e})"


# ---------------------------------------------------------------------------
# the emulator in its own process
# ---------------------------------------------------------------------------
class EmulatorProcessError(RuntimeError):
    """The emulator child process failed to start or died (one line)."""


class FrameRing:
    """Camera frames in shared memory: ``slots`` frames (H, W, 3) uint8 with a header each.

    Layout: a 4096-byte header - ``ctrl[0]`` the newest complete sequence
    number (0: none yet), per slot ``seqs[k] = (seq at write start, seq at
    write end)`` and ``times[k]`` the capture time [s, time.monotonic] - then
    the frames.  Frame ``s`` (1, 2, ...) goes to slot ``s % slots``; a reader
    copying a slot accepts the copy only if both sequence numbers equal the
    one it wanted before and after the copy (a seqlock, so a slot overwritten
    mid-copy is detected and the read retried).  The creator owns the segment
    and unlinks it (``close(unlink=True)``).
    """

    HEADER = 4096

    def __init__(self, height: int, width: int, slots: int = 4, name: str = None):
        from multiprocessing import shared_memory

        self.height, self.width, self.slots = int(height), int(width), int(slots)
        if not 2 <= self.slots <= 64:
            raise ValueError("FrameRing: slots must be in [2, 64]")
        self.frame_bytes = self.height * self.width * 3
        size = self.HEADER + self.slots * self.frame_bytes
        self.owner = name is None
        self.shm = shared_memory.SharedMemory(name=name, create=self.owner, size=size if self.owner else 0)
        self.name = self.shm.name
        buf = self.shm.buf
        self.ctrl = np.ndarray((8,), np.int64, buf, 0)
        self.seqs = np.ndarray((self.slots, 2), np.int64, buf, 64)
        self.times = np.ndarray((self.slots,), np.float64, buf, 64 + 16 * self.slots)
        self.frames = np.ndarray((self.slots, self.height, self.width, 3), np.uint8, buf, self.HEADER)
        if self.owner:
            self.ctrl[:] = 0
            self.seqs[:] = 0
            self.times[:] = 0.0
        self._closed = False

    def latest(self) -> int:
        """The newest complete sequence number (0: no frame yet)."""
        return int(self.ctrl[0])

    def write(self, frame, t: float) -> int:
        """Store ``frame`` (H, W, 3) uint8 captured at ``t`` [s]; returns its sequence number (one writer)."""
        seq = int(self.ctrl[0]) + 1
        k = seq % self.slots
        self.seqs[k, 0] = seq
        np.copyto(self.frames[k], frame)
        self.times[k] = t
        self.seqs[k, 1] = seq
        self.ctrl[0] = seq
        return seq

    def read(self, seq: int):
        """``(frame copy, t)`` of sequence ``seq``, or None if its slot was (being) overwritten."""
        k = seq % self.slots
        if int(self.seqs[k, 1]) != seq:
            return None
        t = float(self.times[k])
        frame = self.frames[k].copy()
        if int(self.seqs[k, 0]) != seq or int(self.seqs[k, 1]) != seq:
            return None
        return frame, t

    def close(self, unlink: bool = None):
        """Release the mapping; the owner (or ``unlink=True``) also removes the segment."""
        if self._closed:
            return
        self._closed = True
        unlink = self.owner if unlink is None else unlink
        self.ctrl = self.seqs = self.times = self.frames = None
        try:
            self.shm.close()
        except BufferError:  # a reader still holds a view: the mapping goes with the process
            pass
        finally:
            if unlink:
                try:
                    self.shm.unlink()
                except FileNotFoundError:
                    pass


class _RingWriter:
    """The child's frame sink (Emulator ``frame_source``): ring write, then wake the reader."""

    def __init__(self, ring: FrameRing, event):
        self.ring = ring
        self.event = event

    def put(self, frame, t):
        self.ring.write(frame, t)
        self.event.set()


class SharedFrameSource:
    """The parent's FrameSource of an :class:`EmulatorProcess`: frames from its :class:`FrameRing`.

    ``read()`` waits (on the child's Event, at most ``timeout_s``) for a
    sequence newer than the last one read and returns ``(frame copy (H, W, 3)
    uint8, capture time [s, time.monotonic])``, or ``(None, now)`` on timeout;
    frames the reader was too slow for are skipped.  Raises
    EmulatorProcessError when the child has died.
    """

    def __init__(self, ring: FrameRing, event, process, timeout_s: float = 0.2):
        self.ring = ring
        self.event = event
        self.process = process
        self.timeout = float(timeout_s)
        self.last_seq = 0
        self.skipped = 0
        self.closed = False

    def read(self):
        deadline = time.monotonic() + self.timeout
        while not self.closed:
            self.event.clear()  # before the check: a frame written after it sets the event again
            seq = self.ring.latest()
            if seq > self.last_seq:
                got = self.ring.read(seq)
                if got is not None:
                    self.skipped += seq - self.last_seq - 1
                    self.last_seq = seq
                    return got
                continue  # overwritten while copying: take the newer one
            if not self.process.is_alive():
                raise EmulatorProcessError(f"emulator process exited (code {self.process.exitcode})")
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            self.event.wait(min(remaining, 0.05))
        return None, time.monotonic()

    def close(self):
        self.closed = True


def _emulator_stats(emu, history: bool) -> dict:
    with emu.lock:
        d = dict(r=emu.r.copy(), v=emu.v.copy(), currents=emu.currents.copy(),
                 max_abs_current=emu.max_abs_current, packets=emu.packets, off_commands=emu.off_commands,
                 crc_errors=emu.crc_errors, frames=emu.frames, t_first_set=emu.t_first_set, error=emu.error,
                 max_backlog_steps=emu.max_backlog_steps, render_s=np.array(emu.render_s),
                 bar_strikes=list(emu.bar_strikes))
    if history:
        d["history"] = list(emu.history)
    return d


def _emulator_child(conn, event, hardware, platform, initial_positions, colors, ring_name, slots,
                    bars=None, bar_restitution=1.0):
    """Entry point of the child process (spawn): run an Emulator, serve requests on ``conn``."""
    # Ctrl+C, a closed terminal (SIGHUP to the process group) or a service manager's SIGTERM to the
    # whole group are the parent's to handle: it switches the coils off through the pty, then stops
    # this "device" (which also ends when the parent is gone: its Pipe closes)
    for sig in (signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGHUP", None)):
        if sig is not None:
            signal.signal(sig, signal.SIG_IGN)
    sys.setswitchinterval(5e-4)  # the serial thread must not wait 5 ms for the render thread
    ring = emu = None
    try:
        import cv2

        cv2.setNumThreads(1)  # one core for the child; the other for the loop and the camera thread
        cam = hardware.camera
        ring = FrameRing(cam.height, cam.width, slots, name=ring_name)
        emu = Emulator(SimpleNamespace(hardware=hardware), platform, initial_positions, colors,
                       frame_source=_RingWriter(ring, event), bars=bars, bar_restitution=bar_restitution)
        calibration_frame = emu.camera.render(np.zeros((0, 2)))
        emu.start()
        conn.send(("ready", emu.port_name, calibration_frame))
    except BaseException as e:
        try:
            conn.send(("error", f"{type(e).__name__}: {e}"))
        except Exception:
            pass
        if emu is not None:
            emu.stop()
        if ring is not None:
            ring.close(unlink=False)
        return
    try:
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):  # the parent is gone
                break
            if msg == "stop":
                break
            conn.send(_emulator_stats(emu, history=(msg == "history")))
    finally:
        emu.stop()
        try:
            conn.send(_emulator_stats(emu, history=True))
        except Exception:
            pass
        ring.close(unlink=False)


@contextlib.contextmanager
def _signals_blocked_for_children():
    """Block SIGINT, SIGTERM and SIGHUP in this thread while child processes are started.

    A child inherits the blocked mask across exec: multiprocessing's resource tracker (which
    ignores SIGINT and SIGTERM itself, but not SIGHUP: a closing terminal killed it, and the
    parent's later unregister calls then printed KeyError tracebacks from a fresh tracker)
    never receives them, and the emulator child is shielded until it ignores them itself.
    A signal arriving meanwhile stays pending for this process and is handled after the block.
    """
    sigs = {s for s in (signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGHUP", None)) if s is not None}
    if not hasattr(signal, "pthread_sigmask"):
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


@contextlib.contextmanager
def _spawn_without_main():
    """Hide ``__main__``'s file and spec while starting a spawn child.

    The child then does not re-run the parent's main script (which would start
    a second emulator from a script without an ``if __name__ == "__main__"``
    guard, and costs the import of the CLI or pytest); its target and
    arguments live in importable package modules.
    """
    main = sys.modules.get("__main__")
    saved = {a: main.__dict__[a] for a in ("__spec__", "__file__") if main is not None and a in main.__dict__}
    try:
        if main is not None:
            main.__dict__.pop("__file__", None)
            main.__dict__["__spec__"] = None
        yield
    finally:
        if main is not None:
            main.__dict__.pop("__spec__", None)
            main.__dict__.update(saved)


class EmulatorProcess:
    """The emulated platform in a child process; the surface of :class:`Emulator` the session uses.

    ``port_name`` (the pty slave to open with the coil driver), ``frame_source``
    (a :class:`SharedFrameSource`), ``calibration()``, ``state() -> (r, v,
    currents)`` (copies, (M, 2) [m], (M, 2) [m/s], (K,) [A]), ``r``,
    statistics ``packets``, ``off_commands``, ``crc_errors``, ``frames``,
    ``max_abs_current`` [A], ``t_first_set`` [s], ``history`` (list of (t, r)
    per frame), ``render_s``, ``max_backlog_steps``, ``bar_strikes``, ``error``; ``stop()``.
    ``bars`` / ``bar_restitution``: as for :class:`Emulator` (sent to the child as arrays).  Starting waits up to
    ``startup_timeout_s`` for the child (it imports numpy and OpenCV).

    Raises EmulatorProcessError (one line) if the child cannot start.
    """

    def __init__(self, config, platform, initial_positions, colors=None, slots: int = 4,
                 startup_timeout_s: float = 60.0, bars=None, bar_restitution: float = 1.0):
        import multiprocessing as mp

        hw = config.hardware
        if hw.emulator.physics_rate_hz < 1000.0:
            raise ValueError("hardware.emulator.physics_rate_hz must be >= 1000")
        cols = colors if colors is not None else hw.vision.colors()
        r0 = np.array(initial_positions, dtype=float).reshape(-1, 2)
        lo, hi = bar_rectangles(bars)
        rects = (lo, hi) if lo.shape[0] else None
        self.ring = None
        self.process = None
        self.conn = None
        self._final = None
        self._stopped = False
        self._lock = threading.Lock()
        self._calibration = None
        try:
            ctx = mp.get_context("spawn")
            with _signals_blocked_for_children():
                from multiprocessing import resource_tracker

                resource_tracker.ensure_running()  # started here, so it never sees SIGHUP either
                self.ring = FrameRing(hw.camera.height, hw.camera.width, slots)
                self.event = ctx.Event()
                self.conn, child_conn = ctx.Pipe(duplex=True)
                self.process = ctx.Process(
                    target=_emulator_child, name="magman-emulator", daemon=True,
                    args=(child_conn, self.event, hw, platform, r0, list(cols), self.ring.name, slots,
                          rects, float(bar_restitution)))
                with _spawn_without_main():
                    self.process.start()
            child_conn.close()
            atexit.register(self.stop)
            deadline = time.monotonic() + startup_timeout_s
            while not self.conn.poll(0.1):
                if not self.process.is_alive():
                    raise EmulatorProcessError(f"emulator process exited at start (code {self.process.exitcode})")
                if time.monotonic() > deadline:
                    raise EmulatorProcessError(f"emulator process not ready within {startup_timeout_s:g} s")
            msg = self.conn.recv()
            if msg[0] != "ready":
                raise EmulatorProcessError(f"emulator process: {msg[1]}")
            _, self.port_name, self._calibration_frame = msg
            self.frame_source = SharedFrameSource(self.ring, self.event, self.process)
        except BaseException:
            self.stop()
            raise

    @property
    def pid(self):
        return self.process.pid if self.process is not None else None

    def calibration(self):
        """vision.Calibration from a ball-free rendered frame (the real calibration code path)."""
        from magman_drake.hardware.vision import calibrate

        if self._calibration is None:
            self._calibration = calibrate(self._calibration_frame, source="emulator")
        return self._calibration

    def _stats(self, history: bool = False) -> dict:
        if self._final is not None:
            return self._final
        with self._lock:
            if self._final is not None:
                return self._final
            try:
                self.conn.send("history" if history else "stats")
                if not self.conn.poll(5.0):
                    raise EmulatorProcessError("emulator process does not answer")
                return self.conn.recv()
            except (EOFError, OSError, BrokenPipeError):
                raise EmulatorProcessError(f"emulator process exited (code {self.process.exitcode})") from None

    def state(self):
        """Copies of (r, v, currents) in the child."""
        d = self._stats()
        return d["r"].copy(), d["v"].copy(), d["currents"].copy()

    r = property(lambda self: self._stats()["r"].copy(), doc="True ball positions (M, 2) [m].")
    v = property(lambda self: self._stats()["v"].copy(), doc="True ball velocities (M, 2) [m/s].")
    currents = property(lambda self: self._stats()["currents"].copy(), doc="Applied currents (K,) [A].")
    max_abs_current = property(lambda self: self._stats()["max_abs_current"])
    packets = property(lambda self: self._stats()["packets"])
    off_commands = property(lambda self: self._stats()["off_commands"])
    crc_errors = property(lambda self: self._stats()["crc_errors"])
    frames = property(lambda self: self._stats()["frames"])
    t_first_set = property(lambda self: self._stats()["t_first_set"])
    history = property(lambda self: self._stats(history=True)["history"])
    max_backlog_steps = property(lambda self: self._stats()["max_backlog_steps"])
    render_s = property(lambda self: self._stats()["render_s"].copy(), doc="Render time of each frame [s].")
    bar_strikes = property(lambda self: list(self._stats()["bar_strikes"]),
                           doc="Ball-bar bounces (t [s, time.monotonic], ball, bar, approach speed [m/s]).")

    @property
    def error(self):
        if self.process is not None and not self._stopped and not self.process.is_alive():
            return f"emulator process exited (code {self.process.exitcode})"
        return self._stats()["error"] if self.conn is not None else None

    def stop(self):
        """Drain the last serial bytes in the child, stop it and unlink the shared memory (idempotent)."""
        if self._stopped:
            return
        self._stopped = True
        try:
            atexit.unregister(self.stop)
        except Exception:
            pass
        try:
            if self.process is not None and self.process.is_alive() and self.conn is not None:
                with self._lock:
                    try:
                        self.conn.send("stop")
                        if self.conn.poll(5.0):
                            self._final = self.conn.recv()
                    except (EOFError, OSError):
                        pass
        finally:
            try:
                if self.process is not None and self.process.pid is not None:
                    self.process.join(timeout=3.0)
                    if self.process.is_alive():  # it ignores SIGTERM (see _emulator_child)
                        self.process.kill()
                        self.process.join(timeout=2.0)
            finally:
                if getattr(self, "frame_source", None) is not None:
                    self.frame_source.close()
                if self.conn is not None:
                    self.conn.close()
                if self.ring is not None:
                    self.ring.close()
        if self._final is None:
            self._final = dict(r=np.zeros((0, 2)), v=np.zeros((0, 2)), currents=np.zeros(0), max_abs_current=0.0,
                               packets=0, off_commands=0, crc_errors=0, frames=0, t_first_set=None,
                               max_backlog_steps=0, render_s=np.zeros(0), bar_strikes=[],
                               error="emulator process ended without its final state", history=[])


def start_emulator(config, platform, initial_positions, colors=None, separate_process=None, bars=None,
                   bar_restitution=None):
    """Create and start the emulated platform for a SystemConfig (its ``hardware:`` section).

    ``separate_process`` (default ``hardware.emulator.separate_process``): an
    :class:`EmulatorProcess`, else an in-process :class:`Emulator`.  ``bars`` /
    ``bar_restitution`` (default none): xylophone bars the balls bounce off (any form
    :func:`bar_rectangles` takes).
    """
    bar_restitution = 1.0 if bar_restitution is None else float(bar_restitution)
    if separate_process is None:
        separate_process = bool(getattr(config.hardware.emulator, "separate_process", True))
    if separate_process:
        return EmulatorProcess(config, platform, initial_positions, colors, bars=bars,
                               bar_restitution=bar_restitution)
    return Emulator(config, platform, initial_positions, colors, bars=bars, bar_restitution=bar_restitution).start()
