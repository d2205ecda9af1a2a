"""Gravity: levelling keeps the heading, roll/pitch conventions, prior validation, scan estimates."""

from __future__ import annotations

import math

import numpy as np
import pytest

from soar.data.sensor import rot_x, rot_y, rot_z
from soar.geometry.gravity import (
    GravityPrior,
    angle_deg,
    down_from_roll_pitch,
    estimate_gravity,
    levelling_rotation,
)

DOWN = np.array([0.0, 0.0, -1.0])


def _attitude(roll_deg: float, pitch_deg: float, yaw_deg: float = 0.0) -> np.ndarray:
    """Sensor -> world rotation of a Z-Y-X (yaw, pitch, roll) attitude."""
    return rot_z(math.radians(yaw_deg)) @ rot_y(math.radians(pitch_deg)) @ rot_x(math.radians(roll_deg))


def _random_downs(n: int, seed: int, max_tilt_deg: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    tilt = np.radians(rng.uniform(0, max_tilt_deg, n))
    az = rng.uniform(-np.pi, np.pi, n)
    return np.column_stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), -np.cos(tilt)])


# --- levelling -------------------------------------------------------------------------------


def test_levelling_maps_down_to_minus_z_with_a_proper_rotation() -> None:
    for d in _random_downs(50, 0, 80.0):
        r = levelling_rotation(d * 3.7)  # any length
        np.testing.assert_allclose(r @ d, DOWN, atol=1e-12)
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
        assert np.isclose(np.linalg.det(r), 1.0)


def test_levelling_turns_about_a_horizontal_axis_only() -> None:
    # The smallest rotation: its axis lies in the horizontal plane, so nothing turns about z.
    for d in _random_downs(50, 1, 60.0):
        r = levelling_rotation(d)
        w, v = np.linalg.eig(r)
        axis = np.real(v[:, np.argmin(np.abs(w - 1.0))])
        assert abs(axis[2]) < 1e-9
        assert abs(axis @ d) < 1e-9  # and it is perpendicular to gravity as well


def test_levelling_keeps_the_sensor_heading() -> None:
    # Pure roll or pure pitch: the forward axis keeps heading 0 exactly once levelled.
    for roll, pitch in ((12.0, 0.0), (-7.0, 0.0), (0.0, 9.0), (0.0, -15.0)):
        r = levelling_rotation(down_from_roll_pitch(roll, pitch))
        fwd = r @ np.array([1.0, 0.0, 0.0])
        assert abs(math.atan2(fwd[1], fwd[0])) < 1e-12
    # Combined tilts only leave the second-order turn of the tilt itself (< 1 degree up to 10 / 10).
    rng = np.random.default_rng(2)
    for roll, pitch in rng.uniform(-10, 10, (40, 2)):
        r = levelling_rotation(down_from_roll_pitch(roll, pitch))
        fwd = r @ np.array([1.0, 0.0, 0.0])
        assert abs(math.degrees(math.atan2(fwd[1], fwd[0]))) < 1.0


def test_levelled_frame_differs_from_the_world_by_a_yaw_only() -> None:
    # What the 4-DoF solver relies on: world <- levelled is a rotation about z.
    rng = np.random.default_rng(3)
    tilts = np.column_stack([rng.uniform(-20, 20, 30), rng.uniform(-20, 20, 30), rng.uniform(-180, 180, 30)])
    for roll, pitch, yaw in tilts:
        w = _attitude(roll, pitch, yaw)
        r = levelling_rotation(GravityPrior.from_pose(np.block([[w, np.zeros((3, 1))], [0, 0, 0, 1]])).vector)
        rest = w @ r.T
        np.testing.assert_allclose(rest[2], [0, 0, 1], atol=1e-12)
        np.testing.assert_allclose(rest[:, 2], [0, 0, 1], atol=1e-12)
        # The remaining yaw is the attitude's own, up to the second-order tilt term.
        got = math.degrees(math.atan2(rest[1, 0], rest[0, 0]))
        assert abs((got - yaw + 180) % 360 - 180) < 4.0


def test_levelling_of_the_vertical_and_of_upside_down() -> None:
    np.testing.assert_allclose(levelling_rotation(DOWN), np.eye(3))
    flip = levelling_rotation(-DOWN)
    np.testing.assert_allclose(flip @ -DOWN, DOWN)
    assert np.isclose(np.linalg.det(flip), 1.0)


# --- roll / pitch convention --------------------------------------------------------------------


