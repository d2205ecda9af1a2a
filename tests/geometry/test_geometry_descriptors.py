"""Levelled ring descriptors: yaw/translation invariance, shapes and caps, and place recognition on a scan."""

from __future__ import annotations

import math

import numpy as np
import pytest

from soar.data.samples import synthetic_scan
from soar.geometry.descriptors import (
    DescriptorConfig,
    describe,
    describe_levelled,
    ring_descriptors,
    voxel_centroids,
)
from soar.geometry.gravity import GravityPrior, down_from_roll_pitch
from soar.pose.ransac4 import yaw_matrix


def _anchors_and_neighbours(points: np.ndarray, cfg: DescriptorConfig) -> tuple[np.ndarray, np.ndarray]:
    nbr, _ = voxel_centroids(points.astype(np.float64), cfg.neighbour_voxel)
    anchors, _ = voxel_centroids(nbr, cfg.anchor_voxel)
    return anchors, nbr


# --- invariance ------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ring_descriptors_ignore_yaw_and_translation(seed: int) -> None:
    cfg = DescriptorConfig()
    anchors, nbr = _anchors_and_neighbours(synthetic_scan(8000, seed), cfg)
    base = ring_descriptors(anchors, nbr, cfg)
    rng = np.random.default_rng(seed)
    rz = yaw_matrix(np.array(rng.uniform(-np.pi, np.pi)))
    shift = np.array([*rng.uniform(-300, 300, 2), rng.uniform(-40, 40)])
    moved = ring_descriptors(anchors @ rz.T + shift, nbr @ rz.T + shift, cfg)
    assert moved.shape == base.shape and moved.dtype == np.float32
    # Exact up to pairs that sit on a bin boundary (float32 differences land either side).
    diff = np.abs(moved - base)
    assert (diff <= 1e-5).mean() >= 0.99
    row_l1 = diff.sum(axis=1)
    assert row_l1.max() < 1.0 and row_l1.mean() < 0.01, (row_l1.max(), row_l1.mean())
    assert np.abs(base).sum(axis=1).mean() > 5.0  # the rows are not trivially empty


def test_ring_descriptors_see_height_not_position() -> None:
    # One neighbour straight below, one far above: the share below and the height above the low point.
    cfg = DescriptorConfig(rings=3, radius=30.0)
    anchor = np.array([[0.0, 0.0, 0.0]])
    nbr = np.array([[1.0, 0.0, -10.0], [2.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 1.0, 4.0]])
    d = ring_descriptors(anchor, nbr, cfg)[0]
    assert d.shape == (cfg.dim,)
    nb = cfg.dz_bins
    shape = d[: cfg.rings * nb].reshape(cfg.rings, nb)
    np.testing.assert_allclose(shape[0].sum(), 1.0, atol=1e-6)  # all four in the innermost ring
    assert shape[1:].sum() == 0
    np.testing.assert_allclose(d[-1], 0.25, atol=1e-6)  # one of four neighbours below the anchor
    np.testing.assert_allclose(d[-2], math.log1p(10.0 / 2.0), atol=1e-5)  # 10 m above the lowest


# --- describe ---------------------------------------------------------------------------------


def test_describe_shapes_dtypes_and_levelling() -> None:
    cfg = DescriptorConfig()
    down = down_from_roll_pitch(4.0, -6.0)
    pts = synthetic_scan(20_000, 3)
    d = describe(pts, down, cfg)
    a = len(d.anchors)
    assert cfg.min_anchors <= a <= cfg.max_anchors
    assert d.anchors.shape == (a, 3) and d.anchors.dtype == np.float64
    assert d.features.shape == (a, cfg.dim) and d.features.dtype == np.float32
    assert np.isfinite(d.features).all()
    assert d.levelling.shape == (3, 3)
    np.testing.assert_allclose(d.levelling @ GravityPrior(tuple(down)).vector, [0, 0, -1], atol=1e-12)
    assert 0 < d.num_neighbours <= cfg.max_neighbours
    # The same as describing the levelled points directly.
    anchors, feats, n = describe_levelled(pts.astype(np.float64) @ d.levelling.T, cfg)
    np.testing.assert_array_equal(anchors, d.anchors)
    np.testing.assert_array_equal(feats, d.features)
    assert n == d.num_neighbours
    # No gravity: the sensor's own axes.
    assert np.array_equal(describe(pts, None, cfg).levelling, np.eye(3))


