"""The client's settings: one frozen dataclass shared by ``Client`` and ``AsyncClient``."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from soar_client.link import KEEPALIVE_TIME_MS, KEEPALIVE_TIMEOUT_MS, RETRY_BUDGET_S, Backoff


@dataclass(frozen=True)
class ClientOptions:
    """How a client talks to the server; checked once, when it is made.

    ``Client(target, options)`` takes one; ``Client(target, timeout=3.0)`` makes one from the
    keywords (on top of ``options`` when both are given)."""

    timeout: float = 5.0  # deadline of each call, seconds; a stream's answer timeout
    # None: as many as retry_budget_s allows; for a stream, reconnects without an answer between
    retries: int | None = None
    # total time a unary call retries UNAVAILABLE, and a broken stream reconnects (from the
    # first break after its last answer)
    retry_budget_s: float = RETRY_BUDGET_S
    token: str | None = None  # bearer token sent as `authorization` metadata
    tls: bool = False
    root_certificates: bytes | None = None  # PEM; implies TLS
    keepalive_time_ms: int = KEEPALIVE_TIME_MS
    keepalive_timeout_ms: int = KEEPALIVE_TIMEOUT_MS
    backoff: Backoff = field(default_factory=Backoff)
    step: float = 0.01  # quantization step of the scan encoding, metres
    channel_options: dict[str, object] | None = None  # extra gRPC channel arguments

    def __post_init__(self) -> None:
        if self.timeout <= 0:
            raise ValueError("timeout must be positive")
        if self.retries is not None and self.retries < 0:
            raise ValueError("retries must be >= 0 (or None: as many as retry_budget_s allows)")
        if self.retry_budget_s < 0:
            raise ValueError("retry_budget_s must be >= 0")
        if self.keepalive_time_ms < 10_000:
            raise ValueError("keepalive_time_ms below 10000 breaks the server's ping limit (too_many_pings)")
        if self.step <= 0:
            raise ValueError("step must be positive")

    @classmethod
    def of(cls, options: ClientOptions | None = None, /, **changes: Any) -> ClientOptions:
        """``options`` (or the defaults) with ``changes``; ``options=`` is the old name of
        ``channel_options`` and ``backoff=None`` means the default backoff."""
        if "options" in changes:
            changes["channel_options"] = changes.pop("options")
        if changes.get("backoff", ...) is None:
            changes["backoff"] = Backoff()
        base = options or cls()
        return dataclasses.replace(base, **changes) if changes else base

    @property
    def metadata(self) -> tuple[tuple[str, str], ...]:
        return (("authorization", f"Bearer {self.token}"),) if self.token else ()
