"""Build the synthetic benchmark: scenes, flights and simulated scans in the native layout."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from soar.data.flights import PLATFORMS, FlightPlan, default_plans, drive, fly, street_route
from soar.data.native import SequenceWriter
from soar.data.realism import RealismConfig, remap_altitude
from soar.data.scenes import KINDS, Scene, build_scene
from soar.data.sensor import SensorConfig, preset
from soar_client.pointfiles import write_ply

if TYPE_CHECKING:  # hints only: the realistic route imports these where it uses them
    from soar.data.imu import ImuError
    from soar.data.lidar import LidarSimulator
    from soar.data.sweep import MotionLevel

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
    platform: str = "uav"  # or a ground platform of soar.data.flights.PLATFORMS (upright sensor)

    def __post_init__(self) -> None:
        bad = [s for s in self.scenes if s not in KINDS]
        if bad:
            raise ValueError(f"unknown scenes {bad}; expected some of {', '.join(KINDS)}")
        if self.frames < 1 or self.rate_hz <= 0:
            raise ValueError("frames must be >= 1 and rate_hz > 0")
        if self.platform != "uav" and (self.platform not in PLATFORMS or not self.realism.is_plain):
            raise ValueError(f"platform must be uav or {', '.join(PLATFORMS)} (the latter plain only)")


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
    rng = _rng(cfg, scene, 2, seq)
    if cfg.platform == "uav":
        body, stamps = fly(plan, rng, scene.extent / 2, ground_datum(scene), cfg.frames, cfg.rate_hz)
    else:
        body, stamps = ground_run(scene, sim, plan, cfg, rng)
    poses = body @ sensor.mount_transform
    gravity = imu_gravity(poses, _rng(cfg, scene, 4, seq))
    sensor_meta = sensor.to_dict() | {"plan": plan.__dict__, "stored_rate_hz": cfg.rate_hz}
    total = 0
    with SequenceWriter(out / seq, sensor_meta) as writer:
        for start in range(0, len(poses), BATCH):
            chunk = poses[start : start + BATCH]
            rngs = [_rng(cfg, scene, 3, seq, start + k) for k in range(len(chunk))]
            for k, pts in enumerate(sim.scan_batch(chunk, rngs)):
                writer.add(pts, chunk[k], stamps[start + k], (gravity[start + k], IMU_SIGMA_DEG))
                total += len(pts)
                if on_frame:
                    on_frame()
    return total


def ground_run(
    scene: Scene, sim: LidarSimulator, plan: FlightPlan, cfg: SynthConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Body poses and stamps of a ground run (cfg.platform), clear at sensor height of all but terrain."""
    from soar.data.lidar import LidarSimulator

    platform = PLATFORMS[cfg.platform]
    ground = [i for i, (tag, _) in enumerate(scene.objects) if tag in ("ground", "kerb")]
    obstacles = LidarSimulator(scene.vertices, scene.faces[~np.isin(scene.face_object, ground)], sim.sensor)
    xs = np.arange(-scene.extent / 2 + 3, scene.extent / 2 - 3 + 1e-9, 1.0)
    xy = np.stack(np.meshgrid(xs, xs), -1).reshape(-1, 2)
    q = np.column_stack([xy, scene.ground_height(xy) + plan.alt_start])
    up = replace(sim.sensor, beams=1, columns=1, fov_down_deg=89.0, fov_up_deg=90.0, mount_tilt_deg=0.0)
    at_q = np.tile(np.eye(4), (len(q), 1, 1))
    at_q[:, :3, 3] = q  # open sky above (not in a hall, under a tree) and no kerb raised over the terrain
    sky = ~np.isfinite(LidarSimulator(scene.vertices, scene.faces, up).ranges(at_q)[:, 0])
    clear = np.where(
        sky & (sim.distance_to_surface(q) > 0.75 * plan.alt_start), obstacles.distance_to_surface(q), 0
    )
    length = 1.2 * platform.speed[1] * cfg.frames / cfg.rate_hz  # never turns back
    route = street_route(xs, clear.reshape(len(xs), -1), platform.clearance, length, rng)
    return drive(plan, platform, rng, route, scene.ground_height, cfg.frames, cfg.rate_hz)


