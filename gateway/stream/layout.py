"""Which fragments a skeleton's frame splits into: one per joint and key type (the root sends a
translation fragment and a rotation fragment), three values each in the joint's channel order."""

from __future__ import annotations

import numpy as np

from gateway.skeleton.model import POSITION_CHANNELS, ROTATION_CHANNELS, Skeleton
from gateway.stream.packet import ROTATION, TRANSLATION


class FragmentLayout:
    """Maps a ``(C,)`` channel vector to ``(K, 3)`` fragment values and back.

    Slot k is fragment ``(joint_ids[k], key_types[k])``.  A joint with fewer than three channels
    of a type pads its fragment with zeros.
    """

    def __init__(self, skeleton: Skeleton) -> None:
        joint_ids, key_types, chan_slot = [], [], []
        for j, joint in enumerate(skeleton.joints):
            start = int(skeleton.channel_starts[j])
            groups = ((TRANSLATION, POSITION_CHANNELS), (ROTATION, ROTATION_CHANNELS))
            for key_type, names in groups:
                cols = [start + i for i, c in enumerate(joint.channels) if c in names]
                if not cols:
                    continue
                slot = len(joint_ids)
                joint_ids.append(j)
                key_types.append(key_type)
                for comp, col in enumerate(cols):
                    chan_slot.append((col, slot, comp))
        chan_slot.sort()
        self.num_channels = skeleton.num_channels
        self.joint_ids = np.array(joint_ids, dtype=np.int64)
        self.key_types = np.array(key_types, dtype=np.int64)
        self.channel_slot = np.array([s for _, s, _ in chan_slot], dtype=np.int64)
        self.channel_comp = np.array([c for _, _, c in chan_slot], dtype=np.int64)
        # (joint, key type) → slot, -1 where the skeleton has no such fragment.
        self.slot_of = np.full((len(skeleton), 2), -1, dtype=np.int64)
        self.slot_of[self.joint_ids, self.key_types] = np.arange(len(joint_ids))

    @property
    def fragments_per_frame(self) -> int:
        return len(self.joint_ids)

    def to_fragments(self, channels: np.ndarray) -> np.ndarray:
        """``(C,)`` or ``(F, C)`` channels → ``(K, 3)`` or ``(F, K, 3)`` float32 values."""
        channels = np.asarray(channels)
        out = np.zeros(channels.shape[:-1] + (self.fragments_per_frame, 3), dtype=np.float32)
        out[..., self.channel_slot, self.channel_comp] = channels
        return out

    def to_channels(self, values: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`to_fragments` (float64 channels of the float32 values)."""
        return np.asarray(values)[..., self.channel_slot, self.channel_comp].astype(np.float64)
