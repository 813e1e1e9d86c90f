"""The predictive method: closed-loop prediction is exact, the error compensation lowers the
joint error at the same steps, targets are met, and corrupt predicted clips are FormatErrors."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from gateway.compress.balance import position_jacobian
from gateway.compress.clipfile import FLAG_PREDICTED, decode_clip
from gateway.compress.codec import ClipCompressor, CompressionError, compress, decompress, raw_bytes
from gateway.compress.predictive import (
    LPC,
    PREDICTORS,
    encode_channels,
    integers_in_range,
    quantise_closed_loop,
    undo_prediction,
)
from gateway.errors import FormatError
from gateway.formats import read_bvh
from gateway.metrics import rmse
from gateway.skeleton.kinematics import forward_kinematics
from gateway.skeleton.model import guess_unit_cm
from tests.conftest import FIXTURES


@pytest.fixture(scope="module")
def motion():
    return read_bvh(FIXTURES / "cmu_60_01_short.bvh").slice(0, 120)


@pytest.fixture(scope="module")
def clip(motion):
    return compress(motion, max_error_cm=0.05, method="predictive")


def _with_crc(body: bytes) -> bytes:
    return body + struct.pack("<I", zlib.crc32(body))


@pytest.mark.parametrize("predictor", PREDICTORS)
def test_closed_loop_residuals_decode_to_within_half_a_step(predictor):
    rng = np.random.default_rng(predictor)
    target = np.cumsum(np.cumsum(rng.normal(0, 3, 300))) + 1e4
    coefficients = (5000, -1500) if predictor == LPC else (0, 0)
    r = quantise_closed_loop(target, predictor, coefficients)
    y = undo_prediction(r, predictor, coefficients)
    assert np.max(np.abs(y - target)) <= 0.5
    assert integers_in_range(r, predictor, coefficients)
    if predictor:
        assert np.abs(r[5:]).mean() < np.abs(np.round(target[5:])).mean() / 100


def test_hostile_residuals_are_out_of_range():
    assert not integers_in_range(np.full(50, 1 << 44), 2)
    assert not integers_in_range(np.full(60, 1 << 20), LPC, (32000, 0))


def test_compensation_lowers_the_joint_error_at_the_same_steps(motion):
    comp = ClipCompressor(motion)
    real = comp.skeleton.real_joints
    jac = position_jacobian(comp.coded_skeleton, comp.channels, real)
    steps = 0.02 / np.maximum(comp.weight_rms, 1e-9)

    def error(channels):
        values = np.stack([c.evaluate(comp.frames) for c in channels], axis=1)
        return comp.distortion(values)

    plain = error(encode_channels(comp.coded, steps))
    shaped = error(encode_channels(comp.coded, steps, jac))
    assert shaped < 0.9 * plain


def test_jacobian_matches_finite_differences(motion):
    sk, ch = motion.skeleton, motion.channels[:4]
    jac = position_jacobian(sk, ch, sk.real_joints)
    base = forward_kinematics(sk, ch)[:, sk.real_joints]
    for c in (0, 2, 3, 11, 40):
        moved = ch.copy()
        moved[:, c] += 1e-5
        d = (forward_kinematics(sk, moved)[:, sk.real_joints] - base) / 1e-5
        assert np.allclose(d, jac[:, :, c], atol=1e-4)


def test_round_trip_meets_the_error_bound(motion, clip):
    assert clip.data[5] & FLAG_PREDICTED
    decoded = decompress(clip.data)
    unit = guess_unit_cm(motion.skeleton)[0]
    assert rmse(motion, decoded, unit_cm=unit) == pytest.approx(clip.rmse_cm, rel=1e-6)
    assert 0.04 < clip.rmse_cm <= 0.05
    assert clip.ratio > 3


def test_ratio_target_and_groups(motion):
    result = compress(motion, ratio=8, method="predictive")
    assert len(result.data) <= raw_bytes(motion) / 8
    assert result.ratio > 0.98 * 8
    with pytest.raises(CompressionError, match="PCA"):
        compress(motion, ratio=8, method="predictive", groups=[[3, 4, 5]])


def test_corrupt_predicted_clips_are_format_errors(clip):
    data = clip.data
    for n in range(0, len(data), max(1, len(data) // 40)):
        with pytest.raises(FormatError) as info:
            decode_clip(data[:n], "p.mgc")
        assert info.value.offset is not None
    body = bytearray(data[:-4])
    body[5] = 0x7
    with pytest.raises(FormatError, match="flags") as info:
        decode_clip(_with_crc(bytes(body)))
    assert info.value.offset == 5
    rng = np.random.default_rng(3)
    errors = 0
    for _ in range(150):
        bad = bytearray(data[:-4])
        for pos in rng.integers(len(bad) // 2, len(bad), size=rng.integers(1, 4)):
            bad[pos] = int(rng.integers(0, 256))
        try:
            decoded = decode_clip(_with_crc(bytes(bad)))
        except FormatError as exc:
            assert exc.offset is not None and 0 <= exc.offset <= len(bad) + 4
            errors += 1
        else:
            assert decoded.frames > 0
    assert errors > 0