def test_describe_respects_the_caps() -> None:
    pts = synthetic_scan(20_000, 4)
    free = describe(pts, None, DescriptorConfig(max_anchors=100_000, max_neighbours=100_000))
    assert len(free.anchors) > 120 and free.num_neighbours > 500
    cfg = DescriptorConfig(max_anchors=120, max_neighbours=500)
    capped = describe(pts, None, cfg)
    assert len(capped.anchors) == 120
    assert capped.num_neighbours == 500
    assert capped.features.shape == (120, cfg.dim)
    # The subsets spread over the whole scan, not one corner of it.
    lo, hi = free.anchors.min(axis=0), free.anchors.max(axis=0)
    assert (capped.anchors[:, :2].max(axis=0) - capped.anchors[:, :2].min(axis=0) > 0.8 * (hi - lo)[:2]).all()


def test_describe_needs_min_anchors() -> None:
    rng = np.random.default_rng(5)
    small = rng.uniform(0.0, 3.0, (50, 3)).astype(np.float32)  # one 4 m voxel: one anchor
    with pytest.raises(ValueError, match="anchors"):
        describe(small, None, DescriptorConfig())
    # Enough when the config asks for only one.
    assert len(describe(small, None, DescriptorConfig(min_anchors=1)).anchors) >= 1


def test_descriptor_config_validation_and_round_trip() -> None:
    cfg = DescriptorConfig(max_anchors=300, rings=7)
    assert DescriptorConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.dim == 7 * cfg.dz_bins + 7 + 2
    for bad in ({"radius": 0.0}, {"neighbour_voxel": float("nan")}, {"rings": 0}, {"min_anchors": 0}):
        with pytest.raises(ValueError):
            DescriptorConfig(**bad)
    with pytest.raises(ValueError, match="unknown"):
        DescriptorConfig.from_dict({"radius": 40.0, "bogus": 1})


# --- place recognition on a simulated scan ---------------------------------------------------


@pytest.fixture(scope="module")
def lab_scan():
    """One tilted scan over a small generated park (scene frame) and its pose."""
    pytest.importorskip("open3d")
    from soar.data.lidar import LidarSimulator
    from soar.data.scenes import build_scene
    from soar.data.sensor import preset, rot_x, rot_y, rot_z

    scene = build_scene("lab", 0, 120.0)
    sim = LidarSimulator(scene.vertices, scene.faces, preset("os1-32-512"))
    pose = np.eye(4)
    pose[:3, :3] = rot_z(0.7) @ rot_y(math.radians(4.0)) @ rot_x(math.radians(-6.0))
    pose[:3, 3] = [5.0, -3.0, float(scene.ground_height(np.array([[5.0, -3.0]]))[0]) + 60.0]
    return sim.scan(pose, np.random.default_rng(0)), pose


@pytest.mark.parametrize("seed", [1, 2])
def test_a_yawed_shifted_scan_finds_its_places_in_descriptor_space(lab_scan, seed: int) -> None:
    pts, pose = lab_scan
    cfg = DescriptorConfig()
    ref = describe(pts, GravityPrior.from_pose(pose).vector, cfg)
    levelled = pts.astype(np.float64) @ ref.levelling.T
    rng = np.random.default_rng(seed)
    rz = yaw_matrix(np.array(rng.uniform(-np.pi, np.pi)))
    shift = rng.uniform(-150, 150, 3)
    # The voxel grids fall differently on the moved scan, so anchors and neighbours are new sets.
    anchors, feats, _ = describe_levelled(levelled @ rz.T + shift, cfg)
    back = (anchors - shift) @ rz  # the new anchors in the reference frame
    d2 = (feats.astype(np.float64) ** 2).sum(1)[:, None] - 2.0 * feats @ ref.features.T
    nearest = np.argmin(d2 + (ref.features.astype(np.float64) ** 2).sum(1)[None, :], axis=1)
    err = np.linalg.norm(back - ref.anchors[nearest], axis=1)
    # Measured: median about 2 m, about 88 % within 5 m (anchors are 4 m voxels).
    assert np.median(err) < 3.0, np.median(err)
    assert (err < 5.0).mean() > 0.75, (err < 5.0).mean()
