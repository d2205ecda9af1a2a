"""RANSAC parameters (the paper's settings by default) and the solver's result type."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from soar.manifest_params import ManifestParams


@dataclass(frozen=True)
class RansacParams(ManifestParams):
    """Pose-solver settings; the defaults are the paper's (appendix "Parameter Settings").

    The field names are also the keys of ``manifest["ransac"]``: ``RansacParams(**d)`` rebuilds it.
    """

    KIND = "RANSAC parameters"

    inlier_threshold: float = 0.6  # metres, residual of a correspondence under a pose
    edge_length: float = 0.9  # similarity of corresponding edge lengths of a sample (Open3D's checker)
    distance_check: bool = True  # the three sampled pairs must fit their own pose within the threshold
    max_iterations: int = 100_000  # cap on sampled triplets
    confidence: float = 0.999  # adaptive stopping: P(at least one all-inlier sample)
    min_inliers: int = 6  # fewer inliers than this is a failure
    refit_rounds: int = 3  # least-squares refit -> re-score rounds on the best hypothesis

    def __post_init__(self) -> None:
        if not (math.isfinite(self.inlier_threshold) and self.inlier_threshold > 0):
            raise ValueError(f"inlier_threshold must be a positive number, got {self.inlier_threshold}")
        if not 0.0 < self.edge_length <= 1.0:
            raise ValueError(f"edge_length must be in (0, 1], got {self.edge_length}")
        if int(self.max_iterations) != self.max_iterations or self.max_iterations < 1:
            raise ValueError(f"max_iterations must be a positive integer, got {self.max_iterations}")
        if not 0.0 < self.confidence < 1.0:
            raise ValueError(f"confidence must be in (0, 1), got {self.confidence}")
        if int(self.min_inliers) != self.min_inliers or self.min_inliers < 3:
            raise ValueError(f"min_inliers must be an integer >= 3, got {self.min_inliers}")
        if int(self.refit_rounds) != self.refit_rounds or self.refit_rounds < 0:
            raise ValueError(f"refit_rounds must be an integer >= 0, got {self.refit_rounds}")


@dataclass
class PoseResult:
    """A solved (or failed) pose. ``pose`` is sensor -> world, (4, 4) float64.

    On failure ``success`` is False, ``pose`` is the identity and ``stats["reason"]`` says why.
    """

    success: bool
    pose: np.ndarray
    inlier_mask: np.ndarray
    num_inliers: int
    num_correspondences: int
    inlier_ratio: float
    stats: dict[str, Any] = field(default_factory=dict)
    # Solvers with several candidates per point: the candidate each point was scored with.
    chosen: np.ndarray | None = None

    @property
    def reason(self) -> str:
        return str(self.stats.get("reason", ""))


def failure(num_correspondences: int, reason: str, stats: dict[str, Any] | None = None) -> PoseResult:
    """A clear failure result: identity pose, no inliers, the reason in ``stats``."""
    m = max(int(num_correspondences), 0)
    return PoseResult(
        success=False,
        pose=np.eye(4),
        inlier_mask=np.zeros(m, dtype=bool),
        num_inliers=0,
        num_correspondences=m,
        inlier_ratio=0.0,
        # What the best rejected hypothesis had (if any) stays in stats for diagnosis.
        stats={**(stats or {}), "reason": reason, "num_correspondences": float(m)},
    )


def solved(
    pose: np.ndarray, inlier_mask: np.ndarray, stats: dict[str, Any], chosen: np.ndarray | None = None
) -> PoseResult:
    """A successful result: the pose, its inliers among all correspondences, and the stats."""
    n_in, m = int(inlier_mask.sum()), len(inlier_mask)
    return PoseResult(
        success=True,
        pose=pose,
        inlier_mask=inlier_mask,
        num_inliers=n_in,
        num_correspondences=m,
        inlier_ratio=n_in / m,
        stats={"reason": "", **stats},
        chosen=chosen,
    )
