"""Typed REST response bodies (they make the OpenAPI schema and its examples)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class PoseModel(BaseModel):
    translation: list[float] = Field(description="metres, map frame (float64)", examples=[[12.5, -3.2, 41.0]])
    quaternion_wxyz: list[float] = Field(
        description="unit quaternion, w first", examples=[[1.0, 0.0, 0.0, 0.0]]
    )
    matrix: list[list[float]] = Field(description="4x4 sensor -> map transform, row-major")


class TimingsModel(BaseModel):
    decode_ms: float = 0.0
    preprocess_ms: float = 0.0
    inference_ms: float = 0.0
    solver_ms: float = Field(0.0, description="RANSAC and refinement (refine_ms is the latter's share)")
    queue_ms: float = 0.0
    total_ms: float = 0.0
    deskew_ms: float = 0.0
    refine_ms: float = Field(0.0, description="point-to-plane refinement, included in solver_ms")
    prepare_ms: float = Field(0.0, description="the Scan stage (crop, deskew, voxels), in preprocess_ms")


class LocalizeResponseModel(BaseModel):
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "request_id": "3f2a9c0d1b7e4a55",
                    "map_id": "demo",
                    "map_version": "20261214T021500Z",
                    "success": True,
                    "pose": {
                        "translation": [12.5, -3.2, 41.0],
                        "quaternion_wxyz": [0.98, 0.0, 0.0, 0.199],
                        "matrix": [
                            [0.92, -0.39, 0, 12.5],
                            [0.39, 0.92, 0, -3.2],
                            [0, 0, 1, 41.0],
                            [0, 0, 0, 1],
                        ],
                    },
                    "num_points": 24000,
                    "num_correspondences": 1500,
                    "num_inliers": 900,
                    "inlier_ratio": 0.6,
                    "confidence": 0.97,
                    "timings": {
                        "decode_ms": 2.1,
                        "preprocess_ms": 18.0,
                        "inference_ms": 60.0,
                        "solver_ms": 9.0,
                        "queue_ms": 0.1,
                        "total_ms": 90.0,
                        "deskew_ms": 0.0,
                        "refine_ms": 4.0,
                    },
                    "gravity_source": "request",
                    "status": "localized",
                    "mode": "global",
                    "deskewed": False,
                    "points_dropped": 0,
                }
            ]
        }
    )

    request_id: str
    map_id: str
    map_version: str
    success: bool = Field(
        description="true when a pose came back (status localized or uncertain); false when the solver "
        "found no pose it could support (status failed: the pose is the identity, confidence 0). "
        "Act on status, not on success alone: an uncertain pose is below the map's confidence threshold."
    )
    pose: PoseModel
    num_points: int
    num_correspondences: int
    num_inliers: int
    inlier_ratio: float
    confidence: float = Field(description="calibrated probability that the pose is within 5 m and 5 degrees")
    timings: TimingsModel
    gravity_source: Literal["request", "scan", "request_corrected", "none"] = Field(
        description="what levelled the scan: the request's prior, an estimate from the scan, the prior "
        "corrected by the map's vertical, or nothing"
    )
    status: Literal["localized", "uncertain", "failed"] = Field(
        description="what to act on: localized (confidence at or above the map's confidence_threshold), "
        "uncertain (a pose below it: do not fly on it alone), failed (no pose)"
    )
    mode: Literal["global", "tracking"] = Field(
        description="which search gave the pose: tracking (near the request's pose_prior or a stream's "
        "last fix) or global (the whole map, also when tracking near a prior failed)"
    )
    deskewed: bool = Field(False, description="the scan was deskewed with per-point time and the motion")
    points_dropped: int = Field(0, description="returns not used: NaN, infinite or beyond the sensor's range")


class MapInfoModel(BaseModel):
    map_id: str = Field(examples=["demo"])
    version: str = Field(description="served now, or served once it loads", examples=["20261214T021500Z"])
    versions: list[str]
    loaded: bool
    ready: bool
    voxel_size_m: float = Field(description="clients voxel-downsample to this")
    min_range_m: float
    max_range_m: float
    model_config_name: str = Field(alias="model_config", serialization_alias="model_config")
    model_bytes: int
    metrics: dict[str, float]
    min_points: int
    max_points: int
    confidence_threshold: float = Field(0.5, description="confidence at or above which a pose is localized")
    tiles: int = Field(1, description="tiles of a tiled map (1 for a map built in one piece)")
    error: str | None = Field(None, description="why the map could not be loaded, if it could not")

    model_config = ConfigDict(populate_by_name=True, protected_namespaces=())


class MapListModel(BaseModel):
    maps: list[MapInfoModel]


class ReloadResponseModel(BaseModel):
    map: MapInfoModel
    swapped: bool
    message: str


class UnloadResponseModel(BaseModel):
    was_loaded: bool


class ErrorDetail(BaseModel):
    code: str = Field(examples=["INVALID_ARGUMENT"])
    http_status: int = Field(examples=[400])
    message: str = Field(examples=["scan has NaN or infinite coordinates"])
    request_id: str = Field(examples=["3f2a9c0d1b7e4a55"])


class ErrorBody(BaseModel):
    error: ErrorDetail
