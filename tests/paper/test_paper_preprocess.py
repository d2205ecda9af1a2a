"""Voxel means, pooling parents and counts, window masks and tokens on hand-made scans."""

import numpy as np
import pytest
from soar_paper.geometry import (
    GeometryConfig,
    input_names,
    load_cached,
    preprocess,
    window_mask,
    window_tokens,
)
from soar_paper.geometry.pooling import pool
from soar_paper.geometry.procedural import ProceduralScene
from soar_paper.geometry.voxelize import voxelize


def test_voxel_means_and_counts() -> None:
    pts = np.array([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2], [0.4, 0.1, 0.1], [-0.1, 0.0, 0.0]])
    means, grid, counts, inverse = voxelize(pts, 0.3, 16)
    assert len(means) == 3
    assert inverse[0] == inverse[1] != inverse[2]
    row = inverse[0]
    assert counts[row] == 2
    np.testing.assert_allclose(means[row], [0.15, 0.15, 0.15])
    np.testing.assert_allclose(means[inverse[3]], [-0.1, 0.0, 0.0])
    # neighbouring voxels on x differ by one grid step
    assert grid[inverse[2], 0] - grid[row, 0] == 1 and grid[row, 0] - grid[inverse[3], 0] == 1


def test_pooling_parents_counts_and_point_weighted_means() -> None:
    xyz = np.array([[0.0, 0, 0], [1.0, 0, 0], [4.0, 0, 0]])
    grid = np.array([[10, 0, 0], [11, 0, 0], [12, 0, 0]], dtype=np.int64)
    lv = pool(xyz, grid, np.array([1, 3, 2]), 16)
    assert lv.parent[0] == lv.parent[1] != lv.parent[2]
    assert lv.child_count[lv.parent[0]] == 2 and lv.point_count[lv.parent[0]] == 4
    np.testing.assert_allclose(lv.xyz[lv.parent[0]], [0.75, 0, 0])  # (0*1 + 1*3) / 4
    assert lv.grid[lv.parent[2]].tolist() == [6, 0, 0]


def test_window_mask_truncates_at_the_ends() -> None:
    m = window_mask(4, 2)
    assert m.tolist() == [
        [0, 0, 1, 1, 1],
        [0, 1, 1, 1, 1],
        [1, 1, 1, 1, 0],
        [1, 1, 1, 0, 0],
    ]
    assert window_mask(1, 1).tolist() == [[0, 1, 0]]


def test_tokens_of_a_hand_placed_window() -> None:
    xyz = np.array([[0.0, 0, 0], [3.0, 4.0, 0.0], [3.0, 4.0, 5.0]])
    tok, mask = window_tokens(xyz, 1)
    # centre item 1 sees item 0 at r = 5, dz = 0 and item 2 at r = 0, dz = 5 (straight up)
    np.testing.assert_allclose(tok[1, 0], [5.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(tok[1, 1], [0.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(tok[1, 2], [0.0, np.pi / 2, 5.0], atol=1e-6)
    # item 2 sees item 1 straight down; its missing right neighbour is masked and zero
    np.testing.assert_allclose(tok[2, 0], [0.0, -np.pi / 2, -5.0], atol=1e-6)
    assert mask[2, 2] == 0 and np.all(tok[2, 2] == 0)
    # pitch of a 45 degree rise
    tok2, _ = window_tokens(np.array([[0.0, 0, 0], [1.0, 0, 1.0]]), 1)
    np.testing.assert_allclose(tok2[0, 2, 1], np.pi / 4, atol=1e-6)


def test_tokens_do_not_change_with_yaw_or_altitude() -> None:
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(50, 3)) * 5
    a = 0.7
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    moved = xyz @ rot.T + [0, 0, 30.0]
    np.testing.assert_allclose(window_tokens(xyz, 3)[0], window_tokens(moved, 3)[0], atol=1e-4)


def test_preprocess_arrays_are_consistent(tmp_path) -> None:
    cfg = GeometryConfig(half_windows=(2, 2, 3), orders_per_level=(1, 2, 4))
    pts, _ = ProceduralScene.make(seed=1, extent=60, buildings=5).scan(
        np.random.default_rng(0), 2000, radius=20
    )
    geo = preprocess(pts, cfg)
    arrays = geo.as_arrays()
    assert set(input_names(cfg)) <= set(arrays)
    n = geo.tokens_per_level
    assert n[0] >= n[1] >= n[2] > 0
    for li in range(cfg.num_levels):
        k = cfg.half_windows[li]
        for oi in range(cfg.orders_per_level[li]):
            perm, inv = arrays[f"l{li}_o{oi}_perm"], arrays[f"l{li}_o{oi}_inv"]
            assert np.array_equal(np.sort(perm), np.arange(n[li])) and np.array_equal(
                perm[inv], np.arange(n[li])
            )
            assert arrays[f"l{li}_o{oi}_tok"].shape == (n[li], 2 * k + 1, 3)
        if li:
            parent, count = arrays[f"l{li}_parent"], arrays[f"l{li}_count"]
            assert parent.shape == (n[li - 1],) and parent.max() == n[li] - 1
            assert np.array_equal(np.bincount(parent), count.astype(int))
    # the coarse points are the point-weighted means of the raw points in each coarse cell
    assert np.allclose(geo.coarse_xyz.mean(0), pts.astype(np.float64).mean(0), atol=5.0)
    geo.save(tmp_path / "f.npz")
    cached, coarse = load_cached(tmp_path / "f.npz")
    assert np.array_equal(coarse, geo.coarse_xyz) and cached.keys() == arrays.keys()


@pytest.mark.parametrize(
    "points, message",
    [
        (np.zeros((10, 2)), r"\(N, 3\)"),
        (np.zeros((3, 3)), "need"),
        (np.full((50, 3), np.nan), "NaN"),
        (np.full((50, 3), 1e7), "grid codes"),
        (np.array([["a", "b", "c"]] * 50), "numeric"),
    ],
)
def test_bad_scans_get_clear_errors(points: np.ndarray, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        preprocess(points, GeometryConfig())


def test_bad_configs_are_rejected() -> None:
    with pytest.raises(ValueError):
        GeometryConfig(voxel_size=0)
    with pytest.raises(ValueError):
        GeometryConfig(half_windows=(2, 2), orders_per_level=(1,))
    with pytest.raises(ValueError):
        GeometryConfig(orders=("spiral",))
