"""The rotation representation channels are coded in: per joint, the Euler order that keeps the
motion away from gimbal lock.

Near gimbal lock (middle angle ±90°) the first and third Euler channels swing fast in opposite
directions while the pose barely moves; smoothing each channel on its own then breaks the
cancellation and the limb jumps (on CMU 17_10 the elbows reach 88° in the file's ZYX order).
Re-expressing such a joint in the Tait–Bryan order whose middle angle stays smallest gives
smooth curves; the decoder converts back to the file's order, so forward kinematics is exact.
"""

from __future__ import annotations

from itertools import permutations

import numpy as np

from gateway.skeleton.kinematics import local_rotations, matrices_to_euler
from gateway.skeleton.model import POSITION_CHANNELS, Joint, Skeleton

#: Tait–Bryan orders, indexed by the code the clip file stores.
ORDERS = tuple("".join(p) for p in permutations("XYZ"))
#: Re-express a joint only when its file order gets this close to gimbal lock (degrees) ...
SWITCH_ABOVE = 60.0
#: ... and another order keeps the middle angle at least this much further away.
SWITCH_GAIN = 15.0


def _three_axis(joint: Joint) -> bool:
    return joint.axis is None and len(set(joint.rotation_order)) == 3 \
        and len(joint.rotation_order) == 3


def choose_orders(skeleton: Skeleton, channels: np.ndarray, local: np.ndarray | None = None
                  ) -> dict[int, str]:
    """Joints to re-express, ``{joint index: order}``; joints not listed keep the file order
    (``local``: ``local_rotations(skeleton, channels, fast=True)`` when at hand)."""
    if channels.shape[0] == 0:
        return {}
    if local is None:  # fast: only compared with thresholds
        local = local_rotations(skeleton, channels, fast=True)
    joints = [j for j, joint in enumerate(skeleton.joints) if _three_axis(joint)]
    if not joints:
        return {}
    # (orders, joints) worst middle angle: for R = R_a·R_b·R_c with distinct axes,
    # R[a, c] = ±sin(middle), so its size needs no Euler conversion
    mats = local[:, joints]
    worst = np.array([np.degrees(np.arcsin(np.clip(
        np.abs(mats[:, :, "XYZ".index(o[0]), "XYZ".index(o[2])]).max(axis=0), 0.0, 1.0)))
        for o in ORDERS])
    chosen = {}
    for k, j in enumerate(joints):
        own = worst[ORDERS.index(skeleton.joints[j].rotation_order), k]
        best = int(np.argmin(worst[:, k]))
        if own > SWITCH_ABOVE and worst[best, k] < own - SWITCH_GAIN:
            chosen[j] = ORDERS[best]
    return chosen


def recoded_skeleton(skeleton: Skeleton, orders: dict[int, str]) -> Skeleton:
    """The skeleton with the listed joints' rotation channels in the new orders (positions
    first, in file order)."""
    joints = []
    for j, joint in enumerate(skeleton.joints):
        if j in orders:
            positions = tuple(c for c in joint.channels if c in POSITION_CHANNELS)
            joint = Joint(joint.name, joint.parent, joint.offset,
                          positions + tuple(f"{a}rotation" for a in orders[j]),
                          joint.is_end_site, joint.axis)
        joints.append(joint)
    return Skeleton(joints, name=skeleton.name)


def convert_channels(source: Skeleton, target: Skeleton, channels: np.ndarray,
                     fast: bool = False, local: np.ndarray | None = None) -> np.ndarray:
    """Channels of ``source`` re-expressed for ``target`` (same joints, maybe other orders;
    ``fast``: see ``kinematics.local_rotations``; ``local``: its result for ``source`` and
    ``channels`` at this ``fast``, when at hand)."""
    channels = np.asarray(channels, dtype=np.float64)
    out = np.empty((channels.shape[0], target.num_channels))
    for j, (sj, tj) in enumerate(zip(source.joints, target.joints, strict=True)):
        s0, t0 = int(source.channel_starts[j]), int(target.channel_starts[j])
        if sj.channels == tj.channels:
            out[:, t0 : t0 + len(tj.channels)] = channels[:, s0 : s0 + len(sj.channels)]
            continue
        if local is None:
            local = local_rotations(source, channels, fast=fast)
        euler = matrices_to_euler(local[:, j], tj.rotation_order)
        for k, name in enumerate(tj.channels):
            if name in POSITION_CHANNELS:
                out[:, t0 + k] = channels[:, s0 + sj.channels.index(name)]
            else:
                out[:, t0 + k] = euler[:, tj.rotation_order.index(name[0])]
    return out
