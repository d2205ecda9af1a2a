"""A stream's own pose prior: its last accepted fix, widened with the time since.

A drone that streams scans moves at most `speed_mps` between two of them, so the last
LOCALIZED pose of its stream, with a sigma grown by speed x elapsed time, bounds where the
next scan can be: the server uses it as the pose prior of a request that brings none.
Past `max_age_s` (a stream that paused, a drone that may have been carried) it is dropped
and the next scan is relocalized globally.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from soar.pose.tracking import PosePrior


@dataclass
class Fix:
    position: tuple[float, float, float]
    yaw_deg: float
    at: float  # time.monotonic()


class StreamTrack:
    def __init__(
        self, *, speed_mps: float, base_sigma_m: float, yaw_rate_dps: float, max_age_s: float
    ) -> None:
        self.speed_mps = speed_mps
        self.base_sigma_m = base_sigma_m
        self.yaw_rate_dps = yaw_rate_dps
        self.max_age_s = max_age_s
        self.fix: Fix | None = None

    def prior(self, now: float | None = None) -> PosePrior | None:
        if self.fix is None:
            return None
        now = time.monotonic() if now is None else now
        age = max(0.0, now - self.fix.at)
        if age > self.max_age_s:
            return None
        sigma = self.base_sigma_m + self.speed_mps * age
        yaw_sigma = 5.0 + self.yaw_rate_dps * age
        if yaw_sigma > 60.0:  # the heading says little any more: position only
            return PosePrior(self.fix.position, sigma)
        return PosePrior(self.fix.position, sigma, self.fix.yaw_deg, yaw_sigma)

    def update(self, status: str, pose: np.ndarray, now: float | None = None) -> None:
        """Remember a LOCALIZED pose (sensor -> map); anything less leaves the last fix."""
        if status != "localized":
            return
        pose = np.asarray(pose, dtype=np.float64)
        heading = math.degrees(math.atan2(pose[1, 0], pose[0, 0]))  # the sensor's x axis in the map
        x, y, z = (float(v) for v in pose[:3, 3])
        self.fix = Fix((x, y, z), heading, time.monotonic() if now is None else now)
