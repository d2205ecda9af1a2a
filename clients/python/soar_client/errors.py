"""Errors by meaning, mapped from gRPC status codes, so callers never handle raw RpcErrors."""

from __future__ import annotations

import grpc


class SoarError(Exception):
    """Any failure of a SOAR call; ``code`` is the gRPC status code when the server sent one."""

    def __init__(self, message: str, code: grpc.StatusCode | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.code = code


class BadScanError(SoarError):
    """The scan was refused (INVALID_ARGUMENT): empty, NaN, too few or many points, corrupt."""


class UnknownMapError(SoarError):
    """No such map on the server (NOT_FOUND)."""


class OverloadedError(SoarError):
    """The server's queue is full (RESOURCE_EXHAUSTED); retry after ``retry_after`` seconds."""

    def __init__(self, message: str, code: grpc.StatusCode | None = None, retry_after: float | None = None):
        super().__init__(message, code)
        self.retry_after = retry_after


class DeadlineError(SoarError):
    """The call ran past its deadline (DEADLINE_EXCEEDED)."""


class UnavailableError(SoarError):
    """The server or the link is down, or the map cannot load (UNAVAILABLE)."""


class AuthError(SoarError):
    """Missing or wrong token (UNAUTHENTICATED, PERMISSION_DENIED)."""


class PreconditionError(SoarError):
    """The server cannot take the request as it stands, and the caller can put that right
    (FAILED_PRECONDITION): a pinned map version it does not serve, or a ``sensor-range`` scan
    naming a sensor whose intrinsics it does not hold (``unknown_sensor``; resend them)."""

    @property
    def unknown_sensor(self) -> bool:
        from soar_client.codec import is_unknown_sensor

        return is_unknown_sensor(self.message)


_BY_CODE: dict[grpc.StatusCode, type[SoarError]] = {
    grpc.StatusCode.INVALID_ARGUMENT: BadScanError,
    grpc.StatusCode.NOT_FOUND: UnknownMapError,
    grpc.StatusCode.RESOURCE_EXHAUSTED: OverloadedError,
    grpc.StatusCode.DEADLINE_EXCEEDED: DeadlineError,
    grpc.StatusCode.UNAVAILABLE: UnavailableError,
    grpc.StatusCode.UNAUTHENTICATED: AuthError,
    grpc.StatusCode.PERMISSION_DENIED: AuthError,
    grpc.StatusCode.FAILED_PRECONDITION: PreconditionError,
}
_CODE_BY_NUMBER = {c.value[0]: c for c in grpc.StatusCode}


def _retry_after(metadata: object) -> float | None:
    for key, value in metadata or ():  # type: ignore[attr-defined]
        if key == "retry-after-ms":
            try:
                return max(0.0, float(value) / 1000.0)
            except (TypeError, ValueError):
                return None
    return None


def make_error(code: grpc.StatusCode | None, message: str, trailing: object = None) -> SoarError:
    """The SoarError subclass for a status code (SoarError for codes without a meaning here)."""
    cls = _BY_CODE.get(code, SoarError) if code is not None else SoarError
    label = code.name if code is not None else "ERROR"
    text = f"{label}: {message}" if message else label
    if cls is OverloadedError:
        return OverloadedError(text, code, _retry_after(trailing))
    return cls(text, code)


def from_rpc_error(err: grpc.RpcError) -> SoarError:
    """Map a grpc.RpcError (sync or aio) to its SoarError."""
    code = err.code() if hasattr(err, "code") else None
    details = err.details() if hasattr(err, "details") else str(err)
    trailing = err.trailing_metadata() if hasattr(err, "trailing_metadata") else None
    return make_error(code, details or "", trailing)


def from_status_number(number: int, message: str) -> SoarError:
    """Map a stream's per-request Error (a google.rpc.Code number) to its SoarError."""
    return make_error(_CODE_BY_NUMBER.get(int(number), grpc.StatusCode.UNKNOWN), message)
