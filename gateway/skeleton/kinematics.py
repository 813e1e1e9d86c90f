"""Forward kinematics and rotation conversions, vectorised over frames."""

from __future__ import annotations

from collections import defaultdict

import numpy as np
from scipy.spatial.transform import Rotation

from gateway.skeleton.model import (
    POSITION_CHANNELS,
    ROTATION_CHANNELS,
    Joint,
    Motion,
    Skeleton,
)


def _rotation_columns(joint: Joint, start: int) -> list[int]:
    return [start + k for k, c in enumerate(joint.channels) if c in ROTATION_CHANNELS]


def euler_matrices(order: str, degrees: np.ndarray) -> np.ndarray:
    """``(n, 3, 3)`` intrinsic rotations ``R = R_a·R_b·R_c`` for the axes of ``order`` from
    ``(n, len(order))`` angles in degrees (as ``Rotation.from_euler(order.upper(), ...)``,
    without its per-call cost: a few times faster on a minute of frames)."""
    rad = np.deg2rad(np.asarray(degrees, dtype=np.float64))
    out = None
    for k, name in enumerate(order.upper()):
        c, s = np.cos(rad[:, k]), np.sin(rad[:, k])
        m = np.zeros((rad.shape[0], 3, 3))
        a = "XYZ".index(name)
        b, d = (a + 1) % 3, (a + 2) % 3
        m[:, a, a] = 1.0
        m[:, b, b] = c
        m[:, d, d] = c
        m[:, b, d] = -s
        m[:, d, b] = s
        out = m if out is None else out @ m
    return out if out is not None else np.broadcast_to(np.eye(3), (rad.shape[0], 3, 3)).copy()


def local_rotations(skeleton: Skeleton, channels: np.ndarray, fast: bool = False) -> np.ndarray:
    """``(frames, joints, 3, 3)`` rotation of each joint relative to its parent.

    ``fast``: the Euler products in numpy (:func:`euler_matrices`, a few times faster; equal to
    scipy's ``Rotation`` to ~1e-15 but not bit for bit, so callers whose output is compared
    byte for byte keep the default)."""
    channels = np.asarray(channels, dtype=np.float64)
    frames = channels.shape[0]
    out = np.broadcast_to(np.eye(3), (frames, len(skeleton), 3, 3)).copy()
    # One scipy call per distinct rotation order keeps this vectorised over joints too.
    groups: dict[str, list[tuple[int, list[int]]]] = defaultdict(list)
    for j, joint in enumerate(skeleton.joints):
        order = joint.rotation_order
        if order:
            groups[order].append((j, _rotation_columns(joint, int(skeleton.channel_starts[j]))))
    for order, members in groups.items():
        idx = [j for j, _ in members]
        cols = np.array([c for _, c in members])  # (k, len(order))
        angles = channels[:, cols]  # (frames, k, len(order))
        flat = angles.reshape(-1, len(order))
        mats = (euler_matrices(order, flat) if fast
                else Rotation.from_euler(order, flat, degrees=True).as_matrix())
        out[:, idx] = mats.reshape(frames, len(idx), 3, 3)
    for j, joint in enumerate(skeleton.joints):
        if joint.axis is not None:
            c = np.asarray(joint.axis, dtype=np.float64)
            out[:, j] = c @ out[:, j] @ c.T
    return out


def local_translations(skeleton: Skeleton, channels: np.ndarray) -> np.ndarray:
    """``(frames, joints, 3)`` translation of each joint in its parent's frame."""
    channels = np.asarray(channels, dtype=np.float64)
    out = np.broadcast_to(skeleton.offsets, (channels.shape[0], len(skeleton), 3)).copy()
    for j, joint in enumerate(skeleton.joints):
        start = int(skeleton.channel_starts[j])
        for k, c in enumerate(joint.channels):
            if c in POSITION_CHANNELS:
                out[:, j, POSITION_CHANNELS.index(c)] = channels[:, start + k]
    return out


