"""Distortion between two motions as the thesis measures it: RMSE over joints and end effectors."""

from __future__ import annotations

import numpy as np

from gateway.errors import SkeletonError
from gateway.skeleton.kinematics import forward_kinematics
from gateway.skeleton.model import Motion


def _positions(a: Motion | np.ndarray) -> np.ndarray:
    return forward_kinematics(a) if isinstance(a, Motion) else np.asarray(a, dtype=np.float64)


def _check(pa: np.ndarray, pb: np.ndarray) -> None:
    if pa.shape != pb.shape:
        raise SkeletonError(f"cannot compare positions of shapes {pa.shape} and {pb.shape}")


def joint_distances(a: Motion | np.ndarray, b: Motion | np.ndarray) -> np.ndarray:
    """``(frames, joints)`` Euclidean distance between matching joints, in the file's unit."""
    pa, pb = _positions(a), _positions(b)
    _check(pa, pb)
    return np.linalg.norm(pa - pb, axis=-1)


def _reference(a, b) -> Motion:
    for m in (a, b):
        if isinstance(m, Motion):
            return m
    raise SkeletonError("pass a Motion (or joints=...) so the skeleton's joints are known")


def rmse(a: Motion | np.ndarray, b: Motion | np.ndarray, joints=None,
         unit_cm: float | None = None, mask: np.ndarray | None = None) -> float:
    """The thesis RMSE: mean over frames and joints of the distance between joint positions.

    End sites are left out (they duplicate a joint or carry no motion of their own) unless
    ``joints`` lists them.  ``mask`` ``(frames, joints)`` keeps only the marked (frame, joint)
    pairs (a hand that was not tracked has nothing to be compared with); NaN when none is.
    Returns the file's unit, or centimetres when ``unit_cm`` is given.
    """
    d = joint_distances(a, b)
    if joints is None:
        joints = _reference(a, b).skeleton.real_joints
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != d.shape:
            raise SkeletonError(f"mask of shape {mask.shape} does not match {d.shape} distances")
        kept = d[:, joints][mask[:, joints]]
        value = float(np.mean(kept)) if kept.size else float("nan")
    else:
        value = float(np.mean(d[:, joints])) if d.size else 0.0
    return value * unit_cm if unit_cm is not None else value


def rmse_end(a: Motion | np.ndarray, b: Motion | np.ndarray, joints=None,
             unit_cm: float | None = None, mask: np.ndarray | None = None) -> float:
    """RMSE over the end effectors only (chain tips: end sites, or leaf joints)."""
    if joints is None:
        joints = _reference(a, b).skeleton.end_effectors
    return rmse(a, b, joints=joints, unit_cm=unit_cm, mask=mask)


def rmse_cm(a: Motion, b: Motion) -> float:
    """RMSE in centimetres; the motions must know their unit."""
    unit = a.unit_cm if a.unit_cm is not None else b.unit_cm
    if unit is None:
        raise SkeletonError(f"the length unit of {a.source or 'the motion'} is unknown; give it")
    return rmse(a, b, unit_cm=unit)
