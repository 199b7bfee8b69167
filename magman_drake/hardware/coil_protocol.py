"""Coil packet codec and the serial coil driver (thesis 1.2.1: RS-485 over USB).

The MagMan packet format is not public, so this module defines its own
framed binary protocol behind a small interface (:class:`CoilCodec`): a lab
format can replace :class:`MagmanCodec` without touching anything else.

Protocol (one packet per module of 2 x 2 coils, 13 bytes)::

    offset size  field
    0      1     start byte 0xA5
    1      1     module address (0x00-0xFE; 0xFF = broadcast)
    2      1     command: 0x01 set currents, 0x00 all coils off
    3      8     4 currents, int16 little-endian, in units of ``current_lsb_a``
                 (default 0.1 mA), local coil order (0,0) (1,0) (0,1) (1,1)
                 i.e. +x first, then +y
    11     2     CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) of bytes 1..10,
                 big-endian

A command frame for the whole platform is the concatenation of the packets of
every module, in module order.  "All off" is one broadcast packet with command
0x00 and zero payload.

Module ``m = mj * (cols / 2) + mi`` covers coils ``(2 mi + a, 2 mj + b)``,
``a, b in {0, 1}``; its address is ``module_addresses[m]`` if given, else
``first_module_address + m``.  Coils are numbered as in Platform
(``n = j * cols + i``).

The one place where currents are clipped to the coil limit is
:func:`clip_currents`, called only by :meth:`CoilDriver.send`; the driver is
the only object that writes to the port.  It switches all coils off on close,
on any error, and from a watchdog thread when no command arrived within the
timeout; after a fault it refuses further commands (latched).
"""


from magman_drake.errors import MagmanError
import binascii
import os
import threading
import time

import numpy as np


START_BYTE = 0xA5
BROADCAST_ADDRESS = 0xFF
CMD_OFF = 0x00
CMD_SET = 0x01
PACKET_SIZE = 13
COILS_PER_MODULE = 4


class HardwareError(MagmanError):
    """A hardware fault or set-up error; ``str()`` is one line naming the thing."""


class ProtocolError(ValueError):
    """A packet that cannot be encoded or decoded."""


class ChecksumError(ProtocolError):
    """A packet whose CRC does not match."""


class FramingError(ProtocolError):
    """Bytes that are not a well-formed packet (start byte, length, command, modules)."""


def crc16_ccitt(data: bytes, init: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, no reflection, no final xor); check('123456789') = 0x29B1.
    The standard library's ``binascii.crc_hqx`` is this CRC."""
    return binascii.crc_hqx(bytes(data), init)


class ModuleMap:
    """Which coils (indices into Platform.coil_positions) each 2 x 2 module drives, and its address."""

    def __init__(self, coil_rows: int, coil_cols: int, addresses=None, first_address: int = 1):
        if coil_rows % 2 or coil_cols % 2:
            raise ValueError(f"coil grid {coil_rows} x {coil_cols} is not made of 2 x 2 modules")
        mcols, mrows = coil_cols // 2, coil_rows // 2
        n = mcols * mrows
        if addresses is None or len(addresses) == 0:
            addresses = [first_address + m for m in range(n)]
        addresses = [int(a) for a in addresses]
        if len(addresses) != n:
            raise ValueError(f"module_addresses: need {n} addresses, got {len(addresses)}")
        if len(set(addresses)) != n or any(not 0 <= a < BROADCAST_ADDRESS for a in addresses):
            raise ValueError("module_addresses: must be distinct and in 0..254")
        self.addresses = addresses
        self.num_coils = coil_rows * coil_cols
        coils = []
        for mj in range(mrows):
            for mi in range(mcols):
                coils.append([(2 * mj + b) * coil_cols + 2 * mi + a for b in (0, 1) for a in (0, 1)])
        self.coils = np.array(coils, dtype=int)  # (modules, 4)
        self.index_of_address = {a: m for m, a in enumerate(addresses)}

    @property
    def num_modules(self) -> int:
        return len(self.addresses)