def global_transforms(skeleton: Skeleton, channels: np.ndarray, fast: bool = False,
                      local: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World rotations ``(frames, joints, 3, 3)`` and positions ``(frames, joints, 3)``
    (``fast``: see :func:`local_rotations`; ``local``: its result for these channels, when at
    hand)."""
    local_r = local_rotations(skeleton, channels, fast) if local is None else local
    local_t = local_translations(skeleton, channels)
    world_r = np.empty_like(local_r)
    world_p = np.empty_like(local_t)
    for j, parent in enumerate(skeleton.parents):
        if parent < 0:
            world_r[:, j] = local_r[:, j]
            world_p[:, j] = local_t[:, j]
        else:
            world_r[:, j] = world_r[:, parent] @ local_r[:, j]
            world_p[:, j] = world_p[:, parent] + np.einsum(
                "fab,fb->fa", world_r[:, parent], local_t[:, j]
            )
    return world_r, world_p


def forward_kinematics(motion: Motion | Skeleton, channels: np.ndarray | None = None,
                       fast: bool = False, local: np.ndarray | None = None) -> np.ndarray:
    """``(frames, joints, 3)`` world positions of every joint, end sites included.

    Call with a :class:`Motion`, or with a skeleton and a ``(frames, channels)`` array
    (``fast``, ``local``: see :func:`global_transforms`).
    """
    if isinstance(motion, Motion):
        skeleton, channels = motion.skeleton, motion.channels
    else:
        skeleton = motion
        if channels is None:
            raise TypeError("forward_kinematics(skeleton, channels) needs the channel array")
    return global_transforms(skeleton, channels, fast, local)[1]


def own_bone_positions(skeleton: Skeleton, channels: np.ndarray,
                       transforms: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """``(frames, joints, 3)`` positions when each joint's offset is a bone turned by that
    joint's OWN world rotation, not its parent's.

    CMU's ASF-named BVH conversions (``cmu_60_01.bvh``) are written this way: joint X sits at
    the end of ASF bone X and carries bone X's rotation, so plain BVH kinematics turns every
    bone by its parent's rotation, one joint too high up the chain.  ``transforms`` takes
    already computed ``global_transforms(skeleton, channels)``.
    """
    world_r, world_p = transforms or global_transforms(skeleton, channels)
    out = np.empty_like(world_p)
    for j, parent in enumerate(skeleton.parents):
        if parent < 0:
            out[:, j] = world_p[:, j]
        else:
            out[:, j] = out[:, parent] + world_r[:, j] @ skeleton.offsets[j]
    return out


def matrices_to_euler(mats: np.ndarray, order: str) -> np.ndarray:
    """``(..., 3, 3)`` rotations to ``(..., 3)`` intrinsic Euler angles in degrees, in ``order``.

    Consecutive rows (the first axis) are unwrapped so the angles stay continuous in time.
    """
    shape = mats.shape[:-2]
    angles = Rotation.from_matrix(mats.reshape(-1, 3, 3)).as_euler(order, degrees=True)
    angles = angles.reshape(*shape, 3)
    if len(shape) >= 1 and shape[0] > 1:
        angles = np.rad2deg(np.unwrap(np.deg2rad(angles), axis=0))
    return angles


def euler_near(mats: np.ndarray, order: str, reference: np.ndarray) -> np.ndarray:
    """Euler angles (degrees) of ``(n, 3, 3)`` rotations in a three-axis ``order``, choosing
    among the equivalent angle triples (±360° shifts, and ``(a+180, 180-b, c+180)``) the one
    closest to ``reference`` ``(n, 3)``, so interpolated frames join their neighbours smoothly."""
    if len(set(order.upper())) != 3:
        raise ValueError(f"euler_near needs three distinct axes, got {order!r}")
    base = Rotation.from_matrix(mats).as_euler(order, degrees=True)
    alt = base + np.array([180.0, 0.0, 180.0])
    alt[:, 1] = 180.0 - base[:, 1]
    best, best_cost = None, None
    for cand in (base, alt):
        shifted = cand + 360.0 * np.round((reference - cand) / 360.0)
        cost = np.sum((shifted - reference) ** 2, axis=1)
        if best is None:
            best, best_cost = shifted, cost
        else:
            take = cost < best_cost
            best = np.where(take[:, None], shifted, best)
            best_cost = np.minimum(cost, best_cost)
    return best


def bake_axes(motion: Motion, order: str = "ZXY") -> Motion:
    """Re-express a motion whose joints have fixed axes (ASF) or partial rotations as a plain
    BVH-style skeleton: every rotating joint gets three rotation channels in ``order`` and no
    axis, with identical forward kinematics."""
    skeleton = motion.skeleton
    local_r = local_rotations(skeleton, motion.channels)
    joints, columns = [], []
    for j, joint in enumerate(skeleton.joints):
        start = int(skeleton.channel_starts[j])
        positions = [c for c in joint.channels if c in POSITION_CHANNELS]
        pos_cols = [motion.channels[:, start + joint.channels.index(c)] for c in positions]
        rotates = bool(joint.rotation_order) or joint.axis is not None
        if not rotates or (joint.axis is None and len(joint.rotation_order) == 3):
            # Already plain: keep the file's channel order and values untouched.
            joints.append(Joint(joint.name, joint.parent, joint.offset, joint.channels,
                                joint.is_end_site))
            columns.extend(motion.channels[:, start + k] for k in range(len(joint.channels)))
            continue
        euler = matrices_to_euler(local_r[:, j], order)
        rot_names = tuple(f"{axis}rotation" for axis in order)
        joints.append(Joint(joint.name, joint.parent, joint.offset, tuple(positions) + rot_names,
                            joint.is_end_site))
        columns.extend(pos_cols)
        columns.extend(euler.T)
    baked = Skeleton(joints, name=skeleton.name)
    data = np.stack(columns, axis=1) if columns else np.zeros((motion.frames, 0))
    out = Motion(baked, data, motion.frame_time, motion.unit_cm, motion.source, dict(motion.meta))
    return out
