"""How many LocalizeStream calls may be open: in total and per client connection.

An open stream on the asyncio server costs memory (a coroutine and its queue), not a thread,
so the limits are about memory and fairness: one ground station cannot take every slot of a
replica, and a replica refuses the stream past its share at once with RESOURCE_EXHAUSTED
(naming the limit) instead of accepting it and starving the others.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager

from soar_service.errors import ServiceError


class StreamLimits:
    def __init__(self, max_total: int, max_per_connection: int) -> None:
        self.max_total = max_total
        self.max_per_connection = max_per_connection
        self._lock = threading.Lock()
        self._by_peer: dict[str, int] = {}
        self.open_streams = 0
        self.refused = 0

    def _admit(self, peer: str) -> None:
        with self._lock:
            on_peer = self._by_peer.get(peer, 0)
            if self.open_streams >= self.max_total:
                self.refused += 1
                raise ServiceError(
                    "RESOURCE_EXHAUSTED",
                    f"too many open streams on this server: {self.open_streams} of {self.max_total} "
                    "(max_streams); retry on another replica or later",
                    retry_after_ms=1000,
                )
            if on_peer >= self.max_per_connection:
                self.refused += 1
                raise ServiceError(
                    "RESOURCE_EXHAUSTED",
                    f"too many open streams on this connection: {on_peer} of {self.max_per_connection} "
                    "(max_streams_per_connection); open another connection or close idle streams",
                    retry_after_ms=1000,
                )
            self._by_peer[peer] = on_peer + 1
            self.open_streams += 1

    def _release(self, peer: str) -> None:
        with self._lock:
            self.open_streams -= 1
            left = self._by_peer.get(peer, 1) - 1
            if left > 0:
                self._by_peer[peer] = left
            else:
                self._by_peer.pop(peer, None)

    @contextmanager
    def open(self, peer: str) -> Iterator[None]:
        """Hold one stream slot for `peer` (grpc's context.peer(): one per TCP connection)."""
        self._admit(peer)
        try:
            yield
        finally:
            self._release(peer)


class InFlight:
    """Calls being served now (unary localizations, streams, admin calls), so that a stop
    knows when nothing is left to drain."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.calls = 0

    def __enter__(self) -> InFlight:
        with self._lock:
            self.calls += 1
        return self

    def __exit__(self, *exc: object) -> None:
        with self._lock:
            self.calls -= 1
