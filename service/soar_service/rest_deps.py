"""What the REST routers depend on, as FastAPI dependencies: the service's parts (kept on
``app.state`` by ``create_app``), the request id, and the admin bearer check."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Header, Request

from soar_service.auth import check_bearer
from soar_service.localizer import Localizer, new_request_id
from soar_service.metrics import ServiceMetrics
from soar_service.registry import MapRegistry
from soar_service.settings import Settings


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_registry(request: Request) -> MapRegistry:
    return request.app.state.registry


def get_localizer(request: Request) -> Localizer:
    return request.app.state.localizer


def get_metrics(request: Request) -> ServiceMetrics:
    return request.app.state.metrics


def request_id(request: Request) -> str:
    """The caller's X-Request-Id when it is printable (128 characters at most), else a new one."""
    rid = getattr(request.state, "request_id", None)
    if rid is None:
        given = request.headers.get("x-request-id", "")
        rid = given[:128] if given and given.isprintable() else new_request_id()
        request.state.request_id = rid
    return rid


SettingsDep = Annotated[Settings, Depends(get_settings)]
RegistryDep = Annotated[MapRegistry, Depends(get_registry)]
LocalizerDep = Annotated[Localizer, Depends(get_localizer)]
MetricsDep = Annotated[ServiceMetrics, Depends(get_metrics)]
RequestIdDep = Annotated[str, Depends(request_id)]


def require_admin(
    settings: SettingsDep,
    authorization: Annotated[str | None, Header(description="Bearer <admin token>")] = None,
) -> None:
    """UNAUTHENTICATED (401) unless the call carries the admin token."""
    check_bearer(authorization, settings.admin_token)
