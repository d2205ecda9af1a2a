"""Surviving the link: channel options that match the server's limits, and retry backoff."""

from __future__ import annotations

import random
from dataclasses import dataclass

import grpc

# The server allows a ping every >= 10 s without calls (min_ping_interval_without_data_ms =
# 10000, permit_without_calls = 1). Pinging every 20 s stays well clear of that limit, so the
# server never answers GOAWAY too_many_pings, and a dead link is noticed within 30 s.
KEEPALIVE_TIME_MS = 20_000
KEEPALIVE_TIMEOUT_MS = 10_000
# After a drop, try to reconnect quickly and never wait more than a few seconds between
# tries: the drone wants its answers as soon as the link is back.
INITIAL_RECONNECT_BACKOFF_MS = 100
MAX_RECONNECT_BACKOFF_MS = 2_000
MAX_MESSAGE_BYTES = 32 * 1024 * 1024
# Total time a unary call keeps retrying UNAVAILABLE, and a broken stream reconnecting: a
# replica restart takes a few seconds to answer again (about 4.4 s seen), so 10 s rides one
# out with room for a slow one.
RETRY_BUDGET_S = 10.0


def channel_options(
    keepalive_time_ms: int = KEEPALIVE_TIME_MS,
    keepalive_timeout_ms: int = KEEPALIVE_TIMEOUT_MS,
    extra: dict[str, object] | None = None,
) -> list[tuple[str, object]]:
    if keepalive_time_ms < 10_000:
        raise ValueError("keepalive_time_ms below 10000 breaks the server's ping limit (too_many_pings)")
    opts: dict[str, object] = {
        "grpc.keepalive_time_ms": keepalive_time_ms,
        "grpc.keepalive_timeout_ms": keepalive_timeout_ms,
        "grpc.keepalive_permit_without_calls": 1,
        # Pings without data are paced by keepalive_time_ms alone, never faster.
        "grpc.http2.max_pings_without_data": 0,
        "grpc.initial_reconnect_backoff_ms": INITIAL_RECONNECT_BACKOFF_MS,
        "grpc.min_reconnect_backoff_ms": INITIAL_RECONNECT_BACKOFF_MS,
        "grpc.max_reconnect_backoff_ms": MAX_RECONNECT_BACKOFF_MS,
        "grpc.max_send_message_length": MAX_MESSAGE_BYTES,
        "grpc.max_receive_message_length": MAX_MESSAGE_BYTES,
        # Our own retries (UNAVAILABLE only, with jitter) replace gRPC's transparent ones.
        "grpc.enable_retries": 0,
    }
    opts.update(extra or {})
    return list(opts.items())


def make_credentials(tls: bool, root_certificates: bytes | None) -> grpc.ChannelCredentials | None:
    if not tls and root_certificates is None:
        return None
    return grpc.ssl_channel_credentials(root_certificates=root_certificates)


@dataclass(frozen=True)
class Backoff:
    """Exponential backoff with full jitter: try k waits uniform(0, min(cap, base * 2**k))."""

    base_s: float = 0.1
    cap_s: float = 5.0

    def delay(self, attempt: int, rng: random.Random | None = None) -> float:
        hi = min(self.cap_s, self.base_s * (2.0**attempt))
        return (rng or random).uniform(0.0, hi)


def is_retryable(code: grpc.StatusCode | None) -> bool:
    """Only UNAVAILABLE: the request did not reach a server able to answer it, and
    localization is idempotent, so sending it again is safe."""
    return code == grpc.StatusCode.UNAVAILABLE


# What grpc-core reports when the transport under a stream breaks, though no server answered
# anything: a reset connection or an RST_STREAM (INTERNAL by the HTTP/2 mapping), or a router
# ending the stream without a status when its replica's connection dropped (UNKNOWN).
TRANSPORT_RESETS = ("Internal error from Core", "RST_STREAM", "Stream removed")


# grpc's details of a call this process cancelled itself: cancel(), or the caller closing
# the channel. (grpc.aio's read() raises asyncio.CancelledError for those: aio._read.)
LOCAL_CANCELS = ("Locally cancelled by application!", "Channel closed!")


def _code_details(error: grpc.RpcError) -> tuple[grpc.StatusCode | None, str]:
    code = error.code() if hasattr(error, "code") else None
    return code, (error.details() if hasattr(error, "details") else "") or ""


def is_transport_reset(error: grpc.RpcError) -> bool:
    """A stream ended by its link rather than by a server (INTERNAL or UNKNOWN from the transport)."""
    code, details = _code_details(error)
    transport = code in (grpc.StatusCode.INTERNAL, grpc.StatusCode.UNKNOWN)
    return transport and any(s in details for s in TRANSPORT_RESETS)


def is_stream_break(error: grpc.RpcError) -> bool:
    """A stream ended by its link or its replica going away, not by a verdict on it, so it
    is resumed: UNAVAILABLE, a transport reset, or CANCELLED that this process did not
    cause. A router answers its replica's death with RST_STREAM(CANCEL), which grpc reports
    as CANCELLED; a server shutting down cancels its streams the same way."""
    code, details = _code_details(error)
    if code == grpc.StatusCode.CANCELLED:
        return not any(s in details for s in LOCAL_CANCELS)
    return is_retryable(code) or is_transport_reset(error)
