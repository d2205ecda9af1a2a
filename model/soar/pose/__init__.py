"""Pose solving from predicted scene coordinates, and its confidence: numpy only, never torch.

``solve_pose`` is the own vectorised RANSAC; ``soar.pose.reference.solve_pose_open3d`` (imports
open3d when called) is the reference it is measured against.
"""

from soar.pose.confidence import FEATURES, Confidence
from soar.pose.kabsch import kabsch
from soar.pose.params import PoseResult, RansacParams
from soar.pose.ransac import iterations_needed, solve_pose
from soar.pose.support import rotation_angle_deg

__all__ = [
    "FEATURES",
    "Confidence",
    "PoseResult",
    "RansacParams",
    "iterations_needed",
    "kabsch",
    "rotation_angle_deg",
    "solve_pose",
]
