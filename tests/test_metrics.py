"""The thesis RMSE and RMSE_End."""

from __future__ import annotations

import numpy as np
import pytest

from gateway.formats import read_bvh
from gateway.metrics import rmse, rmse_cm, rmse_end
from gateway.skeleton import CMU_UNIT_CM, forward_kinematics


def test_rmse_is_zero_for_identical_and_equals_a_known_shift(fixtures):
    motion = read_bvh(fixtures / "cmu_60_01_short.bvh")
    assert rmse(motion, motion) == 0.0
    shifted = motion.with_channels(motion.channels.copy())
    shifted.channels[:, 0] += 3.0  # root Xposition: every joint moves by 3 units
    assert rmse(motion, shifted) == pytest.approx(3.0)
    assert rmse(motion, shifted, unit_cm=CMU_UNIT_CM) == pytest.approx(3.0 * CMU_UNIT_CM)
    assert rmse_end(motion, shifted) == pytest.approx(3.0)


def test_rmse_end_only_looks_at_chain_tips(fixtures):
    motion = read_bvh(fixtures / "10_01_makehuman19.bvh")
    sk = motion.skeleton
    p = forward_kinematics(motion)
    q = p.copy()
    tips = sk.end_effectors
    q[:, tips] += np.array([0.0, 4.0, 0.0])
    assert rmse_end(motion, q) == pytest.approx(4.0)
    # End sites are not part of the all-joint RMSE.
    assert rmse(motion, q) == pytest.approx(0.0)
    q[:, sk.real_joints[0]] += np.array([0.0, 0.0, 19.0])
    assert rmse(motion, q) == pytest.approx(19.0 / len(sk.real_joints))


def test_rmse_cm_needs_a_unit(fixtures):
    motion = read_bvh(fixtures / "10_01_makehuman19.bvh")
    with pytest.raises(ValueError, match="length unit"):
        rmse_cm(motion, motion)
    motion.unit_cm = 2.54
    assert rmse_cm(motion, motion) == 0.0
