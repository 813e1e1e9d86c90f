"""Error-balanced channel leverage: fit weights that make an equal-slope allocation minimise the
mean joint distance (the clip's RMSE as the project defines it) instead of a squared error.

The reported error is a mean of Euclidean distances over joints.  A squared-error allocation
spends bits where errors are largest; for a mean of distances, a joint's marginal cost of extra
squared error is ``1 / (2·|e_d|)``, so joints that are already accurate (root, hips, spine)
deserve more weight than the chain ends that carry the accumulated error.  With per-joint
leverage ``L_d[f, c]`` (displacement of joint ``d`` per unit of channel ``c``) the weight of
channel ``c`` becomes ``sqrt(Σ_d u_d·L_d²/|D|)`` with ``u_d = mean(e)/e_d`` from a first
allocation's per-joint errors ``e_d``; ``u = 1`` gives the root-mean-square leverage.
"""

from __future__ import annotations

import numpy as np

from gateway.compress.allocate import channel_leverage
from gateway.skeleton.model import Skeleton

#: Per-joint weights are kept within this factor of their mean, so a joint with (nearly) no
#: error cannot claim every bit.
MAX_JOINT_WEIGHT = 20.0


def joint_leverage(skeleton: Skeleton, channels: np.ndarray, joints) -> np.ndarray:
    """``(joints, frames, channels)``: displacement of each joint per unit of each channel."""
    return np.stack([channel_leverage(skeleton, channels, [int(d)]) for d in joints])


def joint_weights(joint_error: np.ndarray) -> np.ndarray:
    """``u_d = mean(e)/e_d`` from per-joint mean errors ``e_d`` (``e_d`` held above
    ``mean(e)/MAX_JOINT_WEIGHT``).  Not renormalised: ``rd``'s step grid is relative to the
    weights, and this scale (mean u ≥ 1) is the one measured."""
    e = np.asarray(joint_error, dtype=np.float64)
    mean = float(e.mean()) if e.size else 0.0
    if not mean > 0.0:
        return np.ones_like(e)
    u = mean / np.maximum(e, mean / MAX_JOINT_WEIGHT)
    return u


def balanced_leverage(per_joint: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """``(frames, channels)`` leverage ``sqrt(Σ_d u_d·L_d² / |D|)`` (``u = 1`` when omitted)."""
    per_joint = np.asarray(per_joint, dtype=np.float64)
    u = np.ones(per_joint.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64)
    return np.sqrt(np.einsum("j,jfc->fc", u, per_joint**2) / max(per_joint.shape[0], 1))
