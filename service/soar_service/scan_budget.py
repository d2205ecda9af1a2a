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

from soar_client.prepare import voxel_mean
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


def bound(points: np.ndarray, voxel: float, settings: Settings) -> np.ndarray:
    """(N, 3) float32 -> at most `settings.max_scan_voxels` points, one per occupied voxel."""
    limit = settings.max_scan_voxels
    if voxel > 0.0:
        # A scan the client already reduced comes back unchanged (one point per voxel).
        points = voxel_mean(points, voxel)
    if len(points) > limit:
        raise too_large(len(points), voxel, limit)
    return np.ascontiguousarray(points, dtype=np.float32)
