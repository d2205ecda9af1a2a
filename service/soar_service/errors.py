"""One error type for the whole service, with its gRPC code and HTTP status side by side."""

from __future__ import annotations

import json
from dataclasses import dataclass

import grpc

# gRPC status name -> HTTP status; one table so both front ends always agree.
HTTP_STATUS: dict[str, int] = {
    "OK": 200,
    "CANCELLED": 499,  # the client went away (nginx's convention)
    "INVALID_ARGUMENT": 400,
    "UNAUTHENTICATED": 401,
    "NOT_FOUND": 404,
    "FAILED_PRECONDITION": 409,
    "PAYLOAD_TOO_LARGE": 413,  # REST only; gRPC refuses big messages itself (RESOURCE_EXHAUSTED)
    "RESOURCE_EXHAUSTED": 429,
    "UNIMPLEMENTED": 501,
    "INTERNAL": 500,
    "UNAVAILABLE": 503,
    "DEADLINE_EXCEEDED": 504,
}


@dataclass
class ServiceError(Exception):
    code: str  # a grpc.StatusCode name
    message: str
    retry_after_ms: int | None = None
    # An HTTP status more precise than the code's (405, 408, 431); REST only.
    status: int | None = None

    def __str__(self) -> str:
        return f"{self.code}: {self.message}"

    @property
    def http_status(self) -> int:
        return self.status if self.status is not None else HTTP_STATUS.get(self.code, 500)

    @property
    def grpc_code(self) -> grpc.StatusCode:
        if self.code == "PAYLOAD_TOO_LARGE":
            return grpc.StatusCode.RESOURCE_EXHAUSTED
        return grpc.StatusCode[self.code]


def invalid(message: str) -> ServiceError:
    return ServiceError("INVALID_ARGUMENT", message)


def failed_precondition(message: str) -> ServiceError:
    """A request the service cannot take as it stands, which the client can put right
    (pin the served version, resend a sensor's intrinsics) and send again."""
    return ServiceError("FAILED_PRECONDITION", message)


def not_found(message: str) -> ServiceError:
    return ServiceError("NOT_FOUND", message)


def unavailable(message: str) -> ServiceError:
    return ServiceError("UNAVAILABLE", message)


def deadline(message: str = "deadline exceeded") -> ServiceError:
    return ServiceError("DEADLINE_EXCEEDED", message)


def exhausted(message: str, retry_after_ms: int) -> ServiceError:
    return ServiceError("RESOURCE_EXHAUSTED", message, retry_after_ms=retry_after_ms)


def error_json(code: str, http_status: int, message: str, request_id: str) -> dict[str, object]:
    """The one REST error body: {"error": {"code", "http_status", "message", "request_id"}}."""
    return {"error": {"code": code, "http_status": http_status, "message": message, "request_id": request_id}}


def error_bytes(err: ServiceError, request_id: str) -> bytes:
    return json.dumps(error_json(err.code, err.http_status, err.message, request_id)).encode()