class CoilCodec:
    """Interface of a coil packet format (replace with the lab's own).

    ``encode(currents (K,) [A]) -> bytes`` for one full command; ``encode_off()``
    the all-coils-off command; ``decode(bytes) -> (K,) [A]`` the inverse of
    ``encode`` (raises ChecksumError / FramingError); ``feed(bytes)`` a
    streaming decoder returning complete commands ``[(kind, currents or None)]``.
    """

    def encode(self, currents) -> bytes:
        raise NotImplementedError

    def encode_off(self) -> bytes:
        raise NotImplementedError

    def decode(self, data: bytes) -> np.ndarray:
        raise NotImplementedError

    def stream_decoder(self):
        raise NotImplementedError


class MagmanCodec(CoilCodec):
    """The framed protocol of this module's docstring (13-byte packets, CRC-16)."""

    def __init__(self, module_map: ModuleMap, current_lsb_a: float = 1e-4):
        if current_lsb_a <= 0:
            raise ValueError("current_lsb_a must be > 0")
        self.map = module_map
        self.lsb = float(current_lsb_a)

    # -- packets -----------------------------------------------------------
    @staticmethod
    def pack(address: int, command: int, counts) -> bytes:
        body = bytes([address & 0xFF, command & 0xFF]) + np.asarray(counts, dtype="<i2").tobytes()
        crc = crc16_ccitt(body)
        return bytes([START_BYTE]) + body + bytes([crc >> 8, crc & 0xFF])

    @staticmethod
    def unpack(packet: bytes):
        """One 13-byte packet -> (address, command, int16 counts (4,))."""
        if len(packet) != PACKET_SIZE:
            raise FramingError(f"packet of {len(packet)} bytes, expected {PACKET_SIZE}")
        if packet[0] != START_BYTE:
            raise FramingError(f"start byte 0x{packet[0]:02X}, expected 0x{START_BYTE:02X}")
        crc = (packet[11] << 8) | packet[12]
        if crc16_ccitt(packet[1:11]) != crc:
            raise ChecksumError(f"CRC mismatch in packet for module 0x{packet[1]:02X}")
        if packet[2] not in (CMD_OFF, CMD_SET):
            raise FramingError(f"unknown command 0x{packet[2]:02X}")
        return packet[1], packet[2], np.frombuffer(packet[3:11], dtype="<i2").astype(int)

    # -- interface ---------------------------------------------------------
    def to_counts(self, currents) -> np.ndarray:
        c = np.asarray(currents, dtype=float).reshape(-1)
        if c.shape[0] != self.map.num_coils:
            raise ProtocolError(f"need {self.map.num_coils} currents, got {c.shape[0]}")
        if not np.all(np.isfinite(c)):
            raise ProtocolError("non-finite current")
        counts = np.rint(c / self.lsb)
        if np.any(np.abs(counts) > 32767):
            raise ProtocolError(f"current {np.max(np.abs(c)):.4g} A does not fit int16 at {self.lsb:g} A/LSB")
        return counts.astype(int)

    def encode(self, currents) -> bytes:
        counts = self.to_counts(currents)
        return b"".join(self.pack(a, CMD_SET, counts[self.map.coils[m]])
                        for m, a in enumerate(self.map.addresses))

    def encode_off(self) -> bytes:
        return self.pack(BROADCAST_ADDRESS, CMD_OFF, [0, 0, 0, 0])

    def decode(self, data: bytes) -> np.ndarray:
        n = self.map.num_modules
        if len(data) != n * PACKET_SIZE:
            raise FramingError(f"frame of {len(data)} bytes, expected {n * PACKET_SIZE}")
        out = np.full(self.map.num_coils, np.nan)
        for k in range(n):
            addr, cmd, counts = self.unpack(data[k * PACKET_SIZE:(k + 1) * PACKET_SIZE])
            if cmd != CMD_SET or addr not in self.map.index_of_address:
                raise FramingError(f"packet {k}: not a set-currents packet for a known module")
            out[self.map.coils[self.map.index_of_address[addr]]] = counts * self.lsb
        if np.any(np.isnan(out)):
            raise FramingError("frame does not address every module")
        return out

    def stream_decoder(self):
        return MagmanStreamDecoder(self)


