"""The own solver against Open3D's RANSAC on the same correspondences, same parameters."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from test_pose_synth import make_correspondences, pose_errors

from soar.pose import solve_pose
from soar.pose.reference import solve_pose_open3d

pytest.importorskip("open3d")


@pytest.mark.parametrize(("outliers", "noise", "seed"), [(0.6, 0.01, 11), (0.7, 0.3, 12)])
def test_own_solver_matches_open3d(outliers: float, noise: float, seed: int) -> None:
    src, dst, pose, _ = make_correspondences(m=1000, outliers=outliers, noise=noise, seed=seed)
    own = solve_pose(src, dst, seed=seed)
    ref = solve_pose_open3d(src, dst, seed=seed)
    assert own.success and ref.success, (own.reason, ref.reason)
    t_own, r_own = pose_errors(pose, own.pose)
    t_ref, r_ref = pose_errors(pose, ref.pose)
    # Both land on the right pose; the own refit on all inliers is at least as accurate.
    assert t_ref < 1.0 and r_ref < 1.0
    assert t_own <= t_ref + 0.02 and r_own <= r_ref + 0.02
    assert abs(own.num_inliers - ref.num_inliers) <= 0.1 * ref.num_inliers


def test_open3d_reference_degenerate_input() -> None:
    res = solve_pose_open3d(np.zeros((2, 3)), np.zeros((2, 3)))
    assert not res.success and "fewer than 3" in res.reason
    rng = np.random.default_rng(13)
    res = solve_pose_open3d(rng.uniform(-50, 50, (200, 3)), rng.uniform(-500, 500, (200, 3)))
    assert not res.success and np.array_equal(res.pose, np.eye(4))


def test_import_soar_pose_does_not_load_open3d() -> None:
    code = "import sys, soar.pose; assert 'open3d' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)
