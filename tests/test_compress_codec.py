"""Compression end to end on a real CMU fixture: targets met, methods ordered, transforms exact."""

from __future__ import annotations

import numpy as np
import pytest

from gateway.compress.allocate import channel_leverage, lagrangian_allocation, optimise_allocation
from gateway.compress.codec import (
    ClipCompressor,
    compress,
    continuous_euler,
    decompress,
)
from gateway.compress.pca import fit_group, rotation_channels_of
from gateway.compress.represent import choose_orders, convert_channels, recoded_skeleton
from gateway.errors import GatewayError
from gateway.formats import read_bvh
from gateway.metrics import rmse
from gateway.skeleton.kinematics import forward_kinematics
from gateway.skeleton.model import guess_unit_cm
from tests.clip_helpers import short_walk
from tests.conftest import FIXTURES


@pytest.fixture(scope="module")
def motion():
    return short_walk()


@pytest.fixture(scope="module")
def walk():
    return read_bvh(FIXTURES / "12_03_short.bvh")


def test_representation_changes_keep_forward_kinematics(walk):
    p = forward_kinematics(walk)
    smooth = continuous_euler(walk.skeleton, walk.channels)
    assert np.allclose(forward_kinematics(walk.skeleton, smooth), p, atol=1e-9)
    orders = {j: "XZY" for j, joint in enumerate(walk.skeleton.joints)
              if len(joint.rotation_order) == 3}
    coded = recoded_skeleton(walk.skeleton, orders)
    there = convert_channels(walk.skeleton, coded, walk.channels)
    back = convert_channels(coded, walk.skeleton, there)
    assert np.allclose(forward_kinematics(coded, there), p, atol=1e-7)
    assert np.allclose(forward_kinematics(walk.skeleton, back), p, atol=1e-7)


def test_gimbal_lock_joint_is_reexpressed(walk):
    channels = walk.channels.copy()
    j = walk.skeleton.index(walk.skeleton.names[2])
    cols = [int(walk.skeleton.channel_starts[j]) + k for k in range(3)]
    channels[:, cols[1]] = np.linspace(60, 89, walk.frames)  # middle angle towards ±90°
    assert j in choose_orders(walk.skeleton, channels)


def test_leverage_matches_finite_differences(motion):
    sk, ch = motion.skeleton, motion.channels[:5]
    lev = channel_leverage(sk, ch)
    base = forward_kinematics(sk, ch)[:, sk.real_joints]
    for c in (0, 3, 7, 20, 40):
        moved = ch.copy()
        moved[:, c] += 1e-4
        d = np.linalg.norm(forward_kinematics(sk, moved)[:, sk.real_joints] - base, axis=-1)
        assert np.allclose(d.mean(axis=1) / 1e-4, lev[:, c], rtol=1e-2, atol=1e-6)


@pytest.fixture(scope="module")
def at_25(motion):
    return {m: compress(motion, ratio=25, method=m) for m in ("fixed", "rd")}


@pytest.mark.parametrize("method", ["fixed", "rd"])
def test_ratio_target_met(motion, at_25, method):
    result = at_25[method]
    assert result.ratio >= 25 and result.ratio < 25 * 1.05
    decoded = decompress(result.data)
    unit = guess_unit_cm(motion.skeleton)[0]
    assert rmse(motion, decoded, unit_cm=unit) == pytest.approx(result.rmse_cm, rel=1e-6)
    assert result.rmse_cm > 0 and result.peak_error_cm >= result.rmse_cm


def test_rd_beats_fixed_at_the_same_size(at_25):
    assert at_25["rd"].rmse_cm < at_25["fixed"].rmse_cm


def test_max_error_target_met(motion):
    for method in ("fixed", "rd"):
        result = compress(motion, max_error_cm=0.5, method=method)
        assert result.rmse_cm <= 0.5
        if method == "fixed":
            assert result.rmse_cm >= 0.4  # and not far better than asked (it would waste bytes)
        else:  # rd's size search 5 % beyond rd's ratio at the bound misses the bound
            assert compress(motion, ratio=1.05 * result.ratio, method="rd").rmse_cm > 0.5


