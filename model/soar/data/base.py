"""The base types of every data set reader: a frame, a sequence, the error for bad data.

Readers (``native``, ``kitti``, ``folder``) subclass ``Sequence``; ``soar.data.sequence``
detects the layout and opens them. Keeping the base here means no reader imports the
module that imports the readers.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np


class DatasetError(ValueError):
    """A data set on disk is missing files or is malformed."""


@dataclass
class Frame:
    points: np.ndarray  # (N, 3) float32, sensor frame
    pose: np.ndarray  # (4, 4) float64, sensor -> world
    timestamp: float
    index: int
    # The IMU's gravity direction (unit, pointing down, sensor frame) and its 1-sigma in
    # degrees, where the data set records an attitude; None where it does not.
    gravity: np.ndarray | None = None
    gravity_sigma_deg: float = 1.0
    # Per-point time (N,) in seconds from the sweep's start, and the sweep motion the drone
    # reported (soar.geometry.deskew.SweepMotion), where the data set records them.
    times: np.ndarray | None = None
    motion: object | None = None


class Sequence:
    """Base: subclasses fill `name`, `poses`, `timestamps`, `sensor` and implement `load_points`.

    `gravity` (F, 3) is the IMU's gravity direction per frame where the data set has one.
    """

    name: str
    poses: np.ndarray
    timestamps: np.ndarray
    sensor: dict
    gravity: np.ndarray | None = None
    gravity_sigma_deg: float = 1.0
    gravity_sigmas: np.ndarray | None = None  # per frame, where the data set records it
    motion: np.ndarray | None = None  # (F, 6) wx wy wz vx vy vz

    def __len__(self) -> int:
        return len(self.poses)

    def load_points(self, i: int) -> np.ndarray:
        raise NotImplementedError

    def load_times(self, i: int) -> np.ndarray | None:
        return None

    def __getitem__(self, i: int) -> Frame:
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame {i} out of range for {len(self)} frames")
        i %= len(self)
        g = None if self.gravity is None else self.gravity[i]
        sigma = self.gravity_sigma_deg if self.gravity_sigmas is None else float(self.gravity_sigmas[i])
        motion = None
        if self.motion is not None:
            from soar.geometry.deskew import SweepMotion

            motion = SweepMotion(tuple(self.motion[i, :3]), tuple(self.motion[i, 3:]))
        return Frame(
            self.load_points(i),
            self.poses[i],
            float(self.timestamps[i]),
            i,
            g,
            sigma,
            self.load_times(i),
            motion,
        )

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r}, {len(self)} frames)"
