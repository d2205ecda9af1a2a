"""What the blocking and the asyncio client share: settings, call metadata, the channel."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from soar_client.link import STREAM_RETRIES, Backoff, channel_options, make_credentials


class ClientBase:
    """Validated settings and the gRPC channel; ``Client`` and ``AsyncClient`` add the calls."""

    def _setup(
        self,
        target: str,
        *,
        timeout: float,
        retries: int | None,
        retry_budget_s: float,
        token: str | None,
        tls: bool,
        root_certificates: bytes | None,
        keepalive_time_ms: int,
        keepalive_timeout_ms: int,
        backoff: Backoff | None,
        step: float,
        options: dict[str, object] | None,
        insecure_channel: Callable[..., Any],
        secure_channel: Callable[..., Any],
    ) -> Any:
        """Store the settings and open the channel with the given (sync or aio) factories."""
        if timeout <= 0:
            raise ValueError("timeout must be positive")
        if retries is not None and retries < 0:
            raise ValueError("retries must be >= 0 (or None: as many as retry_budget_s allows)")
        if retry_budget_s < 0:
            raise ValueError("retry_budget_s must be >= 0")
        self.target = target
        self.timeout = float(timeout)
        self.retries = None if retries is None else int(retries)
        self.retry_budget_s = float(retry_budget_s)
        self.backoff = backoff or Backoff()
        self.step = step
        self._metadata: tuple[tuple[str, str], ...] = (("authorization", f"Bearer {token}"),) if token else ()
        opts = channel_options(keepalive_time_ms, keepalive_timeout_ms, options)
        creds = make_credentials(tls, root_certificates)
        if creds is None:
            return insecure_channel(target, options=opts)
        return secure_channel(target, creds, options=opts)

    def _routed(self, map_id: str) -> tuple[tuple[str, str], ...]:
        """Call metadata; ``x-soar-map-id`` lets a load balancer route gRPC by map (deploy/haproxy.cfg)."""
        return (*self._metadata, ("x-soar-map-id", map_id)) if map_id else self._metadata

    @property
    def stream_retries(self) -> int:
        """Consecutive stream reconnects allowed: `retries`, or a fixed default when None."""
        return STREAM_RETRIES if self.retries is None else self.retries
