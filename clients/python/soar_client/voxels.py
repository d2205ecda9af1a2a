"""The one voxel grouping of a scan, shared by the client's preparation and every server step.

Points are binned into cubes of side ``voxel``; each occupied cube gets one integer key
(mixed radix over the scan's own cell span, or the cell rows themselves when that span would
not fit 62 bits), and the cubes come back in key order: lexicographic in (x, y, z) cell
index, whatever the scan's position. Coordinates whose cell index would leave float64's exact
integers (a return at 1e20 m) are refused with a clear error rather than wrapped around.
"""

from __future__ import annotations

import numpy as np

# Cell indices stay exact integers in float64 below 2^52; beyond that floor() is no grid.
MAX_CELL = float(2**52)


def voxel_index(points: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(first point of each voxel (V,), voxel of each point (N,), points per voxel (V,)), key order.

    Raises ValueError for a non-positive voxel, non-finite points, or coordinates too far out.
    """
    if not voxel > 0.0:
        raise ValueError(f"voxel size must be positive, got {voxel}")
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    if len(pts) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
    cell_f = np.floor(pts / voxel)
    if not np.isfinite(cell_f).all() or np.abs(cell_f).max() >= MAX_CELL:
        far = float(np.abs(pts).max()) if np.isfinite(pts).all() else float("inf")
        raise ValueError(f"a point {far:.3g} m from the origin is too far out to voxelize at {voxel} m")
    cell = cell_f.astype(np.int64)
    cell -= cell.min(axis=0)
    span = cell.max(axis=0) + 1
    # One int64 key per voxel (mixed radix) is much faster to unique than rows, and keeps their order.
    if float(span[0]) * float(span[1]) * float(span[2]) < 2**62:
        key = (cell[:, 0] * span[1] + cell[:, 1]) * span[2] + cell[:, 2]
        _, first, inverse, counts = np.unique(key, return_index=True, return_inverse=True, return_counts=True)
    else:
        _, first, inverse, counts = np.unique(
            cell, axis=0, return_index=True, return_inverse=True, return_counts=True
        )
    return first.astype(np.int64), inverse.reshape(-1).astype(np.int64), counts.astype(np.int64)


def voxel_means(points: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean of each voxel (V, 3) float64, points per voxel (V,), first point of each (V,)), key order."""
    first, inverse, counts = voxel_index(points, voxel)
    pts = np.asarray(points, dtype=np.float64)
    sums = np.empty((len(counts), 3), dtype=np.float64)
    for axis in range(3):
        sums[:, axis] = np.bincount(inverse, weights=pts[:, axis], minlength=len(counts))
    return sums / np.maximum(counts, 1)[:, None], counts, first
