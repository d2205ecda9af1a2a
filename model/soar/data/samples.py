"""Scans on demand: simulated flights for benchmarks, and a cheap synthetic cloud.

One flight over a generated scene with a given sensor preset; used where a data set on
disk would be overkill (latency and codec benchmarks on os1-128 scans).
"""

from __future__ import annotations

import numpy as np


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


def synthetic_scan(n: int, seed: int) -> np.ndarray:
    """A scan-like cloud (rolling ground below the sensor plus a few boxes) for tracing and parity."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-45.0, 45.0, size=(n, 2))
    z = -55.0 + 3.0 * np.sin(xy[:, 0] / 9.0) * np.cos(xy[:, 1] / 13.0)
    boxes = rng.uniform(-35, 35, size=(6, 2))
    for bx, by in boxes:
        inside = (np.abs(xy[:, 0] - bx) < 6) & (np.abs(xy[:, 1] - by) < 4)
        z[inside] += 12.0
    z += rng.normal(0.0, 0.03, size=n)
    return np.column_stack([xy, z]).astype(np.float32)
