"""A cell map's manifest as one typed config, parsed once with one set of defaults.

Every step reads its settings from here (the pipeline, the Scan stage's limits, the status
threshold), never from the manifest dict: a missing section takes the class's defaults in this
one place, and a malformed one is a ``ValueError`` at load, not at the first request.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from soar.geometry.descriptors import DescriptorConfig
from soar.package import DEFAULT_LIMITS
from soar.pose import Confidence, RansacParams
from soar.pose.confidence import DEFAULT_THRESHOLD
from soar.pose.ransac4 import Ransac4Params
from soar.pose.refine import RefineParams
from soar.pose.tracking import TrackingParams
from soar.scan import FARTHEST_RETURN_M, ScanLimits


@dataclass(frozen=True)
class CellMapConfig:
    """What serving a cell map needs of its manifest (``soar.package`` is the file format)."""

    descriptors: DescriptorConfig
    ransac4: Ransac4Params
    ransac6: RansacParams
    refine: RefineParams
    tracking: TrackingParams
    confidence4: Confidence  # answers levelled with gravity
    confidence6: Confidence  # 6-DoF answers without gravity
    confidence_track: Confidence | None  # answers registered from a pose prior; None: not calibrated
    confidence_threshold: float  # LOCALIZED at or above it
    centre: np.ndarray  # (3,) float64: the head predicts relative to it
    scan: ScanLimits  # what the Scan stage takes of a request's points
    surface: str | None  # the package file of the surface layer

    @classmethod
    def from_manifest(cls, manifest: dict[str, Any]) -> CellMapConfig:
        limits = {**DEFAULT_LIMITS, **manifest.get("limits", {})}
        sensor_range = float((manifest.get("sensor") or {}).get("max_range", 0.0) or 0.0)
        return cls(
            descriptors=DescriptorConfig.from_dict(manifest["descriptors"]),
            ransac4=Ransac4Params.from_dict(manifest["ransac4"]),
            ransac6=RansacParams.from_dict(manifest["ransac"]),
            refine=RefineParams.from_dict(manifest.get("refine", {})),
            tracking=TrackingParams.from_dict(manifest.get("tracking", {})),
            confidence4=Confidence.from_dict(manifest["confidence"]),
            confidence6=Confidence.from_dict(manifest.get("confidence_6dof")),
            confidence_track=Confidence.from_dict(manifest["confidence_tracking"])
            if manifest.get("confidence_tracking")
            else None,
            confidence_threshold=float(manifest.get("confidence_threshold", DEFAULT_THRESHOLD)),
            centre=np.asarray(manifest["scene_centre"], dtype=np.float64),
            scan=ScanLimits(
                min_points=int(limits["min_points"]),
                max_points=int(limits["max_points"]),
                max_range=min(sensor_range, FARTHEST_RETURN_M) if sensor_range > 0 else FARTHEST_RETURN_M,
                voxel=float(manifest["geometry"]["voxel_size"]),
            ),
            surface=manifest.get("surface"),
        )
