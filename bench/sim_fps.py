"""Frames per second of LiDAR simulation for both presets, and the mount's hit rates at 40 and 85 m.

Generation = ray casting + range noise + dropout + points in the sensor frame, for one scene
of the default benchmark (320 m, seed 0), frames cast in batches of 8 as `soar data synth` does.
Hit rates: share of all rays that return within range, and the share of returns on
near-horizontal surfaces (ground, roofs: |n_z| > 0.7) and near-vertical ones (facades, trunks:
|n_z| < 0.3), level flight at random positions and headings over all four scenes.

    .venv/bin/python bench/sim_fps.py
"""

from __future__ import annotations

import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

from soar.data.lidar import LidarSimulator
from soar.data.scenes import KINDS, build_scene
from soar.data.sensor import preset
from soar.data.synth import BATCH, ground_datum

FRAMES = 48
POSES_PER_SCENE = 12


def level_poses(rng: np.random.Generator, n: int, half: float, z: float) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    yaw = rng.uniform(-np.pi, np.pi, n)
    poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = (
        np.cos(yaw),
        -np.sin(yaw),
        np.sin(yaw),
        np.cos(yaw),
    )
    poses[:, :2, 3] = rng.uniform(-half * 0.8, half * 0.8, (n, 2))
    poses[:, 2, 3] = z
    return poses


def main() -> None:
    import open3d as o3d

    results: dict = {"command": "python bench/sim_fps.py", "frames": FRAMES, "batch": BATCH, "presets": {}}
    scene = build_scene("town", seed=0, extent=320.0)
    results["scene"] = {"kind": "town", "extent": 320.0, "triangles": len(scene.faces)}
    z60 = ground_datum(scene) + 60.0
    for name in ("os1-32-512", "os1-128"):
        sensor = preset(name)
        sim = LidarSimulator(scene.vertices, scene.faces, sensor)
        poses = level_poses(np.random.default_rng(0), FRAMES, 160.0, z60)
        sim.scan_batch(poses[:BATCH], [np.random.default_rng(k) for k in range(BATCH)])  # warm-up
        t0 = time.perf_counter()
        points = 0
        for s in range(0, FRAMES, BATCH):
            chunk = poses[s : s + BATCH]
            for pts in sim.scan_batch(chunk, [np.random.default_rng(s + k) for k in range(len(chunk))]):
                points += len(pts)
        dt = time.perf_counter() - t0
        results["presets"][name] = {
            "rays_per_frame": sensor.beams * sensor.columns,
            "frames_per_s": FRAMES / dt,
            "ms_per_frame": 1000 * dt / FRAMES,
            "points_per_frame_at_60m": points / FRAMES,
        }
        print(
            f"{name:>11}: {FRAMES / dt:7.1f} frames/s ({1000 * dt / FRAMES:.1f} ms/frame, "
            f"{points / FRAMES:.0f} points/frame at 60 m)"
        )

    sensor = preset("os1-32-512")
    hit: dict = {}
    for alt in (40.0, 85.0):
        rates, horiz, vert = [], [], []
        for kind in KINDS:
            sc = scene if kind == "town" else build_scene(kind, seed=0, extent=320.0)
            sim = LidarSimulator(sc.vertices, sc.faces, sensor)
            rng = np.random.default_rng([int(alt), KINDS.index(kind)])
            poses = level_poses(rng, POSES_PER_SCENE, 160.0, ground_datum(sc) + alt)
            t, n = sim.ranges(poses @ sensor.mount_transform, return_normals=True)
            ok = np.isfinite(t) & (t >= sensor.min_range) & (t <= sensor.max_range)
            nz = np.abs(n[..., 2])[ok]
            rates.append(ok.mean())
            horiz.append((nz > 0.7).mean())
            vert.append((nz < 0.3).mean())
        hit[f"{alt:.0f}m"] = {
            "hit_rate": float(np.mean(rates)),
            "hit_rate_per_scene": dict(zip(KINDS, map(float, rates), strict=True)),
            "share_horizontal_surfaces": float(np.mean(horiz)),
            "share_vertical_surfaces": float(np.mean(vert)),
        }
        print(
            f"altitude {alt:.0f} m: {np.mean(rates):.1%} of rays return within {sensor.max_range:.0f} m "
            f"(per scene {', '.join(f'{k} {r:.1%}' for k, r in zip(KINDS, rates, strict=True))}); "
            f"returns on ground/roofs {np.mean(horiz):.1%}, on facades/vertical {np.mean(vert):.1%}"
        )
    results["hit_rates_os1_32_512_default_mount"] = hit
    results["machine"] = {
        "python": sys.version.split()[0],
        "open3d": o3d.__version__,
        "platform": platform.platform(),
    }
    out = Path(__file__).parent / "results" / "sim_fps.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
