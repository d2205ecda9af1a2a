"""The outcome of one localization and its two wire forms (protobuf and JSON)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from soar.rotations import matrix_to_quaternion as quaternion_wxyz
from soar_client.proto import localization_pb2 as pb
from soar_service.wire.gravity import to_proto_source

TIMING_KEYS = (
    "decode_ms",
    "preprocess_ms",
    "inference_ms",
    "solver_ms",
    "queue_ms",
    "total_ms",
    "deskew_ms",
    "refine_ms",
    "prepare_ms",
)
STATUS_TO_PROTO = {
    "localized": pb.LOCALIZATION_STATUS_LOCALIZED,
    "uncertain": pb.LOCALIZATION_STATUS_UNCERTAIN,
    "failed": pb.LOCALIZATION_STATUS_FAILED,
}
MODE_TO_PROTO = {"global": pb.LOCALIZATION_MODE_GLOBAL, "tracking": pb.LOCALIZATION_MODE_TRACKING}


@dataclass
class LocalizeOutcome:
    request_id: str
    map_id: str
    map_version: str
    success: bool
    pose: np.ndarray  # (4, 4) float64, sensor -> map
    num_points: int
    num_correspondences: int
    num_inliers: int
    inlier_ratio: float
    confidence: float
    timings: dict[str, float] = field(default_factory=dict)
    gravity_source: str = "none"  # "request", "scan", "request_corrected" or "none": what levelled the scan
    status: str = "failed"  # "localized" | "uncertain" | "failed": what the caller acts on
    mode: str = "global"  # "global" | "tracking": which search gave the pose
    deskewed: bool = False
    prior_source: str = "none"  # "request" | "stream" | "none": where the pose prior came from
    points_dropped: int = 0  # returns not used: NaN, infinite or beyond the sensor's range

    def to_proto(self) -> pb.LocalizeResult:
        q = quaternion_wxyz(self.pose[:3, :3])
        t = self.pose[:3, 3]
        return pb.LocalizeResult(
            request_id=self.request_id,
            map_id=self.map_id,
            map_version=self.map_version,
            success=self.success,
            pose=pb.Pose(
                tx=float(t[0]),
                ty=float(t[1]),
                tz=float(t[2]),
                qw=float(q[0]),
                qx=float(q[1]),
                qy=float(q[2]),
                qz=float(q[3]),
                matrix=[float(v) for v in self.pose.reshape(-1)],
            ),
            num_points=self.num_points,
            num_correspondences=self.num_correspondences,
            num_inliers=self.num_inliers,
            inlier_ratio=self.inlier_ratio,
            confidence=self.confidence,
            timings=pb.Timings(**{k: float(self.timings.get(k, 0.0)) for k in TIMING_KEYS}),
            gravity_source=to_proto_source(self.gravity_source),  # type: ignore[arg-type]
            status=STATUS_TO_PROTO.get(self.status, pb.LOCALIZATION_STATUS_UNSPECIFIED),
            mode=MODE_TO_PROTO.get(self.mode, pb.LOCALIZATION_MODE_UNSPECIFIED),
            deskewed=self.deskewed,
            points_dropped=self.points_dropped,
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "request_id": self.request_id,
            "map_id": self.map_id,
            "map_version": self.map_version,
            "success": self.success,
            "pose": {
                "translation": [float(v) for v in self.pose[:3, 3]],
                "quaternion_wxyz": [float(v) for v in quaternion_wxyz(self.pose[:3, :3])],
                "matrix": [[float(v) for v in row] for row in self.pose],
            },
            "num_points": self.num_points,
            "num_correspondences": self.num_correspondences,
            "num_inliers": self.num_inliers,
            "inlier_ratio": self.inlier_ratio,
            "confidence": self.confidence,
            "timings": {k: float(self.timings.get(k, 0.0)) for k in TIMING_KEYS},
            "gravity_source": self.gravity_source,
            "status": self.status,
            "mode": self.mode,
            "deskewed": self.deskewed,
            "points_dropped": self.points_dropped,
        }
