"""Build the synthetic benchmark: scenes, flights and simulated scans in the native layout."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from soar.data.flights import FlightPlan, default_plans, fly
from soar.data.native import SequenceWriter
from soar.data.realism import RealismConfig, remap_altitude
from soar.data.scenes import KINDS, Scene, build_scene
from soar.data.sensor import SensorConfig, preset
from soar_client.pointfiles import write_ply

TRAIN, TEST = ("01", "02"), ("03", "04")
BATCH = 8  # frames per ray-casting call


@dataclass(frozen=True)
class SynthConfig:
    scenes: tuple[str, ...] = KINDS
    seed: int = 0
    preset: str = "os1-32-512"
    extent: float = 320.0
    frames: int = 200  # stored frames per sequence
    rate_hz: float = 1.0  # stored frame rate; the sensor itself spins at 20 Hz
    realism: RealismConfig = field(default_factory=RealismConfig)  # test flights' realism (plain: none)

    def __post_init__(self) -> None:
        bad = [s for s in self.scenes if s not in KINDS]
        if bad:
            raise ValueError(f"unknown scenes {bad}; expected some of {', '.join(KINDS)}")
        if self.frames < 1 or self.rate_hz <= 0:
            raise ValueError("frames must be >= 1 and rate_hz > 0")


IMU_SIGMA_DEG = 0.3  # the 1-sigma a flight controller's attitude filter reports for roll/pitch
IMU_BIAS_DEG = 0.2  # a per-flight tilt bias (mounting and accelerometer calibration)
IMU_NOISE_DEG = 0.1  # frame-to-frame noise


def imu_gravity(poses: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The IMU's gravity direction per frame (sensor frame, down): truth tilted by a per-flight bias
    and per-frame noise, as an attitude filter reports it."""
    down = np.einsum("nji,j->ni", np.asarray(poses)[:, :3, :3], np.array([0.0, 0.0, -1.0]))
    bias = np.radians(IMU_BIAS_DEG) * rng.standard_normal(2)
    noise = np.radians(IMU_NOISE_DEG) * rng.standard_normal((len(down), 2))
    tilt = bias + noise  # small rotations about the sensor's x and y axes
    out = down.copy()
    out[:, 0] += tilt[:, 1] * down[:, 2]
    out[:, 1] -= tilt[:, 0] * down[:, 2]
    out[:, 2] += tilt[:, 0] * down[:, 1] - tilt[:, 1] * down[:, 0]
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def ground_datum(scene: Scene) -> float:
    """The altitude datum: the median terrain height of the flyable area (like a take-off altitude);
    a survey's scene states its own (raised to clear its tallest structure)."""
    if "datum" in scene.params:
        return float(scene.params["datum"])
    h = scene.extent / 2
    xs, ys = scene.ground_xs, scene.ground_ys
    inner = np.ix_((ys >= -h) & (ys <= h), (xs >= -h) & (xs <= h))
    return float(np.median(scene.ground_z[inner]))


def synth_sequence(
    scene: Scene,
    sensor: SensorConfig,
    plan: FlightPlan,
    seq: str,
    out: Path,
    cfg: SynthConfig,
    sim,
    on_frame: Callable[[], None] | None = None,
) -> int:
    """Fly `plan`, simulate and write one sequence; returns the number of points written."""
    if cfg.realism.applies(seq):
        return _synth_realistic(scene, sensor, plan, seq, out, cfg, sim, on_frame)
    kind_id = _kind_id(scene)
    rng = np.random.default_rng([cfg.seed, kind_id, 2, int(seq)])
    body, stamps = fly(plan, rng, scene.extent / 2, ground_datum(scene), cfg.frames, cfg.rate_hz)
    poses = body @ sensor.mount_transform
    gravity = imu_gravity(poses, np.random.default_rng([cfg.seed, kind_id, 4, int(seq)]))
    sensor_meta = sensor.to_dict() | {"plan": plan.__dict__, "stored_rate_hz": cfg.rate_hz}
    total = 0
    with SequenceWriter(out / seq, sensor_meta) as writer:
        for start in range(0, len(poses), BATCH):
            chunk = poses[start : start + BATCH]
            rngs = [
                np.random.default_rng([cfg.seed, kind_id, 3, int(seq), start + k]) for k in range(len(chunk))
            ]
            for k, pts in enumerate(sim.scan_batch(chunk, rngs)):
                writer.add(pts, chunk[k], stamps[start + k], (gravity[start + k], IMU_SIGMA_DEG))
                total += len(pts)
                if on_frame:
                    on_frame()
    return total


def _kind_id(scene: Scene) -> int:
    return KINDS.index(scene.kind) if scene.kind in KINDS else len(KINDS)


