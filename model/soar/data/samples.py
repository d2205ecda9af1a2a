"""Scans on demand: simulated flights for benchmarks, and a cheap synthetic cloud.

One flight over a generated scene with a given sensor preset; used where a data set on
disk would be overkill (latency and codec benchmarks on os1-128 scans).
"""

from __future__ import annotations

import numpy as np

from soar.warmup import synthetic_scan

__all__ = ["simulate_scans", "synthetic_scan"]


def simulate_scans(
    frames: int, *, kind: str = "town", seed: int = 0, sensor_preset: str = "os1-128", extent: float = 320.0
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """``frames`` scans (sensor frame, float32) and their sensor->world poses along test route 03."""
    from soar.data.flights import default_plans, fly
    from soar.data.lidar import LidarSimulator
    from soar.data.scenes import build_scene
    from soar.data.sensor import preset
    from soar.data.synth import ground_datum

    scene = build_scene(kind, seed, extent)
    sensor = preset(sensor_preset)
    sim = LidarSimulator(scene.vertices, scene.faces, sensor)
    plan = default_plans(np.random.default_rng([seed, 0, 1]))["03"]
    body, _ = fly(plan, np.random.default_rng([seed, 7]), scene.extent / 2, ground_datum(scene), frames, 0.2)
    poses = body @ sensor.mount_transform
    rngs = [np.random.default_rng([seed, 9, k]) for k in range(frames)]
    scans = [pts.astype(np.float32) for pts in sim.scan_batch(poses, rngs)]
    return scans, list(poses)
