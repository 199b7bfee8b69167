"""Coil packet codec and the serial coil driver: round trip, checksums, the clipping point, coils-off."""

import os
import time

import numpy as np
import pytest

from magman_drake.hardware.coil_protocol import (
    BROADCAST_ADDRESS, CMD_OFF, PACKET_SIZE, START_BYTE, ChecksumError, CoilDriver, FramingError,
    HardwareError, MagmanCodec, ModuleMap, ProtocolError, crc16_ccitt, open_coil_driver, open_serial)
from magman_drake.hardware_config import HardwareConfig
from magman_drake.model.platform import Platform

LIMIT = 0.44


from fakes import FakePort  # noqa: E402


@pytest.fixture
def codec():
    return MagmanCodec(ModuleMap(8, 8))


def is_off(data: bytes) -> bool:
    return len(data) == PACKET_SIZE and data[1] == BROADCAST_ADDRESS and data[2] == CMD_OFF


def test_crc_check_value():
    # the standard check value of CRC-16/CCITT-FALSE
    assert crc16_ccitt(b"123456789") == 0x29B1


def test_module_map_covers_each_coil_once():
    mm = ModuleMap(8, 8)
    assert mm.num_modules == 16
    assert sorted(mm.coils.ravel().tolist()) == list(range(64))
    # module 0: coils (0,0) (1,0) (0,1) (1,1); module 1 is the next 2 x 2 block along +x
    assert mm.coils[0].tolist() == [0, 1, 8, 9]
    assert mm.coils[1].tolist() == [2, 3, 10, 11]
    assert mm.coils[4].tolist() == [16, 17, 24, 25]
    assert mm.addresses == list(range(1, 17))
    plat = Platform()
    # the 4 coils of a module are a 2 x 2 square of side one pitch
    p = plat.coil_positions[mm.coils[5]]
    assert np.allclose(p.max(0) - p.min(0), [0.025, 0.025])
    with pytest.raises(ValueError):
        ModuleMap(8, 8, addresses=[1, 2, 3])
    with pytest.raises(ValueError):
        ModuleMap(7, 8)


def test_round_trip_seeded(codec):
    rng = np.random.default_rng(1)
    for _ in range(300):
        c = rng.uniform(-LIMIT, LIMIT, 64)
        data = codec.encode(c)
        assert len(data) == 16 * PACKET_SIZE
        back = codec.decode(data)
        assert np.max(np.abs(back - c)) <= codec.lsb / 2 + 1e-12
        # encode(decode(x)) is the identity on the wire
        assert codec.encode(back) == data


def test_packet_layout(codec):
    c = np.zeros(64)
    c[[0, 1, 8, 9]] = [0.1, -0.2, 0.3, 0.44]
    pk = codec.encode(c)[:PACKET_SIZE]
    assert pk[0] == START_BYTE and pk[1] == 1 and pk[2] == 0x01
    assert np.frombuffer(pk[3:11], "<i2").tolist() == [1000, -2000, 3000, 4400]
    assert (pk[11] << 8 | pk[12]) == crc16_ccitt(pk[1:11])


def test_every_single_bit_flip_is_rejected(codec):
    rng = np.random.default_rng(2)
    data = codec.encode(rng.uniform(0, LIMIT, 64))
    for byte in range(PACKET_SIZE):
        for bit in range(8):
            bad = bytearray(data)
            bad[3 * PACKET_SIZE + byte] ^= 1 << bit
            with pytest.raises(ProtocolError):
                codec.decode(bytes(bad))
    # payload and CRC corruption are checksum errors, a wrong start byte a framing error
    bad = bytearray(data)
    bad[5] ^= 0x10
    with pytest.raises(ChecksumError):
        codec.decode(bytes(bad))
    bad = bytearray(data)
    bad[0] = 0x00
    with pytest.raises(FramingError):
        codec.decode(bytes(bad))
    with pytest.raises(FramingError):
        codec.decode(data[:-1])


def test_random_corruption_seeded(codec):
    rng = np.random.default_rng(3)
    for _ in range(200):
        data = bytearray(codec.encode(rng.uniform(-LIMIT, LIMIT, 64)))
        k = rng.integers(1, 4)
        for pos in rng.choice(len(data), size=k, replace=False):
            data[pos] ^= int(rng.integers(1, 256))
        with pytest.raises(ProtocolError):
            codec.decode(bytes(data))


def test_stream_decoder_resynchronises(codec):
    rng = np.random.default_rng(4)
    c = rng.uniform(0, LIMIT, 64)
    frame = codec.encode(c)
    bad = bytearray(frame[:PACKET_SIZE])
    bad[4] ^= 0xFF
    stream = bytes([START_BYTE, 0x12, 0x34]) + bytes(bad) + frame + codec.encode_off()
    dec = codec.stream_decoder()
    out = []
    for i in range(0, len(stream), 7):  # arbitrary chunking
        out += dec.feed(stream[i:i + 7])
    sets = [p for p in out if p[1] == 0x01]
    assert len(sets) == 16 and out[-1][0] == BROADCAST_ADDRESS and out[-1][1] == CMD_OFF
    got = np.zeros(64)
    for addr, _, cur in sets:
        got[codec.map.coils[codec.map.index_of_address[addr]]] = cur
    assert np.max(np.abs(got - c)) <= codec.lsb / 2 + 1e-12
    assert dec.errors >= 1


