"""The client's decisions without I/O: stream resumption and retries (sans-IO, as h11).

``StreamCore`` keeps the books of one resumable localization stream: which scans are
unanswered, which go (again) on the next stream, what an answer or the end of a stream
means, and when a broken stream is reopened or given up. ``UnaryRetry`` decides how long a
unary call waits before its next try. Neither sleeps, reads a clock nor touches a socket:
the drivers (``stream.ResumableStream`` with threads, ``aio._AsyncResumableStream`` with
tasks, and the two clients' ``_call``) pass in events and the time, and act on the answer.
The core is not thread-safe; the threaded driver holds its lock around every call.
"""

from __future__ import annotations

import random
from collections import OrderedDict, deque
from dataclasses import dataclass
from typing import Any

import grpc

from soar_client.errors import BadScanError, SoarError, UnavailableError, from_rpc_error, from_status_number
from soar_client.link import Backoff, is_retryable, is_transport_reset, retry_delay
from soar_client.options import ClientOptions
from soar_client.results import StreamItem, result_from_proto

# ---- what the driver does next ------------------------------------------------------------


@dataclass(frozen=True)
class Continue:
    """Nothing to do: wait for the next event."""


@dataclass(frozen=True)
class Reconnect:
    """Wait ``delay_s``, then ``reopen()`` and open a new stream."""

    delay_s: float


@dataclass(frozen=True)
class Fail:
    """End the stream by raising ``error``."""

    error: SoarError


Action = Continue | Reconnect | Fail
CONTINUE = Continue()


class UnaryRetry:
    """Retries of one unary call: UNAVAILABLE only, bounded by count and by time budget."""

    def __init__(self, options: ClientOptions, started: float) -> None:
        self._options = options
        self._started = started
        self.attempt = 0

    def after(self, code: grpc.StatusCode | None, now: float) -> float | None:
        """Seconds to wait before trying again after a failure with ``code``, or None: give up."""
        if not is_retryable(code):
            return None
        wait = retry_delay(
            self.attempt,
            now - self._started,
            retries=self._options.retries,
            budget_s=self._options.retry_budget_s,
            backoff=self._options.backoff,
        )
        if wait is not None:
            self.attempt += 1
        return wait


class StreamCore:
    """The books of a resumable stream. Every scan is unanswered until a response with its
    request_id arrives; a reopened stream sends every unanswered scan first, in order; a
    response for a scan already answered is dropped, so each scan gets one answer."""

    def __init__(
        self,
        *,
        window: int,
        answer_timeout: float,
        retries: int,
        backoff: Backoff,
        rng: random.Random | None = None,
    ) -> None:
        if window < 1:
            raise ValueError("window must be >= 1")
        self.window = window
        self.answer_timeout = answer_timeout
        self.retries = retries
        self.backoff = backoff
        self._rng = rng
        self.attempt = 0  # the stream now open; events of older ones are stale
        self.input_done = False
        self._unanswered: OrderedDict[str, tuple[Any, int]] = OrderedDict()  # rid -> (request, bytes)
        self._answered: set[str] = set()
        self._outbox: deque[str] = deque()
        self._sent_at: dict[str, float] = {}
        self._local: deque[StreamItem] = deque()  # answered on this side, not yet yielded
        self._failures = 0  # consecutive broken streams without an answer in between

    # ---- the caller's scans ---------------------------------------------------------------

    def has_room(self) -> bool:
        return len(self._unanswered) < self.window

    def admit(self, rid: str) -> bool:
        """True if ``rid`` may be built and sent; a duplicate is answered here with an error."""
        if rid in self._unanswered or rid in self._answered:
            self._local.append(StreamItem(rid, error=BadScanError(f"duplicate request_id {rid!r}")))
            return False
        return True

    def queue(self, rid: str, request: Any, nbytes: int) -> None:
        self._unanswered[rid] = (request, nbytes)
        self._outbox.append(rid)

    def refuse(self, rid: str, message: str) -> None:
        """The scan could not be encoded: it is answered here with BadScanError."""
        self._answered.add(rid)
        self._local.append(StreamItem(rid, error=BadScanError(message)))

    def end_input(self) -> None:
        self.input_done = True

    # ---- the request side -----------------------------------------------------------------

    def next_request(self, now: float) -> Any | None:
        """The next request to write on the open stream, or None when none is queued."""
        while self._outbox:
            rid = self._outbox.popleft()
            entry = self._unanswered.get(rid)
            if entry is not None:  # else answered meanwhile (a late answer from the last stream)
                self._sent_at[rid] = now
                return entry[0]
        return None

    def writing_done(self) -> bool:
        """The request side may half-close: no more input and nothing left to write."""
        return self.input_done and not self._outbox

    # ---- the response side ----------------------------------------------------------------

    def receive(self, resp: Any, now: float) -> StreamItem | None:
        """A response -> the item to yield, or None for a duplicate (or a stranger's)."""
        rid = resp.request_id
        entry = self._unanswered.pop(rid, None)
        if entry is None:
            return None
        self._answered.add(rid)
        self._failures = 0
        latency = (now - self._sent_at.pop(rid, now)) * 1000.0
        nbytes = entry[1]
        if resp.WhichOneof("outcome") == "error":
            err = from_status_number(resp.error.code, resp.error.message)
            return StreamItem(rid, error=err, bytes_sent=nbytes, latency_ms=latency)
        result = result_from_proto(resp.result, bytes_sent=nbytes, latency_ms=latency)
        return StreamItem(rid, result=result, bytes_sent=nbytes, latency_ms=latency)

    def take_local(self) -> StreamItem | None:
        """An item answered on this side (duplicate id, unencodable scan), in order."""
        return self._local.popleft() if self._local else None

    def stream_ended(self, attempt: int, error: grpc.RpcError | None) -> Action:
        """Stream ``attempt`` ended, cleanly (``error`` None) or with an RPC error."""
        if attempt != self.attempt:
            return CONTINUE  # an older stream, already replaced
        if error is None:
            if self.input_done and not self._unanswered:
                return CONTINUE  # done; what is left to yield is local
            return self._broken(UnavailableError("UNAVAILABLE: stream ended with scans unanswered"))
        if is_retryable(error.code()) or is_transport_reset(error):
            # Resending is safe: answers are paired by request id and the unanswered ones resent.
            return self._broken(from_rpc_error(error))
        return Fail(from_rpc_error(error))

    def tick(self, now: float) -> Action:
        """Time passed without an event: a scan waiting past the answer timeout breaks the stream."""
        oldest = min(self._sent_at.values(), default=None)
        if oldest is not None and now - oldest > self.answer_timeout:
            stalled = f"UNAVAILABLE: no answer within {self.answer_timeout:.1f} s"
            return self._broken(UnavailableError(stalled))
        return CONTINUE

    def _broken(self, error: SoarError) -> Action:
        if self._failures >= self.retries:
            return Fail(error)
        delay = self.backoff.delay(self._failures, self._rng)
        self._failures += 1
        return Reconnect(delay)

    def reopen(self) -> int:
        """A new stream: every unanswered scan is queued again, oldest first. Returns its attempt."""
        self.attempt += 1
        self._outbox = deque(self._unanswered.keys())
        self._sent_at.clear()
        return self.attempt

    def finished(self) -> bool:
        """Every scan answered and yielded, and no more input."""
        return self.input_done and not self._unanswered and not self._local
