"""The error statuses the map routes document (one JSON error body for all of them)."""

from __future__ import annotations

from typing import Any

from soar_service.rest_models import ErrorBody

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
