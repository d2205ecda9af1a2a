"""A procedural scene and scans of it, for tests and benchmarks that must not need the simulator.

The scene is a rolling ground with box buildings, sampled as a world point cloud; a scan
is the world points within a horizontal radius of a drone pose, subsampled, moved into the
sensor frame, plus range noise. No occlusion: this is a stand-in geometry, not a LiDAR model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class ProceduralScene:
    points: np.ndarray  # (P, 3) float64 world
    extent: float

    @staticmethod
    def make(
        seed: int = 0, extent: float = 120.0, buildings: int = 40, spacing: float = 0.6
    ) -> ProceduralScene:
        rng = np.random.default_rng(seed)
        n = int((extent / spacing) ** 2)
        xy = rng.uniform(-extent / 2, extent / 2, (n, 2))
        z = 2.0 * np.sin(xy[:, 0] / 13.0) * np.cos(xy[:, 1] / 17.0)
        parts = [np.column_stack([xy, z])]
        for _ in range(buildings):
            c = rng.uniform(-extent / 2 + 8, extent / 2 - 8, 2)
            half = rng.uniform(2.0, 7.0, 2)
            h = rng.uniform(3.0, 25.0)
            area = 4 * half[0] * half[1]
            roof = rng.uniform(-1, 1, (int(area / spacing**2), 2)) * half + c
            parts.append(np.column_stack([roof, np.full(len(roof), h)]))
            for axis in (0, 1):
                for sgn in (-1.0, 1.0):
                    m = int(2 * half[1 - axis] * h / spacing**2)
                    w = np.empty((m, 3))
                    w[:, axis] = c[axis] + sgn * half[axis]
                    w[:, 1 - axis] = c[1 - axis] + rng.uniform(-1, 1, m) * half[1 - axis]
                    w[:, 2] = rng.uniform(0, h, m)
                    parts.append(w)
        return ProceduralScene(points=np.concatenate(parts), extent=extent)

    def scan(
        self, rng: np.random.Generator, num_points: int = 6000, radius: float = 35.0, noise: float = 0.02
    ) -> tuple[np.ndarray, np.ndarray]:
        """(points (N,3) float32 sensor frame, pose (4,4) float64 sensor->world)."""
        lim = self.extent / 2 - radius / 2
        t = np.array([*rng.uniform(-lim, lim, 2), rng.uniform(30.0, 50.0)])
        yaw = rng.uniform(-np.pi, np.pi)
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        near = self.points[np.hypot(*(self.points[:, :2] - t[:2]).T) < radius]
        pick = near[rng.choice(len(near), size=min(num_points, len(near)), replace=False)]
        local = (pick - t) @ rot  # R^T (p - t)
        local += rng.normal(0.0, noise, local.shape)
        pose = np.eye(4)
        pose[:3, :3] = rot
        pose[:3, 3] = t
        return local.astype(np.float32), pose
