"""One error body for every REST failure: {"error": {"code", "http_status", "message", "request_id"}}."""

from __future__ import annotations

import logging
import math

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from soar_service.errors import ServiceError, error_json, invalid
from soar_service.rest_deps import request_id

log = logging.getLogger("soar_service.rest")

# HTTP status of a routing error -> the code in the error body (its http_status stays exact).
HTTP_CODES = {
    401: "UNAUTHENTICATED",
    404: "NOT_FOUND",
    405: "UNIMPLEMENTED",
    413: "PAYLOAD_TOO_LARGE",
}


def error_response(request: Request, err: ServiceError) -> JSONResponse:
    rid = request_id(request)
    body = error_json(err.code, err.http_status, err.message, rid)
    headers = {"X-Request-Id": rid}
    if err.retry_after_ms is not None:
        headers["Retry-After"] = str(max(1, math.ceil(err.retry_after_ms / 1000)))  # HTTP wants seconds
        headers["Retry-After-Ms"] = str(err.retry_after_ms)
    return JSONResponse(body, status_code=err.http_status, headers=headers)


async def _service_error(request: Request, err: Exception) -> JSONResponse:
    assert isinstance(err, ServiceError)
    return error_response(request, err)


async def _validation_error(request: Request, err: Exception) -> JSONResponse:
    assert isinstance(err, RequestValidationError)
    parts = [f"{'.'.join(str(p) for p in e.get('loc', ()))}: {e.get('msg')}" for e in err.errors()]
    return error_response(request, invalid("; ".join(parts) or "invalid request"))


async def _http_error(request: Request, err: Exception) -> JSONResponse:
    assert isinstance(err, StarletteHTTPException)
    code = HTTP_CODES.get(err.status_code, "INTERNAL" if err.status_code >= 500 else "INVALID_ARGUMENT")
    resp = error_response(request, ServiceError(code, str(err.detail), status=err.status_code))
    for name, value in (err.headers or {}).items():  # e.g. Allow on a 405
        resp.headers[name] = value
    return resp


async def _unexpected(request: Request, err: Exception) -> JSONResponse:
    # The catch-all: a bug answers the same JSON body as every other error, never text.
    log.exception("unhandled error on %s %s", request.method, request.url.path)
    return error_response(request, ServiceError("INTERNAL", f"internal error: {type(err).__name__}"))


def install_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(ServiceError, _service_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(Exception, _unexpected)
