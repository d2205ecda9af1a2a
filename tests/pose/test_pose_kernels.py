"""The pose solver's compiled kernels (numba) against brute-force numpy oracles on small inputs."""

from __future__ import annotations

import numpy as np

from soar.geometry.surface import FACES, build_surface
from soar.pose import ransac4, refine


def _rot(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _candidates(rng: np.random.Generator, m: int = 300, k: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Anchors and K candidates each, one of them near the true pose (yaw 0.3, t (5, -2, 1))."""
    src = rng.uniform(-30, 30, (m, 3))
    dst = rng.uniform(-40, 40, (m, k, 3))
    right = rng.integers(0, k, m)
    dst[np.arange(m), right] = src @ _rot(0.3).T + [5.0, -2.0, 1.0] + rng.normal(0, 0.8, (m, 3))
    return src, dst


def test_inlier_counts_match_a_float32_oracle() -> None:
    rng = np.random.default_rng(3)
    src, dst = _candidates(rng)
    h = 200
    yaw = 0.3 + rng.normal(0, 0.05, h)
    t = np.array([5.0, -2.0, 1.0]) + rng.normal(0, 1.5, (h, 3))
    s32, d32, thr2 = src.astype(np.float32), dst.astype(np.float32), np.float32(4.0)
    c, s, t32 = np.cos(yaw).astype(np.float32), np.sin(yaw).astype(np.float32), t.astype(np.float32)
    px = c[:, None] * s32[None, :, 0] - s[:, None] * s32[None, :, 1] + t32[:, 0:1]  # (H, M)
    py = s[:, None] * s32[None, :, 0] + c[:, None] * s32[None, :, 1] + t32[:, 1:2]
    pz = s32[None, :, 2] + t32[:, 2:3]
    d2 = (
        (px[..., None] - d32[None, :, :, 0]) ** 2
        + (py[..., None] - d32[None, :, :, 1]) ** 2
        + (pz[..., None] - d32[None, :, :, 2]) ** 2
    )  # (H, M, K)
    want = (d2.min(axis=2) < thr2).sum(axis=1)
    got = ransac4._inlier_counts(yaw, t, s32, d32, thr2)
    assert got.dtype == np.int64 and want.min() < want.max() < len(src)  # counts that vary
    np.testing.assert_array_equal(got, want)


def test_assign_matches_a_float64_oracle() -> None:
    rng = np.random.default_rng(4)
    src, dst = _candidates(rng)
    dst[:100, 2] = dst[:100, 0]  # equal residuals: the first candidate is chosen, as argmin chooses
    yaw, t = 0.31, np.array([5.2, -1.9, 0.8])
    d2 = ((src @ _rot(yaw).T + t)[:, None, :] - dst) ** 2
    d2 = d2.sum(axis=2)
    pick = d2.argmin(axis=1)
    r2 = d2[np.arange(len(src)), pick]
    mask, got_pick, res = ransac4._assign(src, dst, yaw, t, 2.0)
    assert 0 < mask.sum() < len(src)
    np.testing.assert_array_equal(got_pick, pick)
    np.testing.assert_array_equal(mask, r2 < 4.0)
    np.testing.assert_allclose(res, np.sqrt(r2), rtol=1e-12, atol=1e-12)


def test_match_finds_the_nearest_of_seven_voxels_like_a_brute_force_oracle() -> None:
    rng = np.random.default_rng(5)
    # Two planes (ground and a wall), voxelised; queries scattered around them, many in empty voxels.
    ground = np.column_stack([rng.uniform(-10, 10, (4000, 2)), rng.normal(0, 0.05, 4000)])
    wall = np.column_stack([rng.normal(3.0, 0.05, 2000), rng.uniform(-10, 10, 2000), rng.uniform(0, 5, 2000)])
    layer = build_surface(np.concatenate([ground, wall]), 1.0)
    p = np.concatenate([ground[:400], wall[:200]]) + rng.normal(0, 0.8, (600, 3))
    index = {tuple(ijk): v for v, ijk in enumerate(layer.ijk.astype(np.int64))}
    for max_d2 in (4.0, 1.0, 0.25):
        want_ok, want_vox = [], []
        for i, q in enumerate(p):
            base = np.floor(q / layer.voxel).astype(np.int64)
            cands = [
                index.get(tuple(base + off), -1) for off in np.vstack([np.zeros((1, 3), np.int64), FACES])
            ]
            d2 = [np.sum((q - layer.centroid[v]) ** 2) if v >= 0 else np.inf for v in cands]
            j = int(np.argmin(d2))
            if d2[j] < max_d2:
                want_ok.append(i)
                want_vox.append(cands[j])
        ok, vox = refine._match(
            p, layer.voxel, layer.key_table, layer.face_neighbours, layer.centroid, max_d2
        )
        np.testing.assert_array_equal(ok, want_ok)
        np.testing.assert_array_equal(vox, want_vox)
    empty = np.array([index.get(tuple(b), -1) for b in np.floor(p / layer.voxel).astype(np.int64)]) < 0
    assert 0.1 < empty.mean() < 0.9  # both table lookups and key searches were exercised


def test_normal_equations_match_the_dense_jacobian() -> None:
    """The compiled residuals, weights, centroid and normal equations against numpy's dense form."""
    rng = np.random.default_rng(6)
    v = 200
    normal = rng.normal(0, 1, (v, 3))
    normal = (normal / np.linalg.norm(normal, axis=1, keepdims=True)).astype(np.float32)
    centroid = rng.normal(0, 20, (v, 3)).astype(np.float32)
    planarity = rng.uniform(0, 1, v).astype(np.float32)
    vox = rng.integers(0, v, 500)
    q = centroid[vox].astype(np.float64) + rng.normal(0, 0.5, (500, 3))
    n, c = normal[vox].astype(np.float64), centroid[vox].astype(np.float64)
    res = np.einsum("ij,ij->i", n, q - c)
    w = planarity[vox] / (1.0 + (res / 0.3) ** 2)
    m = (w[:, None] * q).sum(0) / w.sum()
    jac = np.column_stack([np.cross(q - m, n), n])
    h, g, m_k = refine._normal_equations(q, vox, normal, centroid, planarity, 0.3)
    np.testing.assert_allclose(m_k, m, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(h, jac.T @ (w[:, None] * jac), rtol=1e-10, atol=1e-8)
    np.testing.assert_allclose(g, jac.T @ (w * res), rtol=1e-10, atol=1e-8)