def _kind_id(scene: Scene) -> int:
    return KINDS.index(scene.kind) if scene.kind in KINDS else len(KINDS)


def _rng(cfg: SynthConfig, scene: Scene, stream: int, seq: str, *frame: int) -> np.random.Generator:
    """The generator of one random stream of a sequence (2 the route, 3 a frame's scan, 4 the IMU,
    5 the sweep motion, 6 the shift outside the map), each seeded on its own: a realism axis
    that draws more or less leaves the others' draws as they were."""
    return np.random.default_rng([cfg.seed, _kind_id(scene), stream, int(seq), *frame])


def _synth_realistic(
    scene: Scene,
    sensor: SensorConfig,
    plan: FlightPlan,
    seq: str,
    out: Path,
    cfg: SynthConfig,
    sim: LidarSimulator,
    on_frame: Callable[[], None] | None,
) -> int:
    """A test flight with the realism axes of ``cfg.realism`` (soar.data.realism)."""
    from soar.data.sweep import MOTION_LEVELS

    real = cfg.realism
    plan, body, stamps = _realistic_route(scene, plan, seq, cfg)
    level = MOTION_LEVELS[real.motion]
    test_sensor = _test_sensor(sensor, real.test_sensor, level)
    poses = body @ test_sensor.mount_transform
    gravity, sigmas = _test_imu(poses, real.imu, _rng(cfg, scene, 4, seq))
    sim, changes = _test_world(scene, real, test_sensor, sim)
    record: dict = {"realism": real.to_dict()}
    if changes is not None:
        record["changes"] = changes
    meta = test_sensor.to_dict() | {"plan": plan.__dict__, "stored_rate_hz": cfg.rate_hz} | record
    sweep = level is not None or test_sensor.pattern != "spinning"
    m_rng = _rng(cfg, scene, 5, seq)
    total = 0
    with SequenceWriter(out / seq, meta) as writer:
        for i, pose in enumerate(poses):
            frame_rng = _rng(cfg, scene, 3, seq, i)
            imu = (gravity[i], float(sigmas[i]))
            if sweep:
                total += _sweep_frame(writer, sim, pose, stamps[i], imu, test_sensor, level, m_rng, frame_rng)
            else:
                pts = sim.scan_batch(pose[None], [frame_rng])[0]
                writer.add(pts, pose, stamps[i], imu)
                total += len(pts)
            if on_frame:
                on_frame()
    return total


def _realistic_route(
    scene: Scene, plan: FlightPlan, seq: str, cfg: SynthConfig
) -> tuple[FlightPlan, np.ndarray, np.ndarray]:
    """The test flight's (plan, body poses, stamps): its altitudes remapped into the realism's band,
    the whole flight shifted partly outside the mapped area where the realism says so."""
    real = cfg.realism
    # The flight itself draws from the same seeds as the plain benchmark's: the same route.
    alt_range = (40.0, 85.0)
    if real.altitude is not None:
        plan = replace(
            plan,
            alt_start=remap_altitude(plan.alt_start, real.altitude),
            alt_end=remap_altitude(plan.alt_end, real.altitude),
        )
        alt_range = real.altitude
    rng = _rng(cfg, scene, 2, seq)
    body, stamps = fly(
        plan, rng, scene.extent / 2, ground_datum(scene), cfg.frames, cfg.rate_hz, alt_range=alt_range
    )
    if real.outside > 0:
        # Shift the whole flight: part of it leaves the area the mapping flights covered (the
        # scene's terrain reaches its padding past the extent; beyond that the world ends).
        a = _rng(cfg, scene, 6, seq).uniform(0, 2 * np.pi)
        body = body.copy()
        body[:, :2, 3] += real.outside * scene.extent * np.array([np.cos(a), np.sin(a)])
    return plan, body, stamps


