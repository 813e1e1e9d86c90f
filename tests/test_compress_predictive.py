"""The predictive method: closed-loop prediction is exact, the error compensation lowers the
joint error at the same steps, targets are met, corrupt predicted clips are FormatErrors, and the
vectorised encoder gives what the frame-by-frame one gave, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from gateway.compress import predicted
from gateway.compress.balance import balanced_leverage, error_correction, position_jacobian
from gateway.compress.clipfile import FLAG_PREDICTED, decode_clip, step_code, step_value
from gateway.compress.codec import ClipCompressor, CompressionError, compress, decompress, raw_bytes
from gateway.compress.predictive import (
    LPC,
    MAX_CORRECTION,
    PREDICTORS,
    ErrorFeedback,
    cheapest_prediction,
    encode_channels,
    encode_payload,
    integers_in_range,
    payload_bits,
    prediction_residuals,
    quantise_closed_loop,
    quantised_error,
    undo_prediction,
)
from gateway.errors import FormatError
from gateway.metrics import rmse
from gateway.skeleton.kinematics import forward_kinematics
from gateway.skeleton.model import guess_unit_cm
from tests.clip_helpers import short_walk, with_crc


@pytest.fixture(scope="module")
def motion():
    return short_walk()


@pytest.fixture(scope="module")
def clip(motion):
    return compress(motion, max_error_cm=0.05, method="predictive")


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
    body[5] = 0x9  # bit 3 is reserved (bit 2 marks a metadata block)
    with pytest.raises(FormatError, match="flags") as info:
        decode_clip(with_crc(body))
    assert info.value.offset == 5
    rng = np.random.default_rng(3)
    errors = 0
    for _ in range(150):
        bad = bytearray(data[:-4])
        for pos in rng.integers(len(bad) // 2, len(bad), size=rng.integers(1, 4)):
            bad[pos] = int(rng.integers(0, 256))
        try:
            decoded = decode_clip(with_crc(bad))
        except FormatError as exc:
            assert exc.offset is not None and 0 <= exc.offset <= len(bad) + 4
            errors += 1
        else:
            assert decoded.frames > 0
    assert errors > 0


# -- the vectorised encoder against the frame-by-frame one it replaced ---------------------------

def _reference_prediction(y1, y2, y3, f, predictor, coefficients):
    if predictor == 0 or f == 0:
        return 0
    if predictor == 1 or f == 1:
        return y1
    if predictor == 2:
        return 2 * y1 - y2
    if f == 2:
        return y1
    b1, b2 = coefficients
    return y1 + ((b1 * (y1 - y2) + b2 * (y2 - y3) + (1 << 11)) >> 12)


def _reference_closed_loop(target, predictor, coefficients=(0, 0)):
    """The closed loop frame by frame, on Python integers (the encoder before vectorising)."""
    out, y1, y2, y3 = [], 0, 0, 0
    for f, t in enumerate(np.asarray(target, dtype=np.float64).tolist()):
        p = _reference_prediction(y1, y2, y3, f, predictor, coefficients)
        q = round(t - p)
        out.append(q)
        y3, y2, y1 = y2, y1, p + q
    return np.array(out, dtype=np.int64)


def _reference_encoder(values, steps, jacobian):
    """Root-first error compensation through the whole Jacobian, then the closed loop."""
    frames, count = values.shape
    error = np.zeros((frames, jacobian.shape[1], 3))
    out = []
    for c in range(count):
        x, step = values[:, c], float(steps[c])
        # at most 8 steps, and never more than 8 times the channel's own range
        limit = MAX_CORRECTION * min(step, np.ptp(x))
        target = x + error_correction(jacobian[:, :, c], error, limit)
        q = np.round(target / step).astype(np.int64)
        predictor, coefficients, _ = cheapest_prediction(q)
        r = _reference_closed_loop(target / step, predictor, coefficients)
        out.append((predictor, coefficients, r))
        y = undo_prediction(r, predictor, coefficients).astype(np.float64) * step
        error += jacobian[:, :, c] * (y - x)[:, None, None]
    return out


@pytest.fixture(scope="module")
def coded(motion):
    comp = ClipCompressor(motion)
    jac = position_jacobian(comp.coded_skeleton, comp.channels, comp.skeleton.real_joints)
    return comp, jac


@pytest.mark.parametrize("scale", [0.002, 0.05])
def test_vectorised_encoder_is_the_frame_by_frame_one(coded, scale):
    comp, jac = coded
    steps = np.array([step_value(step_code(scale / w)) for w in comp.weight_rms])
    ours = encode_channels(comp.coded, steps, ErrorFeedback(jac))
    ref = _reference_encoder(comp.coded, steps, jac)
    assert len({ch.predictor for ch in ours}) > 1  # the fixture exercises several predictors
    for ch, (predictor, coefficients, r) in zip(ours, ref, strict=True):
        assert (ch.predictor, ch.coefficients) == (predictor, coefficients)
        assert np.array_equal(ch.residuals, r)
        # the integers the encoder kept are those the decoder rebuilds
        assert np.array_equal(ch.integers(),
                              undo_prediction(ch.residuals, ch.predictor, ch.coefficients))
    # the error-only pass (the error search's) leaves the same joint displacement
    error = quantised_error(comp.coded, steps, ErrorFeedback(jac))
    decoded = np.stack([ch.evaluate(comp.frames) for ch in ours], axis=1)
    linear = np.einsum("fdca,fc->fda", jac, decoded - comp.coded)
    assert np.allclose(error, linear, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("predictor", PREDICTORS)
def test_vector_closed_loop_matches_the_frame_loop_with_ties_and_huge_integers(predictor):
    rng = np.random.default_rng(10 + predictor)
    coefficients = (5000, -1500) if predictor == LPC else (0, 0)
    smooth = np.cumsum(np.cumsum(rng.normal(0, 3, 200))) + 1e4
    ties = np.round(smooth) + 0.5  # every value half-way: rounding to even follows p
    for target in (smooth, ties):
        r = quantise_closed_loop(target, predictor, coefficients)
        assert np.array_equal(r, _reference_closed_loop(target, predictor, coefficients))
        y = undo_prediction(r, predictor, coefficients)
        assert np.array_equal(prediction_residuals(y, predictor, coefficients), r)
    # integers whose predictor-3 products overflow int64: Python integers take over
    big = (30000, -29000) if predictor == LPC else (0, 0)
    y = np.cumsum(rng.integers(-(2**48), 2**48, 200))
    assert float(np.max(np.abs(np.diff(y)))) * (30000 + 29000) > 2.0**63
    yl = [0, 0, 0] + y.tolist()
    expected = [yl[f + 3] - _reference_prediction(yl[f + 2], yl[f + 1], yl[f], f, predictor, big)
                for f in range(len(y))]
    r = prediction_residuals(y, predictor, big)
    assert r.tolist() == expected
    assert np.array_equal(undo_prediction(r, predictor, big), y)


def test_feedback_leverage_is_the_balanced_leverage(coded):
    _, jac = coded
    per_joint = np.linalg.norm(jac, axis=-1).transpose(1, 0, 2)
    assert np.allclose(ErrorFeedback(jac).leverage, balanced_leverage(per_joint), rtol=1e-12)


@pytest.mark.parametrize("scale", [0.002, 0.05])
def test_payload_estimate_is_close_to_the_coded_payload(coded, scale):
    comp, jac = coded
    steps = np.array([step_value(step_code(scale / w)) for w in comp.weight_rms])
    channels = encode_channels(comp.coded, steps, ErrorFeedback(jac))
    actual = len(encode_payload(channels, comp.frames, step_code))
    assert payload_bits(channels, comp.frames, step_code) / 8 == pytest.approx(actual, rel=0.01)


def test_encoder_writes_the_clip_the_frame_by_frame_encoder_wrote(fixtures, motion):
    # committed clip from the encoder before vectorising (tests/fixtures/README.md)
    old = (fixtures / "cmu_60_01_short_predictive.mgc").read_bytes()
    assert compress(motion, tolerance_cm=0.02, method="predictive").data == old
    decoded = decompress(old)
    assert decoded.frames == motion.frames
    assert rmse(motion, decoded, unit_cm=guess_unit_cm(motion.skeleton)[0]) < 0.05


@pytest.mark.parametrize("bound", [0.01, 0.3, 5.0, 40.0])
def test_error_bound_holds_where_the_linearised_error_is_far_off(motion, bound):
    # at tens of cm the joint error is far from linear in the steps: the search on the
    # linearised estimate must still hand back a clip within the bound
    result = compress(motion, max_error_cm=bound, method="predictive")
    assert result.rmse_cm <= bound
    assert result.rmse_cm > 0.9 * bound


def test_error_bound_holds_when_the_estimate_is_useless(motion, monkeypatch):
    # an estimate that sees no error sends the search to the coarsest steps: the check on
    # the true error must pull s back within the bound
    monkeypatch.setattr(predicted, "quantised_error", lambda values, steps, feedback:
                        np.zeros((values.shape[0], feedback.joints, 3)))
    result = compress(motion, max_error_cm=0.3, method="predictive")
    assert 0.0 < result.rmse_cm <= 0.3
