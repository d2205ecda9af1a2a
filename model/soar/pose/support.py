"""Statistics of a pose's inlier support: what the confidence model and diagnostics read."""

from __future__ import annotations

import numpy as np

from soar.rotations import rotation_angle_deg


def spread(points: np.ndarray) -> np.ndarray:
    """Square roots of the eigenvalues of the points' covariance, ascending (3,), in metres.

    The smallest flags planar support, a near-zero middle one collinear support (rotation undetermined).
    """
    if len(points) < 2:
        return np.zeros(3)
    cov = np.cov(np.asarray(points, dtype=np.float64).T)
    return np.sqrt(np.clip(np.linalg.eigvalsh(cov), 0.0, None))


def runner_up_ratio(
    counts: np.ndarray,
    rotations: np.ndarray,
    positions: np.ndarray,
    best: int,
    min_distance_m: float = 5.0,
    min_angle_deg: float = 5.0,
) -> float:
    """Inliers of the best hypothesis that is NOT near the best pose, over the best's inliers.

    "Near" uses the success criterion (5 m, 5 degrees): a strong runner-up elsewhere means the scene
    is ambiguous for this scan, so the winner may be the wrong one of two places.
    """
    if len(counts) == 0 or counts[best] <= 0:
        return 0.0
    far = np.linalg.norm(positions - positions[best], axis=1) > min_distance_m
    rel = np.einsum("ji,bjk->bik", rotations[best], rotations)  # R_best^T R_b
    far |= rotation_angle_deg(rel) > min_angle_deg
    if not far.any():
        return 0.0
    return float(counts[far].max() / counts[best])


def off_line_count(points: np.ndarray, threshold: float) -> int:
    """Points farther than ``threshold`` from their principal line: only these fix the roll about it."""
    if len(points) < 3:
        return 0
    centred = points - points.mean(axis=0)
    axis = np.linalg.eigh(np.cov(centred.T))[1][:, -1]
    dist = np.linalg.norm(centred - np.outer(centred @ axis, axis), axis=1)
    return int((dist > threshold).sum())


def support_stats(
    src: np.ndarray, mask: np.ndarray, res: np.ndarray, off_line_threshold: float | None
) -> dict[str, float]:
    """Inlier count, ratio, residuals and spatial spread (sensor frame) of a pose's inliers, and
    given a threshold, how many of them lie off their principal line (what ``judge`` reads)."""
    n_in = int(mask.sum())
    sp = spread(src[mask])
    inl = res[mask]
    stats = {
        "num_inliers": float(n_in),
        "num_correspondences": float(len(src)),
        "inlier_ratio": n_in / max(len(src), 1),
        "residual_mean": float(inl.mean()) if n_in else float("nan"),
        "residual_median": float(np.median(inl)) if n_in else float("nan"),
        "spread_min": float(sp[0]),
        "spread_mid": float(sp[1]),
        "spread_max": float(sp[2]),
    }
    if off_line_threshold is not None:
        stats["off_line_inliers"] = float(off_line_count(src[mask], off_line_threshold))
    return stats


def judge(stats: dict, min_inliers: int) -> str:
    """Why a pose with these support statistics must be refused ("" when it may be trusted to exist)."""
    n_in = int(stats["num_inliers"])
    if n_in < min_inliers:
        return f"too few inliers ({n_in} < {min_inliers})"
    # Within the threshold of one line, the inliers cannot tell a rotation about that line.
    if stats["off_line_inliers"] < 3:
        return "the inliers are collinear: the rotation about their line is undetermined"
    return ""
