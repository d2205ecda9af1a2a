"""Bearer-token check for admin calls (gRPC metadata `authorization` or the HTTP header)."""

from __future__ import annotations

import hmac

from soar_service.errors import ServiceError


def check_bearer(header: str | None, token: str) -> None:
    """UNAUTHENTICATED unless `header` is `Bearer <token>`; no configured token refuses all."""
    if not token:
        raise ServiceError("UNAUTHENTICATED", "admin calls are disabled: no admin token is configured")
    scheme, _, given = (header or "").partition(" ")
    if scheme.lower() != "bearer" or not given:
        raise ServiceError("UNAUTHENTICATED", "admin calls need an 'authorization: Bearer <token>' header")
    if not hmac.compare_digest(given.strip().encode(), token.encode()):
        raise ServiceError("UNAUTHENTICATED", "invalid admin token")
