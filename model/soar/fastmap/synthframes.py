"""Pretraining frames generated on the fly: scenes and flights the benchmark never uses.

Scene j of the stream is kind ``KINDS[j % 4]`` with seed ``PRETRAIN_SEED + j``; the
benchmark uses seed 0 and the generalisation check its own seed (``GENERALISATION_SEED``),
so the encoder never sees a place it is evaluated on. Everything is seeded from (seed, j),
so a resumed run regenerates exactly the same frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PRETRAIN_SEED = 1000
GENERALISATION_SEED = 7777


@dataclass
class SceneFrames:
    """The simulated frames of one generated scene: points in the sensor frame, poses, its centre."""

    name: str
    points: list[np.ndarray]  # (N, 3) float32 each
    poses: np.ndarray  # (F, 4, 4) float64 sensor -> world
    centre: np.ndarray  # (3,) float64: mean world position of the returns
    scale: float  # half the extent of the returns (the head's output scale)


def simulate_scene(
    kind: str, seed: int, frames: int = 120, extent: float = 320.0, preset_name: str = "os1-32-512"
) -> SceneFrames:
    """Build scene (kind, seed) and fly three of its default plans (frames split among them)."""
    from soar.data.flights import default_plans, fly
    from soar.data.lidar import LidarSimulator
    from soar.data.scenes import KINDS, build_scene
    from soar.data.sensor import preset
    from soar.data.synth import ground_datum

    scene = build_scene(kind, seed, extent)
    sensor = preset(preset_name)
    sim = LidarSimulator(scene.vertices, scene.faces, sensor)
    plans = default_plans(np.random.default_rng([seed, KINDS.index(kind), 1]))
    # Training and test route families alike: the encoder must work for any flight pattern.
    # The "tour" route (04) needs waypoints 90 m apart, which a small test scene cannot hold.
    names = ("01", "02", "04") if extent >= 300.0 else ("01", "02", "03")
    per = [frames // len(names) + (k < frames % len(names)) for k in range(len(names))]
    poses_all, points = [], []
    for k, (seq, n) in enumerate(zip(names, per, strict=True)):
        if n == 0:
            continue
        rng = np.random.default_rng([seed, KINDS.index(kind), 2, k])
        # 0.5 Hz spreads the frames over the whole route instead of its first minutes
        body, _ = fly(plans[seq], rng, scene.extent / 2, ground_datum(scene), n, 0.5)
        poses = body @ sensor.mount_transform
        rngs = [np.random.default_rng([seed, KINDS.index(kind), 3, k, i]) for i in range(n)]
        for start in range(0, n, 16):
            points += sim.scan_batch(poses[start : start + 16], rngs[start : start + 16])
        poses_all.append(poses)
    poses = np.concatenate(poses_all)
    sample = np.concatenate(
        [p[::20].astype(np.float64) @ T[:3, :3].T + T[:3, 3] for p, T in zip(points, poses, strict=True)]
    )
    centre = sample.mean(axis=0)
    lo, hi = np.percentile(sample, [1, 99], axis=0)
    return SceneFrames(f"{kind}-{seed}", points, poses, centre, float(max((hi - lo).max() / 2.0, 1.0)))


def stream_scene(j: int, frames: int = 120) -> SceneFrames:
    """Scene j of the pretraining stream."""
    from soar.data.scenes import KINDS

    return simulate_scene(KINDS[j % len(KINDS)], PRETRAIN_SEED + j, frames)
