"""What the REST routers depend on, as FastAPI dependencies: the service's parts (kept on
``app.state`` by ``create_app``), the request id, and the admin bearer check."""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated, Any

from fastapi import Depends, Header, Request

from soar_service.auth import check_bearer
from soar_service.localizer import Localizer, new_request_id
from soar_service.metrics import ServiceMetrics
from soar_service.registry import MapRegistry
from soar_service.settings import Settings


def _state(name: str) -> Callable[[Request], Any]:
    """A dependency on ``app.state.<name>``."""

    def get(request: Request) -> Any:
        return getattr(request.app.state, name)

    return get


def request_id(request: Request) -> str:
    """The caller's X-Request-Id when it is printable (128 characters at most), else a new one."""
    rid = getattr(request.state, "request_id", None)
    if rid is None:
        given = request.headers.get("x-request-id", "")
        rid = given[:128] if given and given.isprintable() else new_request_id()
        request.state.request_id = rid
    return rid


SettingsDep = Annotated[Settings, Depends(_state("settings"))]
RegistryDep = Annotated[MapRegistry, Depends(_state("registry"))]
LocalizerDep = Annotated[Localizer, Depends(_state("localizer"))]
MetricsDep = Annotated[ServiceMetrics, Depends(_state("metrics"))]
RequestIdDep = Annotated[str, Depends(request_id)]


def require_admin(
    settings: SettingsDep,
    authorization: Annotated[str | None, Header(description="Bearer <admin token>")] = None,
) -> None:
    """UNAUTHENTICATED (401) unless the call carries the admin token."""
    check_bearer(authorization, settings.admin_token)
