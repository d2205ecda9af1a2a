"""One error type for the whole service, with its gRPC code and HTTP status side by side."""

from __future__ import annotations

from dataclasses import dataclass

import grpc

# gRPC status name -> HTTP status; one table so both front ends always agree.
HTTP_STATUS: dict[str, int] = {
    "OK": 200,
    "INVALID_ARGUMENT": 400,
    "UNAUTHENTICATED": 401,
    "NOT_FOUND": 404,
    "FAILED_PRECONDITION": 409,
    "PAYLOAD_TOO_LARGE": 413,  # REST only; gRPC refuses big messages itself (RESOURCE_EXHAUSTED)
    "RESOURCE_EXHAUSTED": 429,
    "INTERNAL": 500,
    "UNAVAILABLE": 503,
    "DEADLINE_EXCEEDED": 504,
}


@dataclass
class ServiceError(Exception):
    code: str  # a grpc.StatusCode name
    message: str
    retry_after_ms: int | None = None

    def __str__(self) -> str:
        return f"{self.code}: {self.message}"

    @property
    def http_status(self) -> int:
        return HTTP_STATUS.get(self.code, 500)

    @property
    def grpc_code(self) -> grpc.StatusCode:
        if self.code == "PAYLOAD_TOO_LARGE":
            return grpc.StatusCode.RESOURCE_EXHAUSTED
        return grpc.StatusCode[self.code]


def invalid(message: str) -> ServiceError:
    return ServiceError("INVALID_ARGUMENT", message)


def not_found(message: str) -> ServiceError:
    return ServiceError("NOT_FOUND", message)


def unavailable(message: str) -> ServiceError:
    return ServiceError("UNAVAILABLE", message)


def deadline(message: str = "deadline exceeded") -> ServiceError:
    return ServiceError("DEADLINE_EXCEEDED", message)


def exhausted(message: str, retry_after_ms: int) -> ServiceError:
    return ServiceError("RESOURCE_EXHAUSTED", message, retry_after_ms=retry_after_ms)
