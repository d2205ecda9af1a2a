"""Typed results: what a drone's code reads, with no protobuf in sight.

``LocalizeResult`` is the one answer type on both sides of the wire: the service builds it
from the map's answer and writes it with ``to_proto`` (gRPC) or ``to_json`` (REST); the client
reads it back with ``result_from_proto``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from soar_client.errors import SoarError
from soar_client.proto import localization_pb2 as pb


@dataclass(frozen=True)
class Timings:
    """Server-side milliseconds per stage."""

    decode_ms: float = 0.0
    preprocess_ms: float = 0.0
    inference_ms: float = 0.0
    solver_ms: float = 0.0
    queue_ms: float = 0.0
    total_ms: float = 0.0
    deskew_ms: float = 0.0
    refine_ms: float = 0.0  # included in solver_ms
    prepare_ms: float = 0.0  # the Scan stage (crop, deskew, voxels), included in preprocess_ms

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class LocalizeResult:
    """One scan's answer. ``pose`` is 4x4 float64 sensor -> map; quaternion is (w, x, y, z)."""

    request_id: str
    map_id: str
    map_version: str
    success: bool
    pose: np.ndarray
    translation: np.ndarray
    quaternion: np.ndarray
    num_points: int
    num_correspondences: int
    num_inliers: int
    inlier_ratio: float
    confidence: float
    timings: Timings
    bytes_sent: int = 0
    encoding: str = ""
    latency_ms: float = 0.0
    # What levelled the scan: "request" (the prior sent), "scan" (estimated from the points),
    # "none" (not levelled); "" from a server that does not say.
    gravity_source: str = ""
    # What to act on: "localized" (confidence at or above the map's threshold), "uncertain"
    # (a pose below it: do not fly on it alone), "failed" (no pose); "" from an older server.
    status: str = ""
    # Which search gave the pose: "global" or "tracking" (near a pose prior); "" from an older server.
    mode: str = ""
    deskewed: bool = False
    points_dropped: int = 0  # returns the map did not use (NaN, inf, beyond the sensor's range)

    @property
    def localized(self) -> bool:
        """True only for a pose the map's threshold accepts (an older server: ``success``)."""
        return self.status == "localized" if self.status else self.success

    def to_proto(self) -> pb.LocalizeResult:
        t, q = self.translation.tolist(), self.quaternion.tolist()
        msg = pb.LocalizeResult(
            **{name: getattr(self, name) for name in _WIRE_FIELDS},
            pose=pb.Pose(tx=t[0], ty=t[1], tz=t[2], qw=q[0], qx=q[1], qy=q[2], qz=q[3]),
            timings=pb.Timings(**self.timings.as_dict()),
            gravity_source=_to_proto(GRAVITY_SOURCES, self.gravity_source),
            status=_to_proto(STATUSES, self.status),
            mode=_to_proto(MODES, self.mode),
        )
        msg.pose.matrix.extend(self.pose.reshape(-1).tolist())
        return msg

    def to_json(self) -> dict:
        """The REST answer's body."""
        body = self.to_dict()
        for key in ("translation", "quaternion_wxyz", "pose", "bytes_sent", "encoding", "latency_ms"):
            del body[key]
        pose = {"translation": self.translation.tolist(), "quaternion_wxyz": self.quaternion.tolist()}
        return {**body, "pose": {**pose, "matrix": self.pose.tolist()}}

    def to_dict(self) -> dict:
        return {
            "request_id": self.request_id,
            "map_id": self.map_id,
            "map_version": self.map_version,
            "success": self.success,
            "translation": self.translation.tolist(),
            "quaternion_wxyz": self.quaternion.tolist(),
            "pose": self.pose.tolist(),
            "num_points": self.num_points,
            "num_correspondences": self.num_correspondences,
            "num_inliers": self.num_inliers,
            "inlier_ratio": self.inlier_ratio,
            "confidence": self.confidence,
            "timings": self.timings.as_dict(),
            "bytes_sent": self.bytes_sent,
            "encoding": self.encoding,
            "latency_ms": self.latency_ms,
            "gravity_source": self.gravity_source,
            "status": self.status,
            "mode": self.mode,
            "deskewed": self.deskewed,
            "points_dropped": self.points_dropped,
        }


