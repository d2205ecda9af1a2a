"""Kernel-2 pooling hierarchy: each level halves the grid coordinates of the previous one."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from soar_paper.geometry.voxelize import group_cells, scatter_mean


@dataclass
class PooledLevel:
    xyz: np.ndarray  # (M, 3) float64 mean of the raw points in each cell, sensor frame
    grid: np.ndarray  # (M, 3) int64 cell coordinates at this level
    parent: np.ndarray  # (N,) int64 cell of each item of the finer level
    child_count: np.ndarray  # (M,) int64 finer-level items per cell
    point_count: np.ndarray  # (M,) int64 raw points per cell


def pool(xyz: np.ndarray, grid: np.ndarray, point_count: np.ndarray, bits: int) -> PooledLevel:
    """Merge the cells of one level into their kernel-2 parents."""
    coarse = grid >> 1
    first, parent = group_cells(coarse, bits)
    m = len(first)
    # weighting by raw points makes the parent the mean of all its raw points
    mean = scatter_mean(xyz, parent, m, weights=point_count)
    return PooledLevel(
        xyz=mean,
        grid=coarse[first],
        parent=parent,
        child_count=np.bincount(parent, minlength=m).astype(np.int64),
        point_count=np.bincount(parent, weights=point_count, minlength=m).astype(np.int64),
    )
