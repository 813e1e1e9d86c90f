"""Error-balanced leverage: per-joint leverage adds up to the channel leverage, joint weights
follow the inverse error, and the balanced rd allocation keeps its better pass."""

from __future__ import annotations

import numpy as np
import pytest

from gateway.compress.allocate import channel_leverage
from gateway.compress.balance import (
    MAX_JOINT_WEIGHT,
    balanced_leverage,
    joint_leverage,
    joint_weights,
)
from gateway.compress.codec import ClipCompressor, raw_bytes
from gateway.compress.rd import rd_balanced, rd_curves
from tests.clip_helpers import short_walk


@pytest.fixture(scope="module")
def motion():
    return short_walk(90)


def test_joint_leverage_averages_to_channel_leverage(motion):
    sk = motion.skeleton
    per = joint_leverage(sk, motion.channels[:10], sk.real_joints)
    assert per.shape == (len(sk.real_joints), 10, sk.num_channels)
    assert np.allclose(per.mean(axis=0), channel_leverage(sk, motion.channels[:10]))
    rms = balanced_leverage(per)
    assert np.allclose(rms, np.sqrt(np.mean(per**2, axis=0)))
    # doubling one joint's weight raises exactly the channels that move it
    u = np.ones(per.shape[0])
    u[3] = 2.0
    raised = balanced_leverage(per, u) > rms + 1e-12
    assert np.array_equal(raised, (per[3] > 0) & (rms > 0))


def test_joint_weights_follow_inverse_error():
    u = joint_weights(np.array([1.0, 2.0, 4.0]))
    assert np.allclose(u * np.array([1.0, 2.0, 4.0]), 7.0 / 3.0)
    clipped = joint_weights(np.array([0.0, 1.0, 1.0]))
    assert clipped[0] == pytest.approx(MAX_JOINT_WEIGHT)
    assert np.array_equal(joint_weights(np.zeros(3)), np.ones(3))


def test_balanced_rd_keeps_its_better_pass(motion):
    comp = ClipCompressor(motion)
    target = int(raw_bytes(motion) / 20)
    tau = comp.tau_for_size(target)
    per = joint_leverage(comp.coded_skeleton, comp.channels, comp.skeleton.real_joints)
    comp.use_leverage(balanced_leverage(per))
    first = rd_curves(comp, tau, target, None)
    first_error = comp.distortion(comp.values(first))
    best = rd_balanced(comp, tau, target, None)
    assert len(comp.encode(best)) <= target
    assert comp.distortion(comp.values(best)) <= first_error + 1e-12


def test_compensated_refit_lowers_the_joint_error(motion):
    from gateway.compress.balance import position_jacobian
    from gateway.compress.rd import compensated_curves

    comp = ClipCompressor(motion)
    tau = comp.tau_for_size(int(raw_bytes(motion) / 20))
    curves, values = comp.build(tau)
    jac = position_jacobian(comp.coded_skeleton, comp.channels, comp.skeleton.real_joints)
    shaped = compensated_curves(comp, curves, jac)
    assert [len(c.coefficients) for c in shaped] == [len(c.coefficients) for c in curves]
    assert [c.step for c in shaped] == [c.step for c in curves]
    assert comp.distortion(comp.values(shaped)) < 0.95 * comp.distortion(values)


def _reference_compensation(comp, curves, jacobian, sweeps, joint_weights=None):
    """The refit as first written: whole-skeleton Jacobian slices and FITPACK's solver; in
    the last ``DESCENT_SWEEPS`` sweeps (never the first) a refit is kept only if the
    joint-weighted squared joint error it leaves (linearised) is smaller than with the
    channel's values as they are."""
    from gateway.compress.balance import error_correction
    from gateway.compress.predictive import MAX_CORRECTION
    from gateway.compress.rd import DESCENT_SWEEPS
    from gateway.compress.spline import ChannelCurve, best_predictor, least_squares, quantise

    u = np.ones(jacobian.shape[1]) if joint_weights is None else joint_weights

    def joint_error(rest, j, change):
        moved = rest + j * change[:, None, None]
        return float(np.einsum("d,fda,fda->", u, moved, moved))

    out = list(curves)
    values = comp.values(out)
    error = np.zeros((comp.frames, jacobian.shape[1], 3))
    for sweep in range(sweeps):
        for c, curve in enumerate(out):
            x = comp.coded[:, c]
            rest = error - (jacobian[:, :, c] * (values[:, c] - x)[:, None, None] if sweep
                            else 0.0)
            if curve.degree and len(curve.coefficients) > curve.degree + 1:
                target = x + error_correction(jacobian[:, :, c], rest,
                                              MAX_CORRECTION * curve.step, joint_weights)
                q = quantise(least_squares(target, curve.knots, comp.weights[:, c]), curve.step)
                refit = ChannelCurve(curve.degree, curve.knots, curve.step, q,
                                     best_predictor(q), curve.uniform)
                new = refit.evaluate(comp.frames)
                if (not sweep or sweep < sweeps - DESCENT_SWEEPS
                        or joint_error(rest, jacobian[:, :, c], new - x)
                        < joint_error(rest, jacobian[:, :, c], values[:, c] - x)):
                    out[c] = refit
                    values[:, c] = new
            error = rest + jacobian[:, :, c] * (values[:, c] - x)[:, None, None]
    return out


