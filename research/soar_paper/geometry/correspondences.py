"""The model's answer for one scan: sensor-frame points and their predicted world positions."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Correspondences:
    src: np.ndarray  # (M, 3) float64, sensor frame (coarse points)
    dst: np.ndarray  # (M, 3) float64, world frame (predicted)

    def __post_init__(self) -> None:
        if self.src.shape != self.dst.shape or self.src.ndim != 2 or self.src.shape[1] != 3:
            raise ValueError(f"src and dst must both be (M, 3), got {self.src.shape} and {self.dst.shape}")

    def __len__(self) -> int:
        return len(self.src)
