"""Frame augmentation with exact targets: a random yaw folded into the pose, dropout and jitter."""

from __future__ import annotations

import math

import numpy as np


def yaw_matrix(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def augment(
    points: np.ndarray, pose: np.ndarray, rng: np.random.Generator, dropout: float = 0.1, jitter: float = 0.01
) -> tuple[np.ndarray, np.ndarray]:
    """Rotate the scan about the sensor's vertical axis and compensate in the pose
    (R p = (R rot^T)(rot p): the same world points), drop and jitter points."""
    rot = yaw_matrix(rng.uniform(-math.pi, math.pi))
    keep = rng.random(len(points)) >= dropout
    if keep.sum() < 16:
        keep[:] = True
    pts = points[keep].astype(np.float64) @ rot.T + rng.normal(0.0, jitter, (int(keep.sum()), 3))
    new_pose = pose.copy()
    new_pose[:3, :3] = pose[:3, :3] @ rot.T
    return pts.astype(np.float32), new_pose


def world_targets(coarse_xyz: np.ndarray, pose: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Offsets (M, 3) float64 of the coarse points' world positions from ``centre``."""
    return coarse_xyz @ pose[:3, :3].T + pose[:3, 3] - centre