def test_encoder_refuses_unrepresentable(codec):
    with pytest.raises(ProtocolError):
        codec.encode(np.full(64, 5.0))  # 50000 LSB does not fit int16
    with pytest.raises(ProtocolError):
        codec.encode(np.zeros(63))


def test_clipping_cannot_be_bypassed(codec):
    port = FakePort()
    drv = CoilDriver(port, codec, LIMIT, watchdog_timeout_s=0)
    rng = np.random.default_rng(5)
    for _ in range(100):
        c = rng.normal(0, 10.0, 64) * rng.choice([1e-3, 1, 1e3, 1e6])
        sent = drv.send(c)
        assert np.all(np.abs(sent) <= LIMIT)
        wire = codec.decode(port.writes[-1])
        assert np.all(np.abs(wire) <= LIMIT + codec.lsb / 2)
        inside = np.abs(c) <= LIMIT
        assert np.allclose(wire[inside], c[inside], atol=codec.lsb / 2 + 1e-12)
        assert np.allclose(np.abs(wire[~inside]), LIMIT, atol=codec.lsb / 2 + 1e-12)
    # every byte the driver ever wrote is either a clipped command or coils-off
    for w in port.writes:
        if not is_off(w):
            assert np.all(np.abs(codec.decode(w)) <= LIMIT + codec.lsb / 2)
    drv.close()


def test_non_finite_current_switches_off_and_latches(codec):
    port = FakePort()
    drv = CoilDriver(port, codec, LIMIT, watchdog_timeout_s=0)
    drv.send(np.full(64, 0.2))
    c = np.zeros(64)
    c[7] = np.nan
    with pytest.raises(HardwareError):
        drv.send(c)
    assert is_off(port.writes[-1]) and drv.fault
    with pytest.raises(HardwareError, match="fault"):
        drv.send(np.zeros(64))
    assert is_off(port.writes[-1])


def test_close_switches_off(codec):
    port = FakePort()
    with CoilDriver(port, codec, LIMIT, watchdog_timeout_s=0) as drv:
        drv.send(np.full(64, 0.3))
    assert is_off(port.writes[-1]) and port.closed
    with pytest.raises(HardwareError):
        drv.send(np.zeros(64))


def test_serial_unplugged_gives_one_line_error(codec):
    port = FakePort()
    drv = CoilDriver(port, codec, LIMIT, watchdog_timeout_s=0, port_name="/dev/ttyUSB0")
    drv.send(np.full(64, 0.3))
    port.unplugged = True
    with pytest.raises(HardwareError) as e:
        drv.send(np.full(64, 0.3))
    assert "/dev/ttyUSB0" in str(e.value) and "\n" not in str(e.value)
    assert drv.fault
    drv.close()


def test_watchdog_switches_off(codec):
    port = FakePort()
    drv = CoilDriver(port, codec, LIMIT, watchdog_timeout_s=0.03)
    drv.send(np.full(64, 0.3))
    time.sleep(0.2)
    assert is_off(port.writes[-1])
    assert "watchdog" in drv.fault
    with pytest.raises(HardwareError, match="watchdog"):
        drv.send(np.zeros(64))
    drv.close()


def test_missing_serial_port_message():
    with pytest.raises(HardwareError) as e:
        open_serial("/dev/ttyNOPE_magman", 921600, "systems/hardware.yaml")
    assert str(e.value) == ("systems/hardware.yaml: hardware.serial_port: cannot open /dev/ttyNOPE_magman "
                            "(No such file or directory)")
    hw = HardwareConfig(serial_port="/dev/ttyNOPE_magman")
    with pytest.raises(HardwareError, match="hardware.serial_port"):
        open_coil_driver(hw, Platform(), "systems/hardware.yaml")


def test_driver_over_a_real_pty():
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        plat = Platform()
        drv = open_coil_driver(HardwareConfig(serial_port=os.ttyname(slave), watchdog_timeout_s=0), plat)
        codec = drv.codec
        c = np.linspace(-0.5, 0.5, 64)
        drv.send(c)
        drv.close()
        data = b""
        while len(data) < 2 * PACKET_SIZE + 16 * PACKET_SIZE:
            data += os.read(master, 4096)
        # off at open, the command, off at close
        assert is_off(data[:PACKET_SIZE]) and is_off(data[-PACKET_SIZE:])
        wire = codec.decode(data[PACKET_SIZE:-PACKET_SIZE])
        assert np.allclose(wire, np.clip(c, -plat.current_limit, plat.current_limit), atol=codec.lsb / 2)
    finally:
        os.close(master)
        os.close(slave)


def test_crc_is_the_bitwise_ccitt_false_on_random_packets():
    """crc16_ccitt (binascii.crc_hqx) against a bit-by-bit CRC-16/CCITT-FALSE written here."""
    def bitwise(data):
        crc = 0xFFFF
        for b in data:
            crc ^= b << 8
            for _ in range(8):
                crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
        return crc
    rng = np.random.default_rng(5)
    for n in (0, 1, 10, 37):
        data = bytes(rng.integers(0, 256, n, dtype=np.uint8))
        assert crc16_ccitt(data) == bitwise(data)
