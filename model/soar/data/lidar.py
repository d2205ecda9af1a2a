"""LiDAR simulation by ray casting against a scene mesh (open3d RaycastingScene).

``scan`` / ``scan_batch``: a frame is one full revolution at a single pose (the plain
benchmark). ``scan_sweep``: every ray fires at its own time within the sweep while the sensor
moves (soar.geometry.deskew's motion model) and the points come back as the sensor gives
them, each in the sensor frame of its own time, with that time; rosette sensors go through
it too. Returns outside [min_range, max_range] and dropped beams are removed; the survivors
get Gaussian range noise along their ray.
"""

from __future__ import annotations

import numpy as np

from soar.data.sensor import SensorConfig


class LidarSimulator:
    """Casts the rays of `sensor` into a triangle mesh given as (vertices, faces)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, sensor: SensorConfig):
        import open3d as o3d  # heavy: only when simulating

        self.sensor = sensor
        self._o3d = o3d
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor(np.asarray(vertices, dtype=np.float32)),
            o3d.core.Tensor(np.asarray(faces, dtype=np.uint32)),
        )
        self._dirs = sensor.ray_directions("sensor").reshape(-1, 3)  # (B*C, 3) float64

    def ranges(self, poses: np.ndarray, return_normals: bool = False):
        """Noise-free hit distances (F, B*C) for sensor->world poses (F, 4, 4); inf = no hit.

        With `return_normals`, also the (F, B*C, 3) world normals of the surfaces hit (to tell
        ground and roofs from facades).
        """
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
        dirs = np.einsum("fij,nj->fni", poses[:, :3, :3], self._dirs)
        origins = np.broadcast_to(poses[:, None, :3, 3], dirs.shape)
        rays = np.concatenate([origins, dirs], axis=-1).astype(np.float32)
        hits = self._scene.cast_rays(self._o3d.core.Tensor(rays))
        t = hits["t_hit"].numpy().astype(np.float64)
        if return_normals:
            return t, hits["primitive_normals"].numpy()
        return t

    def scan(
        self, pose: np.ndarray, rng: np.random.Generator | None = None, return_index: bool = False
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Points (N, 3) float32 in the sensor frame for one sensor->world pose.

        With `return_index`, also (N, 2) int32 (beam, column) of each return: the organized
        range-image position, beam 0 being the lowest.
        """
        return self.scan_batch(np.asarray(pose)[None], [rng], return_index=return_index)[0]

    def scan_batch(self, poses: np.ndarray, rngs: list, return_index: bool = False) -> list:
        """`scan` for several poses in one ray-casting call (faster); one rng per pose."""
        s = self.sensor
        t = self.ranges(poses)
        out = []
        for f in range(len(t)):
            rng = rngs[f] if rngs[f] is not None else np.random.default_rng()
            r = t[f]
            # Draw noise and dropout for every ray, hit or not, so the random stream (and thus
            # the output) does not depend on how many rays happened to hit.
            noise = rng.normal(0.0, s.range_noise, r.shape) if s.range_noise > 0 else 0.0
            kept = rng.random(r.shape) >= s.dropout
            valid = np.isfinite(r) & (r >= s.min_range) & (r <= s.max_range) & kept
            idx = np.flatnonzero(valid)
            rn = (r + noise)[idx]
            pts = (self._dirs[idx] * rn[:, None]).astype(np.float32)
            if return_index:
                bc = np.column_stack([idx // s.columns, idx % s.columns]).astype(np.int32)
                out.append((pts, bc))
            else:
                out.append(pts)
        return out

    def scan_sweep(
        self, pose: np.ndarray, rng: np.random.Generator, frame: int = 0, motion=None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(points (N, 3) float32, per-point time (N,) float32 s) of one sweep starting at ``pose``
        (sensor -> world at time 0), moving by ``motion`` (a SweepMotion; None = still)."""
        from soar.geometry.deskew import sweep_poses

        s = self.sensor
        dirs, times = s.rays(frame)
        pose = np.asarray(pose, dtype=np.float64)
        if motion is None:
            world_dirs = dirs @ pose[:3, :3].T
            origins = np.broadcast_to(pose[:3, 3], dirs.shape)
        else:
            rot, trans = sweep_poses(times, motion)
            world_dirs = np.einsum("ij,njk,nk->ni", pose[:3, :3], rot, dirs)
            origins = trans @ pose[:3, :3].T + pose[:3, 3]
        rays = np.concatenate([origins, world_dirs], axis=-1).astype(np.float32)
        r = self._scene.cast_rays(self._o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
        noise = rng.normal(0.0, s.range_noise, r.shape) if s.range_noise > 0 else 0.0
        kept = rng.random(r.shape) >= s.dropout
        idx = np.flatnonzero(np.isfinite(r) & (r >= s.min_range) & (r <= s.max_range) & kept)
        pts = (dirs[idx] * (r + noise)[idx, None]).astype(np.float32)
        return pts, times[idx].astype(np.float32)

    def distance_to_surface(self, points_world: np.ndarray) -> np.ndarray:
        """Unsigned distance of world points to the mesh (used to check pose conventions)."""
        q = self._o3d.core.Tensor(np.asarray(points_world, dtype=np.float32))
        return self._scene.compute_distance(q).numpy()