def _test_sensor(sensor: SensorConfig, name: str | None, level: MotionLevel | None) -> SensorConfig:
    """The test flights' sensor: the preset ``name`` instead of the mapping one where given; a
    spinning one turns at the motion level's rate."""
    test_sensor = preset(name) if name else sensor
    if level is not None and test_sensor.pattern == "spinning":
        test_sensor = replace(test_sensor, rate_hz=level.spin_hz)
    return test_sensor


def _test_imu(
    poses: np.ndarray, imu: ImuError | None, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """The IMU's gravity and reported sigma per frame: the plain benchmark's IMU, or one with the
    realism's error."""
    from soar.data.imu import imu_with_error

    if imu is None:
        return imu_gravity(poses, rng), np.full(len(poses), IMU_SIGMA_DEG)
    gravity, sigmas, _ = imu_with_error(poses, imu, rng)
    return gravity, sigmas


def _test_world(
    scene: Scene, real: RealismConfig, test_sensor: SensorConfig, sim: LidarSimulator
) -> tuple[LidarSimulator, dict | None]:
    """The simulator of the test flights and the world change's report (None without a change):
    the mapping flights' simulator where neither the world nor the sensor differs."""
    from soar.data.changes import change_world
    from soar.data.lidar import LidarSimulator

    vertices, faces, report = scene.vertices, scene.faces, None
    if real.changes != "none":
        world = change_world(scene, real.changes, real.change_seed)
        vertices, faces, report = world.vertices, world.faces, world.report
    if real.changes != "none" or test_sensor != sim.sensor:
        sim = LidarSimulator(vertices, faces, test_sensor)
    return sim, report


def _sweep_frame(
    writer: SequenceWriter,
    sim: LidarSimulator,
    pose: np.ndarray,
    stamp: float,
    imu: tuple[np.ndarray, float],
    sensor: SensorConfig,
    level: MotionLevel | None,
    m_rng: np.random.Generator,
    frame_rng: np.random.Generator,
) -> int:
    """One frame scanned over its sweep (a non-spinning pattern, or motion during the sweep): its
    points with their times, and the motion the flight controller reports; the points written."""
    from soar.data.sweep import draw_motion

    true, reported = draw_motion(pose, level, m_rng) if level is not None else (None, None)
    frame = round(stamp * sensor.rate_hz)
    pts, times = sim.scan_sweep(pose, frame_rng, frame=frame, motion=true)
    motion = None if reported is None else np.r_[reported.angular, reported.velocity]
    writer.add(pts, pose, stamp, imu, times=times, motion=motion)
    return len(pts)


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
    if cfg.platform != "uav":
        meta["platform"] = cfg.platform
    (out / "scene.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    sensor, plan_rng = preset(cfg.preset), np.random.default_rng([cfg.seed, KINDS.index(kind), 1])
    plans = default_plans(plan_rng, cfg.extent)
    if cfg.platform != "uav":  # upright (a rosette looking forward) at the body origin
        p, tilt = PLATFORMS[cfg.platform], 0.0 if sensor.pattern == "spinning" else 90.0
        sensor = replace(sensor, mount_tilt_deg=tilt, mount_offset=(0.0, 0.0, 0.0))
        h, v = plan_rng.uniform(*p.height, 4), plan_rng.uniform(*p.speed, 4)  # alt_*: over the terrain
        plans = {s: FlightPlan("street", 0.0, 0.0, 0.0, h[k], h[k], v[k]) for k, s in enumerate(TRAIN + TEST)}
    sim = LidarSimulator(scene.vertices, scene.faces, sensor)
    points = {
        seq: synth_sequence(scene, sensor, plans[seq], seq, out, cfg, sim, on_frame) for seq in sequences
    }
    return {"scene": kind, "triangles": len(scene.faces), "points": points}
