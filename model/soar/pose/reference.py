"""The reference solver: Open3D's RANSAC on correspondences with the same parameters.

Used by tests and benchmarks only; open3d is imported when the function runs, never at
``import soar.pose``, so the serving path stays light.
"""

from __future__ import annotations

import numpy as np

from soar.pose.params import PoseResult, RansacParams, failure, solved
from soar.pose.ransac import squared_residuals, validate
from soar.pose.support import judge, support_stats


def solve_pose_open3d(src, dst, params: RansacParams = RansacParams(), seed: int = 0) -> PoseResult:
    """Open3D's ``registration_ransac_based_on_correspondence`` -> the same PoseResult as ``solve_pose``.

    Open3D has no final refit and no runner-up; ``runner_up_ratio`` and ``iterations`` are NaN. Its
    random generator is global (seeded here) and its loop is multi-threaded, so runs may differ.
    """
    import open3d as o3d

    checked = validate(src, dst)
    if isinstance(checked, PoseResult):
        return checked
    src, dst = checked
    m = len(src)
    reg = o3d.pipelines.registration
    o3d.utility.random.seed(int(seed))
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(dst))
    idx = np.arange(m, dtype=np.int32)
    corres = o3d.utility.Vector2iVector(np.stack([idx, idx], axis=1))
    checkers = [reg.CorrespondenceCheckerBasedOnEdgeLength(params.edge_length)]
    if params.distance_check:
        checkers.append(reg.CorrespondenceCheckerBasedOnDistance(params.inlier_threshold))
    out = reg.registration_ransac_based_on_correspondence(
        source,
        target,
        corres,
        params.inlier_threshold,
        reg.TransformationEstimationPointToPoint(False),
        3,
        checkers,
        reg.RANSACConvergenceCriteria(params.max_iterations, params.confidence),
    )
    pose = np.asarray(out.transformation, dtype=np.float64).copy()
    res = np.sqrt(squared_residuals(pose, src, dst))
    mask = res < params.inlier_threshold
    stats: dict = {"iterations": float("nan"), "runner_up_ratio": float("nan"), "fitness": float(out.fitness)}
    stats.update(support_stats(src, mask, res, params.inlier_threshold))
    if out.fitness <= 0.0:
        return failure(m, "no sample passed the edge-length and distance checks", stats)
    reason = judge(stats, params.min_inliers)
    if reason:
        return failure(m, reason, stats)
    return solved(pose, mask, stats)
