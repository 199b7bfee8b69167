"""Property-based checks of the coil packet codec (Hypothesis)."""

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from magman_drake.hardware.coil_protocol import (  # noqa: E402
    PACKET_SIZE, ChecksumError, MagmanCodec, ModuleMap, ProtocolError, clip_currents)

CODEC = MagmanCodec(ModuleMap(8, 8), current_lsb_a=1e-4)
currents = st.lists(st.floats(-0.44, 0.44, allow_nan=False), min_size=64, max_size=64).map(np.array)


@settings(max_examples=200, deadline=None)
@given(currents)
def test_round_trip_within_half_an_lsb(c):
    back = CODEC.decode(CODEC.encode(c))
    assert np.max(np.abs(back - c)) <= 0.5e-4 + 1e-12


@settings(max_examples=200, deadline=None)
@given(currents, st.integers(0, 16 * PACKET_SIZE - 1), st.integers(1, 255))
def test_any_corrupted_byte_is_rejected(c, index, flip):
    data = bytearray(CODEC.encode(c))
    data[index] ^= flip
    with pytest.raises(ProtocolError):
        CODEC.decode(bytes(data))


@settings(max_examples=100, deadline=None)
@given(currents, st.integers(0, 16 * PACKET_SIZE - 1), st.integers(1, 255), st.binary(max_size=20))
def test_stream_decoder_drops_corrupted_packets_and_resynchronises(c, index, flip, junk):
    data = bytearray(CODEC.encode(c))
    data[index] ^= flip
    dec = CODEC.stream_decoder()
    packets = dec.feed(bytes(junk) + bytes(data) + CODEC.encode(c))
    good = [p for p in packets if p[1] == 0x01]
    # the clean second frame always arrives whole; a corrupted packet of the first is never accepted as valid
    # with a wrong payload (CRC-16 catches every single-byte error)
    counts = CODEC.to_counts(c) * 1e-4
    for addr, _, cur in good:
        m = CODEC.map.index_of_address[addr]
        np.testing.assert_allclose(cur, counts[CODEC.map.coils[m]], atol=1e-12)
    assert len(good) >= 16


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=1, max_size=64).map(np.array))
def test_clipping_cannot_be_bypassed(c):
    out = clip_currents(c, 0.44)
    assert np.all(np.abs(out) <= 0.44)
    inside = np.abs(c) <= 0.44
    np.testing.assert_array_equal(out[inside], c[inside])


def test_single_byte_errors_are_checksum_errors():
    data = bytearray(CODEC.encode(np.full(64, 0.1)))
    data[5] ^= 0x10
    with pytest.raises(ChecksumError):
        CODEC.decode(bytes(data))
