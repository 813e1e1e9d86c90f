"""PCA of a correlated channel group (finger joints of a hand, or any set of body channels):
keep the fewest principal components that retain a given share of the variance (≥ 95%), and
compress those components as channels instead of the group's members."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gateway.errors import SkeletonError
from gateway.skeleton.model import ROTATION_CHANNELS, Skeleton

#: Joint-name fragments that mark a finger joint (Leap-style and common BVH hand rigs).
FINGER_WORDS = ("thumb", "index", "middle", "ring", "pinky", "little", "finger")
#: Fewest rotation channels a hand's group needs (a Leap-style hand has 5 fingers × 5 DOF).
MIN_GROUP_CHANNELS = 10


@dataclass
class GroupPCA:
    """``data[:, members] ≈ mean + components @ basis.T``; ``basis`` is ``(n, K)`` orthonormal
    columns.  Mean and basis are float32-exact so encoder and decoder use the same numbers."""

    members: np.ndarray
    mean: np.ndarray
    basis: np.ndarray
    explained: float

    @property
    def num_components(self) -> int:
        return int(self.basis.shape[1])

    def project(self, channels: np.ndarray) -> np.ndarray:
        """``(frames, K)`` component values of a ``(frames, channels)`` array."""
        return (np.asarray(channels)[:, self.members] - self.mean) @ self.basis

    def reconstruct(self, components: np.ndarray) -> np.ndarray:
        """``(frames, n)`` member-channel values from ``(frames, K)`` components."""
        return self.mean + np.asarray(components) @ self.basis.T


def fit_group(channels: np.ndarray, members, variance: float = 0.95,
              max_components: int | None = None) -> GroupPCA:
    """Fit PCA to the ``members`` columns of ``channels`` keeping ≥ ``variance`` of the variance."""
    if not 0.0 < variance <= 1.0:
        raise ValueError(f"variance share must be in (0, 1], got {variance}")
    members = np.asarray(list(members), dtype=np.int64)
    if len(members) == 0:
        raise SkeletonError("a PCA channel group needs at least one channel")
    data = np.asarray(channels, dtype=np.float64)[:, members]
    mean = data.mean(axis=0).astype(np.float32).astype(np.float64)
    centred = data - mean
    _, sv, vt = np.linalg.svd(centred, full_matrices=False)
    energy = sv**2
    total = float(energy.sum())
    if total <= 0.0:
        k = 1
        share = 1.0
    else:
        cumulative = np.cumsum(energy) / total
        k = int(np.searchsorted(cumulative, variance - 1e-12) + 1)
        k = min(k, len(sv))
        share = float(cumulative[k - 1])
    if max_components is not None:
        k = max(1, min(k, max_components))
        share = float(np.sum(energy[:k]) / total) if total > 0 else 1.0
    basis = vt[:k].T.astype(np.float32).astype(np.float64)
    return GroupPCA(members, mean, basis, share)


def rotation_channels_of(skeleton: Skeleton, joint_names) -> list[int]:
    """Column indices of the rotation channels of the named joints (a channel group)."""
    columns = []
    for name in joint_names:
        j = skeleton.index(name)
        start = int(skeleton.channel_starts[j])
        columns += [start + k for k, c in enumerate(skeleton.joints[j].channels)
                    if c in ROTATION_CHANNELS]
    return columns


def finger_groups(skeleton: Skeleton) -> list[list[int]]:
    """One channel group per hand: the rotation channels of every finger joint below a common
    wrist/palm joint.  Empty for skeletons without finger joints (the body-only ones)."""
    fingers = [j for j, joint in enumerate(skeleton.joints)
               if joint.channels and any(w in joint.name.lower() for w in FINGER_WORDS)]
    by_hand: dict[int, list[int]] = {}
    for j in fingers:
        # walk up to the first ancestor that is not itself a finger joint: the hand
        hand = int(skeleton.parents[j])
        while hand >= 0 and hand in fingers:
            hand = int(skeleton.parents[hand])
        by_hand.setdefault(hand, []).append(j)
    groups = []
    for joints in by_hand.values():
        columns = rotation_channels_of(skeleton, [skeleton.joints[j].name for j in joints])
        # a stub (CMU's one "fingers" and one "thumb" joint) is too small to gain from PCA
        if len(columns) >= MIN_GROUP_CHANNELS:
            groups.append(columns)
    return groups
