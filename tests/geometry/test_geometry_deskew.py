"""Deskew: a sweep taken while the sensor moves, brought back to the frame at time 0."""

from __future__ import annotations

import numpy as np
import pytest

from soar.geometry.deskew import SweepMotion, deskew, sweep_poses


def _moving_sweep(motion: SweepMotion, n: int = 20_000, period: float = 0.1, seed: int = 0):
    """World points of a box-shaped scene, taken by a sensor that moves by ``motion`` during the
    sweep: each point expressed in the sensor frame of its own firing time."""
    rng = np.random.default_rng(seed)
    world = np.column_stack([rng.uniform(-80, 80, n), rng.uniform(-80, 80, n), rng.uniform(-60, -40, n)])
    times = np.sort(rng.uniform(0, period, n))
    rot, trans = sweep_poses(times, motion)
    # sensor(t) -> frame 0 is (rot, trans); the measurement is the inverse applied to the point.
    measured = np.einsum("nji,nj->ni", rot, world - trans)
    return world, measured, times


def test_deskew_recovers_a_known_motion_within_2_cm() -> None:
    motion = SweepMotion(angular=(0.1, -0.15, np.radians(60)), velocity=(15.0, -2.0, 0.5))
    world, measured, times = _moving_sweep(motion)
    skewed = np.linalg.norm(measured - world, axis=1).max()
    assert skewed > 5.0  # the sweep is bent by metres
    fixed = deskew(measured.astype(np.float32), times, motion)
    assert fixed.dtype == np.float32
    assert np.linalg.norm(fixed - world, axis=1).max() < 0.02


def test_deskew_with_the_wrong_motion_leaves_an_error_and_still_motion_is_a_no_op() -> None:
    motion = SweepMotion(angular=(0.0, 0.0, 1.0), velocity=(10.0, 0.0, 0.0))
    world, measured, times = _moving_sweep(motion)
    half = SweepMotion(angular=(0.0, 0.0, 0.5), velocity=(5.0, 0.0, 0.0))
    assert np.linalg.norm(deskew(measured, times, half) - world, axis=1).max() > 1.0
    still = SweepMotion()
    assert deskew(measured, times, still) is measured


@pytest.mark.parametrize(
    ("times", "match"),
    [(np.zeros(3), "one per point"), (np.full(4, np.nan), "NaN"), (np.full(4, 5.0), "within")],
)
def test_bad_times_are_clear_errors(times, match) -> None:
    with pytest.raises(ValueError, match=match):
        deskew(np.zeros((4, 3), np.float32), times, SweepMotion(velocity=(1.0, 0.0, 0.0)))


def test_bad_motion_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="finite"):
        SweepMotion(angular=(np.nan, 0.0, 0.0))
    with pytest.raises(ValueError, match="out of range"):
        SweepMotion(velocity=(1000.0, 0.0, 0.0))


def test_simulated_sweep_is_deskewed_onto_the_mesh() -> None:
    """The simulator's moving sweep and the deskew step share one motion model."""
    pytest.importorskip("open3d")
    from soar.data.lidar import LidarSimulator
    from soar.data.sensor import preset

    verts = np.array([[-500, -500, 0], [500, -500, 0], [500, 500, 0], [-500, 500, 0]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    wall_v = np.array([[30, -500, 0], [30, 500, 0], [30, 500, 80], [30, -500, 80]], float)
    sim = LidarSimulator(np.r_[verts, wall_v], np.r_[faces, faces + 4], preset("os1-32-512", range_noise=0.0))
    pose = np.eye(4)
    pose[2, 3] = 50.0
    motion = SweepMotion(angular=(0.0, 0.0, np.radians(60)), velocity=(15.0, 0.0, 0.0))
    pts, times = sim.scan_sweep(pose, np.random.default_rng(0), motion=motion)
    fixed = deskew(pts, times, motion)
    on_ground = lambda p: np.minimum(np.abs(p[:, 2] + 50.0), np.abs(p[:, 0] - 30.0))  # noqa: E731
    assert np.percentile(on_ground(pts.astype(float)), 99) > 0.1
    assert np.percentile(on_ground(fixed.astype(float)), 99) < 0.02
