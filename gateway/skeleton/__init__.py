"""Skeleton model, forward kinematics and resampling shared by every stage of the flow."""

from .kinematics import bake_axes, forward_kinematics
from .model import CMU_UNIT_CM, Joint, Motion, Skeleton
from .resample import resample

__all__ = ["Joint", "Skeleton", "Motion", "CMU_UNIT_CM", "forward_kinematics", "bake_axes",
           "resample"]
