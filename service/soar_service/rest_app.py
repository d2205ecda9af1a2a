"""The REST front end (FastAPI): localize, map listing, health, readiness, metrics, admin.

One error body everywhere: {"error": {"code", "http_status", "message", "request_id"}}.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from typing import Annotated, Any

from fastapi import FastAPI, Header, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST
from starlette.exceptions import HTTPException as StarletteHTTPException

from soar_service.auth import check_bearer
from soar_service.errors import ServiceError, error_json, invalid
from soar_service.executor import AdmissionExecutor
from soar_service.localizer import Localizer, new_request_id
from soar_service.metrics import ServiceMetrics
from soar_service.registry import MapRegistry, check_map_id
from soar_service.rest_models import (
    ErrorBody,
    LocalizeResponseModel,
    MapInfoModel,
    MapListModel,
    ReloadResponseModel,
    UnloadResponseModel,
)
from soar_service.rest_scans import SCAN_CONTENT_TYPE, read_body, scan_from_request
from soar_service.settings import Settings

log = logging.getLogger("soar_service.rest")

ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    status: {"model": ErrorBody, "description": desc}
    for status, desc in {
        400: "bad scan or map id (INVALID_ARGUMENT)",
        404: "unknown map (NOT_FOUND)",
        413: "body over the size limit",
        429: "server busy (RESOURCE_EXHAUSTED); see Retry-After",
        503: "the map cannot be loaded (UNAVAILABLE)",
        504: "deadline exceeded (DEADLINE_EXCEEDED)",
    }.items()
}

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
                    },
                },
                "example": {
                    "points": [[1.0, 2.0, 0.5], [3.5, -1.0, 0.2], [10.0, 4.0, -2.0]],
                    "gravity": {"down": [0.0, 0.0, -1.0], "sigma_deg": 1.0},
                },
            },
        },
    }
}


# HTTP status of a routing error -> the code in the error body (its http_status stays exact).
HTTP_CODES = {
    401: "UNAUTHENTICATED",
    404: "NOT_FOUND",
    405: "UNIMPLEMENTED",
    413: "PAYLOAD_TOO_LARGE",
}

# Module level: FastAPI resolves the string annotations of the endpoints here.
Auth = Annotated[str | None, Header(description="Bearer <admin token>")]


def _request_id(request: Request) -> str:
    rid = getattr(request.state, "request_id", None)
    if rid is None:
        given = request.headers.get("x-request-id", "")
        rid = given[:128] if given and given.isprintable() else new_request_id()
        request.state.request_id = rid
    return rid


def error_response(request: Request, err: ServiceError) -> JSONResponse:
    rid = _request_id(request)
    body = error_json(err.code, err.http_status, err.message, rid)
    headers = {"X-Request-Id": rid}
    if err.retry_after_ms is not None:
        headers["Retry-After"] = str(max(1, math.ceil(err.retry_after_ms / 1000)))  # HTTP wants seconds
        headers["Retry-After-Ms"] = str(err.retry_after_ms)
    return JSONResponse(body, status_code=err.http_status, headers=headers)


def create_app(
    settings: Settings,
    registry: MapRegistry,
    executor: AdmissionExecutor,
    metrics: ServiceMetrics | None = None,
) -> FastAPI:
    metrics = metrics or ServiceMetrics(registry)
    localizer = Localizer(settings, registry, executor)
    app = FastAPI(
        title="SOAR localization",
        version="1",
        description="LiDAR relocalization: one scan and a map id in, a 6-DoF pose in that map out.",
    )
    app.state.draining = False
    app.state.metrics = metrics

    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, err: ServiceError) -> JSONResponse:
        return error_response(request, err)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, err: RequestValidationError) -> JSONResponse:
        parts = [f"{'.'.join(str(p) for p in e.get('loc', ()))}: {e.get('msg')}" for e in err.errors()]
        return error_response(request, invalid("; ".join(parts) or "invalid request"))

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, err: StarletteHTTPException) -> JSONResponse:
        code = HTTP_CODES.get(err.status_code, "INTERNAL" if err.status_code >= 500 else "INVALID_ARGUMENT")
        resp = error_response(request, ServiceError(code, str(err.detail), status=err.status_code))
        for name, value in (err.headers or {}).items():  # e.g. Allow on a 405
            resp.headers[name] = value
        return resp

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, err: Exception) -> JSONResponse:
        # The catch-all: a bug answers the same JSON body as every other error, never text.
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return error_response(request, ServiceError("INTERNAL", f"internal error: {type(err).__name__}"))

    @app.middleware("http")
    async def _echo_request_id(request: Request, call_next: Any) -> Response:
        rid = _request_id(request)
        response = await call_next(request)
        response.headers["X-Request-Id"] = rid
        return response

    @app.post(
        "/v1/maps/{map_id}/localize",
        response_model=LocalizeResponseModel,
        responses=ERROR_RESPONSES,
        openapi_extra=LOCALIZE_BODY,
        summary="Localize one scan in a map",
    )
    async def localize(
        request: Request,
        map_id: str,
        format: Annotated[
            str | None, Query(description="bin | pcd | ply | npy for octet-stream bodies")
        ] = None,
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
        x_request_timeout_ms: Annotated[int | None, Header(description="deadline in milliseconds")] = None,
    ) -> JSONResponse:
        t0 = time.monotonic()
        rid = _request_id(request)
        code, outcome = "OK", None
        try:
            if x_request_timeout_ms is not None and x_request_timeout_ms <= 0:
                raise invalid("X-Request-Timeout-Ms must be a positive number of milliseconds")
            remaining = x_request_timeout_ms / 1000.0 if x_request_timeout_ms is not None else None
            deadline_at = localizer.deadline_at(remaining)
            check_map_id(map_id)
            registry.require(map_id)
            body = await read_body(request, settings.max_message_bytes)
            t_dec = time.monotonic()
            # gravity, gravity_sigma_deg and x_gravity are read there, beside the body's own.
            points, prior = await scan_from_request(request, body, localizer, format)
            decode_ms = 1000.0 * (time.monotonic() - t_dec)
            fut = localizer.submit(
                map_id,
                points,
                request_id=rid,
                deadline_at=deadline_at,
                version=version,
                decode_ms=decode_ms,
                received_at=t0,
                gravity=prior,
            )
            wrapped = asyncio.wrap_future(fut)
            # asyncio.wait never cancels what it waits on; the job stops by its own deadline.
            done, _ = await asyncio.wait({wrapped}, timeout=max(0.0, deadline_at - time.monotonic()))
            if not done:
                fut.cancel()
                raise ServiceError("DEADLINE_EXCEEDED", "deadline exceeded")
            try:
                outcome = wrapped.result()
            except ServiceError:
                raise
            except Exception as exc:
                log.exception("localization failed")
                raise ServiceError("INTERNAL", f"internal error: {type(exc).__name__}") from exc
            return JSONResponse(outcome.to_json())
        except ServiceError as err:
            code = err.code
            return error_response(request, err)
        finally:
            metrics.observe("rest", map_id, code, outcome)
            log.info(
                "localize %s %s",
                map_id,
                code,
                extra={
                    "request_id": rid,
                    "map_id": map_id,
                    "code": code,
                    "transport": "rest",
                    "latency_ms": round(1000.0 * (time.monotonic() - t0), 2),
                },
            )

    @app.get("/v1/maps", response_model=MapListModel, summary="Every map in the store, loaded or not")
    async def list_maps() -> dict[str, Any]:
        def collect() -> list[dict[str, Any]]:
            out = []
            for map_id in registry.map_ids():
                try:
                    out.append(registry.info(map_id))
                except ServiceError:
                    continue
            return out

        return {"maps": await asyncio.to_thread(collect)}

    @app.get(
        "/v1/maps/{map_id}",
        response_model=MapInfoModel,
        responses=ERROR_RESPONSES,
        summary="One map: what a client needs to prepare scans",
    )
    async def get_map(map_id: str) -> dict[str, Any]:
        return await asyncio.to_thread(registry.info, map_id)

    @app.get("/healthz", summary="Liveness")
    async def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @app.get("/readyz", summary="Readiness: preloaded maps loaded and warmed")
    async def readyz() -> JSONResponse:
        ready = registry.ready and not app.state.draining
        body = {
            "status": "ready" if ready else ("draining" if app.state.draining else "loading"),
            "loaded_maps": registry.loaded_ids(),
        }
        return JSONResponse(body, status_code=200 if ready else 503)

    @app.get("/metrics", summary="Prometheus metrics")
    async def prometheus() -> Response:
        return Response(metrics.render(), media_type=CONTENT_TYPE_LATEST)

    @app.post(
        "/v1/admin/maps/{map_id}/load",
        response_model=MapInfoModel,
        responses=ERROR_RESPONSES,
        summary="Load (and optionally pin) a map version",
    )
    async def admin_load(
        map_id: str, authorization: Auth = None, version: str | None = None
    ) -> dict[str, Any]:
        check_bearer(authorization, settings.admin_token)
        return await asyncio.to_thread(registry.load, map_id, version)

    @app.post(
        "/v1/admin/maps/{map_id}/unload",
        response_model=UnloadResponseModel,
        responses=ERROR_RESPONSES,
        summary="Drop a map from memory",
    )
    async def admin_unload(map_id: str, authorization: Auth = None) -> dict[str, Any]:
        check_bearer(authorization, settings.admin_token)
        return {"was_loaded": await asyncio.to_thread(registry.unload, map_id)}

    @app.post(
        "/v1/admin/maps/{map_id}/reload",
        response_model=ReloadResponseModel,
        responses=ERROR_RESPONSES,
        summary="Swap to the newest valid version",
    )
    async def admin_reload(map_id: str, authorization: Auth = None) -> dict[str, Any]:
        check_bearer(authorization, settings.admin_token)
        info, swapped, message = await asyncio.to_thread(registry.reload, map_id)
        return {"map": info, "swapped": swapped, "message": message}

    return app
