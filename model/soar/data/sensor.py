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


PATTERNS = ("spinning", "rosette")
# Fields added after the first presets: left out of `to_dict` at their defaults, so the
# plain benchmark's sensor.json stays byte for byte what it was.
_NEW_FIELDS = {"pattern": "spinning", "fov_circle_deg": 70.4}


@dataclass(frozen=True)
class SensorConfig:
    """A LiDAR. ``spinning``: beams evenly spaced over the vertical FOV, columns over 360 degrees,
    one column at a time through the revolution. ``rosette`` (Livox Avia-type solid state): a
    non-repetitive rosette of ``columns`` returns per frame over a circular field of view of
    ``fov_circle_deg`` about the LiDAR's z axis, traced by two counter-rotating prisms."""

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
    pattern: str = "spinning"
    fov_circle_deg: float = 70.4  # rosette only

    def __post_init__(self) -> None:
        if self.pattern not in PATTERNS:
            raise ValueError(f"pattern must be one of {PATTERNS}, got {self.pattern!r}")
        if not 0 < self.fov_circle_deg < 180:
            raise ValueError("fov_circle_deg must be in (0, 180)")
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

    def rays(self, frame: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(directions (N, 3) in the sensor frame, firing time (N,) in seconds from the sweep's
        start) of frame number ``frame``; a rosette continues its pattern from frame to frame."""
        period = 1.0 / self.rate_hz
        if self.pattern == "spinning":
            dirs = self.ray_directions("sensor").reshape(-1, 3)
            col = np.tile(np.arange(self.columns), self.beams)
            return dirs, col * (period / self.columns)
        n = self.beams * self.columns
        k = np.arange(n)
        t = (frame * n + k) * (period / n)  # time since the sensor started
        # Two prisms at incommensurate rates deflect the beam by half the field each: the
        # sum of two counter-rotating phasors traces a rosette that never closes.
        half = np.radians(self.fov_circle_deg) / 2
        z = 0.5 * half * (np.exp(2j * np.pi * 177.77 * t) + np.exp(-2j * np.pi * 131.13 * t))
        theta, phi = np.abs(z), np.angle(z)
        d = np.column_stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)])
        return d @ self.mount_rotation.T, k * (period / n)

    def to_dict(self) -> dict:
        d = asdict(self)
        for key, default in _NEW_FIELDS.items():
            if d[key] == default:
                del d[key]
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
    # A 16-beam spinning sensor (Velodyne VLP-16 type): +-15 deg, 0.4 deg columns, 10 Hz, 100 m.
    "spin-16": SensorConfig(
        preset="spin-16", beams=16, columns=900, fov_down_deg=-15.0, fov_up_deg=15.0,
        rate_hz=10.0, max_range=100.0, range_noise=0.03,
    ),
    # Livox Avia type (UAVScenes, MARS-LVIG): a 70.4 deg circular rosette, 24,000 returns per
    # 10 Hz frame (240k/s), its optical axis 30 deg from nadir towards forward (forward-down).
    "livox-avia": SensorConfig(
        preset="livox-avia", beams=1, columns=24_000, rate_hz=10.0, max_range=190.0,
        range_noise=0.02, mount_tilt_deg=150.0, pattern="rosette", fov_circle_deg=70.4,
    ),
}  # fmt: skip


def preset(name: str, **overrides) -> SensorConfig:
    """A named preset, optionally with fields replaced (e.g. max_range=120)."""
    if name not in PRESETS:
        raise ValueError(f"unknown sensor preset {name!r}; expected one of {', '.join(PRESETS)}")
    return replace(PRESETS[name], **overrides)