class MagmanStreamDecoder:
    """Incremental decoder of a byte stream (as a device sees it): resynchronises on the start byte.

    ``feed(data)`` returns the packets completed so far as
    ``[(address, command, currents (4,) [A])]``; packets with a bad CRC are
    dropped and counted in ``errors``.
    """

    def __init__(self, codec: MagmanCodec):
        self.codec = codec
        self.buf = bytearray()
        self.errors = 0

    def feed(self, data: bytes):
        self.buf.extend(data)
        out = []
        while True:
            i = self.buf.find(bytes([START_BYTE]))
            if i < 0:
                self.buf.clear()
                return out
            if i > 0:
                del self.buf[:i]
            if len(self.buf) < PACKET_SIZE:
                return out
            try:
                addr, cmd, counts = self.codec.unpack(bytes(self.buf[:PACKET_SIZE]))
            except ProtocolError:
                self.errors += 1
                del self.buf[:1]
                continue
            del self.buf[:PACKET_SIZE]
            out.append((addr, cmd, counts * self.codec.lsb))


def clip_currents(currents, limit: float) -> np.ndarray:
    """THE clipping point: currents [A] limited to [-limit, limit].  Non-finite values raise."""
    c = np.asarray(currents, dtype=float).reshape(-1)
    if not np.all(np.isfinite(c)):
        raise HardwareError("coil_currents: non-finite current commanded")
    return np.clip(c, -limit, limit)


