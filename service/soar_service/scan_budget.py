"""Bounding one request's work by what the map can use, not by how many points were sent.

The map's pipeline voxelizes at its own voxel size before anything else, so one point per
occupied voxel (the voxel mean, the same reduction the client applies before sending)
loses nothing it would use. What is still too big after that cannot fit the memory a
request may take: it is refused with RESOURCE_EXHAUSTED (HTTP 413) naming the limit,
instead of growing the process by gigabytes.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from soar_client.prepare import voxel_mean_times
from soar_service.errors import ServiceError
from soar_service.settings import Settings


def voxel_size_of(model: Any) -> float:
    """The map's voxel size in metres (0: unknown, no reduction)."""
    size = getattr(model, "voxel_size", None)
    if size is None:
        size = ((getattr(model, "manifest", None) or {}).get("geometry") or {}).get("voxel_size", 0.0)
    try:
        return max(0.0, float(size))
    except (TypeError, ValueError):
        return 0.0


def too_large(voxels: int, voxel: float, limit: int) -> ServiceError:
    return ServiceError(
        "PAYLOAD_TOO_LARGE",
        f"scan occupies {voxels} voxels of {voxel:g} m, over this server's limit of {limit} "
        "(max_scan_voxels): crop it to the sensor's useful range or send fewer points",
    )


def min_points_of(model: Any) -> int:
    """The fewest points (after voxel reduction) the map accepts (0: no minimum known)."""
    limits = getattr(model, "limits", None) or {}
    try:
        return max(0, int(limits.get("min_points", 0)))
    except (TypeError, ValueError, AttributeError):
        return 0


def too_few(sent: int, voxels: int, voxel: float, needed: int) -> ServiceError:
    return ServiceError(
        "INVALID_ARGUMENT",
        f"scan of {sent} points occupies only {voxels} voxel{'s' if voxels != 1 else ''} of {voxel:g} m; "
        f"this map needs at least {needed} (points are counted after the reduction to one per voxel): "
        "send a scan with more distinct points",
    )


def bound(points: np.ndarray, voxel: float, settings: Settings, min_points: int = 0) -> np.ndarray:
    """(N, 3) float32 -> at most `settings.max_scan_voxels` points, one per occupied voxel;
    fewer than `min_points` voxels is refused naming what was sent and what it reduced to."""
    return bound_timed(points, None, voxel, settings, min_points)[0]


def bound_timed(
    points: np.ndarray, times: np.ndarray | None, voxel: float, settings: Settings, min_points: int = 0
) -> tuple[np.ndarray, np.ndarray | None]:
    """``bound`` with the scan's per-point times (None: none sent), each voxel's its mean time."""
    limit = settings.max_scan_voxels
    sent = len(points)
    if voxel > 0.0:
        # A scan the client already reduced comes back unchanged (one point per voxel).
        points, times = voxel_mean_times(points, times, voxel)
    if len(points) > limit:
        raise too_large(len(points), voxel, limit)
    if len(points) < min_points:
        raise too_few(sent, len(points), voxel, min_points)
    out_t = None if times is None else np.ascontiguousarray(times, dtype=np.float32)
    return np.ascontiguousarray(points, dtype=np.float32), out_t
