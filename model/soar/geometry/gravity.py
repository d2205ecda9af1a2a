"""Gravity: the prior a drone's IMU gives, its estimate from a scan, and levelling.

A drone always knows its roll and pitch; the direction of gravity in the sensor frame is
what levelling needs. ``GravityPrior.down`` is that direction (a unit vector pointing
down, sensor frame). Without a prior the scan itself tells it: the ground and roofs seen
from 40-85 m are the dominant near-horizontal planes, so the normals of locally flat
patches cluster around "up". Yaw is never touched: the levelled frame keeps the sensor's
heading, so a 4-DoF solver is left with yaw and translation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from soar_client.voxels import voxel_index

SOURCES = ("request", "scan", "none")


@dataclass(frozen=True)
class GravityPrior:
    """Gravity direction (unit vector pointing down) in the sensor frame, with its 1-sigma."""

    down: tuple[float, float, float]
    sigma_deg: float = 1.0

    def __post_init__(self) -> None:
        v = np.asarray(self.down, dtype=np.float64)
        if v.shape != (3,) or not np.isfinite(v).all():
            raise ValueError("gravity must be three finite numbers")
        n = float(np.linalg.norm(v))
        if n < 1e-6:
            raise ValueError("gravity vector must not be zero")
        if not (math.isfinite(self.sigma_deg) and 0 <= self.sigma_deg <= 90):
            raise ValueError(f"gravity sigma_deg must be in [0, 90], got {self.sigma_deg}")
        object.__setattr__(self, "down", tuple(float(x) for x in v / n))

    @property
    def vector(self) -> np.ndarray:
        return np.asarray(self.down, dtype=np.float64)

    @classmethod
    def from_roll_pitch(cls, roll_deg: float, pitch_deg: float, sigma_deg: float = 1.0) -> GravityPrior:
        return cls(tuple(down_from_roll_pitch(roll_deg, pitch_deg)), sigma_deg)

    @classmethod
    def from_pose(cls, pose: np.ndarray, sigma_deg: float = 0.0) -> GravityPrior:
        """The exact gravity of a sensor -> world pose (world z up)."""
        r = np.asarray(pose, dtype=np.float64)[:3, :3]
        return cls(tuple(r.T @ np.array([0.0, 0.0, -1.0])), sigma_deg)


def down_from_roll_pitch(roll_deg: float, pitch_deg: float) -> np.ndarray:
    """Gravity (down) in the body frame of a roll-pitch-yaw (Z-Y-X) attitude: R^T (0, 0, -1)."""
    r, p = math.radians(roll_deg), math.radians(pitch_deg)
    return np.array([math.sin(p), -math.sin(r) * math.cos(p), -math.cos(r) * math.cos(p)])


def levelling_rotation(down: np.ndarray) -> np.ndarray:
    """R (3, 3) with R @ down = (0, 0, -1) and no turn about the vertical (yaw kept).

    The smallest rotation taking ``down`` to -z (Rodrigues); levelled = points @ R.T.
    """
    d = np.asarray(down, dtype=np.float64)
    d = d / np.linalg.norm(d)
    target = np.array([0.0, 0.0, -1.0])
    axis = np.cross(d, target)
    s, c = float(np.linalg.norm(axis)), float(d @ target)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = axis / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * (kx @ kx)


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two directions in degrees."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def estimate_gravity(
    points: np.ndarray, *, cell: float = 6.0, max_tilt_deg: float = 35.0, iterations: int = 3
) -> GravityPrior:
    """Gravity from the scan: the dominant direction of flat-patch normals below the sensor.

    Points are binned into ``cell``-metre voxels; each voxel with enough points gets a plane
    fit (the smallest eigenvector of its scatter). Normals are oriented up (towards the
    sensor, which flies above what it sees) and those within ``max_tilt_deg`` of the current
    estimate are averaged, weighted by their point count (flatness only selects: a patch is kept
    when its smallest spread is under 5 % of the middle one); three rounds from the sensor's
    own z axis converge. The 1-sigma is the spread of the kept normals over sqrt(count), floored.
    Raises ValueError when the scan has no flat patches (nothing to level on).
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 10:
        raise ValueError("gravity estimation needs an (N, 3) scan with at least 10 points")
    _, inv, counts = voxel_index(pts, cell)
    m = len(counts)
    mean = np.zeros((m, 3))
    np.add.at(mean, inv, pts)
    mean /= counts[:, None]
    d = pts - mean[inv]
    outer = d[:, :, None] * d[:, None, :]
    cov = np.zeros((m, 3, 3))
    np.add.at(cov, inv, outer)
    ok = counts >= 8
    if ok.sum() < 3:
        raise ValueError("the scan has too few dense patches to estimate gravity")
    cov, mean, counts = cov[ok] / counts[ok, None, None], mean[ok], counts[ok]
    w, v = np.linalg.eigh(cov)  # ascending eigenvalues
    normal = v[:, :, 0]
    # Flat patches: the smallest spread well below the other two (a line or a blob is no plane).
    flat = w[:, 0] < 0.05 * w[:, 1]
    if flat.sum() < 3:
        raise ValueError("the scan has no flat patches to estimate gravity from")
    normal, mean, counts = normal[flat], mean[flat], counts[flat]
    # Up is towards the sensor: the sensor (origin) lies above the surfaces it sees.
    sign = np.sign(np.einsum("ij,ij->i", normal, -mean))
    sign[sign == 0] = 1.0
    normal *= sign[:, None]
    up = np.array([0.0, 0.0, 1.0])
    cos_max = math.cos(math.radians(max_tilt_deg))
    kept = np.zeros(len(normal), dtype=bool)
    for _ in range(iterations):
        kept = normal @ up > cos_max
        if kept.sum() < 3:
            raise ValueError("no flat patches near the vertical: cannot estimate gravity")
        s = (normal[kept] * counts[kept, None]).sum(0)
        up = s / np.linalg.norm(s)
        cos_max = max(cos_max, math.cos(math.radians(10.0)))  # tighten after the first round
    spread = np.degrees(np.arccos(np.clip(normal[kept] @ up, -1, 1)))
    sigma = max(0.2, float(np.sqrt(np.mean(spread**2)) / math.sqrt(kept.sum())) * 3.0)
    return GravityPrior(tuple(-up), min(sigma, 90.0))
