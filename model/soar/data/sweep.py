"""Motion during the sweep: how fast the drone moves and turns while one revolution is taken.

The flights' own speeds (5-6.5 m/s, turns of 20-45 deg/s) would understate the axis, so each
frame's sweep motion is drawn on its own from a level: a horizontal velocity of 50-100 % of
``speed`` in a random direction, a yaw rate of 50-100 % of ``yaw_rate_deg`` either way, and
roll / pitch rates of ``tilt_rate_deg`` (1-sigma), at a spin rate of ``spin_hz``. What the
request reports (the IMU's gyro and the velocity estimate) carries small noise on top.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from soar.geometry.deskew import SweepMotion


@dataclass(frozen=True)
class MotionLevel:
    speed: float  # m/s
    yaw_rate_deg: float  # deg/s
    tilt_rate_deg: float  # deg/s, 1-sigma of roll and pitch rates
    spin_hz: float  # revolutions per second (10 Hz: a 100 ms sweep)
    gyro_noise_deg: float = 0.2  # deg/s, 1-sigma of the reported rate
    velocity_noise: float = 0.1  # m/s, 1-sigma of the reported velocity

    def to_dict(self) -> dict:
        return asdict(self)


MOTION_LEVELS: dict[str, MotionLevel | None] = {
    "none": None,
    "mild": MotionLevel(speed=5.0, yaw_rate_deg=20.0, tilt_rate_deg=5.0, spin_hz=20.0),
    "strong": MotionLevel(speed=15.0, yaw_rate_deg=60.0, tilt_rate_deg=15.0, spin_hz=10.0),
}


def draw_motion(
    pose: np.ndarray, level: MotionLevel, rng: np.random.Generator
) -> tuple[SweepMotion, SweepMotion]:
    """(true motion, reported motion) of one sweep starting at ``pose`` (sensor -> world)."""
    r = np.asarray(pose, dtype=np.float64)[:3, :3]
    heading = rng.uniform(0, 2 * np.pi)
    speed = level.speed * rng.uniform(0.5, 1.0)
    v_world = speed * np.array([math.cos(heading), math.sin(heading), 0.0])
    yaw = math.radians(level.yaw_rate_deg) * rng.uniform(0.5, 1.0) * rng.choice([-1.0, 1.0])
    tilt = math.radians(level.tilt_rate_deg) * rng.standard_normal(2)
    w_world = np.array([tilt[0], tilt[1], yaw])
    true = SweepMotion(tuple(r.T @ w_world), tuple(r.T @ v_world))
    w_rep = np.asarray(true.angular) + math.radians(level.gyro_noise_deg) * rng.standard_normal(3)
    v_rep = np.asarray(true.velocity) + level.velocity_noise * rng.standard_normal(3)
    return true, SweepMotion(tuple(w_rep), tuple(v_rep))