def test_optimized_never_worse_and_history_descends(motion, at_25):
    fixed = at_25["fixed"]
    opt = compress(motion, ratio=25, method="optimized", max_iter=2)
    assert opt.ratio >= 25
    assert all(b <= a for a, b in zip(opt.history, opt.history[1:], strict=False))
    assert opt.iterations >= 1 and len(opt.history) == opt.iterations + 1
    assert opt.rmse_cm <= fixed.rmse_cm * 1.1  # the heuristic optimises RMSE_End, not RMSE


def test_tolerance_is_one_pass_and_scales_the_error(motion):
    loose = compress(motion, tolerance_cm=2.0)
    tight = compress(motion, tolerance_cm=0.2)
    assert tight.rmse_cm < loose.rmse_cm and len(tight.data) > len(loose.data)
    assert 0.05 < tight.rmse_cm < 2.0


def test_bad_requests():
    m = read_bvh(FIXTURES / "cmu_60_01_short.bvh").slice(0, 10)
    with pytest.raises(GatewayError):
        compress(m, ratio=0.5)
    with pytest.raises(GatewayError):
        compress(m)
    with pytest.raises(GatewayError):
        compress(m, ratio=10, method="zip")
    bad = m.with_channels(np.where(np.arange(m.skeleton.num_channels) == 3, np.nan, m.channels))
    with pytest.raises(GatewayError, match="non-finite"):
        compress(bad, ratio=10)


def test_pca_group_of_body_channels(motion):
    """The correlated-group PCA on body channels (the hand skeleton is not there yet): keeps
    ≥ 95% of the variance with fewer components, and the clip decodes through it."""
    sk = motion.skeleton
    names = [n for n in sk.names if "leg" in n.lower() or "foot" in n.lower()
             or "knee" in n.lower() or "hip" in n.lower()][:4] or sk.names[1:5]
    group = rotation_channels_of(sk, names)
    pca = fit_group(motion.channels, group, 0.95)
    assert pca.explained >= 0.95 and pca.num_components < len(group)
    recon = pca.reconstruct(pca.project(motion.channels))
    resid = np.sum((recon - motion.channels[:, group]) ** 2)
    total = np.sum((motion.channels[:, group] - motion.channels[:, group].mean(0)) ** 2)
    assert resid <= 0.05 * total + 1e-9
    comp = ClipCompressor(motion, groups=[group])
    assert comp.num_coded == sk.num_channels - len(group) + pca.num_components
    result = compress(motion, ratio=20, groups=[group])
    decoded = decompress(result.data)
    assert decoded.channels.shape == motion.channels.shape
    unit = guess_unit_cm(motion.skeleton)[0]
    assert rmse(motion, decoded, unit_cm=unit) == pytest.approx(result.rmse_cm, rel=1e-6)


def test_allocation_heuristic_on_a_known_problem():
    """Two channels, cost Σ w_i·exp(s_i), size Σ −s_i: moving smoothing from the cheap channel
    to the expensive one at constant size must lower the cost."""
    w = np.array([1.0, 10.0, 3.0])

    def cost(s):
        return float(np.sum(w * np.exp(s)))

    def size(s):
        return int(round(-100 * np.sum(s)))

    result = optimise_allocation(np.zeros(3), cost, size, size(np.zeros(3)), alpha=0.3,
                                 max_iter=15, max_count=3)
    assert result.cost < cost(np.zeros(3)) * 0.9
    assert size(result.offsets) <= 0
    assert result.offsets[1] < result.offsets[0]  # the heavy channel is smoothed less


