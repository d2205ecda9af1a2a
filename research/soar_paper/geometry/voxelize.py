"""Voxel grid of a scan: one point per occupied voxel, the mean of its points."""

from __future__ import annotations

import numpy as np


def grid_coordinates(points: np.ndarray, voxel_size: float, bits: int) -> np.ndarray:
    """Integer voxel coordinates, offset by half the code range so every code is non-negative.

    The offset is a fixed number of whole voxels (not the scan's minimum), so cell borders
    and the kernel-2 pooling that halves these coordinates stay aligned in the sensor frame
    whatever the scan's extent.
    """
    g = np.floor(points / voxel_size).astype(np.int64) + (1 << (bits - 1))
    if g.size and (g.min() < 0 or g.max() >= (1 << bits)):
        reach = voxel_size * (1 << (bits - 1))
        raise ValueError(f"points beyond +-{reach:.0f} m of the sensor do not fit {bits}-bit grid codes")
    return g


def cell_key(grid: np.ndarray, bits: int) -> np.ndarray:
    """One int64 key per cell (bit-packed coordinates) for grouping."""
    return (grid[:, 0] << (2 * bits)) | (grid[:, 1] << bits) | grid[:, 2]


def group_cells(grid: np.ndarray, bits: int) -> tuple[np.ndarray, np.ndarray]:
    """(first index of each distinct cell, cell index of each row); cells in key order."""
    keys = cell_key(grid, bits)
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    return first, inverse.reshape(-1).astype(np.int64)


def scatter_mean(
    values: np.ndarray, index: np.ndarray, n: int, weights: np.ndarray | None = None
) -> np.ndarray:
    """Weighted mean of ``values`` rows grouped by ``index`` (float64)."""
    w = np.ones(len(values)) if weights is None else weights.astype(np.float64)
    total = np.zeros((n, values.shape[1]), dtype=np.float64)
    np.add.at(total, index, values.astype(np.float64) * w[:, None])
    wsum = np.bincount(index, weights=w, minlength=n)
    return total / wsum[:, None]


def voxelize(
    points: np.ndarray, voxel_size: float, bits: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(voxel means (V,3) float64, grid (V,3) int64, points per voxel (V,), voxel of each point (N,))."""
    grid = grid_coordinates(points, voxel_size, bits)
    first, inverse = group_cells(grid, bits)
    counts = np.bincount(inverse, minlength=len(first))
    means = scatter_mean(points, inverse, len(first))
    return means, grid[first], counts, inverse
