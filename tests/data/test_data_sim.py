"""Simulator geometry, pose convention and determinism of the synthetic benchmark."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("open3d")

from soar.data.flights import default_plans, fly
from soar.data.lidar import LidarSimulator
from soar.data.scenes import build_scene
from soar.data.sensor import preset
from soar.data.synth import SynthConfig, ground_datum, synth_scene

PLANE_V = np.array([[-2000, -2000, 0], [2000, -2000, 0], [2000, 2000, 0], [-2000, 2000, 0]], dtype=float)
PLANE_F = np.array([[0, 1, 2], [0, 2, 3]])


def _pose_at(h: float, yaw_deg: float = 0.0) -> np.ndarray:
    a = np.radians(yaw_deg)
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    pose[2, 3] = h
    return pose


def test_flat_ground_vertical_spin_axis_gives_h_over_sin_elevation() -> None:
    # Spin axis vertical (tilt 0): every downward beam meets the plane at h / sin(-elevation).
    h, noise = 30.0, 0.01
    sensor = preset("os1-32-512", mount_tilt_deg=0.0, range_noise=noise, dropout=0.0, max_range=1000.0)
    sim = LidarSimulator(PLANE_V, PLANE_F, sensor)
    pts, bc = sim.scan(_pose_at(h, 37.0), np.random.default_rng(0), return_index=True)
    el = np.radians(sensor.elevations_deg)
    down = np.flatnonzero((el < 0) & (h / np.sin(np.maximum(-el, 1e-9)) <= sensor.max_range))
    assert set(np.unique(bc[:, 0])) == set(down)  # exactly the downward beams hit
    assert np.bincount(bc[:, 0], minlength=sensor.beams)[down].min() == sensor.columns
    expected = h / np.sin(-el[bc[:, 0]])
    residual = np.linalg.norm(pts, axis=1) - expected
    assert abs(residual.mean()) < 3 * noise / np.sqrt(len(residual)) * 10
    assert 0.7 * noise < residual.std() < 1.3 * noise
    assert np.abs(residual).max() < 6 * noise


def test_flat_ground_default_mount_ranges_and_hit_share() -> None:
    # Default mount (spin axis along the flight direction): range = h / (-d_z) for each ray.
    h = 60.0
    sensor = preset("os1-32-512", range_noise=0.0, dropout=0.0)
    sim = LidarSimulator(PLANE_V, PLANE_F, sensor)
    pts, bc = sim.scan(_pose_at(h), np.random.default_rng(0), return_index=True)
    d = sensor.ray_directions("sensor")[bc[:, 0], bc[:, 1]]
    np.testing.assert_allclose(np.linalg.norm(pts, axis=1), h / -d[:, 2], rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(pts[:, 2], -h, atol=1e-3)
    # Analytic share of rays with -d_z >= h / max_range (they reach the ground in range).
    dirs = sensor.ray_directions("sensor").reshape(-1, 3)
    share = np.mean(-dirs[:, 2] >= h / sensor.max_range)
    assert len(pts) / dirs.shape[0] == pytest.approx(share, abs=0.01)
    assert share > 0.25


def test_dropout_and_range_limits() -> None:
    sensor = preset("os1-32-512", mount_tilt_deg=0.0, range_noise=0.0, dropout=0.5, max_range=1000.0)
    sim = LidarSimulator(PLANE_V, PLANE_F, sensor)
    n_all = sensor.columns * int((sensor.elevations_deg < 0).sum())
    n = len(sim.scan(_pose_at(30.0), np.random.default_rng(1)))
    assert 0.45 * n_all < n < 0.55 * n_all
    short = preset("os1-32-512", mount_tilt_deg=0.0, range_noise=0.0, dropout=0.0, max_range=40.0)
    pts = LidarSimulator(PLANE_V, PLANE_F, short).scan(_pose_at(10.0), np.random.default_rng(1))
    assert len(pts) > 0 and np.linalg.norm(pts, axis=1).max() <= 40.0


def test_points_moved_by_pose_lie_on_the_mesh() -> None:
    scene = build_scene("lab", seed=3, extent=120.0)
    sensor = preset("os1-32-512")
    sim = LidarSimulator(scene.vertices, scene.faces, sensor)
    plan = default_plans(np.random.default_rng(0))["04"]
    body, _ = fly(
        plan, np.random.default_rng(1), 60.0, ground_datum(scene), frames=3, rate_hz=1.0, margin=10.0
    )
    poses = body @ sensor.mount_transform
    for k, pose in enumerate(poses):
        pts = sim.scan(pose, np.random.default_rng(k))
        assert len(pts) > 1000
        world = pts.astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
        dist = sim.distance_to_surface(world)
        # Range noise is 2 cm along the ray: the distance to the surface is at most that.
        assert np.median(dist) < 0.03
        assert np.quantile(dist, 0.99) < 4 * sensor.range_noise + 0.01
        # A wrong convention (inverse pose) would put points far off the surface.
        wrong = pts.astype(np.float64) @ pose[:3, :3] + pose[:3, 3]
        assert np.median(sim.distance_to_surface(wrong)) > 0.5


def test_flight_envelope() -> None:
    plans = default_plans(np.random.default_rng(5))
    for plan in plans.values():
        body, stamps = fly(plan, np.random.default_rng(2), 160.0, 10.0, frames=120, rate_hz=1.0)
        alt = body[:, 2, 3] - 10.0
        assert alt.min() >= 40.0 - 1e-6 and alt.max() <= 85.0 + 1e-6
        tilt = np.degrees(np.arccos(np.clip(body[:, 2, 2], -1, 1)))
        assert tilt.max() < 12.0  # small roll/pitch
        np.testing.assert_allclose(
            body[:, :3, :3] @ body[:, :3, :3].transpose(0, 2, 1), np.tile(np.eye(3), (120, 1, 1)), atol=1e-9
        )
        assert np.all(np.diff(stamps) > 0)


@pytest.mark.slow
def test_same_seed_gives_identical_bytes(tmp_path: Path) -> None:
    cfg = SynthConfig(scenes=("town",), seed=7, extent=80.0, frames=3)
    for run in ("a", "b"):
        synth_scene("town", tmp_path / run, cfg, sequences=("01", "03"))
    files_a = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(tmp_path / "b") for p in (tmp_path / "b").rglob("*") if p.is_file())
    assert files_a == files_b and len(files_a) > 8
    for rel in files_a:
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel
    other = SynthConfig(scenes=("town",), seed=8, extent=80.0, frames=3)
    synth_scene("town", tmp_path / "c", other, sequences=("01",))
    assert (tmp_path / "c/town/01/poses.txt").read_bytes() != (tmp_path / "a/town/01/poses.txt").read_bytes()


def test_bad_arguments_are_clear_errors() -> None:
    with pytest.raises(ValueError, match="unknown scene kind"):
        build_scene("forest")
    with pytest.raises(ValueError, match="unknown sensor preset"):
        preset("hdl-64")
    with pytest.raises(ValueError, match="unknown scenes"):
        SynthConfig(scenes=("lab", "moon"))