def test_lagrangian_allocation_equal_slopes():
    # channel 0 buys a lot of distortion per bit, channel 1 little
    dist = np.array([[100.0, 10.0, 1.0], [5.0, 4.0, 3.9]])
    rate = np.array([[0.0, 10.0, 20.0], [0.0, 10.0, 20.0]])
    assert lagrangian_allocation(dist, rate, 20).tolist() == [2, 0]
    assert lagrangian_allocation(dist, rate, 10).tolist() == [1, 0]


def test_very_short_clips_and_unreachable_ratio():
    m = read_bvh(FIXTURES / "cmu_60_01_short.bvh")
    for frames in (1, 2, 3, 5):
        for method in ("fixed", "rd"):
            result = compress(m.slice(0, frames), tolerance_cm=0.1, method=method)
            assert decompress(result.data).frames == frames
    with pytest.raises(GatewayError, match="out of reach"):
        compress(m.slice(0, 2), ratio=3)


def test_finger_groups_of_a_hand_skeleton():
    from gateway.compress.pca import finger_groups
    from gateway.skeleton.model import Joint, Skeleton

    rot = ("Zrotation", "Xrotation", "Yrotation")
    joints = [Joint("palm", -1, (0, 0, 0), ("Xposition", "Yposition", "Zposition") + rot)]
    for finger in ("thumb", "index", "middle"):
        parent = 0
        for k in range(3):
            joints.append(Joint(f"{finger}{k}", parent, (0, 1, 0), rot if k == 0
                                else ("Xrotation",)))
            parent = len(joints) - 1
        joints.append(Joint(f"{finger}_end", parent, (0, 1, 0), (), True))
    sk = Skeleton(joints, "hand")
    groups = finger_groups(sk)
    assert len(groups) == 1 and len(groups[0]) == 3 * 5
    assert all(sk.channel_labels[c].split(".")[1].endswith("rotation") for c in groups[0])
    # CMU's hand stubs (one "fingers" and one "thumb" joint per hand) are left alone
    assert finger_groups(read_bvh(FIXTURES / "cmu_60_01_short.bvh").skeleton) == []


def test_rd_codes_the_file_only_where_the_estimate_cannot_decide(motion, monkeypatch):
    from gateway.compress import compressor

    comp = ClipCompressor(motion)
    curves, _ = comp.build(comp.tau_for_size(int(motion.frames * motion.skeleton.num_channels
                                                 * 4 / 20)))
    coded = []
    real = compressor.encode_clip
    monkeypatch.setattr(compressor, "encode_clip", lambda clip: coded.append(1) or real(clip))
    exact = len(real(comp.clip(curves)))
    estimate = comp.estimated_size(curves)
    far = int(exact * 1.05)
    assert comp.coded_size(curves, far) == estimate and not coded  # clearly fits: no coding
    assert comp.coded_size(curves, exact) == exact and len(coded) == 1
    assert comp.coded_size(curves, exact - 1) == exact and len(coded) == 1  # kept, not recoded
    assert comp.encode(list(curves)) == real(comp.clip(curves))


def test_rd_reruns_coding_every_choice_when_the_estimate_misled_it(motion, monkeypatch):
    """An estimate that says a choice fits when the coded file does not must not make
    compress fail or overshoot: rd runs again, coding every choice near the target."""
    from gateway.compress import rd

    honest = ClipCompressor.coded_size
    # an estimate 3 % low that never asks the coder (while the size error is finite)
    monkeypatch.setattr(ClipCompressor, "coded_size", lambda self, curves, target: (
        honest(self, curves, target) if self.size_error == float("inf")
        else int(self.estimated_size(curves) * 0.97)))
    runs = []
    balanced = rd.rd_balanced
    monkeypatch.setattr(rd, "rd_balanced", lambda comp, *a, **k: runs.append(
        comp.size_error) or balanced(comp, *a, **k))
    target = 25.0
    result = compress(motion, ratio=target, method="rd")
    assert result.ratio >= target
    assert len(runs) == 2 and runs[1] == float("inf")
