"""Liveness, readiness (preloaded maps warm, not draining) and Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST

from soar_service.rest_deps import MetricsDep, RegistryDep

router = APIRouter(tags=["health"])


@router.get("/healthz", summary="Liveness")
async def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get("/readyz", summary="Readiness: preloaded maps loaded and warmed")
async def readyz(request: Request, registry: RegistryDep) -> JSONResponse:
    draining = request.app.state.draining
    ready = registry.ready and not draining
    body: dict[str, object] = {
        "status": "ready" if ready else ("draining" if draining else "loading"),
        "loaded_maps": registry.loaded_ids(),
    }
    if registry.preload_failures:  # ready without them; they answer UNAVAILABLE until fixed
        body["failed_maps"] = dict(registry.preload_failures)
    return JSONResponse(body, status_code=200 if ready else 503)


@router.get("/metrics", summary="Prometheus metrics")
async def prometheus(metrics: MetricsDep) -> Response:
    return Response(metrics.render(), media_type=CONTENT_TYPE_LATEST)
