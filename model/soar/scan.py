"""The Scan stage: a request's points prepared once, before any other step sees them.

    shape and count -> drop what no sensor returns (NaN, inf, beyond range) -> deskew the raw
    points -> one voxel reduction at the map's voxel size -> PreparedScan

Everything after (gravity, descriptors, head, RANSAC, refinement, each tile of a tiled map)
reads the ``PreparedScan``, never the points as sent, and the service hands decoded points
straight here: in process and served, a scan goes the same way. A return that can't be used
is dropped and counted (``PreparedScan.dropped``) rather than refusing the scan; only a scan
with too few usable points is refused, with one message. Deskew runs on the raw points with
their own times (on voxel means it would mix points fired a sweep apart at the seam); the
reduction to one point per voxel of the map's size loses nothing the map uses and bounds a
request's memory and time by what the map can use, not by how many points were sent.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from soar_client.voxels import voxel_means

# Returns farther than this are no LiDAR geometry (a sensor's useful range is at most a few hundred
# metres); a map without a recorded sensor range crops here.
FARTHEST_RETURN_M = 2_000.0


class ScanTooLarge(ValueError):
    """The scan occupies more voxels than this server takes (the service answers 413)."""


@dataclass(frozen=True)
class ScanLimits:
    """What a map takes of a scan: counts as sent, usable range, reduction voxel, voxel budget."""

    min_points: int = 100  # usable, and after the voxel reduction
    max_points: int = 400_000  # after the voxel reduction
    max_range: float = FARTHEST_RETURN_M
    voxel: float = 0.0  # metres; 0 keeps every point
    max_voxels: int | None = None  # None: no budget (in process); the service sets its own


@dataclass(frozen=True)
class PreparedScan:
    """A scan as every later step reads it (sensor frame at per-point time 0)."""

    points: np.ndarray  # (N, 3) float32: finite, within range, deskewed, one per voxel
    sent: int  # points as received
    dropped: int  # not finite or beyond range
    deskewed: bool
    prepare_ms: float  # the whole stage, deskew included
    deskew_ms: float = 0.0
    # What later steps computed of this scan once (soar.pipeline: the gravity estimate, descriptors
    # per levelling), shared by every pass and tile of the request.
    memo: dict[Any, Any] = field(default_factory=dict, compare=False, repr=False)

    @classmethod
    def of(cls, points: np.ndarray) -> PreparedScan:
        """Points already prepared (a test's, a calibration's): taken as they are."""
        pts = np.ascontiguousarray(points, dtype=np.float32)
        return cls(pts, len(pts), 0, False, 0.0)

    def __len__(self) -> int:
        return len(self.points)


def _checked_array(points: Any) -> np.ndarray:
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"points must be numbers, got dtype {arr.dtype}")
    if arr.shape[0] == 0:
        raise ValueError("the scan is empty")
    return arr.astype(np.float32, copy=False)


def prepare_scan(points: Any, limits: ScanLimits, *, times: Any = None, motion: Any = None) -> PreparedScan:
    """Points as sent (+ per-point times and sweep motion) -> the ``PreparedScan``; ValueError
    (``ScanTooLarge`` over the voxel budget) for a scan the map cannot use."""
    t0 = time.perf_counter()
    arr = _checked_array(points)
    sent = len(arr)
    r2 = np.einsum("ij,ij->i", arr, arr, dtype=np.float64)  # NaN and inf fail the comparison
    keep = r2 <= limits.max_range * limits.max_range
    usable = int(keep.sum())
    if usable < limits.min_points:
        raise ValueError(
            f"the scan of {sent} points has {usable} finite returns within {limits.max_range:g} m of the "
            f"sensor; this map needs at least {limits.min_points}"
        )
    t = None
    if times is not None or motion is not None:
        from soar.geometry.deskew import check_times

        t = check_times(times, sent) if times is not None else None
    if usable < sent:
        arr = arr[keep]
        t = None if t is None else t[keep]
    deskewed, t_d = False, time.perf_counter()
    if t is not None and motion is not None:
        from soar.geometry.deskew import deskew

        arr, deskewed = deskew(arr, t, motion).astype(np.float32, copy=False), True
    deskew_ms = (time.perf_counter() - t_d) * 1e3
    if limits.voxel > 0.0:
        arr = voxel_means(arr, limits.voxel)[0].astype(np.float32)
        if limits.max_voxels is not None and len(arr) > limits.max_voxels:
            raise ScanTooLarge(
                f"the scan occupies {len(arr)} voxels of {limits.voxel:g} m, over this server's limit "
                f"of {limits.max_voxels} (max_scan_voxels): crop it to the sensor's useful range or "
                "send fewer points"
            )
        if len(arr) < limits.min_points:
            n = len(arr)
            raise ValueError(
                f"the scan of {sent} points occupies only {n} voxel{'s' if n != 1 else ''} of "
                f"{limits.voxel:g} m; this map needs at least {limits.min_points} (points are counted "
                "after the reduction to one per voxel): send a scan with more distinct points"
            )
    if len(arr) > limits.max_points:  # after the reduction: what the map's steps would take
        raise ValueError(f"the scan keeps {len(arr)} points; this map accepts at most {limits.max_points}")
    ms = (time.perf_counter() - t0) * 1e3
    return PreparedScan(np.ascontiguousarray(arr), sent, sent - usable, deskewed, ms, deskew_ms)
