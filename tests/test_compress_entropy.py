"""The range coder: exact round trips, adaptivity, and clean errors on truncated input."""

from __future__ import annotations

import numpy as np
import pytest

from gateway.compress.entropy import (
    IntModel,
    RangeDecoder,
    RangeEncoder,
    decode_ints,
    encode_ints,
)
from gateway.errors import FormatError


@pytest.mark.parametrize("values", [
    [0] * 50,
    list(range(-300, 300, 7)),
    [2**39 - 1, -(2**39 - 1), 1, -1, 0],
])
def test_round_trip_edge_values(values):
    data = encode_ints(values)
    assert decode_ints(data, len(values)) == values


def test_round_trip_random_and_adapts_to_skew():
    rng = np.random.default_rng(1)
    skewed = rng.geometric(0.7, 4000) - 1  # mostly 0 and 1
    wide = rng.integers(-(2**20), 2**20, 500)
    for values in (skewed.tolist(), wide.tolist()):
        assert decode_ints(encode_ints(values), len(values)) == values
    # entropy of the skewed source is ~1.2 bits; an adaptive coder gets close, a fixed one not
    bits = 8 * len(encode_ints(skewed.tolist(), signed=False)) / len(skewed)
    p = 0.7
    entropy = -(p * np.log2(p) + (1 - p) * np.log2(1 - p)) / p
    assert bits < entropy * 1.15


def test_unsigned_model_rejects_negative():
    enc = RangeEncoder()
    with pytest.raises(ValueError):
        IntModel(signed=False).encode(enc, -1)


def test_direct_bits_and_models_interleave():
    enc = RangeEncoder()
    m = IntModel()
    for v in range(100):
        m.encode(enc, v - 50)
        enc.encode_direct(v, 7)
    data = enc.finish()
    dec = RangeDecoder(data)
    m2 = IntModel()
    for v in range(100):
        assert m2.decode(dec) == v - 50
        assert dec.decode_direct(7) == v


def test_truncated_stream_names_offset():
    values = list(range(-500, 500))
    data = encode_ints(values)
    with pytest.raises(FormatError) as info:
        decode_ints(data[: len(data) // 2], len(values), path="x.mgc")
    assert info.value.offset is not None and info.value.offset >= len(data) // 2
    assert "x.mgc at byte" in str(info.value)