@pytest.mark.parametrize("weighted", [False, True])
def test_block_refit_equals_the_whole_skeleton_gauss_seidel(motion, weighted):
    from gateway.compress.balance import ChannelJacobian, position_jacobian
    from gateway.compress.rd import compensated_curves

    comp = ClipCompressor(motion)
    tau = comp.tau_for_size(int(raw_bytes(motion) / 20))
    curves, _ = comp.build(tau)
    jac = position_jacobian(comp.coded_skeleton, comp.channels, comp.skeleton.real_joints)
    u = (np.linspace(0.5, 3.0, jac.shape[1]) if weighted else None)
    old = _reference_compensation(comp, curves, jac, 3, u)
    new = compensated_curves(comp, curves, ChannelJacobian.of(jac), sweeps=3, joint_weights=u)
    # normal equations and Givens rotations agree to rounding; a coefficient exactly half a
    # step from two integers may round the other way, nothing more
    diff = np.concatenate([a.coefficients - b.coefficients for a, b in zip(old, new,
                                                                            strict=True)])
    assert np.abs(diff).max() <= 1 and np.count_nonzero(diff) <= 0.01 * diff.size
    assert [c.predictor for c in new] == [best_predictor_of(c) for c in new]
    assert comp.distortion(comp.values(new)) == pytest.approx(
        comp.distortion(comp.values(old)), rel=1e-3)


def best_predictor_of(curve):
    from gateway.compress.spline import best_predictor

    return best_predictor(curve.coefficients)


def test_channel_jacobian_blocks_hold_every_nonzero_column(motion):
    from gateway.compress.balance import ChannelJacobian, position_jacobian

    sk = motion.skeleton
    jac = position_jacobian(sk, motion.channels[:20], sk.real_joints)
    for blocks in (ChannelJacobian.of(jac),
                   ChannelJacobian.of_motion(sk, motion.channels[:20], sk.real_joints)):
        for c in range(sk.num_channels):
            rebuilt = np.zeros_like(jac[:, :, c])
            rebuilt[:, blocks.columns[c]] = blocks.blocks[c]
            assert np.array_equal(rebuilt, jac[:, :, c])
        # the root's channels move every joint, a wrist's only the hand below it
        assert blocks.blocks[0].shape[1] == len(sk.real_joints)
        assert min(b.shape[1] for b in blocks.blocks) < len(sk.real_joints) // 4
        per_joint = np.linalg.norm(jac, axis=-1).transpose(1, 0, 2)
        u = np.linspace(0.5, 2.0, len(sk.real_joints))
        for weights in (None, u):
            assert np.allclose(blocks.balanced_leverage(weights),
                               balanced_leverage(per_joint, weights), rtol=1e-12, atol=0)


def test_jacobian_and_leverage_walk_the_hierarchy_alike(motion):
    from gateway.compress.balance import position_jacobian

    sk = motion.skeleton
    jac = position_jacobian(sk, motion.channels[:12], sk.real_joints)
    # the leverage is the joints' mean displacement: |J| averaged over the listed joints
    assert np.allclose(np.linalg.norm(jac, axis=-1).mean(axis=1),
                       channel_leverage(sk, motion.channels[:12]))
    # frame by frame: the rows of a frame sample are the sample's own Jacobian
    sample = [0, 5, 11]
    assert np.array_equal(position_jacobian(sk, motion.channels[sample], sk.real_joints),
                          jac[sample])