def test_down_from_roll_pitch_matches_rot_x_rot_y() -> None:
    rng = np.random.default_rng(4)
    for roll, pitch, yaw in rng.uniform(-40, 40, (30, 3)):
        want = _attitude(roll, pitch, yaw).T @ DOWN  # yaw does not change gravity in the body frame
        np.testing.assert_allclose(down_from_roll_pitch(roll, pitch), want, atol=1e-12)
        prior = GravityPrior.from_roll_pitch(roll, pitch, sigma_deg=0.5)
        np.testing.assert_allclose(prior.vector, want, atol=1e-12)
        assert prior.sigma_deg == 0.5
    # Nose up (positive pitch about +y) puts gravity towards the sensor's +x.
    assert down_from_roll_pitch(0.0, 10.0)[0] > 0
    # Right wing down (positive roll about +x) puts gravity towards the sensor's -y.
    assert down_from_roll_pitch(10.0, 0.0)[1] < 0


def test_prior_from_pose_is_the_pose_gravity() -> None:
    pose = np.eye(4)
    pose[:3, :3] = _attitude(5.0, -3.0, 70.0)
    pose[:3, 3] = [5e5, 5.7e6, 300.0]
    prior = GravityPrior.from_pose(pose)
    np.testing.assert_allclose(pose[:3, :3] @ prior.vector, DOWN, atol=1e-12)
    assert prior.sigma_deg == 0.0


# --- prior validation ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "down",
    [(0.0, 0.0, 0.0), (1e-9, 0.0, 0.0), (float("nan"), 0.0, -1.0), (0.0, float("inf"), -1.0), (0.0, -1.0)],
)
def test_prior_rejects_bad_vectors(down) -> None:
    with pytest.raises(ValueError):
        GravityPrior(down)


@pytest.mark.parametrize("sigma", [-0.1, 91.0, float("nan"), float("inf")])
def test_prior_rejects_bad_sigma(sigma: float) -> None:
    with pytest.raises(ValueError):
        GravityPrior((0.0, 0.0, -1.0), sigma)


def test_prior_is_normalised() -> None:
    p = GravityPrior((0.0, 3.0, -4.0), 2.0)
    np.testing.assert_allclose(p.down, (0.0, 0.6, -0.8))
    assert np.isclose(np.linalg.norm(p.vector), 1.0)


# --- estimate from a scan -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def flat_town():
    """A LiDAR over flat ground with flat-roofed boxes: the normals of ground and roofs are vertical."""
    pytest.importorskip("open3d")
    from soar.data import meshbuild as mb
    from soar.data.lidar import LidarSimulator
    from soar.data.sensor import preset

    builder = mb.MeshBuilder()
    xs = np.arange(-300.0, 300.1, 50.0)
    builder.add(*mb.grid_mesh(xs, xs, np.zeros((len(xs), len(xs)))))
    rng = np.random.default_rng(5)
    for cx, cy in rng.uniform(-90, 90, (14, 2)):
        length, width = rng.uniform(10, 30, 2)
        builder.add(*mb.box(cx, cy, length, width, rng.uniform(0, np.pi), 0.0, rng.uniform(6, 20)))
    verts, faces = builder.build()
    return LidarSimulator(verts, faces, preset("os1-32-512"))


@pytest.mark.parametrize(
    "roll, pitch, yaw", [(0.0, 0.0, 0.0), (6.0, -4.0, 30.0), (-12.0, 8.0, 200.0), (3.0, 14.0, -75.0)]
)
def test_estimate_recovers_a_tilted_sensor_within_half_a_degree(flat_town, roll, pitch, yaw) -> None:
    pose = np.eye(4)
    pose[:3, :3] = _attitude(roll, pitch, yaw)
    pose[:3, 3] = [7.0, -4.0, 60.0]
    pts = flat_town.scan(pose, np.random.default_rng(6))
    est = estimate_gravity(pts)
    err = angle_deg(est.vector, GravityPrior.from_pose(pose).vector)
    assert err < 0.5, f"{err:.3f} deg"  # measured 0.02-0.09 deg
    assert 0.2 <= est.sigma_deg <= 90.0
    # On sloping terrain the estimate leans with the slope (the patches' normals do): that bias is
    # expected, and the pipeline removes it with a second, map-levelled solve.


def test_estimate_refuses_a_scan_without_flat_patches() -> None:
    rng = np.random.default_rng(7)
    blob = rng.uniform(-30, 30, (20_000, 3))  # isotropic scatter in every voxel: no plane anywhere
    with pytest.raises(ValueError, match="flat"):
        estimate_gravity(blob)


def test_estimate_refuses_tiny_or_malformed_scans() -> None:
    with pytest.raises(ValueError):
        estimate_gravity(np.zeros((5, 3)))
    with pytest.raises(ValueError):
        estimate_gravity(np.zeros((100, 2)))
    sparse = np.random.default_rng(8).uniform(-500, 500, (200, 3))  # no voxel holds 8 points
    with pytest.raises(ValueError):
        estimate_gravity(sparse)