def _synth_realistic(scene, sensor, plan, seq, out, cfg, sim, on_frame) -> int:
    """A test flight with the realism axes of ``cfg.realism`` (soar.data.realism)."""
    from dataclasses import replace

    from soar.data.changes import change_world
    from soar.data.imu import imu_with_error
    from soar.data.lidar import LidarSimulator
    from soar.data.sensor import preset as sensor_preset
    from soar.data.sweep import MOTION_LEVELS, draw_motion

    real = cfg.realism
    kind_id = _kind_id(scene)
    # The flight itself draws from the same seeds as the plain benchmark's: the same route.
    alt_range = (40.0, 85.0)
    if real.altitude is not None:
        plan = replace(
            plan,
            alt_start=remap_altitude(plan.alt_start, real.altitude),
            alt_end=remap_altitude(plan.alt_end, real.altitude),
        )
        alt_range = real.altitude
    rng = np.random.default_rng([cfg.seed, kind_id, 2, int(seq)])
    body, stamps = fly(
        plan, rng, scene.extent / 2, ground_datum(scene), cfg.frames, cfg.rate_hz, alt_range=alt_range
    )
    if real.outside > 0:
        # Shift the whole flight: part of it leaves the area the mapping flights covered (the
        # scene's terrain reaches its padding past the extent; beyond that the world ends).
        a = np.random.default_rng([cfg.seed, kind_id, 6, int(seq)]).uniform(0, 2 * np.pi)
        body = body.copy()
        body[:, :2, 3] += real.outside * scene.extent * np.array([np.cos(a), np.sin(a)])
    test_sensor = sensor_preset(real.test_sensor) if real.test_sensor else sensor
    level = MOTION_LEVELS[real.motion]
    if level is not None and test_sensor.pattern == "spinning":
        test_sensor = replace(test_sensor, rate_hz=level.spin_hz)
    poses = body @ test_sensor.mount_transform
    g_rng = np.random.default_rng([cfg.seed, kind_id, 4, int(seq)])
    if real.imu is None:
        gravity, sigmas = imu_gravity(poses, g_rng), np.full(len(poses), IMU_SIGMA_DEG)
    else:
        gravity, sigmas, _ = imu_with_error(poses, real.imu, g_rng)
    record: dict = {"realism": real.to_dict()}
    vertices, faces = scene.vertices, scene.faces
    if real.changes != "none":
        world = change_world(scene, real.changes, real.change_seed)
        vertices, faces = world.vertices, world.faces
        record["changes"] = world.report
    if real.changes != "none" or test_sensor != sim.sensor:
        sim = LidarSimulator(vertices, faces, test_sensor)
    sweep = level is not None or test_sensor.pattern != "spinning"
    m_rng = np.random.default_rng([cfg.seed, kind_id, 5, int(seq)])
    meta = test_sensor.to_dict() | {"plan": plan.__dict__, "stored_rate_hz": cfg.rate_hz} | record
    total = 0
    with SequenceWriter(out / seq, meta) as writer:
        for i, pose in enumerate(poses):
            frame_rng = np.random.default_rng([cfg.seed, kind_id, 3, int(seq), i])
            if sweep:
                true, reported = draw_motion(pose, level, m_rng) if level is not None else (None, None)
                frame = round(stamps[i] * test_sensor.rate_hz)
                pts, times = sim.scan_sweep(pose, frame_rng, frame=frame, motion=true)
                motion = None if reported is None else np.r_[reported.angular, reported.velocity]
                writer.add(pts, pose, stamps[i], (gravity[i], float(sigmas[i])), times=times, motion=motion)
            else:
                pts = sim.scan_batch(pose[None], [frame_rng])[0]
                writer.add(pts, pose, stamps[i], (gravity[i], float(sigmas[i])))
            total += len(pts)
            if on_frame:
                on_frame()
    return total


def synth_scene(kind: str, out_root: Path, cfg: SynthConfig, on_frame=None, sequences=TRAIN + TEST) -> dict:
    """Build one scene and its sequences under out_root/<kind>; returns a summary."""
    from soar.data.lidar import LidarSimulator

    scene = build_scene(kind, cfg.seed, cfg.extent)
    out = out_root / kind
    out.mkdir(parents=True, exist_ok=True)
    write_ply(out / "mesh.ply", scene.vertices, scene.faces)
    meta = scene.meta() | {
        "sequences": {"train": list(TRAIN), "test": list(TEST)},
        "ground_datum": ground_datum(scene),
    }
    if not cfg.realism.is_plain:
        meta["realism"] = cfg.realism.to_dict()
    (out / "scene.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    sensor = preset(cfg.preset)
    sim = LidarSimulator(scene.vertices, scene.faces, sensor)
    plans = default_plans(np.random.default_rng([cfg.seed, KINDS.index(kind), 1]), cfg.extent)
    points = {
        seq: synth_sequence(scene, sensor, plans[seq], seq, out, cfg, sim, on_frame) for seq in sequences
    }
    return {"scene": kind, "triangles": len(scene.faces), "points": points}
