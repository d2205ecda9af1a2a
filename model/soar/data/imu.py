"""IMU attitude error: the gravity direction a flight controller reports, and the sigma it claims.

The plain benchmark's IMU (soar.data.synth.imu_gravity) is nearly perfect: a 0.2-degree
Gaussian per-flight bias and 0.1-degree noise. ``ImuError`` makes it as bad as real ones get:

- a per-flight bias of exactly ``bias_deg`` in a random direction (mounting, accelerometer
  calibration, a filter converged on the wrong vertical);
- per-frame noise of ``noise_deg`` (1-sigma per axis);
- spikes in aggressive manoeuvres: where the body tilts by more than ``spike_tilt_deg``
  (hard acceleration, when an attitude filter confuses acceleration with gravity) a frame
  gets an extra error of up to ``spike_deg`` with probability ``spike_p``;
- the reported sigma: ``honest`` (the error's own size, spikes included) or
  ``overconfident`` (always ``reported_sigma_deg``, whatever the error).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

SIGMA_CHOICES = ("honest", "overconfident")


@dataclass(frozen=True)
class ImuError:
    bias_deg: float = 0.0
    noise_deg: float = 0.1
    spike_deg: float = 0.0
    spike_p: float = 0.5
    spike_tilt_deg: float = 4.0
    sigma: str = "overconfident"
    reported_sigma_deg: float = 0.3

    def __post_init__(self) -> None:
        if not 0 <= self.bias_deg <= 45 or self.noise_deg < 0 or self.spike_deg < 0:
            raise ValueError("IMU bias must be in [0, 45] deg, noise and spikes >= 0")
        if self.sigma not in SIGMA_CHOICES:
            raise ValueError(f"IMU sigma must be one of {SIGMA_CHOICES}, got {self.sigma!r}")
        if not 0 <= self.spike_p <= 1 or self.reported_sigma_deg <= 0:
            raise ValueError("spike_p must be in [0, 1] and reported_sigma_deg > 0")

    def to_dict(self) -> dict:
        return asdict(self)


def _rotate(v: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues: rotate rows of v (n, 3) by the rotation vectors (n, 3)."""
    angle = np.linalg.norm(rotvec, axis=1, keepdims=True)
    k = rotvec / np.maximum(angle, 1e-15)
    c, s = np.cos(angle), np.sin(angle)
    return v * c + np.cross(k, v) * s + k * (k * v).sum(1, keepdims=True) * (1 - c)


def tilt_deg(poses: np.ndarray) -> np.ndarray:
    """Angle (deg) between each pose's z axis and the world's vertical."""
    z = np.asarray(poses)[:, :3, 2]
    return np.degrees(np.arccos(np.clip(z[:, 2], -1.0, 1.0)))


def imu_with_error(
    poses: np.ndarray, err: ImuError, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(reported gravity (F, 3) unit down vectors in the sensor frame, reported sigma (F,) deg,
    true error (F,) deg) for sensor -> world poses."""
    poses = np.asarray(poses, dtype=np.float64)
    down = np.einsum("nji,j->ni", poses[:, :3, :3], np.array([0.0, 0.0, -1.0]))
    n = len(down)
    # Tilt errors are rotations about axes perpendicular to the true down vector.
    phi = rng.uniform(0, 2 * np.pi)
    bias2 = math.radians(err.bias_deg) * np.array([math.cos(phi), math.sin(phi)])
    noise2 = math.radians(err.noise_deg) * rng.standard_normal((n, 2))
    aggressive = tilt_deg(poses) > err.spike_tilt_deg
    spiking = aggressive & (rng.random(n) < err.spike_p)
    mag = math.radians(err.spike_deg) * rng.uniform(0.3, 1.0, n) * spiking
    ang = rng.uniform(0, 2 * np.pi, n)
    spike2 = mag[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])
    tilt = bias2 + noise2 + spike2
    # A basis (e1, e2) perpendicular to each down vector.
    ref = np.where(np.abs(down[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    e1 = np.cross(down, ref)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(down, e1)
    rotvec = tilt[:, :1] * e1 + tilt[:, 1:] * e2
    out = _rotate(down, rotvec)
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    true_err = np.degrees(np.linalg.norm(tilt, axis=1))
    if err.sigma == "honest":
        sigma = np.sqrt(err.bias_deg**2 + err.noise_deg**2 + np.degrees(mag) ** 2)
        sigma = np.maximum(sigma, 0.05)
    else:
        sigma = np.full(n, err.reported_sigma_deg)
    return out, sigma, true_err
