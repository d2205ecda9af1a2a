"""Deskew: a sweep's points, each taken at its own time while the drone moved, brought into
the sensor frame at the sweep's reference time (per-point time 0).

A spinning LiDAR takes 50-100 ms per revolution; at 15 m/s and 60 deg/s the sensor moves
0.75-1.5 m and turns 3-6 degrees meanwhile, which bends a scan by metres at 100 m range. The
motion model is the IMU's over one sweep: a constant angular rate ``w`` and a constant
velocity ``v``, both in the sensor frame at time 0, so the sensor at time t sits at ``v t``
turned by ``exp(t [w]x)``. A point ``q`` measured at time t is, in the frame at time 0,

    p = exp(t [w]x) q + v t

The simulator casts its rays with the same model (``sweep_poses``), so the two cannot drift.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

MAX_RATE = 20.0  # rad/s: past this no IMU reading is believable for a drone
MAX_SPEED = 100.0  # m/s
MAX_SWEEP_S = 1.0  # per-point times beyond +-1 s belong to no single sweep


@dataclass(frozen=True)
class SweepMotion:
    """Angular rate (rad/s) and velocity (m/s) in the sensor frame at the sweep's time 0."""

    angular: tuple[float, float, float] = (0.0, 0.0, 0.0)
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        w = np.asarray(self.angular, dtype=np.float64)
        v = np.asarray(self.velocity, dtype=np.float64)
        if w.shape != (3,) or v.shape != (3,) or not (np.isfinite(w).all() and np.isfinite(v).all()):
            raise ValueError("sweep motion needs three finite angular rates and three finite velocities")
        if np.linalg.norm(w) > MAX_RATE or np.linalg.norm(v) > MAX_SPEED:
            raise ValueError(
                f"sweep motion out of range: |angular| <= {MAX_RATE} rad/s, |velocity| <= {MAX_SPEED} m/s"
            )
        object.__setattr__(self, "angular", tuple(float(x) for x in w))
        object.__setattr__(self, "velocity", tuple(float(x) for x in v))


def rotations(times: np.ndarray, angular: np.ndarray) -> np.ndarray:
    """exp(t [w]x) for every time: (N, 3, 3) (Rodrigues)."""
    w = np.asarray(angular, dtype=np.float64)
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    rate = float(np.linalg.norm(w))
    out = np.tile(np.eye(3), (len(t), 1, 1))
    if rate < 1e-12:
        return out
    k = w / rate
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    a = rate * t
    out += np.sin(a)[:, None, None] * kx + (1 - np.cos(a))[:, None, None] * (kx @ kx)
    return out


def sweep_poses(times: np.ndarray, motion: Any) -> tuple[np.ndarray, np.ndarray]:
    """(rotations (N, 3, 3), translations (N, 3)): the sensor at each time in the frame at time 0."""
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    return rotations(t, np.asarray(motion.angular)), t[:, None] * np.asarray(motion.velocity)


def check_times(times: np.ndarray, n_points: int) -> np.ndarray:
    """Per-point times as float64 (N,): one finite time per point, within +-1 s."""
    t = np.asarray(times)
    if t.ndim != 1 or len(t) != n_points:
        raise ValueError(f"per-point times must be one per point ({n_points}), got shape {t.shape}")
    if not np.issubdtype(t.dtype, np.number):
        raise ValueError(f"per-point times must be numbers, got dtype {t.dtype}")
    t = t.astype(np.float64)
    if not np.isfinite(t).all():
        raise ValueError("per-point times contain NaN or infinite values")
    if len(t) and float(np.abs(t).max()) > MAX_SWEEP_S:
        raise ValueError(f"per-point times must lie within +-{MAX_SWEEP_S:g} s of the sweep's time 0")
    return t


def deskew(points: np.ndarray, times: np.ndarray, motion: Any) -> np.ndarray:
    """Points (N, 3) taken at ``times`` (s) -> the sensor frame at time 0 (same dtype as given)."""
    pts = np.asarray(points)
    t = check_times(times, len(pts))
    # Any object with ``angular`` and ``velocity`` will do (the service builds this SweepMotion).
    if not any(motion.angular) and not any(motion.velocity):
        return pts
    rot, trans = sweep_poses(t, motion)
    out = np.einsum("nij,nj->ni", rot, pts.astype(np.float64)) + trans
    return out.astype(pts.dtype, copy=False)
