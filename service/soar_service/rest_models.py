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
    solver_ms: float = 0.0
    queue_ms: float = 0.0
    total_ms: float = 0.0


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
                    },
                    "gravity_source": "request",
                }
            ]
        }
    )

    request_id: str
    map_id: str
    map_version: str
    success: bool = Field(description="false when no pose is supported; the pose is then the identity")
    pose: PoseModel
    num_points: int
    num_correspondences: int
    num_inliers: int
    inlier_ratio: float
    confidence: float = Field(description="calibrated probability that the pose is within 5 m and 5 degrees")
    timings: TimingsModel
    gravity_source: Literal["request", "scan", "none", "request_corrected"] = Field(
        description="what levelled the scan: the request's prior, an estimate from the scan, nothing, "
        "or the map's vertical where the request's prior disagreed with it (request_corrected)"
    )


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
