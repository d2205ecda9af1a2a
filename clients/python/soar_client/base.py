"""What the blocking and the asyncio client share: settings, call metadata, the channel."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from soar_client.core import StreamCore
from soar_client.link import channel_options, make_credentials
from soar_client.options import ClientOptions
from soar_client.prepare import Prepared, prepare_query
from soar_client.results import MapInfo


class ClientBase:
    """One ``ClientOptions`` and the gRPC channel; ``Client`` and ``AsyncClient`` add the calls."""

    options: ClientOptions
    target: str

    def _setup(
        self,
        target: str,
        options: ClientOptions | None,
        overrides: dict[str, Any],
        *,
        insecure_channel: Callable[..., Any],
        secure_channel: Callable[..., Any],
    ) -> Any:
        """Settle the options and open the channel with the given (sync or aio) factories."""
        self.target = target
        self.options = opts = ClientOptions.of(options, **overrides)
        args = channel_options(opts.keepalive_time_ms, opts.keepalive_timeout_ms, opts.channel_options)
        creds = make_credentials(opts.tls, opts.root_certificates)
        if creds is None:
            return insecure_channel(target, options=args)
        return secure_channel(target, creds, options=args)

    def _deadline(self, timeout: float | None) -> float:
        return self.options.timeout if timeout is None else float(timeout)

    def _prepare(
        self,
        points: np.ndarray,
        info: MapInfo | None,
        encoding: str | None,
        bandwidth_kbps: float | None,
        prepare: bool,
    ) -> Prepared:
        """One scan cropped, reduced and encoded for ``info``'s map with this client's step."""
        return prepare_query(
            points,
            info,
            encoding=encoding,
            bandwidth_kbps=bandwidth_kbps,
            prepare=prepare,
            step=self.options.step,
        )

    def _routed(self, map_id: str) -> tuple[tuple[str, str], ...]:
        """Call metadata; ``x-soar-map-id`` lets a load balancer route gRPC by map (deploy/haproxy.cfg)."""
        metadata = self.options.metadata
        return (*metadata, ("x-soar-map-id", map_id)) if map_id else metadata

    def _stream_core(self, window: int, timeout: float | None) -> StreamCore:
        """The books of one resumable stream: ``timeout`` is how long a scan waits for its answer."""
        return StreamCore(
            window=window,
            answer_timeout=self._deadline(timeout),
            retries=self.options.stream_retries,
            backoff=self.options.backoff,
        )
