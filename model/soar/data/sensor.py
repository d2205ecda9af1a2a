"""Spinning multi-beam LiDAR model and its mount on the UAV.

Frames (see docs/data.md):
- *LiDAR frame* L: the device's own frame, z = spin axis, column 0 along +x.
- *Sensor frame* S (the frame SOAR's points and poses use): origin at the LiDAR's optical
  centre, axes of the UAV body (x forward, y left, z up). p_S = R_mount @ p_L. The LiDAR
  spins about the body's forward axis, so it sweeps a vertical fan across the flight path
  and sees the ground from 40-85 m; expressing its points with body axes keeps z close to
  gravity up, which the yaw/altitude-invariant tokens (horizontal distance, pitch) assume.
- Pose stored per frame: sensor -> world, `T_world_sensor = T_world_body @ T_body_sensor`,
  with `T_body_sensor` a pure translation (`mount_offset`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

import numpy as np


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


@dataclass(frozen=True)
class SensorConfig:
    """A spinning LiDAR: beams evenly spaced over the vertical FOV, columns over 360 degrees."""

    preset: str = "os1-32-512"
    beams: int = 32
    columns: int = 512
    fov_down_deg: float = -22.5
    fov_up_deg: float = 22.5
    rate_hz: float = 20.0  # spin rate of the device (frames are stored at the flight's own rate)
    min_range: float = 1.0
    max_range: float = 150.0
    range_noise: float = 0.02  # std of Gaussian range noise (m)
    dropout: float = 0.02  # probability that a return is lost
    # Mount: the spin axis tilted from the body's up axis (z) towards forward (x) by
    # `mount_tilt_deg` (90 = spin axis along the flight direction), then yawed.
    mount_tilt_deg: float = 90.0
    mount_yaw_deg: float = 0.0
    mount_offset: tuple[float, float, float] = field(default=(0.15, 0.0, -0.25))

    def __post_init__(self) -> None:
        if self.beams < 1 or self.columns < 1:
            raise ValueError("beams and columns must be positive")
        if not -90 <= self.fov_down_deg < self.fov_up_deg <= 90:
            raise ValueError("need -90 <= fov_down_deg < fov_up_deg <= 90")
        if not 0 <= self.min_range < self.max_range:
            raise ValueError("need 0 <= min_range < max_range")
        if self.range_noise < 0 or not 0 <= self.dropout < 1:
            raise ValueError("range_noise must be >= 0 and dropout in [0, 1)")

    @property
    def elevations_deg(self) -> np.ndarray:
        """Beam elevations in the LiDAR frame, lowest first (beam index 0)."""
        if self.beams == 1:
            return np.array([(self.fov_down_deg + self.fov_up_deg) / 2])
        return np.linspace(self.fov_down_deg, self.fov_up_deg, self.beams)

    @property
    def mount_rotation(self) -> np.ndarray:
        """R_mount: LiDAR frame -> sensor (body-axes) frame."""
        # rot_y(+tilt) turns the LiDAR's z (spin axis) from body up towards body forward.
        return rot_z(np.radians(self.mount_yaw_deg)) @ rot_y(np.radians(self.mount_tilt_deg))

    @property
    def mount_transform(self) -> np.ndarray:
        """T_body_sensor: a translation only, since sensor axes are body axes."""
        t = np.eye(4)
        t[:3, 3] = self.mount_offset
        return t

    def ray_directions(self, frame: str = "sensor") -> np.ndarray:
        """(beams, columns, 3) unit ray directions in the LiDAR or the sensor frame."""
        el = np.radians(self.elevations_deg)[:, None]
        az = 2 * np.pi * np.arange(self.columns)[None, :] / self.columns
        d = np.stack(
            np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), axis=-1
        )
        if frame == "lidar":
            return d
        if frame != "sensor":
            raise ValueError(f"frame must be 'lidar' or 'sensor', not {frame!r}")
        return d @ self.mount_rotation.T

    def to_dict(self) -> dict:
        d = asdict(self)
        d["mount_offset"] = list(self.mount_offset)
        d["mount_rotation_lidar_to_sensor"] = np.round(self.mount_rotation, 12).tolist()
        d["frames"] = (
            "points: sensor frame = body axes (x fwd, y left, z up) at the LiDAR origin; "
            "p_sensor = mount_rotation_lidar_to_sensor @ p_lidar; poses: sensor -> world"
        )
        return d

    @classmethod
    def from_dict(cls, d: dict) -> SensorConfig:
        names = {f for f in cls.__dataclass_fields__}
        kwargs = {k: v for k, v in d.items() if k in names}
        if "mount_offset" in kwargs:
            kwargs["mount_offset"] = tuple(kwargs["mount_offset"])
        return cls(**kwargs)


PRESETS: dict[str, SensorConfig] = {
    # The paper's Ouster OS1-128 (UAVLoc): 128 beams over +-22.5 deg, 1024 columns, 20 Hz.
    "os1-128": SensorConfig(preset="os1-128", beams=128, columns=1024),
    # The same optics at a quarter of the beams and half the columns, for CPU training.
    "os1-32-512": SensorConfig(preset="os1-32-512", beams=32, columns=512),
}


def preset(name: str, **overrides) -> SensorConfig:
    """A named preset, optionally with fields replaced (e.g. max_range=120)."""
    if name not in PRESETS:
        raise ValueError(f"unknown sensor preset {name!r}; expected one of {', '.join(PRESETS)}")
    return replace(PRESETS[name], **overrides)