class CoilDriver:
    """Sends coil currents over a serial-like port (``write(bytes)``, ``flush()``, ``close()``).

    Args:
        port: an open pyserial ``Serial`` (or any object with write/flush/close).
        codec: the packet format.
        current_limit: coil limit [A] (platform.current_limit, 0.44 A).
        watchdog_timeout_s: if > 0, a thread switches the coils off when no
            command was sent for this long after the first one (latched fault).
    """

    def __init__(self, port, codec: CoilCodec, current_limit: float, watchdog_timeout_s: float = 0.1,
                 port_name: str = "serial port"):
        if not current_limit > 0:
            raise ValueError("current_limit must be > 0")
        self._port = port
        self.codec = codec
        self.current_limit = float(current_limit)
        self.port_name = port_name
        self._lock = threading.RLock()
        self._last_send = None
        self.fault = None  # str once a fault latched
        self.packets_sent = 0
        self.off_sent = 0
        self.off_failed = 0  # off packets that could not be written
        self.off_confirmed = None  # True while the last packet written is an off packet
        self.write_errors = []  # the first few write failures (one line each)
        self.last_currents = None
        self._closed = False
        self._stop = threading.Event()
        self._watchdog_timeout = float(watchdog_timeout_s)
        self._thread = None
        if self._watchdog_timeout > 0:
            self._thread = threading.Thread(target=self._watchdog, name="coil-watchdog", daemon=True)
            self._thread.start()

    def _write(self, data: bytes):
        try:
            self._port.write(data)
            self._port.flush()
        except Exception as e:  # serial.SerialException, OSError, ...
            reason = getattr(e, "strerror", None) or str(e).split("\n")[0]
            reason = reason.removeprefix("write failed: ")  # pyserial's own prefix
            msg = f"{self.port_name}: write failed ({reason})"
            if msg not in self.write_errors and len(self.write_errors) < 5:
                self.write_errors.append(msg)
            raise HardwareError(msg) from None

    def send(self, currents) -> np.ndarray:
        """Clip ``currents`` (K,) [A] to the limit and send them; returns what was sent.

        Raises HardwareError (after switching the coils off) on a latched fault,
        a non-finite current or a write error.
        """
        with self._lock:
            if self._closed:
                raise HardwareError(f"{self.port_name}: coil driver is closed")
            if self.fault is not None:
                self.coils_off()
                raise HardwareError(f"coils are off after a fault: {self.fault}")
            try:
                sent = clip_currents(currents, self.current_limit)
                self._write(self.codec.encode(sent))
            except Exception as e:
                self.trip(str(e))
                raise
            self._last_send = time.monotonic()
            self.off_confirmed = False  # currents are on until the next off packet is written
            self.packets_sent += 1
            self.last_currents = sent
            return sent

    def coils_off(self) -> bool:
        """Send the all-off command; True if it was written (False if the port is gone).

        ``off_confirmed`` is True from a written off packet until the next set packet, False
        after a failed attempt; ``off_failed`` counts the failures.
        """
        with self._lock:
            try:
                self._write(self.codec.encode_off())
            except HardwareError:
                self.off_failed += 1
                self.off_confirmed = False
                return False
            self.off_sent += 1
            self.off_confirmed = True
            self.last_currents = None
            return True

    def trip(self, reason: str):
        """Latch a fault and switch the coils off; later ``send`` calls raise."""
        with self._lock:
            if self.fault is None:
                self.fault = reason
            if not self._closed:
                self.coils_off()

    def _watchdog(self):
        period = max(self._watchdog_timeout / 4.0, 1e-3)
        while not self._stop.wait(period):
            last = self._last_send
            if last is not None and self.fault is None and time.monotonic() - last > self._watchdog_timeout:
                self.trip(f"watchdog: no coil command for {self._watchdog_timeout * 1e3:.0f} ms")

    def close(self) -> bool:
        """Switch the coils off, stop the watchdog and close the port (idempotent).

        Returns whether the last off packet was written (``off_confirmed``): nothing can be
        sent after it, so True means the coils were told to switch off.
        """
        self._stop.set()
        with self._lock:
            if self._closed:
                return bool(self.off_confirmed)
            self.coils_off()
            self._closed = True
            try:
                self._port.close()
            except Exception:
                pass
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)
        return bool(self.off_confirmed)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def open_serial(port: str, baud_rate: int, config_path: str = "systems/hardware.yaml", timeout_s: float = 0.05):
    """Open ``port`` with pyserial; a failure is one HardwareError line naming the config field."""
    import serial

    try:
        return serial.Serial(port=port, baudrate=baud_rate, timeout=timeout_s, write_timeout=timeout_s)
    except (serial.SerialException, OSError, ValueError) as e:
        errno = getattr(e, "errno", None)
        reason = os.strerror(errno) if isinstance(errno, int) else str(e).split("\n")[0]
        raise HardwareError(f"{config_path}: hardware.serial_port: cannot open {port} ({reason})") from None


def make_codec(hw, platform) -> MagmanCodec:
    """The codec for a HardwareConfig ``hw`` and a Platform (module map from the coil grid)."""
    p = platform.params
    mm = ModuleMap(p.coil_rows, p.coil_cols, list(hw.module_addresses), hw.first_module_address)
    return MagmanCodec(mm, hw.current_lsb_a)


def open_coil_driver(hw, platform, config_path: str = "systems/hardware.yaml") -> CoilDriver:
    """Open the serial port of HardwareConfig ``hw`` and return a CoilDriver (coils switched off first)."""
    try:
        codec = make_codec(hw, platform)
    except ValueError as e:
        raise HardwareError(f"{config_path}: hardware: {e}") from None
    port = open_serial(hw.serial_port, hw.baud_rate, config_path, hw.serial_timeout_s)
    drv = CoilDriver(port, codec, platform.current_limit, hw.watchdog_timeout_s, port_name=hw.serial_port)
    if not drv.coils_off():
        drv.close()
        raise HardwareError(f"{config_path}: hardware.serial_port: cannot write to {hw.serial_port}")
    return drv
