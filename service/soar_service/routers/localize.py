"""POST /v1/maps/{map_id}/localize: one scan in (any upload form of rest_scans), a pose out."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Header, Query, Request
from fastapi.responses import JSONResponse

from soar_service.errors import invalid
from soar_service.localizer import Call
from soar_service.rest_deps import LocalizerDep, RequestIdDep, SettingsDep
from soar_service.rest_models import ErrorBody, LocalizeResponseModel
from soar_service.rest_scans import SCAN_CONTENT_TYPE, read_scan
from soar_service.routers.responses import ERROR_RESPONSES

router = APIRouter(prefix="/v1/maps", tags=["localize"])

LOCALIZE_BODY = {
    "requestBody": {
        "required": True,
        "description": "One scan, sensor frame, metres.",
        "content": {
            SCAN_CONTENT_TYPE: {"schema": {"type": "string", "format": "binary"}},
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
            "application/x-kitti-bin": {"schema": {"type": "string", "format": "binary"}},
            "application/x-pcd": {"schema": {"type": "string", "format": "binary"}},
            "application/x-ply": {"schema": {"type": "string", "format": "binary"}},
            "application/x-npy": {"schema": {"type": "string", "format": "binary"}},
            "multipart/form-data": {
                "schema": {"type": "object", "properties": {"scan": {"type": "string", "format": "binary"}}}
            },
            "application/json": {
                "schema": {
                    "type": "object",
                    "properties": {
                        "points": {"type": "array"},
                        "gravity": {
                            "type": "object",
                            "properties": {"down": {"type": "array"}, "sigma_deg": {"type": "number"}},
                        },
                        "pose_prior": {
                            "type": "object",
                            "description": "rough sensor position in the map frame; asks for tracking",
                            "properties": {
                                "position": {"type": "array"},
                                "sigma_m": {"type": "number", "exclusiveMinimum": 0},
                                "yaw_deg": {"type": "number"},
                                "yaw_sigma_deg": {"type": "number"},
                            },
                            "required": ["position", "sigma_m"],
                        },
                        "motion": {
                            "type": "object",
                            "description": "sweep motion (sensor frame): rad/s and m/s, for deskewing",
                            "properties": {"angular": {"type": "array"}, "velocity": {"type": "array"}},
                        },
                    },
                },
                "example": {
                    "points": [[1.0, 2.0, 0.5], [3.5, -1.0, 0.2], [10.0, 4.0, -2.0]],
                    "gravity": {"down": [0.0, 0.0, -1.0], "sigma_deg": 1.0},
                    "pose_prior": {"position": [12.0, -3.0, 40.0], "sigma_m": 20.0},
                },
            },
        },
    }
}


LOCALIZE_RESPONSES: dict[int | str, dict[str, Any]] = {
    **ERROR_RESPONSES,
    409: {
        "model": ErrorBody,
        "description": "FAILED_PRECONDITION: a pinned version that is not served, or a sensor-range "
        "scan naming a sensor id whose intrinsics the server lacks (resend them)",
    },
}


@dataclass(frozen=True)
class LocalizeParams:
    """What the route itself reads of its query parameters and headers."""

    format: str | None
    version: str | None
    remaining_s: float | None  # X-Request-Timeout-Ms; None: the service's default deadline


def localize_params(
    format: Annotated[str | None, Query(description="bin | pcd | ply | npy for octet-stream bodies")] = None,
    version: Annotated[str | None, Query(description="require this map version")] = None,
    gravity: Annotated[
        str | None,
        Query(description="gravity prior for binary bodies: down vector x,y,z in the sensor frame"),
    ] = None,
    gravity_sigma_deg: Annotated[
        float | None, Query(description="1-sigma of the gravity prior, degrees (default 1)")
    ] = None,
    x_gravity: Annotated[
        str | None, Header(description="gravity prior as a header: x,y,z or x,y,z;sigma_deg")
    ] = None,
    pose_prior: Annotated[
        str | None,
        Query(description="pose prior for binary bodies: sensor position x,y,z in the map frame"),
    ] = None,
    pose_sigma_m: Annotated[
        float | None, Query(description="1-sigma of the pose prior, metres (> 0)")
    ] = None,
    pose_yaw_deg: Annotated[float | None, Query(description="heading prior, degrees (optional)")] = None,
    pose_yaw_sigma_deg: Annotated[
        float | None, Query(description="1-sigma of the heading prior, degrees (default 10)")
    ] = None,
    x_pose_prior: Annotated[
        str | None, Header(description="pose prior as a header: x,y,z;sigma_m[;yaw_deg[;yaw_sigma_deg]]")
    ] = None,
    x_sweep_motion: Annotated[
        str | None, Header(description="sweep motion: wx,wy,wz;vx,vy,vz (rad/s; m/s, sensor frame)")
    ] = None,
    x_request_timeout_ms: Annotated[int | None, Header(description="deadline in milliseconds")] = None,
) -> LocalizeParams:
    """The route's query parameters and headers, declared in one place so that OpenAPI
    documents them and FastAPI checks their types (a bad one is answered before the map is
    looked at). The priors among them are read where the body's own are
    (``rest_scans.read_scan``), so a prior given twice is refused."""
    if x_request_timeout_ms is not None and x_request_timeout_ms <= 0:
        raise invalid("X-Request-Timeout-Ms must be a positive number of milliseconds")
    remaining_s = None if x_request_timeout_ms is None else x_request_timeout_ms / 1000.0
    return LocalizeParams(format, version, remaining_s)


@router.post(
    "/{map_id}/localize",
    response_model=LocalizeResponseModel,
    responses=LOCALIZE_RESPONSES,
    openapi_extra=LOCALIZE_BODY,
    summary="Localize one scan in a map",
)
async def localize(
    request: Request,
    map_id: str,
    settings: SettingsDep,
    localizer: LocalizerDep,
    rid: RequestIdDep,
    params: Annotated[LocalizeParams, Depends(localize_params)],
) -> JSONResponse:
    # The body is read once the map is known, so a bad map costs no upload; a ServiceError is
    # answered by the app's one handler (rest_errors), as every route's.
    call = Call("rest", map_id, rid, params.version, params.remaining_s)
    read = lambda: read_scan(request, localizer, params.format, settings.max_message_bytes)  # noqa: E731
    return JSONResponse((await localizer.localize(call, read)).to_json())
