"""The REST front end (FastAPI): the routers (maps, localize, admin, health) on one app.

The service's parts live on ``app.state`` and reach the routes as dependencies
(``rest_deps``); every error answers one JSON body (``rest_errors``).
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI, Request
from fastapi.responses import Response

from soar_service.localizer import Localizer
from soar_service.rest_deps import request_id
from soar_service.rest_errors import error_response, install_error_handlers
from soar_service.routers import admin, health, localize, maps, ui

__all__ = ["create_app", "error_response"]


def create_app(localizer: Localizer) -> FastAPI:
    """The REST front end over the service's one Localizer (gRPC shares it)."""
    app = FastAPI(
        title="SOAR localization",
        version="1",
        description="LiDAR relocalization: one scan and a map id in, a 6-DoF pose in that map out.",
    )
    app.state.settings = localizer.settings
    app.state.registry = localizer.registry
    app.state.metrics = localizer.metrics
    app.state.localizer = localizer
    app.state.draining = False  # set on SIGTERM: /readyz answers 503 while the listeners drain
    install_error_handlers(app)

    @app.middleware("http")
    async def _echo_request_id(request: Request, call_next: Any) -> Response:
        rid = request_id(request)
        response = await call_next(request)
        response.headers["X-Request-Id"] = rid
        return response

    for router in (localize.router, maps.router, health.router, admin.router, ui.router):
        app.include_router(router)
    return app
