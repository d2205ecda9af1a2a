"""World cells: the classes of a map's head, from the training scene coordinates.

A regular horizontal grid over the scene; every cell that holds training anchors is a
class. Classification keeps ambiguous places apart where a regression head would average
them (two similar roofs 80 m apart give two modes, not their midpoint), and an offset
inside the cell brings each hypothesis back to metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class CellGrid:
    """Occupied cells of a horizontal grid of ``size`` metres (coordinates relative to the scene centre)."""

    size: float
    origin: np.ndarray  # (2,) corner of cell (0, 0)
    shape: tuple[int, int]
    lookup: np.ndarray  # (shape[0] * shape[1],) class id of each grid cell, -1 when unoccupied
    ref: np.ndarray  # (C, 3) reference point of each class: cell centre, mean height of its anchors

    @property
    def num_classes(self) -> int:
        return len(self.ref)

    @classmethod
    def fit(cls, xyz: np.ndarray, size: float, min_count: int = 1) -> CellGrid:
        xyz = np.asarray(xyz, dtype=np.float64)
        origin = xyz[:, :2].min(axis=0) - 1e-6
        ij = np.floor((xyz[:, :2] - origin) / size).astype(np.int64)
        shape = (int(ij[:, 0].max()) + 1, int(ij[:, 1].max()) + 1)
        flat = ij[:, 0] * shape[1] + ij[:, 1]
        counts = np.bincount(flat, minlength=shape[0] * shape[1])
        occupied = np.flatnonzero(counts >= min_count)
        lookup = np.full(shape[0] * shape[1], -1, dtype=np.int64)
        lookup[occupied] = np.arange(len(occupied))
        z_sum = np.bincount(flat, weights=xyz[:, 2], minlength=len(counts))
        ci, cj = np.divmod(occupied, shape[1])
        ref = np.column_stack(
            [origin[0] + (ci + 0.5) * size, origin[1] + (cj + 0.5) * size, z_sum[occupied] / counts[occupied]]
        )
        return cls(size=float(size), origin=origin, shape=shape, lookup=lookup, ref=ref)

    def classify(self, xyz: np.ndarray) -> np.ndarray:
        """Class id of each point (-1 outside the occupied cells)."""
        ij = np.floor((np.asarray(xyz)[:, :2] - self.origin) / self.size).astype(np.int64)
        inside = (ij >= 0).all(axis=1) & (ij[:, 0] < self.shape[0]) & (ij[:, 1] < self.shape[1])
        out = np.full(len(ij), -1, dtype=np.int64)
        out[inside] = self.lookup[ij[inside, 0] * self.shape[1] + ij[inside, 1]]
        return out

    def offsets(self, xyz: np.ndarray, classes: np.ndarray) -> np.ndarray:
        """Offset of each point from its class's reference, in cell sizes (the head's target)."""
        return (np.asarray(xyz) - self.ref[classes]) / self.size
