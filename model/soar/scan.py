"""The Scan stage: a request's points validated once, before anything reduces them.

Shape and numbers, the map's point limits on the points as sent (before any voxel reduction),
finite coordinates, and the sensor's range: returns beyond it (a stray 1e20 m) are dropped,
with the minimum count checked again on what is left. Deskew (``deskew_scan``) comes first of
all: per-point times belong to the points as sent, before the range crop drops any.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def check_points(points: Any, limits: dict[str, int]) -> np.ndarray:
    """Validate a scan: (N, 3) finite numbers within the map's point limits -> float32."""
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"points must be numbers, got dtype {arr.dtype}")
    n = arr.shape[0]
    if n == 0:
        raise ValueError("the scan is empty")
    if n < limits["min_points"]:
        raise ValueError(f"the scan has {n} points; this map needs at least {limits['min_points']}")
    if n > limits["max_points"]:
        raise ValueError(f"the scan has {n} points; this map accepts at most {limits['max_points']}")
    arr = arr.astype(np.float32, copy=False)
    if not np.isfinite(arr).all():
        raise ValueError("the scan contains NaN or infinite coordinates")
    return arr


# Returns farther than this are no LiDAR geometry (a sensor's useful range is at most a few hundred
# metres); a map without a recorded sensor range crops here.
FARTHEST_RETURN_M = 2_000.0


def within_range(points: np.ndarray, max_range: float, min_points: int) -> np.ndarray:
    """The returns within ``max_range`` of the sensor; the rest (a stray 1e20 m) are dropped.

    The minimum count is checked again on what is left, before any voxel reduction.
    """
    r2 = np.einsum("ij,ij->i", points, points, dtype=np.float64)
    keep = r2 <= max_range * max_range
    if keep.all():
        return points
    n = int(keep.sum())
    if n < min_points:
        raise ValueError(
            f"the scan has {n} points within {max_range:.0f} m of the sensor; "
            f"this map needs at least {min_points}"
        )
    return points[keep]


def deskew_scan(points: np.ndarray, times: Any, motion: Any) -> tuple[np.ndarray, bool]:
    """(points, deskewed): the sweep brought to the sensor frame at per-point time 0
    (soar.geometry.deskew) when the request carries both per-point time and sweep motion; times
    alone are checked (one finite time per point) and leave the points as they are."""
    if times is None and motion is None:
        return points, False
    from soar.geometry.deskew import check_times, deskew

    t = check_times(times, len(points)) if times is not None else None
    if t is None or motion is None:
        return points, False
    return deskew(points, t, motion), True
