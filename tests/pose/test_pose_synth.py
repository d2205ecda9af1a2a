"""Synthetic correspondences with a known pose, shared by the pose tests (and checked here)."""

from __future__ import annotations

import numpy as np

from soar.metrics import rotation_error, translation_error


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def make_correspondences(
    m: int = 500, outliers: float = 0.6, noise: float = 0.01, seed: int = 0, offset: float = 200.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """src (sensor frame), dst (world), the true pose and the true-inlier mask."""
    rng = np.random.default_rng(seed)
    src = rng.uniform([-50, -50, -30], [50, 50, 0], size=(m, 3))
    pose = np.eye(4)
    pose[:3, :3] = random_rotation(rng)
    pose[:3, 3] = rng.uniform(-offset, offset, 3)
    dst = src @ pose[:3, :3].T + pose[:3, 3] + rng.normal(0, noise, (m, 3))
    k = round(outliers * m)
    out = rng.choice(m, k, replace=False)
    dst[out] = rng.uniform(dst.min(0) - 20, dst.max(0) + 20, (k, 3))
    inlier = np.ones(m, dtype=bool)
    inlier[out] = False
    return src, dst, pose, inlier


def pose_errors(pose_gt: np.ndarray, pose_est: np.ndarray) -> tuple[float, float]:
    return float(translation_error(pose_gt, pose_est)), float(rotation_error(pose_gt, pose_est))


def test_generator_is_a_rigid_transform_with_the_stated_outliers() -> None:
    src, dst, pose, inlier = make_correspondences(m=200, outliers=0.25, noise=0.0, seed=3)
    r = pose[:3, :3]
    assert np.allclose(r.T @ r, np.eye(3)) and np.isclose(np.linalg.det(r), 1.0)
    assert inlier.sum() == 150
    assert np.allclose(src[inlier] @ r.T + pose[:3, 3], dst[inlier])
    # The same pose: zero up to rounding (the BLAS kernel, which the CPU picks, sets the last bits).
    t_err, r_err = pose_errors(pose, pose)
    assert t_err < 1e-12 and r_err < 1e-9