@dataclass(frozen=True)
class StreamItem:
    """One answer on a stream: a result, or the error of that scan alone."""

    request_id: str
    result: LocalizeResult | None = None
    error: SoarError | None = None
    bytes_sent: int = 0
    latency_ms: float = 0.0

    @property
    def ok(self) -> bool:
        return self.result is not None


@dataclass(frozen=True)
class MapInfo:
    """What the server says about one map: enough to prepare scans for it."""

    map_id: str
    version: str
    versions: tuple[str, ...]
    loaded: bool
    ready: bool
    voxel_size_m: float
    min_range_m: float
    max_range_m: float
    model_config: str
    model_bytes: int
    metrics: dict[str, float] = field(default_factory=dict)
    min_points: int = 0
    max_points: int = 0
    confidence_threshold: float = 0.0  # at or above: "localized"; 0 from an older server
    tiles: int = 1


def quaternion_to_matrix(w: float, x: float, y: float, z: float) -> np.ndarray:
    q = np.array([w, x, y, z], dtype=np.float64)
    n = np.linalg.norm(q)
    if n == 0.0:
        return np.eye(3)
    w, x, y, z = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


GRAVITY_SOURCES = {
    pb.GRAVITY_SOURCE_REQUEST: "request",
    pb.GRAVITY_SOURCE_SCAN: "scan",
    pb.GRAVITY_SOURCE_NONE: "none",
    pb.GRAVITY_SOURCE_REQUEST_CORRECTED: "request_corrected",
}
STATUSES = {
    pb.LOCALIZATION_STATUS_LOCALIZED: "localized",
    pb.LOCALIZATION_STATUS_UNCERTAIN: "uncertain",
    pb.LOCALIZATION_STATUS_FAILED: "failed",
}
MODES = {pb.LOCALIZATION_MODE_GLOBAL: "global", pb.LOCALIZATION_MODE_TRACKING: "tracking"}
# The fields a LocalizeResult and its message share as they are, by the same names.
_WIRE_FIELDS = ("request_id", "map_id", "map_version", "success", "num_points", "num_correspondences",
                "num_inliers", "inlier_ratio", "confidence", "deskewed", "points_dropped")  # fmt: skip


def _to_proto(names: Mapping[Any, str], name: str) -> Any:
    """A name of GRAVITY_SOURCES / STATUSES / MODES -> its enum value (0, UNSPECIFIED, if unknown)."""
    return next((value for value, known in names.items() if known == name), 0)


def result_from_proto(
    msg: pb.LocalizeResult, *, bytes_sent: int = 0, encoding: str = "", latency_ms: float = 0.0
) -> LocalizeResult:
    p = msg.pose
    t = np.array([p.tx, p.ty, p.tz], dtype=np.float64)
    q = np.array([p.qw, p.qx, p.qy, p.qz], dtype=np.float64)
    if len(p.matrix) == 16:
        pose = np.array(p.matrix, dtype=np.float64).reshape(4, 4)
    else:
        pose = np.eye(4)
        pose[:3, :3] = quaternion_to_matrix(*q)
        pose[:3, 3] = t
    tm = msg.timings
    return LocalizeResult(
        **{name: getattr(msg, name) for name in _WIRE_FIELDS},
        pose=pose,
        translation=t,
        quaternion=q,
        timings=Timings(**{name: getattr(tm, name) for name in Timings.__dataclass_fields__}),
        bytes_sent=bytes_sent,
        encoding=encoding,
        latency_ms=latency_ms,
        gravity_source=GRAVITY_SOURCES.get(msg.gravity_source, ""),
        status=STATUSES.get(msg.status, ""),
        mode=MODES.get(msg.mode, ""),
    )


def map_from_proto(msg: pb.MapInfo) -> MapInfo:
    same: dict[str, Any] = {name: getattr(msg, name) for name in MapInfo.__dataclass_fields__}
    same.update(versions=tuple(msg.versions), metrics=dict(msg.metrics), tiles=max(1, msg.tiles))
    return MapInfo(**same)
